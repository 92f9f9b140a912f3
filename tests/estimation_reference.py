"""A frozen copy of the adaptive feedback as it was before it was made fast (the tests' oracle).

Copied from ``tandem.control.estimation`` (tip_filter, backlash, jacobian, adaptive) unchanged
but for the class names; the settings and :class:`FeedbackEstimate` are the library's own. The
fast implementation must give the same outputs on the same inputs (tests/test_estimation.py).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem._validate import frozen_new
from tandem.control.estimation import (
    AdaptiveSettings,
    FeedbackEstimate,
    JacobianSettings,
    PlaySettings,
    TipFilterSettings,
)
from tandem.control.estimation.backlash import DIRECTION_HYSTERESIS_M, SIDE_TOLERANCE_M
from tandem.control.estimation.tip_filter import OUTLIER_NIS
from tandem.kinematics.coupled import N_Q, CoupledState

FloatArray = NDArray[np.float64]
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


class ReferenceTipFilter:
    """Latency-compensated Kalman filter of the tip position (see the module docstring).

    Between corrections the estimate moves exactly as the model predicts, so it is kept as the
    sum of the predicted motions so far and an offset that only the corrections change
    (``p = Σ Δp + b``): a tick costs a few float additions.
    """

    def __init__(self, settings: TipFilterSettings | None = None) -> None:
        self.settings = settings or TipFilterSettings()
        s = self.settings
        self.R = s.measurement_noise_m**2 / 3.0
        self._q_drift = s.drift_m_per_sqrt_s**2
        self._q_motion = s.motion_fraction**2
        self.P = 0.0
        self._b: tuple[float, float, float] | None = None  # p = cumulative motion + b
        self._cum = (0.0, 0.0, 0.0)
        self._cum_q = 0.0
        # Enough ticks for the history at up to 1 kHz (a late frame is matched within it).
        self._history: deque[tuple[float, float, float, float, float]] = deque(
            maxlen=max(8, int(1000 * self.settings.history_s))
        )
        self._time = -math.inf
        self.rejected = 0
        self.rejected_in_a_row = 0
        self.updates = 0

    @property
    def initialised(self) -> bool:
        """Whether a first measurement was taken."""
        return self._b is not None

    @property
    def p(self) -> FloatArray | None:
        """(3,) the tip estimate now [m], or None before the first measurement."""
        b = self._b
        if b is None:
            return None
        c = self._cum
        return np.array([c[0] + b[0], c[1] + b[1], c[2] + b[2]])

    def p_tuple(self) -> tuple[float, float, float] | None:
        """The estimate as floats (cheaper than :attr:`p`)."""
        b = self._b
        if b is None:
            return None
        c = self._cum
        return (c[0] + b[0], c[1] + b[1], c[2] + b[2])

    @property
    def sd_m(self) -> float:
        """The estimate's standard deviation per axis [m]."""
        return math.sqrt(self.P)

    def predict(self, time_s: float, dp_model: tuple[float, float, float] | FloatArray) -> None:
        """Advance to ``time_s`` with the model's predicted tip motion (3,) [m] since the last tick."""
        dx, dy, dz = dp_model
        dt = time_s - self._time if self._time != -math.inf else 0.0
        q = self._q_drift * (dt if dt > 0.0 else 0.0) + self._q_motion * (
            dx * dx + dy * dy + dz * dz
        )
        self._time = time_s
        c = self._cum
        self._cum = (c[0] + dx, c[1] + dy, c[2] + dz)
        self._cum_q += q
        if self._b is not None:
            self.P += q
        self._history.append((time_s, *self._cum, self._cum_q))

    def _lookup(self, time_s: float) -> tuple[float, float, float, float]:
        for entry in reversed(self._history):
            if entry[0] <= time_s + 1e-9:
                return entry[1], entry[2], entry[3], entry[4]
        if self._history:
            first = self._history[0]
            return first[1], first[2], first[3], first[4]
        return (*self._cum, self._cum_q)

    def predicted_at(self, time_s: float) -> tuple[FloatArray, float]:
        """Cumulative predicted motion (3,) and process variance at ``time_s`` (the latest before)."""
        x, y, z, q = self._lookup(time_s)
        return np.array([x, y, z]), q

    def update(self, capture_time_s: float, z: FloatArray) -> bool:
        """Correct with a tracker measurement ``z`` (3,) [m] captured at ``capture_time_s``.

        Returns whether it was used (False: rejected as an outlier).
        """
        zx, zy, zz = z.tolist() if isinstance(z, np.ndarray) else z
        cx, cy, cz, q_c = self._lookup(capture_time_s)
        q_since = self._cum_q - q_c
        b = self._b
        if b is None:
            self._b = (zx - cx, zy - cy, zz - cz)
            self.P = self.R + q_since
            self.updates += 1
            return True
        nx, ny, nz = zx - (cx + b[0]), zy - (cy + b[1]), zz - (cz + b[2])
        P_c = max(self.P - q_since, 1e-18)
        S = P_c + self.R
        if (nx * nx + ny * ny + nz * nz) / S > OUTLIER_NIS:
            self.rejected += 1
            self.rejected_in_a_row += 1
            if self.rejected_in_a_row >= 3:  # the model drifted, not the tracker: start again
                self._b = (zx - cx, zy - cy, zz - cz)
                self.P = self.R + q_since
                self.rejected_in_a_row = 0
                return True
            return False
        K = P_c / S
        self._b = (b[0] + K * nx, b[1] + K * ny, b[2] + K * nz)
        self.P = (1.0 - K) * P_c + q_since
        self.rejected_in_a_row = 0
        self.updates += 1
        return True


