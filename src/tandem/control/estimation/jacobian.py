"""An online correction of the CDM's Jacobian column from tracker feedback (Yip & Camarillo 2014).

The model's column ``c_model = dp/dl`` (fitted once in free bending) is corrected by ``δc``, held
in the CDM base frame so that it does not change when the arm turns the CDM. ``δc`` is a random
walk estimated by a Kalman filter from windows of tracker frames:

    r = Δz - Δp_predicted = (δc_true - δc) Δe + v,   v ~ N(0, 2R I)  (two frames' noise),

with ``Δe`` the effective cable change over the window. Safeguards:

* **excitation** — no update unless ``|Δe|`` is at least ``min_cable_m`` over the window (noise
  dominates otherwise), nor over a window where the marker was lost or the play was crossed;
* **bound** — ``|δc|`` may not exceed ``max_fraction`` of ``|c_model|`` (the estimate is scaled
  back onto the bound, and the event counted);
* **divergence** — when the normalised innovations stay large (their running mean above
  ``divergence_nis``), the estimate is reset to the model (``δc = 0``), and the fall-back counted.

Only the controller's objective uses the estimate; every fixture stays on the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem._validate import positive

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class JacobianSettings:
    """The column estimator's noise model and safeguards.

    Attributes:
        drift_per_sqrt_s: how fast the true column may change [(m/m)/√s].
        initial_sd: the prior's standard deviation per axis [m/m].
        min_cable_m: least effective cable change over a window for an update [m].
        max_fraction: bound of ``|δc| / |c_model|``.
        divergence_nis: running mean of the normalised innovation (χ²₃ / 3 ≈ 1 when consistent)
            above which the estimate falls back to the model.
        nis_memory: updates averaged in that running mean.

    """

    drift_per_sqrt_s: float = 0.02
    initial_sd: float = 0.3
    min_cable_m: float = 0.00003
    max_fraction: float = 0.5
    divergence_nis: float = 4.0
    nis_memory: int = 20

    def __post_init__(self) -> None:
        positive("drift_per_sqrt_s", self.drift_per_sqrt_s)
        positive("initial_sd", self.initial_sd)
        positive("min_cable_m", self.min_cable_m)
        positive("max_fraction", self.max_fraction)
        positive("divergence_nis", self.divergence_nis)


class CDMColumnEstimator:
    """Kalman filter of the CDM column's correction ``δc`` (CDM base frame [m/m])."""

    def __init__(self, settings: JacobianSettings | None = None, *, noise_var_m2: float) -> None:
        self.settings = settings or JacobianSettings()
        self.noise_var = 2.0 * noise_var_m2  # the difference of two frames
        self.delta_xyz = (0.0, 0.0, 0.0)
        self.delta = np.zeros(3)
        self.corrected = False  # whether delta is non-zero
        self.P = self.settings.initial_sd**2
        self._nis = 1.0
        self.updates = 0
        self.skipped_no_excitation = 0
        self.bounded = 0
        self.fallbacks = 0

    @property
    def delta(self) -> FloatArray:
        """(3,) the correction ``δc`` (CDM base frame [m/m]); :attr:`delta_xyz` as floats."""
        return self._delta

    @delta.setter
    def delta(self, value: FloatArray) -> None:
        self._delta = value
        self.delta_xyz = tuple(value.tolist())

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
