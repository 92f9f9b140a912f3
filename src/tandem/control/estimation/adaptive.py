"""tandem's adaptive feedback (``--jacobian adaptive``), in place of the paper's static correction.

The paper moves the model tip onto the last marker. Instead, every tick this

1. follows the cable's play with the identified width (:mod:`.backlash`) and puts the model tip
   at the *effective* cable length;
2. predicts the tip's motion from the measured joints and cable with the corrected Jacobian
   column, and corrects it with each tracker frame at the frame's own capture time (the tip
   Kalman filter, :mod:`.tip_filter`) — the correction no longer jumps with each frame's noise;
3. over windows of frames, scores the play hypotheses and updates the column correction
   (:mod:`.jacobian`);
4. when the motor has entered the play far enough to mean a reversal, crosses it at the cable's
   speed limit as a feedforward step, with the cable's column zeroed in the objective so that the
   arm moves the tip meanwhile (the cable moves no tip while it crosses its play).

Only the objective and the tip estimate change: every fixture, the supervisor and the
velocity and position limits stay on the model and hard whatever the estimates say.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from tandem.control.estimation.backlash import PlayEstimator, PlaySettings
from tandem.control.estimation.jacobian import CDMColumnEstimator, JacobianSettings
from tandem.control.estimation.tip_filter import TipFilter, TipFilterSettings
from tandem.kinematics.coupled import N_Q, CoupledState

FloatArray = NDArray[np.float64]
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False
_new = object.__new__  # FeedbackEstimate without its __init__ (one per tick; see frozen_new)


@dataclass(frozen=True)
class AdaptiveSettings:
    """Settings of the adaptive feedback.

    Attributes:
        tip: the tip filter's noise model.
        play: the play's identification.
        jacobian: the column estimator.
        window_s: length of the windows of tracker frames used for identification [s].
        cable_speed_mps: the speed at which the play is crossed (the cable's velocity limit).
        cable_range_m: the cable's position limits (a crossing never leaves them).

    """

    tip: TipFilterSettings = field(default_factory=TipFilterSettings)
    play: PlaySettings = field(default_factory=PlaySettings)
    jacobian: JacobianSettings = field(default_factory=JacobianSettings)
    window_s: float = 0.2
    cable_speed_mps: float = 0.001
    cable_range_m: tuple[float, float] = (0.0, 0.005)


@dataclass(frozen=True)
class FeedbackEstimate:
    """What the feedback gives the control step.

    Attributes:
        tip: (3,) the tip estimate, base frame [m]; None while the marker is lost (hold).
        column: (3,) the cable's column for the objective (zeros while crossing the play).
        prior: (7,) the feedforward step (the play being crossed), or None.
        crossing: whether the play is being crossed.

    """

    tip: FloatArray | None
    column: FloatArray | None
    prior: FloatArray | None
    crossing: bool


@dataclass
class _Frame:
    time_s: float
    z: FloatArray
    predicted: FloatArray  # the filter's cumulative predicted motion at the capture
    effective: float  # the effective cable length at the capture
    crossing_ticks: int  # crossings so far (a window with a crossing is not used for δc)


class AdaptiveFeedback:
    """Tip filter + play + column estimator, one per run (stateful; not shared between runs)."""

    def __init__(self, settings: AdaptiveSettings | None = None) -> None:
        self.settings = settings or AdaptiveSettings()
        s = self.settings
        self.filter = TipFilter(s.tip)
        self.play = PlayEstimator(s.play, cable_min_m=s.cable_range_m[0])
        self.jacobian = CDMColumnEstimator(s.jacobian, noise_var_m2=self.filter.R)
        self._last_p: tuple[float, float, float] | None = None
        self._last_e = 0.0
        self._last_frame = -1
        self._lost = True
        self._history: deque[tuple[float, float]] = deque(maxlen=64)
        self._window_start: _Frame | None = None
        self._last_sample_s = 0.0
        self.crossing_ticks = 0
        self.crossing_ticks_now = False

    def report(self) -> dict[str, float | int | bool]:
        """What the estimators found and how often their safeguards acted (a run's record).

        ``play_width_mm`` is the identified play; ``play_at_bound`` says it reached
        ``PlaySettings.max_width_m`` (the true play may be wider). The tip filter's frames used,
        rejected as outliers and its restarts on the raw marker; the column's updates, its
        scalings back onto ``max_fraction`` and its falls back to the model; the crossings.
        """
        width = self.play.width_m
        return {
            "play_width_mm": width * 1e3,
            "play_at_bound": self.play.at_bound,
            "filter_updates": self.filter.updates,
            "filter_rejected": self.filter.rejected,
            "filter_restarts": self.filter.restarts,
            "column_updates": self.jacobian.updates,
            "column_bounded": self.jacobian.bounded,
            "column_fallbacks": self.jacobian.fallbacks,
            "crossing_ticks": self.crossing_ticks,
        }

    # -- one tick ---------------------------------------------------------------------------------
    def estimate(
        self,
        state: CoupledState,
        time_s: float,
        marker_base: FloatArray | None,
        frame: int,
        marker_time_s: float,
        dt: float,
    ) -> FeedbackEstimate:
        """The tick's tip estimate, objective column and feedforward (see the module docstring).

        A hot path (every control tick): plain floats rather than numpy's small-array calls,
        each computed once and only where it is used (``R_bc δc`` serves the predicted motion and
        the column alike, and neither while the play is crossed at a standstill).
        """
        m = state.q.item(N_Q - 1)
        play = self.play
        play.step(m)
        e = play.effective_m
        cx, cy, cz, _, _, _ = state.cdm_column.tolist()
        px, py, pz = state.p_tip.tolist()
        de_m = e - m
        p_eff = (px + cx * de_m, py + cy * de_m, pz + cz * de_m)
        last = self._last_p
        jac = self.jacobian
        corrected, delta = jac.corrected, jac.delta_xyz  # as at the tick's start
        rd = None  # R_bc δc as floats, once it is needed
        if last is None:
            dp = (0.0, 0.0, 0.0)
        else:
            dp = (p_eff[0] - last[0], p_eff[1] - last[1], p_eff[2] - last[2])
            if corrected and e != self._last_e:
                rd = _rotate(state.T_base_cdmbase, delta)
                de = e - self._last_e
                dp = (dp[0] + rd[0] * de, dp[1] + rd[1] * de, dp[2] + rd[2] * de)
        self._last_p, self._last_e = p_eff, e
        filt = self.filter
        filt.predict(time_s, dp)
        self._history.append((time_s, e))
        if marker_base is not None and frame != self._last_frame:
            self._last_frame = frame
            z = marker_base.tolist()
            visible = math.isfinite(z[0] + z[1] + z[2])
            self._lost = not visible
            if visible:
                filt.update(marker_time_s, z)
                self._sample_play(m, cx, cy, cz, px, py, pz, time_s)
                self._identify(marker_time_s, marker_base, state)
            else:
                self._window_start = None  # a window may not span a loss of sight
        # (the play is crossed only from inside it: skip the call otherwise)
        step = self._crossing_step(m, dt) if play.side == 0 and play.width_m > 0.0 else 0.0
        crossing = step != 0.0
        self.crossing_ticks_now = crossing
        tip = None if self._lost else filt.p
        out = _new(FeedbackEstimate)
        if crossing:
            self.crossing_ticks += 1
            prior = np.zeros(N_Q)
            prior[N_Q - 1] = step
            out.__dict__.update(tip=tip, column=_ZERO3, prior=prior, crossing=True)
            return out
        if corrected:
            if rd is None:
                rd = _rotate(state.T_base_cdmbase, delta)
            column = np.array((cx + rd[0], cy + rd[1], cz + rd[2]))
        else:
            column = state.cdm_column[:3]
        out.__dict__.update(tip=tip, column=column, prior=None, crossing=False)
        return out

    # -- the play -----------------------------------------------------------------------------------
    def _crossing_step(self, motor_m: float, dt: float) -> float:
        """The feedforward cable step that crosses the play, or 0 (not crossing)."""
        play = self.play
        b = play.width_m
        if b <= 0.0 or play.side != 0:
            return 0.0
        target = play.crossing_target()
        remaining = abs(target - motor_m)
        entered = b - remaining
        ps = self.settings.play
        if entered < max(ps.commit_fraction * b, ps.commit_min_m) or remaining < 2e-6:
            return 0.0
        step = math.copysign(
            min(self.settings.cable_speed_mps * dt * (1.0 - 1e-6), remaining), target - motor_m
        )
        lo, hi = self.settings.cable_range_m
        nxt = min(max(motor_m + step, lo), hi)
        return nxt - motor_m if abs(nxt - motor_m) > 1e-12 else 0.0

    # -- identification -----------------------------------------------------------------------------
    def _sample_play(
        self,
        motor_m: float,
        cx: float,
        cy: float,
        cz: float,
        tx: float,
        ty: float,
        tz: float,
        time_s: float,
    ) -> None:
        """Where the cable acts, from the filtered tip against the model at the motor's length.

        ``c`` the model's column and ``t`` the model tip, base frame.
        """
        p = self.filter.p_tuple()
        c2 = cx * cx + cy * cy + cz * cz
        if p is None or c2 < 1e-12 or self.crossing_ticks_now:
            return
        offset = (cx * (p[0] - tx) + cy * (p[1] - ty) + cz * (p[2] - tz)) / c2
        self.play.observe(offset, motor_m, time_s - self._last_sample_s)
        self._last_sample_s = time_s

    def _effective_at(self, time_s: float) -> float:
        for t, e in reversed(self._history):
            if t <= time_s + 1e-9:
                return e
        return self._history[0][1]

    def _identify(self, capture_s: float, z: FloatArray, state: CoupledState) -> None:
        start = self._window_start
        if start is not None and capture_s - start.time_s < self.settings.window_s:
            return  # inside a window: nothing to do until it closes
        predicted, _ = self.filter.predicted_at(capture_s)
        frame = _Frame(capture_s, z, predicted, self._effective_at(capture_s), self.crossing_ticks)
        self._window_start = frame
        if start is None:
            return
        dt = capture_s - start.time_s
        residual = (z - start.z) - (frame.predicted - start.predicted)
        de = frame.effective - start.effective
        if frame.crossing_ticks == start.crossing_ticks:  # no crossing inside the window
            R_bc = state.T_base_cdmbase[:3, :3]
            self.jacobian.observe(R_bc.T @ residual, de, R_bc.T @ state.cdm_column[:3], dt)


def _rotate(T_a_b: FloatArray, v: tuple[float, float, float]) -> tuple[float, float, float]:
    """``R_a_b @ v`` in floats (a 3 × 3 matrix product costs more in numpy than its 15 flops)."""
    (r0, r1, r2, _), (r3, r4, r5, _), (r6, r7, r8, _), _ = T_a_b.tolist()
    x, y, z = v
    return (r0 * x + r1 * y + r2 * z, r3 * x + r4 * y + r5 * z, r6 * x + r7 * y + r8 * z)
