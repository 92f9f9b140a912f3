"""Scoring a simulated trial from the simulator's truth: a runner observer that only sim/ has.

It counts, from the moment the first waypoint is reached (as the paper scores a traversal):

* the tracked error as the paper measures it — every new, visible tracker frame of the marker,
  its distance to the path (in the cup as the system believes it lies);
* the true error — the true tip at every tick, its distance to the path in the true cup;
* constraint violations on true geometry — the paper's fixtures at the true setup, each tick, by
  their true margins, and the true joint and cable speeds against the velocity limits;
* fixture activity — per fixture, the ticks on which it had an active row, and its smallest true
  margin (mm or degrees, as the key names).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from tandem.fixtures.base import Fixture
from tandem.fixtures.joint_limits import JointVelocityLimits
from tandem.kinematics.transforms import invert
from tandem.runtime.events import RunContext, RunOutcome, TickEvent
from tandem.runtime.observers import TrackedError
from tandem.sim.world import SimWorld

FloatArray = NDArray[np.float64]

#: A true-geometry violation counts when it exceeds this [m, rad, or the limit's unit]: 10 µm,
#: above what the encoders resolve at the shaft (2π/2^20 rad × 0.5 m ≈ 3 µm).
VIOLATION_TOLERANCE = 1e-5


class TrialScorer:
    """Runner observer that scores a simulated trial on the world's true state.

    Args:
        world: the simulated setup (its true state is read here, never by the controller).
        judge: the paper's fixtures at the true geometry.
        T_base_cup_true: the true cup frame.

    """

    def __init__(
        self,
        world: SimWorld,
        judge: Sequence[Fixture],
        T_base_cup_true: FloatArray,
    ) -> None:
        self.world = world
        self.judged = [f for f in judge if not isinstance(f, JointVelocityLimits)]
        self.speed_limits = next((f for f in judge if isinstance(f, JointVelocityLimits)), None)
        T_cup_base = invert(T_base_cup_true)
        self._R_cb, self._t_cb = T_cup_base[:3, :3], T_cup_base[:3, 3]
        self.violation_kinds = {f.name: 0 for f in judge}
        self.active_ticks = {f.name: 0 for f in judge}
        self.min_margins: dict[str, float] = {}
        self.tracked = TrackedError()
        self.true_tips: list[FloatArray] = []
        self.iterations: list[int] = []
        self.solve_times: list[float] = []
        self.true_tip_cup = np.full(3, np.nan)

    def on_start(self, context: RunContext) -> None:
        """Prepare the tracked error."""
        self.tracked.on_start(context)

    def on_tick(self, tick: TickEvent) -> None:
        """Score one tick on the true state."""
        self.tracked.on_tick(tick)
        true_tip = self.world.true_tip_base()
        self.true_tip_cup = self._R_cb @ true_tip + self._t_cb
        if not self.tracked.scored:
            return
        st_true = self.world.true_state
        for f in self.judged:
            margin = f.margin(st_true)
            if margin < -VIOLATION_TOLERANCE:
                self.violation_kinds[f.name] += 1
            self._record(f.named_margins(st_true, margin))
        if self.speed_limits is not None:
            self._judge_speeds(self.speed_limits)
        result = tick.step.result
        if tick.step.status.moves:
            self.iterations.append(result.iterations)
            self.solve_times.append(result.solve_time_s)
        for name in result.active:
            if name in self.active_ticks:
                self.active_ticks[name] += 1
        self.true_tips.append(self.true_tip_cup)

    def on_end(self, outcome: RunOutcome) -> None:
        """Nothing to close."""
        del outcome

    # -- helpers --------------------------------------------------------------------------------
    def _record(self, margins: dict[str, float]) -> None:
        for key, value in margins.items():
            if value < self.min_margins.get(key, math.inf):
                self.min_margins[key] = value

    def _judge_speeds(self, limits: JointVelocityLimits) -> None:
        speed = np.append(self.world.arm.qd, self.world.cable_speed_mps)
        tol = VIOLATION_TOLERANCE
        if np.any(speed > limits.upper_speed + tol) or np.any(speed < limits.lower_speed - tol):
            self.violation_kinds[limits.name] += 1
        spare = np.minimum(limits.upper_speed - speed, speed - limits.lower_speed)
        self._record(
            {
                f"{limits.name}_deg_s": float(np.rad2deg(spare[:6].min())),
                f"{limits.name}_cable_mm_s": float(spare[6] * 1e3),
            }
        )

    def true_tip(self) -> FloatArray:
        """(3,) the true tip in the true cup frame at the last tick [m]."""
        return self.true_tip_cup

    @property
    def duration_s(self) -> float:
        """Time from the first waypoint to the end of the run [s]."""
        return self.tracked.duration_s


__all__ = ["VIOLATION_TOLERANCE", "TrialScorer"]
