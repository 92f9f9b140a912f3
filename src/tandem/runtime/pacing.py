"""Pacing a control loop on the host clock."""

from __future__ import annotations

import time

from tandem._validate import positive


class RealTimePacer:
    """A :class:`~tandem.hardware.Pacer` on ``time.monotonic``.

    Each tick starts one period after the last (sleeping out the rest of the period); a late
    tick starts at once and the loop never tries to catch up.
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = positive("period_s", period_s)
        self._start = 0.0
        self._next: float | None = None

    def begin(self) -> float:
        """Wait for the tick's start time and return it [s, monotonic]."""
        now = time.monotonic()
        if self._next is not None and now < self._next:
            time.sleep(self._next - now)
            now = time.monotonic()
        self._start = now
        self._next = now + self.period_s
        return now

    def end(self) -> float:
        """The tick's work time so far [s] (the wait happens at the next :meth:`begin`)."""
        return time.monotonic() - self._start
