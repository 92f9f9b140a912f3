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
from collections.abc import Sequence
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
        self.restarts = 0  # re-initialisations on the raw marker (three outliers in a row)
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
        return np.array((c[0] + b[0], c[1] + b[1], c[2] + b[2]))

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
        last = self._time
        dt = time_s - last if last != -math.inf else 0.0
        q = self._q_drift * (dt if dt > 0.0 else 0.0) + self._q_motion * (
            dx * dx + dy * dy + dz * dz
        )
        self._time = time_s
        c = self._cum
        x, y, z = c[0] + dx, c[1] + dy, c[2] + dz
        self._cum = (x, y, z)
        cum_q = self._cum_q + q
        self._cum_q = cum_q
        if self._b is not None:
            self.P += q
        self._history.append((time_s, x, y, z, cum_q))

    def _lookup(self, time_s: float) -> tuple[float, float, float, float]:
        limit = time_s + 1e-9
        for entry in reversed(self._history):
            if entry[0] <= limit:
                return entry[1], entry[2], entry[3], entry[4]
        if self._history:
            first = self._history[0]
            return first[1], first[2], first[3], first[4]
        return (*self._cum, self._cum_q)

    def predicted_at(self, time_s: float) -> tuple[FloatArray, float]:
        """Cumulative predicted motion (3,) and process variance at ``time_s`` (the latest before)."""
        x, y, z, q = self._lookup(time_s)
        return np.array([x, y, z]), q

    def update(self, capture_time_s: float, z: FloatArray | Sequence[float]) -> bool:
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
                self.restarts += 1
                return True
            return False
        K = P_c / S
        self._b = (b[0] + K * nx, b[1] + K * ny, b[2] + K * nz)
        self.P = (1.0 - K) * P_c + q_since
        self.rejected_in_a_row = 0
        self.updates += 1
        return True
