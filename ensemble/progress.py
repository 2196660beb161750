"""Progress for long loops: a one-line counter on stderr with rate and time left."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator


def progress_iter(items: Iterable, label: str, enabled: bool = True, stream=None) -> Iterator:
    """Yield ``items`` while printing ``label: k/n, rate, eta`` (nothing if not ``enabled``)."""
    items = list(items)
    stream = stream or sys.stderr
    start = time.perf_counter()
    for k, item in enumerate(items):
        yield item
        if enabled:
            elapsed = time.perf_counter() - start
            eta = elapsed / (k + 1) * (len(items) - k - 1)
            end = "\n" if k + 1 == len(items) else "\r"
            stream.write(f"{label}: {k + 1}/{len(items)}  {elapsed:6.1f} s elapsed, {eta:6.1f} s left{end}")
            stream.flush()
