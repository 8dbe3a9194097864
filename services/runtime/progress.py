"""Progress of long commands: a bar on a terminal, plain periodic lines otherwise (logs, CI)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """``update(done)`` as work advances; ``close()`` at the end. Redraws at most every 0.2 s on a
    terminal; elsewhere writes one line every ``every_s`` seconds and a final line."""

    def __init__(self, label: str, total: int | None = None, *, stream: TextIO | None = None,
                 every_s: float = 5.0, width: int = 30) -> None:
        self.label = label
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s
        self.width = width
        self.done = 0
        self._t0 = time.monotonic()
        self._last = -1e9

    def _line(self) -> str:
        elapsed = max(time.monotonic() - self._t0, 1e-9)
        rate = self.done / elapsed
        if self.total:
            frac = min(1.0, self.done / self.total)
            eta = (self.total - self.done) / rate if rate > 0 else float("inf")
            bar = "#" * round(frac * self.width) + "-" * (self.width - round(frac * self.width))
            eta_text = f"{eta:.0f} s" if eta != float("inf") else "?"
            return f"{self.label} [{bar}] {100 * frac:5.1f}% {self.done}/{self.total} {rate:.0f}/s eta {eta_text}"
        return f"{self.label} {self.done} done, {rate:.0f}/s, {elapsed:.0f} s"

    def update(self, done: int, total: int | None = None) -> None:
        self.done = done
        if total is not None:
            self.total = total
        now = time.monotonic()
        if self.tty and now - self._last >= 0.2:
            self.stream.write("\r" + self._line() + "\x1b[K")
            self.stream.flush()
            self._last = now
        elif not self.tty and now - self._last >= self.every_s:
            self.stream.write(self._line() + "\n")
            self.stream.flush()
            self._last = now

    def advance(self, n: int = 1) -> None:
        self.update(self.done + n)

    def close(self) -> None:
        end = "\n" if self.tty else ""
        self.stream.write(("\r" if self.tty else "") + self._line() + end + ("" if self.tty else "\n"))
        self.stream.flush()
