"""One control step as a pure function (paper §V, loop steps 1–7).

``control_step(controller, measurement, path, settings) -> StepOutput``: forward kinematics;
the model tip translated onto the tracked marker when a new tracker frame arrives; ``dx`` to the
current waypoint; the objective ``dx_obj = k_p dx + k_d Δdx`` limited to the tip speed; the QP; the
waypoint advanced when the tip estimate is within the tolerance. The simulator and the hardware
runner call exactly this.

``k_d`` multiplies the change of ``dx`` over one period (the paper's ``k_d d(dx)/dt`` times ``dt``)
so that both terms are displacements in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum

import numpy as np
import numpy.typing as npt

from tandem._validate import as_matrix, positive
from tandem.control.controller import Controller
from tandem.control.result import FloatArray, Status, TickResult
from tandem.errors import InvalidInputError


class TrackerLossPolicy(Enum):
    """What to do while the tip marker is not visible."""

    HOLD = "hold"  # hold still until it is seen again (default, safest)
    MODEL = "model"  # continue on the kinematic model plus the last measured offset


@dataclass(frozen=True)
class StepSettings:
    """Settings of the path-following loop (defaults: the paper's §VI)."""

    dt: float = 0.008
    kp: float = 0.8
    kd: float = 0.2
    tip_speed_mps: float = 0.0005
    waypoint_tolerance_m: float = 0.001
    on_tracker_loss: TrackerLossPolicy = TrackerLossPolicy.HOLD

    def __post_init__(self) -> None:
        positive("dt", self.dt)
        positive("kp", self.kp)
        positive("kd", self.kd, allow_zero=True)
        positive("tip_speed_mps", self.tip_speed_mps)
        positive("waypoint_tolerance_m", self.waypoint_tolerance_m)


@dataclass(frozen=True)
class Measurement:
    """What the hardware reports at one tick.

    Attributes:
        q: (7,) measured arm joints [rad] and cable length [m].
        marker_base: (3,) tip marker position in the robot base frame [m] (NaN when the tracker
            cannot see it), or None when no tracker is used.
        frame: tracker frame number; a frame number not seen before carries new data.

    """

    q: FloatArray
    marker_base: FloatArray | None = None
    frame: int = 0


@dataclass(frozen=True)
class PathState:
    """Progress along a path of waypoints (base frame [m])."""

    waypoints: FloatArray
    index: int = 0
    prev_dx: FloatArray | None = None
    tip_offset: FloatArray | None = None
    last_frame: int = -1
    marker_lost: bool = False

    @classmethod
    def start(cls, waypoints: npt.ArrayLike) -> PathState:
        """A fresh path state; ``waypoints`` is (N, 3) in metres, base frame."""
        arr = np.asarray(waypoints, dtype=np.float64)
        n = arr.shape[0] if arr.ndim == 2 else 0
        if n == 0:
            raise InvalidInputError(f"a path needs at least one waypoint; got shape {arr.shape}")
        return cls(waypoints=as_matrix("waypoints", arr, (n, 3)))

    @property
    def done(self) -> bool:
        """All waypoints reached."""
        return bool(self.index >= self.waypoints.shape[0])

    @property
    def goal(self) -> FloatArray | None:
        """The current waypoint, or None when done."""
        return None if self.done else self.waypoints[self.index]


@dataclass(frozen=True)
class StepOutput:
    """Result of one step: the step to command, the new path state and diagnostics."""

    dq: FloatArray
    path: PathState
    result: TickResult
    tip_estimate: FloatArray | None
    goal: FloatArray | None

    @property
    def status(self) -> Status:
        """The tick's status."""
        return self.result.status


def _hold(path: PathState, status: Status, message: str, tip: FloatArray | None) -> StepOutput:
    return StepOutput(np.zeros(7), path, TickResult.hold(status, message), tip, path.goal)


def control_step(
    controller: Controller, measurement: Measurement, path: PathState, settings: StepSettings
) -> StepOutput:
    """One tick of the path-following loop (pure: the same inputs give the same outputs)."""
    try:
        state = controller.kinematics.state(measurement.q)
    except InvalidInputError as exc:
        return _hold(path, Status.INVALID_INPUT, f"measurement: {exc}", None)
    p_model = state.p_tip
    offset = path.tip_offset
    marker = measurement.marker_base
    if marker is not None:
        if marker.shape != (3,):
            msg = f"measurement: marker_base must have shape (3,); got {marker.shape}"
            return _hold(path, Status.INVALID_INPUT, msg, None)
        if measurement.frame != path.last_frame:
            visible = bool(np.all(np.isfinite(marker)))
            path = replace(path, last_frame=measurement.frame, marker_lost=not visible)
            if visible:
                offset = marker - p_model
                path = replace(path, tip_offset=offset)
        if path.marker_lost and (
            settings.on_tracker_loss is TrackerLossPolicy.HOLD or offset is None
        ):
            return _hold(path, Status.TRACKER_LOST, "tip marker not visible: holding still", None)
    tip = p_model if offset is None else p_model + offset
    # Advance past every waypoint already within the tolerance (paper step 6).
    index = path.index
    n = path.waypoints.shape[0]
    tol2 = settings.waypoint_tolerance_m**2
    while index < n:
        d = path.waypoints[index] - tip
        if float(d @ d) >= tol2:
            break
        index += 1
    if index != path.index:
        path = replace(path, index=index, prev_dx=None)
    if path.done:
        return _hold(path, Status.PATH_COMPLETE, "every waypoint reached", tip)
    goal = path.waypoints[path.index]
    dx = goal - tip
    dx_obj = settings.kp * dx
    if path.prev_dx is not None:
        dx_obj = dx_obj + settings.kd * (dx - path.prev_dx)
    limit = settings.tip_speed_mps * settings.dt
    norm = math.sqrt(float(dx_obj @ dx_obj))
    if norm > limit:
        dx_obj = dx_obj * (limit / norm)
    result = controller.solve(state, dx_obj, dt=settings.dt)
    path = replace(path, prev_dx=dx)
    return StepOutput(result.dq, path, result, tip, goal)
