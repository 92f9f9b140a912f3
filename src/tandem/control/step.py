"""One control step as a pure function (paper §V, loop steps 1–7).

``control_step(controller, measurement, goal, tracking, settings) -> StepOutput``: forward
kinematics; the model tip translated onto the tracked marker when a new tracker frame arrives;
the goal's requested tip displacement (a path's next waypoint, a teleoperation velocity, …)
limited to the tip speed; the QP. Goals and the tracker correction are immutable values: the step
returns their next versions, so the same inputs always give the same outputs. The runner calls
exactly this, on simulated and on real devices.

For a path, ``dx_obj = k_p dx + k_d Δdx`` with ``dx`` from the tip estimate to the current
waypoint; ``k_d`` multiplies the change of ``dx`` over one period (the paper's ``k_d d(dx)/dt``
times ``dt``) so that both terms are displacements in metres. A waypoint is passed when the tip
estimate is within the tolerance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum
from typing import Protocol

import numpy as np
import numpy.typing as npt

from tandem._validate import as_matrix, frozen_new, positive
from tandem.control.controller import Controller
from tandem.control.estimation.adaptive import AdaptiveFeedback
from tandem.control.result import FloatArray, Status, TickResult
from tandem.errors import InvalidInputError
from tandem.kinematics.coupled import CoupledState


class TrackerLossPolicy(Enum):
    """What to do while the tip marker is not visible."""

    HOLD = "hold"  # hold still until it is seen again (default, safest)
    MODEL = "model"  # continue on the kinematic model plus the last measured offset


@dataclass(frozen=True)
class StepSettings:
    """Settings of the control loop (defaults: the paper's §VI)."""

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
        time_s: the tick's time [s] (runner clock).
        marker_time_s: when the tracker frame was captured [s] (runner clock; its latency).
        arm_velocity: (6,) the arm's measured joint velocities [rad/s] (the servo lag's carry;
            None: not reported, taken as at rest).

    """

    q: FloatArray
    marker_base: FloatArray | None = None
    frame: int = 0
    time_s: float = 0.0
    marker_time_s: float = 0.0
    arm_velocity: FloatArray | None = None


@dataclass(frozen=True)
class TipTracking:
    """The tracker correction: the offset of the marker from the model tip, and frame bookkeeping.

    Attributes:
        offset: (3,) marker − model tip at the last visible frame [m], or None before the first.
        last_frame: the last tracker frame number used.
        lost: whether the last new frame had the marker out of sight.

    """

    offset: FloatArray | None = None
    last_frame: int = -1
    lost: bool = False


class Goal(Protocol):
    """Where the tip should go: each tick it turns the tip estimate into a requested displacement.

    Implementations are immutable; :meth:`advance` returns the goal's next state.
    """

    @property
    def point(self) -> FloatArray | None:
        """(3,) the current target point in the base frame [m], or None (none, or done)."""
        ...

    def advance(self, tip: FloatArray, settings: StepSettings) -> tuple[Goal, FloatArray | None]:
        """``(next goal, dx_obj)``.

        ``dx_obj`` is the requested tip displacement (3,) [m] before the speed limit, or None
        when the goal is complete.
        """
        ...


@dataclass(frozen=True)
class PathState:
    """Progress along a path of waypoints (base frame [m]): the paper's path-following goal."""

    waypoints: FloatArray
    index: int = 0
    prev_dx: FloatArray | None = None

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
    def point(self) -> FloatArray | None:
        """The current waypoint, or None when done."""
        return None if self.done else self.waypoints[self.index]

    def advance(
        self, tip: FloatArray, settings: StepSettings
    ) -> tuple[PathState, FloatArray | None]:
        """Pass every waypoint already within the tolerance (paper step 6), then ``k_p dx + k_d Δdx``."""
        waypoints = self.waypoints
        index = self.index
        n = waypoints.shape[0]
        tol2 = settings.waypoint_tolerance_m**2
        dx: FloatArray | None = None
        while index < n:
            d = waypoints[index] - tip
            if float(d @ d) >= tol2:
                dx = d  # the current waypoint's displacement
                break
            index += 1
        if dx is None:  # every waypoint passed
            return (self if index == self.index else self._next(index, None)), None
        prev_dx = self.prev_dx if index == self.index else None  # a new waypoint starts afresh
        dx_obj = settings.kp * dx
        if prev_dx is not None:
            dx_obj = dx_obj + settings.kd * (dx - prev_dx)
        return self._next(index, dx), dx_obj

    def _next(self, index: int, prev_dx: FloatArray | None) -> PathState:
        """``replace(self, index=index, prev_dx=prev_dx)``, without its ``__init__`` per tick."""
        if type(self) is not PathState:  # a subclass may have fields of its own
            return replace(self, index=index, prev_dx=prev_dx)
        return frozen_new(
            PathState, {"waypoints": self.waypoints, "index": index, "prev_dx": prev_dx}
        )


