"""Kinematics of the cable-driven continuum manipulator (CDM), as the paper models it.

The CDM bends in one plane. In the CDM base frame (x = bending direction, z = along the straight
CDM) the tip lies at ``p = (p_x, 0, p_z)`` with

* ``p_x = B_n(l)``: a degree-n Bernstein polynomial of the normalised cable length
  ``s = l / l_norm`` (paper, §II-B);
* ``p_z = Σ_{i=1..3} a_i sin(b_i p_x + c_i)`` (form ``PAPER``), or a second Bernstein polynomial
  of ``s`` (form ``BERNSTEIN``). The paper's form cannot describe a bend past the point where
  ``p_x`` stops growing (≈134° for a 35 mm CDM), so a model valid to 180° needs the second form.

The tip tangent is estimated as that of the circular arc from the base (tangent z) to the tip:
``θ = 2·atan2(p_x, p_z)``. The models carry their own valid cable range and fail loudly outside.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field
from enum import Enum
from functools import lru_cache
from importlib import resources
from math import comb
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem._validate import positive, readonly
from tandem.errors import InvalidInputError

FloatArray = NDArray[np.float64]

#: Cable lengths this far outside the valid range are still accepted [m]: the rounding of a solver
#: step, and a drive's standstill jitter at a limit (five counts of the EPOS's encoder, 20 nm each).
RANGE_TOLERANCE_M = 1e-7


class CDMForm(Enum):
    """How ``p_z`` is modelled."""

    PAPER = "paper"
    BERNSTEIN = "bernstein"


@lru_cache(maxsize=32)
def _binomials(degree: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    k = np.arange(degree + 1, dtype=np.float64)
    binom = np.array([comb(degree, i) for i in range(degree + 1)], dtype=np.float64)
    return k, degree - k, binom


def _power_coefficients(weights: FloatArray, cable_norm_m: float) -> tuple[float, ...]:
    """Power-basis coefficients (highest degree first) in l of ``Σ β_k b_{k,n}(l / l_norm)``."""
    n = weights.size - 1
    coeffs = np.zeros(n + 1)  # coeffs[j] multiplies s**j
    for k, beta in enumerate(weights):
        for j in range(k, n + 1):
            coeffs[j] += beta * comb(n, k) * comb(n - k, j - k) * (-1.0) ** (j - k)
    scaled = coeffs / cable_norm_m ** np.arange(n + 1)
    return tuple(float(c) for c in scaled[::-1])


def _horner(poly: tuple[float, ...], x: float) -> tuple[float, float]:
    """Value and derivative of a polynomial (highest coefficient first) at ``x``."""
    value = 0.0
    slope = 0.0
    for c in poly:
        slope = slope * x + value
        value = value * x + c
    return value, slope


def bernstein_basis(s: float, degree: int) -> FloatArray:
    """(degree + 1,) Bernstein basis values ``C(n,k) s^k (1-s)^(n-k)`` at ``s``."""
    k, rest, binom = _binomials(degree)
    return np.asarray(binom * s**k * (1.0 - s) ** rest, dtype=np.float64)


#: The longest plausible CDM (and outer diameter) [m]: the osteolysis CDM is 35 mm long.
MAX_LENGTH_M = 0.5
#: The largest plausible cable length (and its normaliser) [m]: the CDM's cable pulls 0-5 mm.
MAX_CABLE_M = 0.1
#: The tip's coordinates the curves give over the cable range [m]: at most this many CDM lengths.
MAX_TIP_LENGTHS = 5.0


def _plausible(name: str, value: float, most: float, of: str = "") -> None:
    if value > most:
        bound = f"{most:g} m" + (f" ({MAX_TIP_LENGTHS:g} x {of})" if of else "")
        raise InvalidInputError(
            f"CDM {name} must be at most {bound}; got {value!r}: millimetres where metres are "
            "meant (the keys ending _m, and the weights, are in metres)?"
        )


@dataclass(frozen=True)
class CDMParameters:
    """Parameters of the fitted CDM model (SI units).

    Attributes:
        x_coeffs: (n+1,) Bernstein weights of ``p_x`` [m].
        z_coeffs: (m+1,) Bernstein weights of ``p_z`` [m] (form ``BERNSTEIN``; empty otherwise).
        sine: (3, 3) rows ``(a_i [m], b_i [1/m], c_i [rad])`` (form ``PAPER``; empty otherwise).
        cable_norm_m: the cable length that maps to ``s = 1``.
        cable_min_m, cable_max_m: the range on which the model is valid.
        length_m, outer_diameter_m: geometry, for drawing and checks.
        form: which ``p_z`` model is used.
        description: where the numbers came from.
        stand_in: True when the numbers are not a calibration of a real CDM.
        bend_plane_rad: angle about the CDM axis from the hand-eye jig's x to the bending
            direction, as the free-bending fit found it (0 when the frame is already aligned).
        straight_length_sd_m: standard uncertainty [m] of the straight CDM's length, from the
            fit's residuals (it tightens the wall); None where no fit recorded it.

    """

    x_coeffs: FloatArray
    z_coeffs: FloatArray
    sine: FloatArray
    cable_norm_m: float
    cable_min_m: float
    cable_max_m: float
    length_m: float
    outer_diameter_m: float
    form: CDMForm
    description: str = ""
    stand_in: bool = False
    bend_plane_rad: float = 0.0
    straight_length_sd_m: float | None = None

    def __post_init__(self) -> None:
        x = np.asarray(self.x_coeffs, dtype=np.float64).reshape(-1)
        z = np.asarray(self.z_coeffs, dtype=np.float64).reshape(-1)
        sine = np.asarray(self.sine, dtype=np.float64)
        if x.size < 2 or not np.all(np.isfinite(x)):
            raise InvalidInputError("CDM x_coeffs must be at least 2 finite Bernstein weights")
        if self.form is CDMForm.PAPER:
            if sine.shape != (3, 3) or not np.all(np.isfinite(sine)):
                raise InvalidInputError("CDM form 'paper' needs sine as 3 finite rows (a, b, c)")
        elif self.form is CDMForm.BERNSTEIN:
            if z.size < 2 or not np.all(np.isfinite(z)):
                raise InvalidInputError("CDM form 'bernstein' needs at least 2 finite z_coeffs")
        else:  # pragma: no cover - enum is closed
            raise InvalidInputError(f"unknown CDM form {self.form!r}")
        if not (math.isfinite(self.bend_plane_rad) and abs(self.bend_plane_rad) <= 2 * math.pi):
            raise InvalidInputError(
                f"CDM bend_plane_rad must be a finite angle in [-2π, 2π] rad; "
                f"got {self.bend_plane_rad!r}"
            )
        sd = self.straight_length_sd_m
        if sd is not None and not (math.isfinite(sd) and 0.0 <= sd < self.length_m):
            raise InvalidInputError(
                f"CDM straight_length_sd_m must be a finite length in [0, length_m) m; got {sd!r}"
            )
        positive("cable_norm_m", self.cable_norm_m)
        positive("length_m", self.length_m)
        positive("outer_diameter_m", self.outer_diameter_m)
        if not (np.isfinite(self.cable_min_m) and np.isfinite(self.cable_max_m)) or not (
            self.cable_min_m < self.cable_max_m
        ):
            raise InvalidInputError(
                f"CDM cable range must satisfy min < max; got "
                f"[{self.cable_min_m!r}, {self.cable_max_m!r}] m"
            )
        # Millimetres in a file of metres: 35.0 for a 35 mm CDM, 5.0 for a 5 mm cable.
        for name, value, most in (
            ("length_m", self.length_m, MAX_LENGTH_M),
            ("outer_diameter_m", self.outer_diameter_m, MAX_LENGTH_M),
            ("cable_norm_m", self.cable_norm_m, MAX_CABLE_M),
            ("cable_min_m", abs(self.cable_min_m), MAX_CABLE_M),
            ("cable_max_m", abs(self.cable_max_m), MAX_CABLE_M),
        ):
            _plausible(name, value, most)
        # The curves over the valid cable range (not the weights: outside the range a fit's
        # weights extrapolate freely, 2.4 m for samples from 4 mm of cable on).
        grid = np.linspace(self.cable_min_m, self.cable_max_m, 21) / self.cable_norm_m
        reach = 0.0
        for w in (x, z) if self.form is CDMForm.BERNSTEIN else (x,):
            values = [float(bernstein_basis(float(u), w.size - 1) @ w) for u in grid]
            reach = max(reach, max(abs(v) for v in values))
        _plausible("x_coeffs/z_coeffs", reach, MAX_TIP_LENGTHS * self.length_m, "length_m")
        object.__setattr__(self, "x_coeffs", readonly(x))
        object.__setattr__(self, "z_coeffs", readonly(z))
        object.__setattr__(self, "sine", readonly(sine.reshape(-1, 3) if sine.size else sine))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (SI units, keys carry their unit)."""
        out = {
            "format": "tandem-cdm-v1",
            "description": self.description,
            "stand_in": self.stand_in,
            "bend_plane_rad": self.bend_plane_rad,
            "form": self.form.value,
            "length_m": self.length_m,
            "outer_diameter_m": self.outer_diameter_m,
            "cable_norm_m": self.cable_norm_m,
            "cable_min_m": self.cable_min_m,
            "cable_max_m": self.cable_max_m,
            "x_bernstein_m": self.x_coeffs.tolist(),
            "z_bernstein_m": self.z_coeffs.tolist(),
            "z_sine_a_m_b_per_m_c_rad": self.sine.tolist(),
        }
        if self.straight_length_sd_m is not None:
            out["straight_length_sd_m"] = self.straight_length_sd_m
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CDMParameters:
        """Inverse of :meth:`to_dict`; a missing or malformed key raises ``InvalidInputError``."""
        if not isinstance(data, dict):
            raise InvalidInputError(
                f"a CDM parameter file holds a JSON object; got {type(data).__name__}"
            )
        if data.get("format") != "tandem-cdm-v1":
            raise InvalidInputError(
                f"CDM parameter file format must be 'tandem-cdm-v1'; got {data.get('format')!r} "
                "(write it with tandem calibrate cdm --out)"
            )
        try:
            form = CDMForm(data["form"])
        except (KeyError, ValueError):
            known = ", ".join(f.value for f in CDMForm)
            raise InvalidInputError(
                f"CDM 'form' must be one of {known}; got {data.get('form')!r}"
            ) from None
        try:
            return cls(
                x_coeffs=np.asarray(data["x_bernstein_m"], dtype=np.float64),
                z_coeffs=np.asarray(data.get("z_bernstein_m", []), dtype=np.float64),
                sine=np.asarray(data.get("z_sine_a_m_b_per_m_c_rad", []), dtype=np.float64),
                cable_norm_m=float(data["cable_norm_m"]),
                cable_min_m=float(data["cable_min_m"]),
                cable_max_m=float(data["cable_max_m"]),
                length_m=float(data["length_m"]),
                outer_diameter_m=float(data["outer_diameter_m"]),
                form=form,
                description=str(data.get("description", "")),
                stand_in=bool(data.get("stand_in", False)),
                bend_plane_rad=float(data.get("bend_plane_rad", 0.0)),
                straight_length_sd_m=(
                    None if (sd := data.get("straight_length_sd_m")) is None else float(sd)
                ),
            )
        except KeyError as exc:
            raise InvalidInputError(f"CDM parameter file lacks the key {exc.args[0]!r}") from None

    def save(self, path: str | Path) -> None:
        """Write the parameters as JSON."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> CDMParameters:
        """Read parameters written by :meth:`save` (or by ``tandem calibrate cdm``)."""
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise InvalidInputError(f"CDM parameter file {path} is not valid JSON: {exc}") from None
        return cls.from_dict(data)


@dataclass(frozen=True)
class CDMModel:
    """Evaluates the fitted CDM model: tip position, dp/dl, tip tangent and tip frame."""

    params: CDMParameters
    _x_poly: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _z_poly: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _sine: tuple[tuple[float, float, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        p = self.params
        # Bernstein weights → power-basis coefficients in l (highest first) for Horner's rule.
        object.__setattr__(self, "_x_poly", _power_coefficients(p.x_coeffs, p.cable_norm_m))
        z = p.z_coeffs if p.z_coeffs.size else np.zeros(2)
        object.__setattr__(self, "_z_poly", _power_coefficients(z, p.cable_norm_m))
        object.__setattr__(self, "_sine", tuple(tuple(map(float, row)) for row in p.sine))

    @functools.cached_property
    def derivative_bounds(self) -> tuple[float, float]:
        """Bounds on ``|dp/dl|`` [m/m] and ``|d²p/dl²|`` [1/m] over the model's valid range.

        Taken on a dense grid (2000 intervals; the second derivative by central differences of
        the analytic first derivative) with a 1.5× margin for what the grid misses: the
        polynomials here are of low degree, so their derivatives vary little between samples.
        """
        p = self.params
        lo, hi = p.cable_min_m, p.cable_max_m
        grid = np.linspace(lo, hi, 2001)
        h = (hi - lo) / 2000.0
        d1 = np.array([self._eval(float(l))[2:] for l in grid])
        first = float(np.max(np.hypot(d1[:, 0], d1[:, 1])))
        d2 = np.diff(d1, axis=0) / h
        second = float(np.max(np.hypot(d2[:, 0], d2[:, 1]))) if len(d2) else 0.0
        return 1.5 * first, 1.5 * second

    def check_cable(self, cable_m: float) -> float:
        """Validate a cable length [m] against the model's valid range."""
        lo, hi = self.params.cable_min_m, self.params.cable_max_m
        value = float(cable_m)
        if not np.isfinite(value) or not (
            lo - RANGE_TOLERANCE_M <= value <= hi + RANGE_TOLERANCE_M
        ):
            raise InvalidInputError(
                f"cable length {value!r} m is outside the CDM model's valid range "
                f"[{lo:.6g}, {hi:.6g}] m ({lo * 1e3:.3g}-{hi * 1e3:.3g} mm); "
                "values in millimetres must be converted with tandem.units.m_from_mm"
            )
        return value

    def _eval(self, cable_m: float) -> tuple[float, float, float, float]:
        """(p_x, p_z, dp_x/dl, dp_z/dl) without range checks."""
        px, dpx = _horner(self._x_poly, cable_m)
        if self.params.form is CDMForm.PAPER:
            pz = dpz_dpx = 0.0
            for a, b, c in self._sine:
                arg = b * px + c
                pz += a * math.sin(arg)
                dpz_dpx += a * b * math.cos(arg)
            return px, pz, dpx, dpz_dpx * dpx
        pz, dpz = _horner(self._z_poly, cable_m)
        return px, pz, dpx, dpz

    def position(self, cable_m: float) -> FloatArray:
        """(3,) tip position in the CDM base frame [m]."""
        px, pz, _, _ = self._eval(self.check_cable(cable_m))
        return np.array([px, 0.0, pz])

    def derivative(self, cable_m: float) -> FloatArray:
        """(3,) ``dp/dl`` in the CDM base frame [m/m]: the CDM Jacobian column."""
        _, _, dpx, dpz = self._eval(self.check_cable(cable_m))
        return np.array([dpx, 0.0, dpz])

    def bend_angle(self, cable_m: float) -> float:
        """Tip tangent angle from the base z axis towards x [rad] (circular-arc estimate)."""
        px, pz, _, _ = self._eval(self.check_cable(cable_m))
        return float(2.0 * np.arctan2(px, pz))

    def bend_rate(self, cable_m: float) -> float:
        """``dθ/dl`` [rad/m] of :meth:`bend_angle`."""
        px, pz, dpx, dpz = self._eval(self.check_cable(cable_m))
        return float(2.0 * (pz * dpx - px * dpz) / (px * px + pz * pz))

    def tangent(self, cable_m: float) -> FloatArray:
        """(3,) unit tip tangent in the CDM base frame."""
        th = self.bend_angle(cable_m)
        return np.array([np.sin(th), 0.0, np.cos(th)])

    def tip_frame(self, cable_m: float) -> FloatArray:
        """``T_cdmbase_tip`` (4, 4): z along the tip tangent, y normal to the bending plane."""
        px, pz, _, _ = self._eval(self.check_cable(cable_m))
        th = 2.0 * np.arctan2(px, pz)
        c, s = np.cos(th), np.sin(th)
        return np.array(
            [[c, 0.0, s, px], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, pz], [0.0, 0.0, 0.0, 1.0]]
        )

    def shape(self, cable_m: float, n: int = 20) -> FloatArray:
        """(n, 3) points along the CDM (circular arc through the tip), base to tip, for drawing."""
        px, pz, _, _ = self._eval(self.check_cable(cable_m))
        th = 2.0 * np.arctan2(px, pz)
        t = np.linspace(0.0, 1.0, n)
        if abs(th) < 1e-9:
            return np.column_stack([np.zeros(n), np.zeros(n), t * pz])
        radius = np.hypot(px, pz) / (2.0 * np.sin(th / 2.0))
        phi = th * t
        return np.column_stack([radius * (1.0 - np.cos(phi)), np.zeros(n), radius * np.sin(phi)])


