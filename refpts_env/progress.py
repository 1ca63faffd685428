"""A plain progress bar for long commands: items done, rate, time left.

On a terminal it redraws one line (``\\r``); elsewhere (a log file, CI) it prints a line at most
every ``log_every_s`` seconds and at the end, so logs stay short. It writes to ``stderr`` so the
command's table on ``stdout`` stays clean.
"""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO


def format_duration(seconds: float) -> str:
    """``75`` -> ``"1m15s"``, ``3725`` -> ``"1h02m"``; ``"?"`` for an unknown (infinite/NaN) duration."""
    if not math.isfinite(seconds):
        return "?"
    s = max(0, round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


class Progress:
    """Progress of ``total`` items of work.

    Args:
        total: items to do (> 0).
        label: what an item is, e.g. ``"jobs"``, ``"episodes"``, ``"frames"``.
        done: items already done before this run (resumed work); they count toward the bar but
            not toward the rate.
        stream: where to write (default ``sys.stderr``).
        enabled: False writes nothing.
        log_every_s: on a non-terminal stream, the shortest interval between two lines.
    """

    def __init__(
        self,
        total: int,
        label: str = "items",
        done: int = 0,
        stream: TextIO | None = None,
        enabled: bool = True,
        log_every_s: float = 30.0,
    ) -> None:
        self.total = max(int(total), 1)
        self.label = label
        self.done = int(done)
        self._start_done = int(done)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.log_every_s = log_every_s
        self._t0 = time.monotonic()
        self._last_log = -float("inf")
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def line(self) -> str:
        """The current progress as one line: bar, count, rate, time left."""
        frac = min(self.done / self.total, 1.0)
        width = 24
        fill = round(frac * width)
        elapsed = time.monotonic() - self._t0
        new = self.done - self._start_done
        rate = new / elapsed if elapsed > 0 and new > 0 else math.nan
        left = (self.total - self.done) / rate if math.isfinite(rate) and rate > 0 else math.nan
        rate_s = f"{rate:.2f} {self.label}/s" if math.isfinite(rate) else f"- {self.label}/s"
        return (
            f"[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} {self.label}  {rate_s}  "
            f"elapsed {format_duration(elapsed)}  left {format_duration(left)}"
        )

    def update(self, n: int = 1) -> None:
        """``n`` more items are done."""
        self.done += n
        if not self.enabled:
            return
        now = time.monotonic()
        final = self.done >= self.total
        if self._tty:
            self.stream.write("\r" + self.line() + ("\n" if final else ""))
            self.stream.flush()
        elif final or now - self._last_log >= self.log_every_s:
            self._last_log = now
            self.stream.write(self.line() + "\n")
            self.stream.flush()

    def close(self) -> None:
        """End the bar's line on a terminal if the work stopped early."""
        if self.enabled and self._tty and self.done < self.total:
            self.stream.write("\n")
            self.stream.flush()


__all__ = ["Progress", "format_duration"]
