"""Refusals in the log without flooding it: the first of each (robot, reason) at once, with its detail;
after that, one line every ``every_s`` seconds with the counts per robot and reason.

Under a flood a line per refused message (tens of thousands a second) buries everything else and costs
the ingest more than the refusal itself. Memory is bounded: past ``max_pairs`` distinct (robot, reason)
pairs in one window, the rest are pooled under robot ``_other``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter

MAX_PAIRS = 10_000
# (robot, reason) pairs shown by name in one summary line; the rest as "and N more".
SHOWN = 20


class RefusalLog:
    def __init__(self, logger: logging.Logger, every_s: float = 5.0, max_pairs: int = MAX_PAIRS) -> None:
        self._log = logger
        self.every_s = every_s
        self._max_pairs = max_pairs
        self._lock = threading.Lock()
        self._window: Counter[tuple[str, str]] = Counter()
        self._seen: set[tuple[str, str]] = set()
        self._window_start = time.monotonic()
        self.lines = 0  # log lines written (tests and the flood bench read it)

    def refused(self, robot_id: str, reason: str, detail: str, *, quiet: bool = False, count: int = 1) -> None:
        """Count ``count`` refusals; the first of a (robot, reason) is logged at once unless ``quiet``."""
        pair = (robot_id, reason)
        first = False
        with self._lock:
            if not self._window:
                self._window_start = time.monotonic()  # a summary covers the time since the refusals began
            if pair not in self._window and len(self._window) >= self._max_pairs:
                pair = ("_other", reason)
            self._window[pair] += count
            if pair not in self._seen and len(self._seen) < self._max_pairs:
                self._seen.add(pair)
                first = not quiet
                self.lines += first  # under the lock: zenoh's callbacks and the worker both count
        if first:
            self._log.warning("refused %s from %s: %s (further refusals are summed every %.0f s)", reason, robot_id,
                              detail, self.every_s, extra={"robot_id": robot_id, "reason": reason})  # fmt: skip

    def flush(self, *, force: bool = False) -> str | None:
        """Write the summary line if a window has passed (or ``force``); returns it (None: nothing)."""
        now = time.monotonic()
        with self._lock:
            if not self._window or (not force and now - self._window_start < self.every_s):
                return None
            window, self._window = self._window, Counter()
            elapsed = now - self._window_start
            self._window_start = now
            self.lines += 1
        top = window.most_common(SHOWN)
        parts = [f"{robot} {reason} x{n}" for (robot, reason), n in top]
        more = len(window) - len(top)
        line = (f"refused {sum(window.values())} messages in the last {elapsed:.1f} s: {', '.join(parts)}"
                + (f" and {more} more (robot, reason) pairs" if more > 0 else ""))
        self._log.warning(line, extra={"refusals": {f"{r}/{c}": n for (r, c), n in top}})
        return line
