"""Pacing a control loop on the host clock."""

from __future__ import annotations

import time

from tandem._validate import positive
from tandem.hardware.interfaces import Pacer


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


class WallClockPacer:
    """Another pacer (the simulator's) held to the host clock: one tick per period of wall time.

    The simulator advances its physics as fast as it can; an operator at a live view needs it to
    run as fast as real time and no faster. Ticks keep the inner pacer's clock.
    """

    def __init__(self, inner: Pacer) -> None:
        self.inner = inner
        self.period_s = inner.period_s
        self._wall = RealTimePacer(inner.period_s)

    def begin(self) -> float:
        """Wait for the tick's wall-clock start, then start the inner tick."""
        self._wall.begin()
        return self.inner.begin()

    def end(self) -> float:
        """The inner pacer's end."""
        return self.inner.end()
