"""The safety supervisor: the same for simulated and real devices, between the controller and them.

It watches what comes in and what goes out, independently of the controller:

* **inputs** — a joint reading that jumps further than the joints can move in a period is
  implausible (stop); tracker data older than ``tracker_max_age_s`` are stale (stop); a tip marker
  out of sight holds the robot until it is back, and stops the run after ``tracker_loss_stop_s``;
  so does a tracked tip that jumps away from the model's by more than ``tip_jump_m`` (a
  reflection, a swapped tool, a bumped reference body);
* **every step before it is sent** — within the velocity and position limits, and, on the
  kinematic model at the configuration it leads to (not on the controller's linear rows), no hard
  fixture violated or, where the robot is already outside one, not violated further;
* **time** — a tick whose work took longer than the period missed its deadline (stop); a
  controller that cannot find a safe step for ``hold_stop_s`` ends the run (stop).

Its verdicts are values (:class:`~tandem.runtime.events.Verdict`); the runner acts on them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from tandem._validate import lag_fraction, positive
from tandem.control.result import Status
from tandem.control.step import StepOutput
from tandem.errors import InvalidInputError
from tandem.fixtures.base import Fixture, FixtureContext, Hardness, Revised, check_fixtures
from tandem.fixtures.halfspace import RawRows
from tandem.fixtures.joint_limits import JointPositionLimits, JointVelocityLimits
from tandem.hardware.interfaces import TIP_TOOL, TrackerFrame
from tandem.kinematics.coupled import N_ARM, CoupledKinematics, CoupledState
from tandem.kinematics.jit import NUMBA_AVAILABLE
from tandem.runtime.events import RUN, Supervision, Verdict
from tandem.runtime.limits import MAX_SUBSTEPS, MOST_WAIT_S, MOST_WAIT_WHY, substeps

if TYPE_CHECKING:
    from tandem.control.compiled.check import StepCheck

FloatArray = NDArray[np.float64]


#: How far the model's tip must move for a path's steps to count as progress [m].
STALL_MOTION_M = 1e-4


@dataclass(frozen=True)
class SupervisorSettings:
    """Limits of the supervisor.

    Attributes:
        tracker_max_age_s: tracker data older than this stop the run (a frozen tracker).
        tracker_loss_stop_s: the tip marker may be out of sight this long (holding still).
        hold_stop_s: the controller may hold (infeasible, unsafe, invalid input) this long.
        reading_speed_factor: a joint reading may move at most this times the fastest the
            controller may move the joint (its velocity limit fixture's speed, at most the rated
            speed; the rated speed without one) over the time since the previous reading (at
            least one period); the cable's at most this times ``cable_speed_mps`` (or the
            velocity limits' cable speed, where faster), likewise. A glitch smaller than
            the rated speed's would otherwise reach the controller as a true state.
        cable_speed_mps: the fastest the cable drive can move [m/s] (10 mm/s: the EPOS's highest
            profile velocity, 12,000 rpm through the 24:1 gear at 1 mm a turn, is 8.3 mm/s).
        step_resolution_m: a step whose tip, CDM base or flange moves farther than this [m] is
            also checked at points along it, no farther apart (a step between two states inside
            a fixture may not pass outside it; at most ``MAX_SUBSTEPS`` parts, beyond which the
            step is refused). Between two points, a tracked point may lie about half of it
            outside.
        margin_tolerance: numerical tolerance of the fixture and limit checks [m, rad].
        require_tracker: stop when a tracker frame carries no tip tool at all.
        compiled: check steps with the compiled kernels (numba; on where it is installed): the
            next state, the limits and every margin of a fixture that has a kernel in one
            call; the same verdicts and messages as the reference (False).
        servo_lag: the arm servo's lag ``c`` (as :class:`~tandem.control.ControllerSettings`):
            a step ``dq`` moves the arm ``(1 - c)·dq + c·qd·dt`` from its measured velocity
            ``qd``; the limits and fixtures are checked where the arm will be, the velocity
            limits on the command.
        start_tip_agreement_m: at the first frame that sees the tip marker, its position may lie
            this far from the model's tip [m]; farther, the calibration (hand-eye, CDM model)
            does not match the robot and the run stops (before it moves: until that frame the
            controller holds for want of the tracker). None: not checked. 3 mm: the simulated
            starts of every built-in path measure 0.3–1.4 mm (the CDM model's own error).
        tip_jump_m: each new frame's tracked tip, less the model's tip, may lie this far from
            that difference's running mean (over about ten frames: the calibration and CDM
            model error, which change slowly) [m]; farther, the frame is not believed: the
            robot holds as if the marker were out of sight (and the run stops after
            ``tracker_loss_stop_s``). A reflection, a swapped tool or a bumped reference body
            moves the marker so. The mean starts at the first frame seen (which
            ``start_tip_agreement_m`` checks against the model); a marker the supervisor does
            not believe reaches the controller as out of sight. None: not checked. 5 mm: more
            than 14 times the Polaris's noise (0.25-0.35 mm RMS).
        tip_drift_m: that running mean may move this far from its reference (below) over the
            whole run [m]; farther, the run stops. A reference body or marker that slips
            slowly (or jumps by less than ``tip_jump_m``) moves the tracked tip by as much,
            which the running mean follows and the controller would follow too. None: not
            checked. 8 mm: the offset holds the CDM model's own error and the cable's play,
            which change with the cable; over the built-in paths the mean moves 0.6-2.8 mm with
            the simulator's 0.4 mm of play, 3.5-4.9 mm with 0.8 mm (tracker noise 0.35-0.7 mm,
            either Jacobian), 5.3-6.0 mm with 1.2 mm (where ``start_tip_agreement_m`` stops most
            starts already; measured 2026-12-24). Its reference is the mean offset of the first
            :data:`DRIFT_REFERENCE_FRAMES` believed frames.
        tracker_max_fit_error_m: a new frame whose tip marker the tracker fits with a larger
            RMS error [m] (:attr:`~tandem.hardware.interfaces.ToolPose.quality`: the larger of
            the tip tool's and the reference body's) is not believed, as a jump: the robot holds
            as if the marker were out of sight, and the run stops after ``tracker_loss_stop_s``.
            A marker partly hidden, soiled or knocked loose on its tool fits so. None: not
            checked. 1 mm: about three times the Polaris's 0.35 mm RMS (paper §IV); an
            assumption, not NDI's figure. The simulated tracker reports its noise as the fit
            error.
        stall_stop_s: a path's steps may leave the model's tip within :data:`STALL_MOTION_M`
            of where it was, heading for the same waypoint, this long [s]; longer, the run stops.
            The fixtures (or the cable's range) hold the tip short of a waypoint they do not
            allow, and every tick solves: a path the workspace check passed, which the tip
            cannot follow there (it sat so until the time limit, minutes later). A tick that
            holds starts the count again. Goals without waypoints (teleoperation) are not
            judged. 20 s: the paper's tip speed covers 0.1 mm in 0.2 s.

    """

    tracker_max_age_s: float = 0.2
    tracker_loss_stop_s: float = 2.0
    hold_stop_s: float = 5.0
    reading_speed_factor: float = 1.5
    cable_speed_mps: float = 0.01
    step_resolution_m: float = 1e-4
    margin_tolerance: float = 1e-9
    require_tracker: bool = True
    compiled: bool = NUMBA_AVAILABLE
    servo_lag: float = 0.0
    start_tip_agreement_m: float | None = 0.003
    tip_jump_m: float | None = 0.005
    tip_drift_m: float | None = 0.008
    tracker_max_fit_error_m: float | None = 0.001
    stall_stop_s: float = 20.0

    def __post_init__(self) -> None:
        for name in ("tracker_max_age_s", "tracker_loss_stop_s", "hold_stop_s", "stall_stop_s"):
            positive(f"supervisor.{name}", getattr(self, name))
        for name, most in MOST_WAIT_S.items():
            if getattr(self, name) > most:
                raise InvalidInputError(
                    f"supervisor.{name} must be at most {most:g} s; got {getattr(self, name)!r} "
                    f"({MOST_WAIT_WHY[name]})"
                )
        positive("supervisor.reading_speed_factor", self.reading_speed_factor)
        positive("supervisor.cable_speed_mps", self.cable_speed_mps)
        positive("supervisor.step_resolution_m", self.step_resolution_m)
        positive("supervisor.margin_tolerance", self.margin_tolerance)
        lag_fraction("supervisor.servo_lag", self.servo_lag)
        for name in (
            "start_tip_agreement_m",
            "tip_jump_m",
            "tip_drift_m",
            "tracker_max_fit_error_m",
        ):
            if getattr(self, name) is not None:
                positive(f"supervisor.{name}", getattr(self, name))
        if self.compiled and not NUMBA_AVAILABLE:
            raise InvalidInputError(
                "supervisor.compiled needs numba (pip install 'numba>=0.60'); or set it to false"
            )


#: A tracker frame is stamped when it is read, after the tick started and the arm and cable were
#: read: it may lie this far [s] (or a period, where longer) after the tick's start. Farther, the
#: stamp is on another clock; a slow read short of it is the deadline check's to judge.
FUTURE_STAMP_S = 0.05
#: Share of each believed frame's offset (tracked less model tip) taken into the running mean.
_OFFSET_MEAN_GAIN = 0.1
#: Believed frames whose mean offset is the reference of ``tip_drift_m`` (a third of a second at
#: 60 Hz: the tip moves 0.2 mm meanwhile at the paper's speed).
DRIFT_REFERENCE_FRAMES = 20


def _stop(reason: str) -> Verdict:
    return Verdict(Supervision.STOP, reason)


def _poor_fit(fit_error_m: float, limit_m: float) -> str | None:
    """Why a visible tip marker's frame is not believed for its fit error (None: it is)."""
    if fit_error_m <= limit_m:
        return None
    return (
        f"the tracker fits the tip marker poorly: an RMS fit error of {fit_error_m * 1e3:.3g} mm "
        f"(at most {limit_m * 1e3:g} mm, supervisor.tracker_max_fit_error_mm): a marker partly "
        "hidden, soiled or loose on its tool, on the tip tool or on the reference body?"
    )


class Supervisor:
    """Checks inputs, steps and deadlines of one run.

    Args:
        kinematics: the controller's kinematics (the model the steps are checked on).
        fixtures: the controller's fixtures; the enabled hard ones are checked.
        period_s: the control period [s].
        settings: limits.

    """

    def __init__(
        self,
        kinematics: CoupledKinematics,
        fixtures: Sequence[Fixture],
        period_s: float,
        settings: SupervisorSettings | None = None,
    ) -> None:
        self.period_s = positive("period_s", period_s)
        self.settings = settings or SupervisorSettings()
        self.kinematics = kinematics.with_compiled(self.settings.compiled)
        check_fixtures(fixtures)
        self._fixtures: tuple[Fixture, ...] = tuple(fixtures)
        self._check: StepCheck | None = None
        self._check_revision = -1
        self._limits_revision = -1
        self._reading_bounds()
        # A command's motion with the servo lag: its arm part scaled by 1 - c.
        self._lag_scale = np.array([1.0 - self.settings.servo_lag] * 6 + [1.0])
        self._q_prev: list[float] | None = None  # the last reading, as plain floats
        self._t_prev = math.nan  # its time [s]
        self._frame_seen: TrackerFrame | None = None  # the last frame, and its tip's visibility
        self._frame_visible = False
        self._changes_seen = -1
        self._lost_since: float | None = None
        self._lost_why: str | None = None  # what started the loss (None: the marker out of sight)
        self._hold_since: float | None = None
        # Since when the moving steps towards waypoint ``index`` left the model's tip near
        # ``tip`` (base frame [m]): ``(index, tip, since)``.
        self._stall: tuple[int, list[float], float] | None = None
        self._stall_last = -math.inf  # the time of the last moving step judged [s]
        self._agreement_checked = self.settings.start_tip_agreement_m is None
        self._offset_mean: list[float] | None = None  # tracked less model tip, running mean
        self._offset_start: list[float] = []  # its reference: the first frames' mean
        self._offset_sum: list[float] = []  # (the sum of those frames' offsets, while counted)
        self._offset_frames = 0
        self.offset_drift_m = 0.0  # how far the mean has moved from it [m] (the largest so far)
        self._frame_doubt: str | None = None  # why the last frame's marker is not believed

    @property
    def fixtures(self) -> tuple[Fixture, ...]:
        """The fixtures checked: read-only (a supervisor is made for one set; make a new one)."""
        return self._fixtures

    def _reading_bounds(self) -> None:
        """How far a reading may move per period: 1.5 × the speed each joint may be commanded.

        Computed again when the velocity limits change (:meth:`check_inputs` looks each tick).
        """
        self._limits_seen = Revised.changes
        revision = sum(f.revision for f in self.fixtures if isinstance(f, JointVelocityLimits))
        if revision == self._limits_revision:
            return
        self._limits_revision = revision
        velocity_limits = [
            f for f in self.fixtures if isinstance(f, JointVelocityLimits) and f.enabled
        ]
        self._bound_by = "its velocity limit" if velocity_limits else "its rated speed"
        arm_speed = np.asarray(self.kinematics.arm.limits.speed, dtype=np.float64)
        if velocity_limits:  # the arm moves no faster than it is commanded
            commanded_arm = np.max(
                [
                    np.maximum(-f.lower_speed[:N_ARM], f.upper_speed[:N_ARM])
                    for f in velocity_limits
                ],
                axis=0,
            )
            arm_speed = np.minimum(arm_speed, commanded_arm)
        self._max_reading_step = arm_speed * self.period_s * self.settings.reading_speed_factor
        commanded = [
            max(-float(f.lower_speed[N_ARM]), float(f.upper_speed[N_ARM])) for f in velocity_limits
        ]
        cable_speed = max([self.settings.cable_speed_mps, *commanded])
        self._max_cable_step = cable_speed * self.period_s * self.settings.reading_speed_factor
        self._max_reading_list: list[float] = [
            *self._max_reading_step.tolist(),
            self._max_cable_step,
        ]

    # -- inputs ---------------------------------------------------------------------------------
    def check_inputs(
        self,
        time_s: float,
        q: FloatArray,
        frame: TrackerFrame | None,
        marker_base: FloatArray | None = None,
    ) -> Verdict:
        """Plausible joint reading, fresh tracker data, tip marker in sight (or not for too long).

        ``marker_base`` (3,): the frame's tip marker in the base frame [m]; the first one seen is
        compared with the model's tip (:attr:`SupervisorSettings.start_tip_agreement_m`).
        """
        s = self.settings
        if Revised.changes != self._limits_seen:  # some fixture changed: maybe the limits
            self._reading_bounds()
        values = q.tolist()  # plain floats: the same comparisons, without numpy's per-call cost
        if not all(map(math.isfinite, values)):
            return _stop(f"implausible reading: non-finite joint or cable value {values}")
        prev, self._q_prev = self._q_prev, values
        t_prev, self._t_prev = self._t_prev, time_s
        if prev is not None:
            periods = (time_s - t_prev) / self.period_s  # a late reading may have moved farther
            scale = periods if periods > 1.0 else 1.0
            limit = self._max_reading_list
            for j in range(N_ARM + 1):
                jump = abs(values[j] - prev[j])
                if not jump <= limit[j] * scale:
                    return _stop(self._implausible(j, jump, scale))
        if frame is None:
            return RUN
        age = time_s - frame.time_s
        ahead = max(self.period_s, FUTURE_STAMP_S)
        if not math.isfinite(frame.time_s) or age < -ahead:
            return _stop(
                f"implausible tracker time stamp: frame {frame.frame} was captured at "
                f"{frame.time_s!r} s, read by the tick of {time_s:.3f} s (a frame must be stamped "
                f"on the runner's clock, at most {ahead:g} s after the tick started: is the "
                "tracker's clock another one, or did the devices take that long to read?)"
            )
        if age > s.tracker_max_age_s:
            return _stop(
                f"tracker data stale: the newest frame ({frame.frame}) is {age:.3f} s old "
                f"(limit {s.tracker_max_age_s:g} s)"
            )
        if s.require_tracker and TIP_TOOL not in frame.tools:
            return _stop(f"the tracker does not report the tip tool {TIP_TOOL!r}")
        if frame is not self._frame_seen:  # a frame is immutable: its tool's visibility too
            self._frame_seen = frame
            tool = frame.tool(TIP_TOOL)
            self._frame_visible = tool.visible
            self._frame_doubt = None
            if self._frame_visible and s.tracker_max_fit_error_m is not None:
                self._frame_doubt = _poor_fit(tool.quality, s.tracker_max_fit_error_m)
            judged = s.tip_jump_m is not None or s.tip_drift_m is not None
            if (
                self._frame_visible
                and self._frame_doubt is None
                and judged
                and marker_base is not None
            ):
                self._frame_doubt = self._judge_jump(q, marker_base, s.tip_jump_m)
                if s.tip_drift_m is not None and self._frame_doubt is None:
                    drift = self._judge_drift(s.tip_drift_m)
                    if drift is not None:
                        return _stop(drift)
        if self._frame_visible and self._frame_doubt is None:
            self._lost_since = None
            if not self._agreement_checked and marker_base is not None:
                return self._check_agreement(q, marker_base)
            return RUN
        doubt = self._frame_doubt
        if self._lost_since is None:
            self._lost_since, self._lost_why = time_s, doubt
        lost = time_s - self._lost_since
        if lost > s.tracker_loss_stop_s:
            how_long = f"for {lost:.3f} s (limit {s.tracker_loss_stop_s:g} s)"
            if self._lost_why is None and doubt is None:
                return _stop(f"tip marker not visible {how_long}")
            return _stop(
                f"{self._lost_why or doubt} Not seen or believed since, {how_long}, "
                "supervisor.tracker_loss_stop_s"
            )
        return Verdict(Supervision.HOLD, "tip marker not visible" if doubt is None else doubt)

    @property
    def marker_believed(self) -> bool:
        """False while the newest frame's tip marker is not believed (it jumped).

        The runner then gives the controller no marker.
        """
        return self._frame_doubt is None

    def _judge_jump(
        self, q: FloatArray, marker_base: FloatArray, limit: float | None
    ) -> str | None:
        """Why a new frame's tracked tip is not believed (None: it is); updates the mean.

        The mean of the first :data:`DRIFT_REFERENCE_FRAMES` believed offsets is the drift's
        reference (one frame's would carry that frame's noise).
        """
        # Plain floats: a handful of numpy calls on 3-vectors cost five times as much.
        try:
            tip = self.kinematics.state(q).p_tip.tolist()
        except InvalidInputError:
            return None  # a reading outside the model: the controller holds and names it
        offset = [m - t for m, t in zip(marker_base.tolist(), tip, strict=True)]
        if not all(map(math.isfinite, offset)):
            return None  # (a pose the tracker marks visible but gives no position: not judged)
        mean = self._offset_mean
        if mean is None:
            self._offset_mean, self._offset_sum, self._offset_frames = offset, list(offset), 1
            return None
        jump = math.dist(offset, mean)
        if limit is not None and jump > limit:
            return (
                f"the tracked tip jumped {jump * 1e3:.2f} mm away from the model's tip, beyond "
                f"their usual offset (at most {limit * 1e3:g} mm, supervisor.tip_jump_mm): a "
                "reflection, a swapped tool or a bumped reference body?"
            )
        for k in range(3):
            mean[k] += _OFFSET_MEAN_GAIN * (offset[k] - mean[k])
        if self._offset_frames < DRIFT_REFERENCE_FRAMES:
            self._offset_frames += 1
            for k in range(3):
                self._offset_sum[k] += offset[k]
            if self._offset_frames == DRIFT_REFERENCE_FRAMES:
                self._offset_start = [v / DRIFT_REFERENCE_FRAMES for v in self._offset_sum]
        return None

    def _judge_drift(self, limit: float) -> str | None:
        """Why the run must stop: the offset's running mean has left its start (None: it has not)."""
        if self._offset_mean is None or not self._offset_start:  # (no reference yet)
            return None
        drift = math.dist(self._offset_mean, self._offset_start)
        self.offset_drift_m = max(self.offset_drift_m, drift)
        if drift <= limit:
            return None
        return (
            f"the tracked tip has drifted {drift * 1e3:.2f} mm from the model's tip since the "
            f"start, beyond their first offset (at most {limit * 1e3:g} mm, "
            "supervisor.tip_drift_mm): a reference body or marker that slipped, or a CDM model "
            "that does not hold this far (a cable play over about 1 mm moves it as far: raise "
            "the limit)? Check the calibration with tandem run --check"
        )

    def _implausible(self, j: int, jump: float, periods: float) -> str:
        since = (
            f"one {self.period_s * 1e3:.3g} ms period"
            if periods == 1.0
            else f"{periods * self.period_s * 1e3:.4g} ms"
        )
        if j == N_ARM:
            return (
                f"implausible cable reading: it moved {jump * 1e3:.4g} mm in {since} (at most "
                f"{self._max_cable_step * periods * 1e3:.3g} mm is possible, "
                "supervisor.cable_speed_mm_s)"
            )
        return (
            f"implausible joint reading: joint {j + 1} moved {jump:.4g} rad in {since} (at most "
            f"{self._max_reading_step[j] * periods:.3g} rad is possible: "
            f"{self.settings.reading_speed_factor:g} times {self._bound_by}, "
            "supervisor.reading_speed_factor)"
        )

    def _check_agreement(self, q: FloatArray, marker_base: FloatArray) -> Verdict:
        """The first tracked tip against the model's: a calibration that does not match stops."""
        if not np.all(np.isfinite(marker_base)):
            return RUN
        self._agreement_checked = True
        limit = self.settings.start_tip_agreement_m
        assert limit is not None
        gap = float(np.linalg.norm(self.kinematics.state(q).p_tip - marker_base))
        if gap <= limit:
            return RUN
        return _stop(
            f"the tracked tip is {gap * 1e3:.2f} mm from the model's tip at the start (at most "
            f"{limit * 1e3:g} mm, supervisor.start_tip_agreement_mm): the calibration (hand-eye, "
            "CDM model) does not match the robot; check it with tandem run --check"
        )

    # -- steps ----------------------------------------------------------------------------------
    def check_step(
        self,
        time_s: float,
        q: FloatArray,
        out: StepOutput,
        arm_velocity: FloatArray | None = None,
    ) -> Verdict:
        """The step the controller proposes, checked just before it is sent.

        ``arm_velocity`` (6,): the arm's measured velocity [rad/s] (with a servo lag, where the
        arm will be depends on it; None: at rest).
        """
        if not out.status.moves:
            self._stall = None
            return self._holding(time_s, out)
        self._hold_since = None
        state = out.state
        if state is None:  # pragma: no cover - a moving status always has a state
            return _stop("no kinematic state for a moving step")
        stalled = self._judge_progress(time_s, out, state)
        if stalled is not None:
            return stalled
        c = self.settings.servo_lag
        if c == 0.0 or out.dq.shape != (7,):
            return self.check_dq(state, q, out.dq)
        move = out.dq * self._lag_scale
        if arm_velocity is not None:
            move[:6] += (c * self.period_s) * arm_velocity
        return self.check_dq(state, q, out.dq, move)

    def hold_step(self, arm_velocity: FloatArray | None) -> FloatArray:
        """(7,) the command that holds the arm still this period [rad, m] (a tick that holds).

        Without a servo lag, zero. With one, a zero command still moves the arm ``c·qd·dt``
        (``arm_velocity`` (6,) ``qd`` [rad/s]): the coast that the last step's plan, which ended
        at an active boundary, does not cover. The command ``-c/(1 - c)·qd·dt`` cancels it, so
        the period's motion ``(1 - c)·dq + c·qd·dt`` is zero and the arm ends where it starts:
        a state already checked (exactly so for a first-order servo whose lag is ``c``).

        The brake is built only from a plausible velocity: finite, and no joint faster than a
        reading may move (``reading_speed_factor`` times the speed it may be commanded). Else
        (or None: at rest) the hold is zero, as without a lag, and so is a brake beyond the
        velocity limits (``c/(1 - c)`` times a plausible velocity: within them for c ≤ 0.4).
        The cable's part is zero: it holds its length.
        """
        c = self.settings.servo_lag
        hold = np.zeros(7)
        if c == 0.0 or arm_velocity is None:
            return hold
        qd = np.asarray(arm_velocity, dtype=np.float64)
        if qd.shape != (6,) or not np.isfinite(qd).all():
            return hold
        self._reading_bounds()
        if (np.abs(qd) * self.period_s > self._max_reading_step).any():
            return hold  # not a velocity this arm can have: nothing is built from it
        hold[:6] = (-c / (1.0 - c) * self.period_s) * qd + 0.0  # (+0: no -0 at rest)
        if self._check_speeds(hold).action is not Supervision.RUN:
            return np.zeros(7)
        return hold

    def check_dq(
        self, state: CoupledState, q: FloatArray, dq: FloatArray, move: FloatArray | None = None
    ) -> Verdict:
        """``dq`` within every enabled limit and hard fixture on the model, at ``q + move``.

        ``move`` (7,): the motion the arm makes under the command ``dq`` (default ``dq``); the
        velocity limits judge the command, everything else the state it leads to.
        """
        tol = self.settings.margin_tolerance
        if dq.shape != (7,) or not all(map(math.isfinite, dq.tolist())):
            return _stop(f"refused a step that is not 7 finite values: {dq!r}")
        if move is not None and (move.shape != (7,) or not all(map(math.isfinite, move.tolist()))):
            return _stop(f"refused a step whose motion is not 7 finite values: {move!r}")
        if self.settings.compiled:
            changes = Revised.changes
            if changes != self._changes_seen:  # some fixture changed since the last check
                self._changes_seen = changes
                revision = sum(f.revision for f in self.fixtures)
                if revision != self._check_revision:
                    from tandem.control.compiled.check import StepCheck

                    self._check = StepCheck(
                        self.kinematics, self.fixtures, self.settings.step_resolution_m
                    )
                    self._check_revision = revision
            if self._check is not None and self._check.run(state, q, dq, self.period_s, tol, move):
                return RUN
            # Something is wrong (or may be): the reference decides and says what.
        return self._check_reference(state, q, dq, move)

    def _check_speeds(self, dq: FloatArray) -> Verdict:
        """The command ``dq`` within the enabled velocity limits."""
        tol = self.settings.margin_tolerance
        for f in self.fixtures:
            if f.enabled and isinstance(f, JointVelocityLimits):
                lo, hi = f.lower_speed * self.period_s, f.upper_speed * self.period_s
                bad = (dq < lo - tol) | (dq > hi + tol)
                if bad.any():
                    j = int(np.argmax(bad))
                    return _stop(
                        f"refused a step beyond the velocity limits: variable {j + 1} by "
                        f"{dq[j]:.4g} in one period, allowed [{lo[j]:.4g}, {hi[j]:.4g}]"
                    )
        return RUN

    def _check_reference(
        self, state: CoupledState, q: FloatArray, dq: FloatArray, move: FloatArray | None = None
    ) -> Verdict:
        """:meth:`check_dq` in numpy, fixture by fixture (the definition; it writes the message)."""
        tol = self.settings.margin_tolerance
        verdict = self._check_speeds(dq)
        if verdict is not RUN:
            return verdict
        dq = dq if move is None else move  # from here on: where the arm will be
        for f in self.fixtures:
            if not f.enabled:
                continue
            if isinstance(f, JointPositionLimits):
                nxt = q + dq
                now_out = np.maximum(f.lower - q, q - f.upper)
                new_out = np.maximum(f.lower - nxt, nxt - f.upper)
                bad = new_out > np.maximum(now_out, 0.0) + tol
                if bad.any():
                    j = int(np.argmax(bad))
                    return _stop(
                        f"refused a step beyond the position limits: variable {j + 1} would be "
                        f"{nxt[j]:.6g}, allowed [{f.lower[j]:.6g}, {f.upper[j]:.6g}]"
                    )
        try:
            nxt_state = self.kinematics.state(q + dq)
        except InvalidInputError as exc:
            return _stop(f"refused a step outside the kinematic model: {exc}")
        judged: list[tuple[Fixture, float]] = []  # the state fixtures and their margins now
        for f in self.fixtures:
            if not f.enabled or f.hardness is not Hardness.HARD:
                continue
            if isinstance(f, JointVelocityLimits | JointPositionLimits):
                continue
            if isinstance(f, RawRows):  # rows on the step itself (the motion), not on a state
                rows = f.rows_at(
                    FixtureContext(state=state, dt=self.period_s, dq_prior=np.zeros(7))
                )
                slack = rows.G @ dq - rows.h
                bad_rows = ~(slack >= -tol)  # NaN refuses too
                if bad_rows.any():
                    i = int(np.argmax(bad_rows))
                    return _stop(
                        f"refused a step that would break the hard rows {f.name!r}: row {i + 1} "
                        f"gives G·dq = {rows.G[i] @ dq:.4g}, at least {rows.h[i]:.4g} allowed"
                    )
                continue
            before = f.margin(state)
            after = f.margin(nxt_state)
            if not after >= min(before, 0.0) - tol:  # NaN (an undefined margin) refuses too
                return _stop(
                    f"refused a step that would violate the hard fixture {f.name!r}: its margin "
                    f"would go from {before:.4g} to {after:.4g} (model geometry; after the step "
                    f"{f.describe_margin(nxt_state, after)})"
                )
            judged.append((f, before))
        return self._check_on_the_way(state, nxt_state, q, dq, judged)

    def _check_on_the_way(
        self,
        state: CoupledState,
        nxt_state: CoupledState,
        q: FloatArray,
        move: FloatArray,
        judged: Sequence[tuple[Fixture, float]],
    ) -> Verdict:
        """The hard fixtures between the step's ends, at points no farther apart than the resolution.

        The ends are checked; a step whose tip, CDM base or flange (the points a fixture tracks)
        moves more than ``step_resolution_m`` is also checked at ``q + (k / n) move``, so that it
        cannot pass through a thin wall (a lesion's bone) between two states that are both inside.
        ``judged``: the hard state fixtures the ends were checked on, with their margins at
        ``state``.
        """
        distance = max(
            float(np.linalg.norm(nxt_state.p_tip - state.p_tip)),
            float(np.linalg.norm(nxt_state.T_base_cdmbase[:3, 3] - state.T_base_cdmbase[:3, 3])),
            float(np.linalg.norm(nxt_state.T_base_flange[:3, 3] - state.T_base_flange[:3, 3])),
        )
        n = substeps(distance, self.settings.step_resolution_m)
        if n > MAX_SUBSTEPS:
            return _stop(
                f"refused a step that moves the CDM {distance * 1e3:.4g} mm in one "
                f"{self.period_s * 1e3:.3g} ms period (at most {MAX_SUBSTEPS} x "
                f"supervisor.step_resolution_mm = "
                f"{MAX_SUBSTEPS * self.settings.step_resolution_m * 1e3:.3g} mm is checked)"
            )
        if n == 1:
            return RUN
        tol = self.settings.margin_tolerance
        for k in range(1, n):
            try:
                st = self.kinematics.state(q + (k / n) * move)
            except InvalidInputError as exc:
                return _stop(f"refused a step that leaves the kinematic model on its way: {exc}")
            for f, before in judged:
                m = f.margin(st)
                if not m >= min(before, 0.0) - tol:
                    return _stop(
                        f"refused a step that would cross the hard fixture {f.name!r} on its "
                        f"way: its margin would be {m:.4g} at {k}/{n} of the step, both ends "
                        f"inside (the CDM moves {distance * 1e3:.3g} mm in one period)"
                    )
        return RUN

    def _judge_progress(
        self, time_s: float, out: StepOutput, state: CoupledState
    ) -> Verdict | None:
        """Stop a path whose steps leave the tip where it is (:attr:`~SupervisorSettings.stall_stop_s`)."""
        index = getattr(out.goal, "index", None)
        waypoints = getattr(out.goal, "waypoints", None)
        if index is None or waypoints is None:
            return None  # no waypoints: nothing to head for (teleoperation)
        tip = state.p_tip.tolist()
        stall, last, self._stall_last = self._stall, self._stall_last, time_s
        if (
            stall is None
            or stall[0] != index
            or math.dist(tip, stall[1]) > STALL_MOTION_M
            or time_s - last > 1.5 * self.period_s  # the tick before held (for its inputs)
        ):
            self._stall = (index, tip, time_s)
            return None
        still = time_s - stall[2]
        limit = self.settings.stall_stop_s
        if still <= limit:
            return None
        gap = (
            f", {math.dist(out.tip_estimate.tolist(), out.goal_point.tolist()) * 1e3:.2f} mm from it"
            if out.tip_estimate is not None and out.goal_point is not None
            else ""
        )
        active = out.result.active
        why = (
            f"the fixtures (active: {', '.join(active)}) hold it short of the path there: check "
            "the path against the workspace and the fixtures' settings"
            if active
            else "no fixture is active: the robot did not carry out the steps sent (a drive "
            "that does not follow?), or they are too small to move it: check the devices"
        )
        return _stop(
            f"no progress for {still:.1f} s (limit {limit:g} s, supervisor.stall_stop_s): the "
            f"tip moved less than {STALL_MOTION_M * 1e3:g} mm heading for waypoint {index + 1} "
            f"of {len(waypoints)}{gap}; {why}"
        )

    def _holding(self, time_s: float, out: StepOutput) -> Verdict:
        status = out.status
        if status in (Status.TRACKER_LOST, Status.PATH_COMPLETE):
            self._hold_since = None
            return Verdict(Supervision.HOLD, out.result.message)
        if self._hold_since is None:
            self._hold_since = time_s
        held = time_s - self._hold_since
        if held > self.settings.hold_stop_s:
            return _stop(
                f"the controller found no safe step for {held:.3f} s "
                f"(limit {self.settings.hold_stop_s:g} s): {status.value}: {out.result.message}"
            )
        return Verdict(Supervision.HOLD, f"{status.value}: {out.result.message}")

    # -- time -----------------------------------------------------------------------------------
    def check_deadline(self, work_s: float) -> Verdict:
        """A tick's work must fit in its period."""
        if math.isfinite(work_s) and work_s <= self.period_s:
            return RUN
        return _stop(
            f"missed the control deadline: the tick took {work_s * 1e3:.2f} ms of a "
            f"{self.period_s * 1e3:.2f} ms period"
        )