class ReferencePlayEstimator:
    """The play's state and width; see the module docstring."""

    def __init__(self, settings: PlaySettings | None = None, *, cable_min_m: float = 0.0) -> None:
        self.settings = settings or PlaySettings()
        s = self.settings
        self.width_m = s.known_width_m if s.known_width_m is not None else 0.0
        self.cable_min_m = cable_min_m
        self.effective_m = 0.0
        self.side = 1  # +1: taken up on the pull side, -1: the release side, 0: in between
        self.last_side = 1  # the side it was last on
        self._started = False
        self._direction = 1  # the motor's last direction of travel
        self._extreme = 0.0  # the farthest it got in that direction
        self._turn = 0.0  # where it last changed direction
        self._mean = {1: 0.0, -1: 0.0}
        self._weight = {1: 0.0, -1: 0.0}
        self.samples = {1: 0, -1: 0}

    def reset(self, motor_m: float) -> None:
        """Start with the play taken up on the pull side (the cable was last pulled)."""
        self.effective_m = max(motor_m - 0.5 * self.width_m, self.cable_min_m)
        self._extreme = self._turn = motor_m
        self.side = self.last_side = 1
        self._started = True

    def step(self, motor_m: float) -> None:
        """Follow a new motor position [m]."""
        if not self._started:
            self.reset(motor_m)
            return
        half = 0.5 * self.width_m
        e = self.effective_m
        if motor_m - e > half:
            e = motor_m - half
        elif e - motor_m > half:
            e = motor_m + half
        if motor_m - e >= half - SIDE_TOLERANCE_M:
            self.side = 1
        elif e - motor_m >= half - SIDE_TOLERANCE_M:
            self.side = -1
        else:
            self.side = 0
        if self.side:
            self.last_side = self.side
        self.effective_m = max(e, self.cable_min_m)
        travel = (motor_m - self._extreme) * self._direction
        if travel < -DIRECTION_HYSTERESIS_M:  # turned at the extreme
            self._direction = -self._direction
            self._turn = self._extreme
            self._extreme = motor_m
        elif travel > 0.0:
            self._extreme = motor_m

    def band_position(self, motor_m: float) -> float:
        """Where the motor is in the play: +½ pull side taken up, -½ release side, else between."""
        b = self.width_m
        if b <= 0.0:
            return 0.5
        return float((motor_m - self.effective_m) / b)

    def observe(self, offset_m: float, motor_m: float, dt: float) -> None:
        """One sample of where the cable acts, ``offset_m = ĉ·(p_est - p_model(m)) / |c|`` [m].

        Args:
            offset_m: the tip estimate's offset from the motor-length model, in cable metres.
            motor_m: the motor position now.
            dt: time since the last sample [s].

        """
        s = self.settings
        if s.known_width_m is not None or not math.isfinite(offset_m):
            return
        direction = self._direction
        if abs(motor_m - self._turn) < self.width_m + s.margin_m:
            return  # the play may not be taken up yet
        lam = math.exp(-dt / s.memory_s)
        w = lam * self._weight[direction] + 1.0
        self._mean[direction] += (offset_m - self._mean[direction]) / w
        self._weight[direction] = w
        self.samples[direction] += 1
        if min(self.samples.values()) >= s.min_samples:
            width = self._mean[-1] - self._mean[1]
            self.set_width(min(max(width, 0.0), s.max_width_m), motor_m)

    def set_width(self, width_m: float, motor_m: float) -> None:
        """Use a new width, keeping where the motor is in the play (taken up: still taken up)."""
        old = self.width_m
        if abs(width_m - old) < SIDE_TOLERANCE_M:
            return
        if old <= 0.0:  # from no play: taken up in the direction the motor travels
            self.side = self.last_side = self._direction
            u = 0.5 * self._direction
        elif self.side:
            u = 0.5 * self.side
        else:
            u = (motor_m - self.effective_m) / old
        self.width_m = width_m
        self.effective_m = max(motor_m - u * width_m, self.cable_min_m)

    def crossing_target(self) -> float:
        """The motor position where the play is taken up on the side opposite ``last_side``."""
        return self.effective_m - self.last_side * 0.5 * self.width_m

    @property
    def direction(self) -> int:
        """+1 while the motor last moved to pull, -1 to release."""
        return self._direction

    @property
    def reversal_m(self) -> float:
        """Where the motor last changed direction [m]."""
        return self._turn