def default_cdm() -> CDMModel:
    """The shipped stand-in CDM (35 mm, 6 mm OD; ~90° at 5 mm and ~180° at 18 mm of cable)."""
    text = resources.files("tandem.kinematics").joinpath("data/cdm_standin.json").read_text()
    return CDMModel(CDMParameters.from_dict(json.loads(text)))


def fit_bernstein_weights(
    cable_m: npt.ArrayLike,
    values_m: npt.ArrayLike,
    *,
    degree: int,
    cable_norm_m: float,
    value_at_zero: float | None = None,
) -> FloatArray:
    """Least-squares Bernstein weights (degree + 1,) so that ``B_n(l / cable_norm_m) ≈ values``.

    ``value_at_zero`` pins ``B_n(0)`` (the first weight) exactly, e.g. a straight CDM at l = 0.
    """
    l = np.asarray(cable_m, dtype=np.float64).reshape(-1)
    y = np.asarray(values_m, dtype=np.float64).reshape(-1)
    if l.size != y.size or l.size < degree + 1:
        raise InvalidInputError(
            f"a degree-{degree} Bernstein fit needs at least {degree + 1} paired samples; "
            f"got {l.size} cable lengths and {y.size} values"
        )
    A = np.stack([bernstein_basis(float(li) / cable_norm_m, degree) for li in l])
    if value_at_zero is None:
        weights, *_ = np.linalg.lstsq(A, y, rcond=None)
        return np.asarray(weights, dtype=np.float64)
    rest, *_ = np.linalg.lstsq(A[:, 1:], y - A[:, 0] * value_at_zero, rcond=None)
    return np.concatenate([[value_at_zero], rest])
