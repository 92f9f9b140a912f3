"""Scoring a teleoperation: lesion contact and penetration, free-space velocity tracking, coverage.

* ``lesion_max_penetration_mm`` — how far the centre line of the CDM (the corners of its
  notch-joint chain from the fixture's first sample fraction to the tip) got beyond the lesion wall itself (0 when it
  stayed inside; the curette's radius, ``teleop.margin_mm``, is not subtracted: the run's
  ``constraint_violations`` judge that margin, this says whether bone outside the lesion was
  reached by the centre line). Simulated devices only: it is measured on the
  simulator's *true* CDM against the true lesion in the true cup, which the controller never sees;
  on real devices nothing measures the whole CDM, and it is None;
* ``lesion_unkept_body_left_mm`` — how far the true CDM's corners before the first sample
  fraction (neither kept nor judged) that began inside the lesion got out of it, deeper along
  the entry axis than the CDM's base began (the channel's, outside from the start, and a CDM
  withdrawn into it are no finding); simulated devices only, None on real devices;
* ``lesion_contact_ticks`` — ticks on which the lesion fixture was active;
* ``mean_velocity_tracking_error_mm_s`` — the commanded tip velocity against the achieved one,
  both averaged over ``window_s``, over windows in which no fixture was active and the command was
  steady (free-space tracking). The achieved velocity is the true tip's in simulation and the
  tracked marker's (in the believed cup frame) on real devices;
* the coverage of the lesion wall by the same tip;
* ``tip_travel_mm`` — the straight-line distance from the tip's first position to its last;
  ``tip_path_mm`` — the length of the way the true tip went (simulated devices only: a tracked
  marker's path length would be mostly its noise; None on real devices).
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from tandem.analysis.coverage import CoverageMap
from tandem.fixtures.lesion import LesionMesh
from tandem.kinematics.transforms import invert
from tandem.runtime.events import RunContext, RunOutcome, TickEvent
from tandem.teleop.goal import TeleopSource

if TYPE_CHECKING:
    from tandem.sim.world import SimWorld

FloatArray = NDArray[np.float64]


class TeleopScorer:
    """Runner observer: the tip against the lesion, and free-space velocity tracking.

    Args:
        source: the teleoperation source (its last clamped command, cup frame).
        T_base_cup: the cup frame the tip is measured in (the true one in simulation).
        lesion: the lesion (cup frame) or None.
        reach_m: the coverage reach.
        world: the simulated setup (None on real devices: the tracked marker is the tip).
        sample_fraction: in simulation, the true CDM's points from this fraction of its length to
            the tip count for the penetration (the points the lesion fixture keeps inside).
        window_s: the velocity averaging window.

    """

    def __init__(
        self,
        source: TeleopSource,
        T_base_cup: FloatArray,
        lesion: LesionMesh | None,
        *,
        reach_m: float,
        world: SimWorld | None = None,
        sample_fraction: float = 0.5,
        window_s: float = 0.1,
    ) -> None:
        self.world = world
        self.lesion = lesion
        T = invert(np.asarray(T_base_cup, dtype=np.float64))
        self._R, self._t = T[:3, :3], T[:3, 3]
        self.source = source
        self.window_s = window_s
        # The centre line's corners (segment ends and notches) from the first sample fraction on.
        n = 2 * world.truth.params.n_joints if world is not None else 0
        self._first = min(n, int(np.floor(sample_fraction * n)))
        self.max_penetration_m = 0.0
        # The stretch before the first sample fraction (not kept): how far its corners that
        # began inside the lesion got out of it (the channel it starts in is no finding).
        self._unkept0: NDArray[np.bool_] | None = None  # the corners that began inside
        self._base_depth0 = 0.0  # the CDM base's depth along the entry axis at the start [m]
        self.unkept_left_m = 0.0
        self.unkept_left_at: tuple[float, float] | None = None  # (time [s], fraction of length)
        self._n_corners = n
        self.contact_ticks = 0
        self.coverage = CoverageMap(lesion.vertices_m, lesion.faces, reach_m) if lesion else None
        self.start_tip_cup: FloatArray | None = None
        self.last_tip_cup: FloatArray | None = None
        self.path_m = 0.0
        self._hist: deque[tuple[float, FloatArray, FloatArray, bool]] = deque()
        self._errors: list[float] = []

    def on_start(self, context: RunContext) -> None:
        """Nothing to prepare."""
        del context

    def _tip(self, tick: TickEvent) -> FloatArray:
        p = self.world.true_tip_base() if self.world is not None else tick.marker_base
        return np.asarray(self._R @ p + self._t, dtype=np.float64)

    def on_tick(self, tick: TickEvent) -> None:
        """Score the tick."""
        tip = self._tip(tick)
        visible = bool(np.all(np.isfinite(tip)))
        if visible:
            if self.start_tip_cup is None:
                self.start_tip_cup = tip
            elif self.last_tip_cup is not None:
                self.path_m += float(np.linalg.norm(tip - self.last_tip_cup))
            self.last_tip_cup = tip
        if "lesion" in tick.step.result.active:
            self.contact_ticks += 1
        if self.lesion is not None and self.world is not None:
            body = self.world.cdm_to_base(self.world.truth.centre_line()) @ self._R.T + self._t
            _, _, signed = self.lesion.closest(body)
            self.max_penetration_m = max(self.max_penetration_m, float(signed[self._first :].max()))
            self._score_unkept(tick.time_s, signed[: self._first], body[: self._first, 2])
        if self.coverage is not None:
            self.coverage.update(tip)
        self._track_velocity(tick, tip, visible)

    def _score_unkept(self, time_s: float, signed: FloatArray, depth: FloatArray) -> None:
        """How far the unkept stretch's corners that began inside the lesion got out of it.

        Those that began outside lie in the channel to the lesion (the start says so), where
        their distance to the mesh changes as the shaft moves: no finding; nor is a corner
        shallower along the entry axis than the CDM's base began (``depth``, cup z [m]): the
        CDM withdrawn back into the channel it came through.
        """
        if not signed.size:
            return
        if self._unkept0 is None:
            self._unkept0 = signed <= 0.0
            self._base_depth0 = float(depth[0])
        judged = self._unkept0 & (depth > self._base_depth0)
        left = np.where(judged, signed, -np.inf)
        i = int(np.argmax(left))
        if left[i] > self.unkept_left_m:
            self.unkept_left_m = float(left[i])
            self.unkept_left_at = (time_s, i / max(self._n_corners, 1))

    def _track_velocity(self, tick: TickEvent, tip: FloatArray, visible: bool) -> None:
        free = visible and tick.sent and not tick.step.result.active
        cmd = np.array(self.source.command_cup_mps)
        h = self._hist
        h.append((tick.time_s, tip, cmd, free))
        while len(h) > 2 and h[1][0] <= tick.time_s - self.window_s + 1e-9:
            h.popleft()  # keep one sample at or before the window's start
        t0, p0, _, _ = h[0]
        if tick.time_s - t0 >= self.window_s - 1e-9 and all(e[3] for e in h):
            cmds = np.array([e[2] for e in h])
            if np.ptp(cmds, axis=0).max() < 1e-9:  # a steady command over the window
                v = (tip - p0) / (tick.time_s - t0)
                self._errors.append(float(np.linalg.norm(v - cmds[-1])))

    def on_end(self, outcome: RunOutcome) -> None:
        """Nothing to close."""
        del outcome

    def summary(self) -> dict[str, object]:
        """The teleoperation keys of the run's JSON summary."""
        start, last = self.start_tip_cup, self.last_tip_cup
        return {
            "lesion_max_penetration_mm": (
                max(self.max_penetration_m, 0.0) * 1e3
                if self.lesion is not None and self.world is not None
                else None
            ),
            "lesion_unkept_body_left_mm": (
                self.unkept_left_m * 1e3
                if self.lesion is not None and self.world is not None
                else None
            ),
            "lesion_contact_ticks": self.contact_ticks,
            "mean_velocity_tracking_error_mm_s": (
                float(np.mean(self._errors)) * 1e3 if self._errors else None
            ),
            "free_motion_windows": len(self._errors),
            "coverage_fraction": self.coverage.fraction if self.coverage is not None else None,
            "start_tip_cup_mm": None if start is None else (start * 1e3).tolist(),
            "final_tip_cup_mm": None if last is None else (last * 1e3).tolist(),
            "tip_travel_mm": (
                None if start is None or last is None else float(np.linalg.norm(last - start)) * 1e3
            ),
            "tip_path_mm": self.path_m * 1e3 if self.world is not None else None,
        }