@dataclass(frozen=True)
class StepOutput:
    """Result of one step: the step to command, the next goal and tracking, and diagnostics."""

    dq: FloatArray
    goal: Goal
    tracking: TipTracking
    result: TickResult
    tip_estimate: FloatArray | None
    goal_point: FloatArray | None
    state: CoupledState | None = None
    request: FloatArray | None = None  # dx_obj after the speed limit (base frame [m])

    @property
    def status(self) -> Status:
        """The tick's status."""
        return self.result.status


def _hold(
    goal: Goal,
    tracking: TipTracking,
    status: Status,
    message: str,
    tip: FloatArray | None,
    state: CoupledState | None,
) -> StepOutput:
    result = TickResult.hold(status, message)
    return StepOutput(np.zeros(7), goal, tracking, result, tip, goal.point, state)


def track_tip(
    p_model: FloatArray, measurement: Measurement, tracking: TipTracking
) -> tuple[TipTracking, bool]:
    """Update the tracker correction from a measurement; returns ``(tracking, visible_now)``.

    A frame number not seen before carries new data: a visible marker sets the offset, a NaN
    marker marks the tracker as lost. A repeated frame number changes nothing.
    """
    marker = measurement.marker_base
    if marker is None or measurement.frame == tracking.last_frame:
        return tracking, not tracking.lost
    if all(map(math.isfinite, marker.tolist())):  # visible
        return _tracking(marker - p_model, measurement.frame, False), True
    return _tracking(tracking.offset, measurement.frame, True), False


def _tracking(offset: FloatArray | None, last_frame: int, lost: bool) -> TipTracking:
    """``TipTracking(offset, last_frame, lost)`` without the frozen dataclass's ``__init__``."""
    return frozen_new(TipTracking, {"offset": offset, "last_frame": last_frame, "lost": lost})


def speed_capped(dx: FloatArray, settings: StepSettings) -> FloatArray:
    """(3,) ``dx`` [m] scaled down to at most a period's motion at the tip speed limit."""
    limit = settings.tip_speed_mps * settings.dt
    norm = math.sqrt(float(dx @ dx))
    return dx * (limit / norm) if norm > limit else dx


def control_step(
    controller: Controller,
    measurement: Measurement,
    goal: Goal,
    tracking: TipTracking,
    settings: StepSettings,
    feedback: AdaptiveFeedback | None = None,
) -> StepOutput:
    """One tick of the control loop.

    Pure with the paper's static feedback (``feedback`` None): the same inputs give the same
    outputs. The adaptive feedback is a stateful estimator that this call advances.
    """
    try:
        state = controller.kinematics.state(measurement.q)
    except InvalidInputError as exc:
        return _hold(goal, tracking, Status.INVALID_INPUT, f"measurement: {exc}", None, None)
    marker = measurement.marker_base
    if marker is not None and marker.shape != (3,):
        msg = f"measurement: marker_base must have shape (3,); got {marker.shape}"
        return _hold(goal, tracking, Status.INVALID_INPUT, msg, None, state)
    column: FloatArray | None = None
    prior: FloatArray | None = None
    if feedback is not None:
        est = feedback.estimate(
            state,
            measurement.time_s,
            marker,
            measurement.frame,
            measurement.marker_time_s,
            settings.dt,
        )
        if est.tip is None:
            msg = "tip marker not visible: holding still"
            return _hold(goal, tracking, Status.TRACKER_LOST, msg, None, state)
        tip, column, prior = est.tip, est.column, est.prior
    else:
        p_model = state.p_tip
        if marker is not None:
            tracking, _ = track_tip(p_model, measurement, tracking)
            if tracking.lost and (
                settings.on_tracker_loss is TrackerLossPolicy.HOLD or tracking.offset is None
            ):
                msg = "tip marker not visible: holding still"
                return _hold(goal, tracking, Status.TRACKER_LOST, msg, None, state)
        offset = tracking.offset
        tip = p_model if offset is None else p_model + offset
    goal, dx_obj = goal.advance(tip, settings)
    if dx_obj is None:
        return _hold(goal, tracking, Status.PATH_COMPLETE, "the goal is complete", tip, state)
    dx_obj = speed_capped(dx_obj, settings)
    result = controller.solve(
        state,
        dx_obj,
        dt=settings.dt,
        cdm_column=column,
        prior=prior,
        arm_velocity=measurement.arm_velocity,
    )
    return frozen_new(  # StepOutput(...) without its per-field __init__ (once per tick)
        StepOutput,
        {
            "dq": result.dq,
            "goal": goal,
            "tracking": tracking,
            "result": result,
            "tip_estimate": tip,
            "goal_point": goal.point,
            "state": state,
            "request": dx_obj,
        },
    )
