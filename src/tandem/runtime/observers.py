"""Observers every run can use: the tracked error as the paper measures it, and OpenIGTLink."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.analysis.tracking import distance_to_polyline, is_tracked_sample
from tandem.hardware.interfaces import TIP_TOOL
from tandem.kinematics.transforms import invert
from tandem.runtime.events import RunContext, RunOutcome, Supervision, TickEvent

FloatArray = NDArray[np.float64]


class TrackedError:
    """Collects the tracked-error samples (:mod:`tandem.analysis.tracking`) in the cup frame.

    A sample is each new, visible tracker frame of the tip marker once the first waypoint is
    reached; its error is the distance to the path. Markers are taken into the cup frame as the
    system believes it lies (the paper's own measurement: tracker and calibration alike).
    """

    def __init__(self, *, from_start: bool = False) -> None:
        self.from_start = from_start  # score every tick (goals without waypoints: teleoperation)
        self.markers_cup: list[FloatArray] = []
        self.started_at: float | None = None
        self.end_time = 0.0
        self._last_frame = -1
        self._T = np.eye(4)
        self._waypoints_cup = np.zeros((0, 3))

    def on_start(self, context: RunContext) -> None:
        """Remember the believed cup frame and the path in it."""
        self._T = invert(context.T_base_cup)
        pts = context.goal_points_base
        self._waypoints_cup = pts @ self._T[:3, :3].T + self._T[:3, 3] if pts.size else pts

    def on_tick(self, tick: TickEvent) -> None:
        """Take the tick's sample, if it is one."""
        started = self.from_start or int(getattr(tick.step.goal, "index", 0)) >= 1
        if started and self.started_at is None:
            self.started_at = tick.time_s
        self.end_time = tick.time_s
        frame = tick.frame
        if frame is None or frame.frame == self._last_frame:
            return  # no frame, or no new one: never a sample (is_tracked_sample needs a new frame)
        if is_tracked_sample(frame.frame, self._last_frame, frame.tool(TIP_TOOL).visible, started):
            R, t = self._T[:3, :3], self._T[:3, 3]
            self.markers_cup.append(R @ tick.marker_base + t)
        self._last_frame = frame.frame

    def on_end(self, outcome: RunOutcome) -> None:
        """Nothing to close."""
        del outcome

    @property
    def scored(self) -> bool:
        """Whether scoring has started (the first waypoint was reached)."""
        return self.started_at is not None

    @property
    def duration_s(self) -> float:
        """Time from the first waypoint to the end of the run [s]."""
        return self.end_time - self.started_at if self.started_at is not None else 0.0

    def errors_m(self, waypoints_cup: FloatArray | None = None) -> FloatArray:
        """(N,) the samples' distances to the path [m]."""
        wp = self._waypoints_cup if waypoints_cup is None else waypoints_cup
        if not self.markers_cup or wp.shape[0] == 0:
            return np.zeros(0)
        return distance_to_polyline(np.array(self.markers_cup), wp)

    def summary(self) -> dict[str, Any]:
        """The tracked errors' ``mean_error_mm``, ``max_error_mm``, ``std_error_mm``.

        With ``tracker_samples`` and ``traversal_s`` (from the first waypoint reached to the
        end, as the simulator's).
        """
        e = self.errors_m() * 1e3
        return {
            "mean_error_mm": float(e.mean()) if e.size else float("nan"),
            "max_error_mm": float(e.max()) if e.size else float("nan"),
            "std_error_mm": float(e.std(ddof=1)) if e.size > 1 else float("nan"),
            "tracker_samples": int(e.size),
            "traversal_s": self.duration_s,
        }


class IGTLObserver:
    """Streams the robot to 3D Slicer: ``Flange``, ``CDMBase`` and ``Tip`` every tick, ``Path`` once.

    Poses are in the robot base frame; the streamer converts to millimetres. The tip's pose is
    the model's tip frame with its position replaced by the controller's tip estimate (the marker
    where the tracker sees it), as the run log records it. A tick without an estimate (the marker
    out of sight, an invalid reading) sends nothing: the robot is held still then, so the last
    poses sent stay right; nor does the tick that stops the run (its marker may be the wild one
    that stopped it, which the streamer would refuse).
    """

    def __init__(self, streamer: Any) -> None:
        self.streamer = streamer

    def on_start(self, context: RunContext) -> None:
        """Send the goal path."""
        if context.goal_points_base.size:
            self.streamer.send_path(context.goal_points_base)

    def on_tick(self, tick: TickEvent) -> None:
        """Send the three poses."""
        st = tick.state
        estimate = tick.step.tip_estimate
        if st is None or estimate is None or tick.verdict.action is Supervision.STOP:
            return
        T_tip = np.array(st.T_base_tip)
        T_tip[:3, 3] = estimate
        self.streamer.send_poses(tick.time_s, st.T_base_flange, st.T_base_cdmbase, T_tip)

    def on_end(self, outcome: RunOutcome) -> None:
        """The streamer is stopped by whoever started it."""
        del outcome