class ReferenceCDMColumnEstimator:
    """Kalman filter of the CDM column's correction ``δc`` (CDM base frame [m/m])."""

    def __init__(self, settings: JacobianSettings | None = None, *, noise_var_m2: float) -> None:
        self.settings = settings or JacobianSettings()
        self.noise_var = 2.0 * noise_var_m2  # the difference of two frames
        self.delta = np.zeros(3)
        self.corrected = False  # whether delta is non-zero
        self.P = self.settings.initial_sd**2
        self._nis = 1.0
        self.updates = 0
        self.skipped_no_excitation = 0
        self.bounded = 0
        self.fallbacks = 0

    def column(self, c_model: FloatArray) -> FloatArray:
        """(3,) the corrected column (CDM base frame) for the model's ``c_model``."""
        return c_model + self.delta

    def reset(self) -> None:
        """Back to the model."""
        self.delta = np.zeros(3)
        self.corrected = False
        self.P = self.settings.initial_sd**2
        self._nis = 1.0

    def observe(self, residual: FloatArray, de: float, c_model: FloatArray, dt: float) -> bool:
        """Update from one window: ``residual`` (3,) [m] (CDM base frame), ``de`` [m], ``dt`` [s].

        Returns whether the estimate was updated.
        """
        s = self.settings
        self.P += s.drift_per_sqrt_s**2 * max(dt, 0.0)
        if abs(de) < s.min_cable_m:
            self.skipped_no_excitation += 1
            return False
        S = de * de * self.P + self.noise_var
        nis = float(residual @ residual) / (3.0 * S)
        a = 1.0 / s.nis_memory
        self._nis = (1.0 - a) * self._nis + a * nis
        if self._nis > s.divergence_nis:
            self.fallbacks += 1
            self.reset()
            return False
        K = self.P * de / S
        self.delta = self.delta + K * residual
        self.corrected = True
        self.P = (1.0 - K * de) * self.P
        limit = s.max_fraction * float(np.linalg.norm(c_model))
        norm = float(np.linalg.norm(self.delta))
        if norm > limit > 0.0:
            self.delta *= limit / norm
            self.bounded += 1
        self.updates += 1
        return True

    @property
    def sd(self) -> float:
        """Standard deviation of each component of ``δc`` [m/m]."""
        return math.sqrt(self.P)


@dataclass
class _Frame:
    time_s: float
    z: FloatArray
    predicted: FloatArray  # the filter's cumulative predicted motion at the capture
    effective: float  # the effective cable length at the capture
    crossing_ticks: int  # crossings so far (a window with a crossing is not used for δc)


