"""Rate-limited warnings: the first few of each reason, then a periodic summary with counts.

A peer that sends 20,000 bad frames must not write 20,000 log lines. Both sides use this
for what a peer can cause (rejected frames and requests, refused handshakes).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter


class Throttle:
    """``warn(reason, msg, *args)`` logs the first ``first`` warnings of each reason; after
    that, at most one line every ``every_s`` seconds, with the counts since the last one."""

    def __init__(self, log: logging.Logger, first: int = 5, every_s: float = 30.0) -> None:
        self.log = log
        self.first = first
        self.every_s = every_s
        self.total: Counter[str] = Counter()
        self._held: Counter[str] = Counter()
        self._last = time.monotonic()
        self._lock = threading.Lock()

    def warn(self, reason: str, msg: str, *args: object) -> None:
        with self._lock:
            self.total[reason] += 1
            if self.total[reason] <= self.first:
                self.log.warning(msg, *args)
                if self.total[reason] == self.first:
                    self.log.warning(
                        "further %r warnings are summarized every %.0f s", reason, self.every_s
                    )
                return
            self._held[reason] += 1
            now = time.monotonic()
            if now - self._last >= self.every_s:
                self._flush(now)

    def _flush(self, now: float) -> None:
        if self._held:
            counts = ", ".join(f"{r}: {n}" for r, n in sorted(self._held.items()))
            self.log.warning(
                "in the last %.0f s, %d more warnings (%s); last: see above",
                now - self._last,
                sum(self._held.values()),
                counts,
            )
            self._held.clear()
        self._last = now

    def flush(self) -> None:
        """The summary of what is held, now (at shutdown)."""
        with self._lock:
            self._flush(time.monotonic())
