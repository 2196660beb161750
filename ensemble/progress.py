"""Progress of long steps on stderr: a live line on a terminal, and in a log a line every few
percent or every ``interval`` seconds, each with the sims done, the rate and the time left."""

from __future__ import annotations

import sys
import time


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 else \
        f"{seconds // 60}:{seconds % 60:02d}"


class Progress:
    """``label: k/n sims (p%), r sims/s, t left`` for ``total`` units of work.

    enabled: False prints nothing; stream: default stderr; on a terminal the line is redrawn
    at most every 0.2 s, elsewhere a new line is printed each ``percent`` % or ``interval`` s."""

    def __init__(self, total: int, label: str, *, enabled: bool = True, stream=None, unit: str = "sims",
                 percent: float = 5.0, interval: float = 30.0):
        self.total, self.label, self.unit = int(total), label, unit
        self.enabled = enabled and self.total > 0
        self.stream = stream or sys.stderr
        self.live = bool(getattr(self.stream, "isatty", lambda: False)())
        self.percent, self.interval = percent, interval
        self.done = 0
        self.start = self._last_time = time.perf_counter()
        self._last_done = 0

    def line(self) -> str:
        elapsed = time.perf_counter() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        eta = _duration(left) if left == left else "?"
        return (f"{self.label}: {self.done}/{self.total} {self.unit} ({100 * self.done / self.total:.0f}%), "
                f"{rate:.3g} {self.unit}/s, {eta} left")

    def update(self, n: int = 1) -> None:
        """``n`` more units done."""
        self.done += n
        if not self.enabled:
            return
        now = time.perf_counter()
        finished = self.done >= self.total
        if self.live:
            if finished or now - self._last_time >= 0.2:
                self.stream.write("\r" + self.line() + ("\n" if finished else ""))
                self._last_time = now
        elif (finished or 100 * (self.done - self._last_done) / self.total >= self.percent
              or now - self._last_time >= self.interval):
            self.stream.write(self.line() + "\n")
            self._last_time, self._last_done = now, self.done
        self.stream.flush()

    def close(self) -> None:
        """End a live line left open by an interrupted step."""
        if self.enabled and self.live and self.done < self.total:
            self.stream.write("\n")
            self.stream.flush()