class ReferenceAdaptiveFeedback:
    """Tip filter + play + column estimator, one per run (stateful; not shared between runs)."""

    def __init__(self, settings: AdaptiveSettings | None = None) -> None:
        self.settings = settings or AdaptiveSettings()
        s = self.settings
        self.filter = ReferenceTipFilter(s.tip)
        self.play = ReferencePlayEstimator(s.play, cable_min_m=s.cable_range_m[0])
        self.jacobian = ReferenceCDMColumnEstimator(s.jacobian, noise_var_m2=self.filter.R)
        self._last_p: tuple[float, float, float] | None = None
        self._last_e = 0.0
        self._last_frame = -1
        self._lost = True
        self._history: deque[tuple[float, float]] = deque(maxlen=64)
        self._window_start: _Frame | None = None
        self._last_sample_s = 0.0
        self.crossing_ticks = 0
        self.crossing_ticks_now = False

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
        """The tick's tip estimate, objective column and feedforward (see the module docstring)."""
        m = float(state.q[N_Q - 1])
        play = self.play
        play.step(m)
        e = play.effective_m
        cx, cy, cz = state.cdm_column[:3].tolist()
        px, py, pz = state.p_tip.tolist()
        de_m = e - m
        p_eff = (px + cx * de_m, py + cy * de_m, pz + cz * de_m)
        last = self._last_p
        delta = self.jacobian.delta
        corrected = self.jacobian.corrected
        R_bc = state.T_base_cdmbase[:3, :3]
        if last is None:
            dp = (0.0, 0.0, 0.0)
        else:
            dp = (p_eff[0] - last[0], p_eff[1] - last[1], p_eff[2] - last[2])
            if corrected and e != self._last_e:
                dx, dy, dz = ((R_bc @ delta) * (e - self._last_e)).tolist()
                dp = (dp[0] + dx, dp[1] + dy, dp[2] + dz)
        self._last_p, self._last_e = p_eff, e
        self.filter.predict(time_s, dp)
        self._history.append((time_s, e))
        if marker_base is not None and frame != self._last_frame:
            self._last_frame = frame
            mx, my, mz = marker_base.tolist()
            visible = math.isfinite(mx + my + mz)
            self._lost = not visible
            if visible:
                c_model = state.cdm_column[:3]
                self.filter.update(marker_time_s, marker_base)
                self._sample_play(state, m, c_model, time_s)
                self._identify(marker_time_s, marker_base, R_bc, c_model)
            else:
                self._window_start = None  # a window may not span a loss of sight
        step = self._crossing_step(m, dt)
        crossing = step != 0.0
        self.crossing_ticks_now = crossing
        tip = None if self._lost else self.filter.p
        if crossing:
            self.crossing_ticks += 1
            prior = np.zeros(N_Q)
            prior[N_Q - 1] = step
            return frozen_new(
                FeedbackEstimate,
                {"tip": tip, "column": _ZERO3, "prior": prior, "crossing": True},
            )
        column = state.cdm_column[:3] + R_bc @ delta if corrected else state.cdm_column[:3]
        return frozen_new(
            FeedbackEstimate, {"tip": tip, "column": column, "prior": None, "crossing": False}
        )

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
        self, state: CoupledState, motor_m: float, c_model: FloatArray, time_s: float
    ) -> None:
        """Where the cable acts, from the filtered tip against the model at the motor's length."""
        p = self.filter.p_tuple()
        cx, cy, cz = c_model.tolist()
        c2 = cx * cx + cy * cy + cz * cz
        if p is None or c2 < 1e-12 or self.crossing_ticks_now:
            return
        tx, ty, tz = state.p_tip.tolist()
        offset = (cx * (p[0] - tx) + cy * (p[1] - ty) + cz * (p[2] - tz)) / c2
        self.play.observe(offset, motor_m, time_s - self._last_sample_s)
        self._last_sample_s = time_s

    def _effective_at(self, time_s: float) -> float:
        for t, e in reversed(self._history):
            if t <= time_s + 1e-9:
                return e
        return self._history[0][1]

    def _identify(
        self, capture_s: float, z: FloatArray, R_bc: FloatArray, c_model: FloatArray
    ) -> None:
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
            self.jacobian.observe(R_bc.T @ residual, de, R_bc.T @ c_model, dt)
