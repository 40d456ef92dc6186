"""A plain progress line with rate and ETA, for long runs (sweeps, studies)."""

from __future__ import annotations

import math
import sys
import time



class Progress:
    """A plain stderr progress line with rate and ETA (no dependency).

    On a terminal the line is redrawn in place; otherwise one line is printed per update,
    at most every ``min_interval`` seconds (and at the end).
    """

    def __init__(self, total: int, done: int = 0, label: str = "sweep", stream=None, enabled: bool = True,
                 min_interval: float = 5.0):
        self.total, self.done, self.label = total, done, label
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.min_interval = 0.0 if self.tty else min_interval
        self.t0 = time.perf_counter()
        self.computed = 0
        self.failed = 0
        self._last = -math.inf

    def update(self, n: int, failed: int = 0) -> None:
        self.done += n
        self.computed += n
        self.failed += failed
        now = time.perf_counter()
        if not self.enabled or (now - self._last < self.min_interval and self.done < self.total):
            return
        self._last = now
        self.stream.write(("\r" if self.tty else "") + self.line(now) + ("" if self.tty else "\n"))
        if self.tty and self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()

    def line(self, now: float | None = None) -> str:
        now = time.perf_counter() if now is None else now
        elapsed = now - self.t0
        rate = self.computed / elapsed if elapsed > 0 else 0.0
        left = self.total - self.done
        eta = left / rate if rate > 0 else math.inf
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        return (f"{self.label} [{bar}] {self.done}/{self.total} ({100 * frac:.0f}%) {rate:.1f} samples/s "
                f"elapsed {_hms(elapsed)} ETA {_hms(eta)} failed {self.failed}")


def _hms(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


