"""Files written whole: each is written to a temporary file in its folder, then renamed into
place (``os.replace``), so that a file that exists is complete (a full disk or a kill leaves
the old file, or none). The temporary names the host and process that writes it, so that the
next write of the file removes what killed writers on the same host left."""

from __future__ import annotations

import os
import socket
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Iterator

HOST = socket.gethostname().replace("/", "_")


def _temporaries(path: Path) -> str:
    """The glob pattern of the temporaries of ``path`` written on this host."""
    return f".{path.name}.tmp-{HOST}-*"


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists (POSIX; elsewhere every process is taken to exist)."""
    if os.name != "posix":
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by another user
        return True
    return True


def _sweep(path: Path) -> None:
    """Remove the temporaries of ``path`` that writers on this host, now gone, left (names that
    end in exactly ``<pid>-<8 hex digits>`` after this host's: not those of a host whose name
    extends this one's, such as ``node-12`` beside ``node``)."""
    prefix = len(_temporaries(path)) - 1
    for tmp in path.parent.glob(_temporaries(path)):
        pid, _, tag = tmp.name[prefix:].partition("-")
        if pid.isdigit() and len(tag) == 8 and all(c in "0123456789abcdef" for c in tag) and not _alive(int(pid)):
            tmp.unlink(missing_ok=True)


@contextmanager
def replacing(path) -> Iterator[BinaryIO]:
    """A binary file that replaces ``path`` when the block ends without error (made with the
    permissions of a new file; the temporary is removed on error). A file-system error is
    raised again naming ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        _sweep(path)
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
