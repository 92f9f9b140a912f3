"""Goals other than the paper's waypoint follower: tracking a path's closest point and tangent.

The paper heads for the current waypoint and passes it within 1 mm (:class:`~tandem.control.step.
PathState`). Heading for a point up to a millimetre ahead cuts the inside of every tight curve.
:class:`PathTracker` instead splits the request into a cross-track part — straight back to the
closest point of the path, over a time constant ``τ`` — and an along-track part along the path's
tangent, which gets what the tip speed limit leaves::

    dx_obj = (dt/τ) e_⊥ + a t̂,   a = √((v dt)² - |(dt/τ) e_⊥|²)  (0 when the correction takes it all),

so the tip goes back onto the path first and then along it. The tracker first brings the tip
onto the first waypoint, within ``start_tolerance_m`` (the traversal starts on the path, not
a millimetre off it). Progress is the arc length of the closest point, which never goes back;
waypoints count as reached as progress passes them, and the path is complete when the tip is
within the waypoint tolerance of the last one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem._validate import as_matrix, positive
from tandem.control.step import StepSettings
from tandem.errors import InvalidInputError

FloatArray = NDArray[np.float64]

#: How far ahead of the current progress the closest point is searched at most [m] (a few
#: waypoints); a tick searches no farther than the waypoint tolerance plus four ticks' motion, so
#: that progress never jumps to a later part of the path that passes close by (a hairpin, an
#: out-and-back), skipping the waypoints between.
SEARCH_AHEAD_M = 0.004
#: The largest share of a tick's speed budget the cross-track correction takes: the rest (at
#: least 44 %) moves along the path, so that a noisy tip estimate (the static Jacobian's: raw
#: tracker noise) cannot stall the progress. 0.9 keeps the adaptive Jacobian's errors as they
#: were (0.8 raised its true maxima by a third).
CROSS_TRACK_SHARE = 0.9


@dataclass(frozen=True)
class PathTracker:
    """Tracking a polyline (base frame [m]): cross-track correction first, then along the tangent.

    Attributes:
        waypoints: (N, 3) the path.
        arc: (N,) arc length at each waypoint [m].
        progress_m: arc length of the closest point so far (never decreases).
        index: waypoints passed (progress past them).
        missed: of those, the ones passed with the tip farther than the waypoint tolerance from
            the path on every tick since the waypoint before (not reached: a tip that cuts a
            corner by millimetres has not followed it; one noisy estimate does not miss one).
        nearest_m: the smallest distance of the tip from the path since the last waypoint
            passed [m].
        prev_error: the previous cross-track error (for ``k_d``).

    """

    waypoints: FloatArray
    arc: FloatArray
    progress_m: float = 0.0
    index: int = 0
    missed: int = 0
    nearest_m: float = math.inf
    prev_error: FloatArray | None = None
    cross_track_time_s: float = 0.25
    start_tolerance_m: float = 0.0001

    @classmethod
    def start(cls, waypoints: npt.ArrayLike) -> PathTracker:
        """A fresh tracker on (N, 3) waypoints in metres (at least two, not all the same)."""
        arr = np.asarray(waypoints, dtype=np.float64)
        n = arr.shape[0] if arr.ndim == 2 else 0
        if n < 2:
            raise InvalidInputError(f"a tracked path needs at least 2 waypoints; got {n}")
        wp = as_matrix("waypoints", arr, (n, 3))
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
        positive("path length", float(arc[-1]))
        return cls(waypoints=wp, arc=arc)

    @property
    def done(self) -> bool:
        """All waypoints reached."""
        return bool(self.index >= self.waypoints.shape[0])

    @property
    def point(self) -> FloatArray | None:
        """The next waypoint ahead, or None when done."""
        return None if self.done else self.waypoints[self.index]

    @property
    def reached(self) -> int:
        """Waypoints passed with the tip within the waypoint tolerance of the path."""
        return self.index - self.missed

    def closest(
        self, tip: FloatArray, ahead_m: float = SEARCH_AHEAD_M
    ) -> tuple[float, FloatArray, FloatArray]:
        """Arc length, point and unit tangent of the path's closest point near the progress.

        Only the path within ``ahead_m`` of arc length past the progress is searched.
        """
        wp, arc = self.waypoints, self.arc
        # The segment holding the progress (the last one at the path's end).
        lo = min(max(int(np.searchsorted(arc, self.progress_m, side="right")) - 1, 0), len(wp) - 2)
        # The segments that start within the window (the last one cut at its end, below).
        starts = int(np.searchsorted(arc, self.progress_m + ahead_m, side="right"))
        hi = min(max(starts, lo + 1), len(wp) - 1)
        a = wp[lo:hi]
        ab = wp[lo + 1 : hi + 1] - a
        l2 = np.einsum("ij,ij->i", ab, ab)
        # Each segment up to the window's end (the last one may reach past it).
        length = np.sqrt(l2)
        end = np.clip((self.progress_m + ahead_m - arc[lo:hi]) / np.maximum(length, 1e-30), 0, 1)
        t = np.clip(np.einsum("ij,ij->i", tip - a, ab) / np.maximum(l2, 1e-30), 0.0, end)
        pts = a + t[:, None] * ab
        d2 = np.einsum("ij,ij->i", tip - pts, tip - pts)
        k = int(np.argmin(d2))
        s = float(arc[lo + k] + t[k] * length[k])
        tangent = ab[k] / max(float(length[k]), 1e-30)
        return s, pts[k], tangent

    def advance(
        self, tip: FloatArray, settings: StepSettings
    ) -> tuple[PathTracker, FloatArray | None]:
        """Progress, reached waypoints and the request (None when the path is complete)."""
        if self.index == 0:  # first onto the start of the path, precisely
            d = self.waypoints[0] - tip
            if float(d @ d) >= self.start_tolerance_m**2:
                return self, settings.kp * d
            return replace(self, index=1), settings.kp * d
        tol = settings.waypoint_tolerance_m
        budget = settings.tip_speed_mps * settings.dt
        s, p_close, tangent = self.closest(tip, min(SEARCH_AHEAD_M, tol + 4.0 * budget))
        progress = max(self.progress_m, s)
        index = max(int(np.searchsorted(self.arc, progress + 1e-12, side="right")), 1)
        n = self.waypoints.shape[0]
        last = self.waypoints[-1]
        if index >= n - 1:
            index = n - 1
            if float((last - tip) @ (last - tip)) < tol * tol:
                return replace(self, progress_m=progress, index=n), None
        error = p_close - tip
        off = math.sqrt(float(error @ error))
        missed, nearest = self.missed, min(self.nearest_m, off)
        if index > self.index:
            if nearest > tol:
                missed += index - self.index  # passed, but never near the path since the last
            nearest = off
        correction = (settings.dt / self.cross_track_time_s) * error
        c2 = float(correction @ correction)
        cap = CROSS_TRACK_SHARE * budget
        if c2 > cap * cap:
            correction = correction * (cap / math.sqrt(c2))
            c2 = cap * cap
        along = math.sqrt(budget * budget - c2) if c2 < budget * budget else 0.0
        remaining = float(self.arc[-1] - progress)
        # Near the end, head for the last waypoint itself.
        request = settings.kp * (last - tip) if remaining < budget else correction + along * tangent
        nxt = replace(
            self,
            progress_m=progress,
            index=index,
            missed=missed,
            nearest_m=nearest,
            prev_error=error,
        )
        return nxt, request
