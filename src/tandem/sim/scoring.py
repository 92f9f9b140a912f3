"""Scoring a simulated trial from the simulator's truth: a runner observer that only sim/ has.

It counts, from the moment the first waypoint is reached (as the paper scores a traversal):

* the tracked error as the paper measures it — every new, visible tracker frame of the marker,
  its distance to the path (in the cup as the system believes it lies);
* the true error — the true tip at every tick, its distance to the path in the true cup;

and from the first tick (the approach to the first waypoint moves the robot too):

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
from tandem.fixtures.lesion import LesionFixture
from tandem.kinematics.coupled import CoupledState
from tandem.kinematics.transforms import invert
from tandem.runtime.events import RunContext, RunOutcome, TickEvent
from tandem.runtime.observers import TrackedError
from tandem.sim.true_margins import RECHECK_BAND, BatchMargin, TrueStates, batch_margin, speed_judge
from tandem.sim.world import SimWorld

FloatArray = NDArray[np.float64]

#: A true-geometry violation counts when it exceeds this [m, rad, or the limit's unit]: 10 µm,
#: above what the encoders resolve at the shaft (2π/2^20 rad × 0.5 m ≈ 3 µm).
VIOLATION_TOLERANCE = 1e-5


#: The version of what a trial's scores mean; bumped when the rules change, so that a sweep does
#: not reuse records scored by other rules (2: violations judged from the first tick).
SCORING_VERSION = 2

#: Scored ticks kept before they are judged together (bounds the scorer's memory).
BATCH_TICKS = 1024


class TrialScorer:
    """Runner observer that scores a simulated trial on the world's true state.

    Each tick records the true joints, CDM base, shaft axis and speeds; the fixtures with a
    batched margin (:mod:`tandem.sim.true_margins`: the paper's RCM, cone, wall and limits) judge
    them every :data:`BATCH_TICKS` ticks and at the end, any other fixture judges each tick on
    :attr:`SimWorld.true_state`, and a lesion on the true CDM's own points at its sample fractions
    (:meth:`SimWorld.true_points_base`: the simulator's chain, not the model's arc at true q).
    :attr:`violation_kinds` and :attr:`min_margins` judge what is pending before they answer, so
    they are up to date whenever they are read.

    Args:
        world: the simulated setup (its true state is read here, never by the controller).
        judge: the paper's fixtures at the true geometry.
        T_base_cup_true: the true cup frame.
        from_start: score the errors from the first tick (teleoperation has no first
            waypoint); violations and fixture activity are always judged from the first tick.

    """

    def __init__(
        self,
        world: SimWorld,
        judge: Sequence[Fixture],
        T_base_cup_true: FloatArray,
        *,
        from_start: bool = False,
    ) -> None:
        self.world = world
        self.judged = [f for f in judge if not isinstance(f, JointVelocityLimits)]
        self.speed_limits = next((f for f in judge if isinstance(f, JointVelocityLimits)), None)
        self._batched = [(f, batch_margin(f)) for f in self.judged]
        self._each_tick = [f for f, b in self._batched if b is None]
        self.T_base_cup_true = np.asarray(T_base_cup_true, dtype=np.float64)
        T_cup_base = invert(T_base_cup_true)
        self._R_cb, self._t_cb = T_cup_base[:3, :3], T_cup_base[:3, 3]
        self._violations = {f.name: 0 for f in judge}
        self.active_ticks = {f.name: 0 for f in judge}
        # Smallest named margins: per judged fixture in order, then the speeds.
        last = [self.speed_limits] if self.speed_limits is not None else []
        self._mins: dict[str, dict[str, float]] = {f.name: {} for f in [*self.judged, *last]}
        self.tracked = TrackedError(from_start=from_start)
        self.true_tips: list[FloatArray] = []
        self.iterations: list[int] = []
        self.solve_times: list[float] = []
        self.true_tip_cup = np.full(3, np.nan)
        # The pending batch: references to the world's per-period arrays (each is new per period).
        self._q_arm: list[FloatArray] = []
        self._cable: list[float] = []
        self._T: list[FloatArray] = []
        self._qd_arm: list[FloatArray] = []
        self._cable_speed: list[float] = []

    def on_start(self, context: RunContext) -> None:
        """Prepare the tracked error."""
        self.tracked.on_start(context)

    def on_tick(self, tick: TickEvent) -> None:
        """Score one tick on the true state."""
        self.tracked.on_tick(tick)
        world = self.world
        self.true_tip_cup = self._R_cb @ world.true_tip_base() + self._t_cb
        arm = world.arm
        self._q_arm.append(arm.q)
        self._cable.append(world.cable.position)
        self._T.append(world.T_base_cdmbase)
        self._qd_arm.append(arm.qd)
        self._cable_speed.append(world.cable_speed_mps)
        if self._each_tick:
            st_true = world.true_state
            for f in self._each_tick:
                margin = (
                    f.margin_of_points(
                        world.true_points_base(f.sample_fractions),
                        world.true_points_base(f.body_fractions),
                    )
                    if isinstance(f, LesionFixture)
                    else f.margin(st_true)
                )
                if margin < -VIOLATION_TOLERANCE:
                    self._violations[f.name] += 1
                self._record(f.name, f.named_margins(st_true, margin))
        if len(self._T) >= BATCH_TICKS:
            self._judge_batch()
        for name in tick.active:
            if name in self.active_ticks:
                self.active_ticks[name] += 1
        if not self.tracked.scored:
            return
        result = tick.step.result
        if tick.step.status.moves:
            self.iterations.append(result.iterations)
            self.solve_times.append(result.solve_time_s)
        self.true_tips.append(self.true_tip_cup)

    def on_end(self, outcome: RunOutcome) -> None:
        """Judge the ticks still pending."""
        del outcome
        self._judge_batch()

    @property
    def violation_kinds(self) -> dict[str, int]:
        """Per fixture, the ticks (from the first) on which the true state violated it."""
        self._judge_batch()
        return self._violations

    @property
    def min_margins(self) -> dict[str, float]:
        """Per reporting key (``NAME_mm``, ``NAME_deg``, …), the smallest true margin."""
        self._judge_batch()
        out: dict[str, float] = {}
        for mins in self._mins.values():
            out.update(mins)
        return out

    # -- helpers --------------------------------------------------------------------------------
    def _record(self, fixture: str, margins: dict[str, float]) -> None:
        mins = self._mins[fixture]
        for key, value in margins.items():
            if value < mins.get(key, math.inf):
                mins[key] = value

    def _judge_batch(self) -> None:
        """Judge the pending ticks with the batched margins and the velocity limits."""
        if not self._T:
            return
        T = np.array(self._T)
        q = np.empty((T.shape[0], 7))
        q[:, :6] = self._q_arm
        q[:, 6] = self._cable
        states = TrueStates(q=q, p_base=T[:, :3, 3], axis=T[:, :3, 2])
        for f, batch in self._batched:
            if batch is not None:
                self._judge_batched(f, batch, states)
        limits = self.speed_limits
        if limits is not None:
            speed = np.empty_like(q)
            speed[:, :6] = self._qd_arm
            speed[:, 6] = self._cable_speed
            over, named = speed_judge(limits, speed, VIOLATION_TOLERANCE)
            self._violations[limits.name] += over
            self._record(limits.name, named)
        for pending in (self._q_arm, self._cable, self._T, self._qd_arm, self._cable_speed):
            pending.clear()

    def _judge_batched(self, f: Fixture, batch: BatchMargin, states: TrueStates) -> None:
        margins = batch.margins(states)
        below = margins < -VIOLATION_TOLERANCE
        if batch.named is not None:  # exact: the fixture's own arithmetic
            self._violations[f.name] += int(np.count_nonzero(below))
            self._record(f.name, batch.named(states))
            return
        # Batched margins agree with f.margin to rounding: the ticks near the threshold, and
        # those that may hold the batch's minimum, are judged by f itself (exact results).
        near = np.abs(margins + VIOLATION_TOLERANCE) <= RECHECK_BAND
        count = int(np.count_nonzero(below & ~near))
        for i in np.flatnonzero(near):
            count += f.margin(self._state_at(states, int(i))) < -VIOLATION_TOLERANCE
        self._violations[f.name] += count
        finite = ~np.isnan(margins)
        if not finite.any():
            return
        lowest = float(margins[finite].min())
        for i in np.flatnonzero(margins <= lowest + RECHECK_BAND):
            st = self._state_at(states, int(i))
            self._record(f.name, f.named_margins(st, f.margin(st)))

    def _state_at(self, states: TrueStates, i: int) -> CoupledState:
        """The true state of the batch's tick ``i`` (as :attr:`SimWorld.true_state` was then)."""
        return CoupledState.build(self.world.kin_true, states.q[i].copy())

    def true_tip(self) -> FloatArray:
        """(3,) the true tip in the true cup frame at the last tick [m]."""
        return self.true_tip_cup

    @property
    def duration_s(self) -> float:
        """Time from the first waypoint to the end of the run [s]."""
        return self.tracked.duration_s


__all__ = ["BATCH_TICKS", "SCORING_VERSION", "VIOLATION_TOLERANCE", "TrialScorer"]
