"""Files written whole: each is written to a temporary file in its folder, then renamed into
place (``os.replace``), so that a file that exists is complete (a full disk or a kill leaves
the old file, or none)."""

from __future__ import annotations

import os
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Iterator


@contextmanager
def replacing(path) -> Iterator[BinaryIO]:
    """A binary file that replaces ``path`` when the block ends without error (made with the
    permissions of a new file; the temporary is removed on error). A file-system error is
    raised again naming ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "xb") as f:
            yield f
        os.replace(tmp, path)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` whole (:func:`replacing`); returns ``path``."""
    with replacing(path) as f:
        f.write(text.encode())
    return Path(path)
