"""A Kalman filter on the CDM tip: the kinematic model predicts, the tracker corrects, late.

The state is the true tip position ``p`` (base frame [m]) with an isotropic variance ``P`` per
axis. Each control tick the model predicts the tip's motion from the measured joints and cable,
``p ← p + Δp_model``, and the variance grows by a drift floor and a share of the predicted motion
(the model's Jacobian is wrong by that much):

    P ← P + q_drift² dt + (α |Δp_model|)².

A tracker frame is a measurement of where the tip *was* when the frame was captured (the tracker's
latency): the filter looks back in its history to that time, compares, and carries the
correction forward (the motion since then is the same either way, so the correction is the same):

    p_c = p - Σ Δp (since the capture),  ν = z - p_c,  K = P_c / (P_c + R),
    p ← p + K ν,  P ← (1 - K) P_c + Σ Q (since the capture).

``R = σ² / 3`` per axis for a tracker of 3-D RMS noise σ. A frame whose normalised innovation
``|ν|² / (P_c + R)`` exceeds the χ²₃ 99.9 % point (16.3) is rejected as an outlier; three in a row
re-initialise the filter on the measurement (the model was wrong, not the tracker).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem._validate import positive

FloatArray = NDArray[np.float64]

#: χ²₃ at 99.9 %: a measurement this far out is an outlier.
OUTLIER_NIS = 16.27


@dataclass(frozen=True)
class TipFilterSettings:
    """Noise model of the tip filter.

    Attributes:
        measurement_noise_m: the tracker's 3-D RMS noise (the paper's Polaris: 0.35 mm).
        drift_m_per_sqrt_s: how fast the model's error may wander with no motion [m/√s].
        motion_fraction: the share of each predicted motion that is uncertain (Jacobian error).
        history_s: how far back a late frame may be matched [s].

    """

    measurement_noise_m: float = 0.00035
    drift_m_per_sqrt_s: float = 0.00005
    motion_fraction: float = 0.2
    history_s: float = 0.25

    def __post_init__(self) -> None:
        positive("measurement_noise_m", self.measurement_noise_m)
        positive("drift_m_per_sqrt_s", self.drift_m_per_sqrt_s)
        positive("motion_fraction", self.motion_fraction, allow_zero=True)
        positive("history_s", self.history_s)


class TipFilter:
    """Latency-compensated Kalman filter of the tip position (see the module docstring)."""

    def __init__(self, settings: TipFilterSettings | None = None) -> None:
        self.settings = settings or TipFilterSettings()
        self.R = self.settings.measurement_noise_m**2 / 3.0
        self.p: FloatArray | None = None
        self.P = 0.0
        self._cum = np.zeros(3)
        self._cum_q = 0.0
        self._history: deque[tuple[float, FloatArray, float]] = deque()
        self._time = -math.inf
        self.rejected = 0
        self.rejected_in_a_row = 0
        self.updates = 0

    @property
    def initialised(self) -> bool:
        """Whether a first measurement was taken."""
        return self.p is not None

    @property
    def sd_m(self) -> float:
        """The estimate's standard deviation per axis [m]."""
        return math.sqrt(self.P)

    def predict(self, time_s: float, dp_model: FloatArray) -> None:
        """Advance to ``time_s`` with the model's predicted tip motion (3,) [m] since the last tick."""
        s = self.settings
        dt = time_s - self._time if math.isfinite(self._time) else 0.0
        q = s.drift_m_per_sqrt_s**2 * max(dt, 0.0) + (s.motion_fraction**2) * float(
            dp_model @ dp_model
        )
        self._time = time_s
        self._cum = self._cum + dp_model
        self._cum_q += q
        if self.p is not None:
            self.p = self.p + dp_model
            self.P += q
        self._history.append((time_s, self._cum, self._cum_q))
        horizon = time_s - s.history_s
        while len(self._history) > 1 and self._history[1][0] <= horizon:
            self._history.popleft()

    def predicted_at(self, time_s: float) -> tuple[FloatArray, float]:
        """Cumulative predicted motion and process variance at ``time_s`` (the latest before)."""
        for t, cum, cq in reversed(self._history):
            if t <= time_s + 1e-9:
                return cum, cq
        _, cum, cq = self._history[0] if self._history else (0.0, self._cum, self._cum_q)
        return cum, cq

    def update(self, capture_time_s: float, z: FloatArray) -> bool:
        """Correct with a tracker measurement ``z`` (3,) [m] captured at ``capture_time_s``.

        Returns whether it was used (False: rejected as an outlier).
        """
        cum_c, q_c = self.predicted_at(capture_time_s)
        since = self._cum - cum_c
        q_since = self._cum_q - q_c
        if self.p is None:
            self.p = z + since
            self.P = self.R + q_since
            self.updates += 1
            return True
        p_c = self.p - since
        P_c = max(self.P - q_since, 1e-18)
        nu = z - p_c
        S = P_c + self.R
        if float(nu @ nu) / S > OUTLIER_NIS:
            self.rejected += 1
            self.rejected_in_a_row += 1
            if self.rejected_in_a_row >= 3:  # the model drifted, not the tracker: start again
                self.p = z + since
                self.P = self.R + q_since
                self.rejected_in_a_row = 0
                return True
            return False
        K = P_c / S
        self.p = self.p + K * nu
        self.P = (1.0 - K) * P_c + q_since
        self.rejected_in_a_row = 0
        self.updates += 1
        return True
