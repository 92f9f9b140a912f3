"""Fit the paper's CDM model to free-bending samples (paper §II-B, ref. [10]).

Samples are ``(cable length, tracked tip position in the CDM base frame)``. The fit

1. finds the bending plane: the angle φ about the CDM axis that best puts the samples in the
   x-z plane (the CDM base frame's x may be off the true bending direction);
2. fits ``p_x = B_n(l / l_max)``, a Bernstein polynomial whose degree ``n`` is chosen by k-fold
   cross-validation, with non-decreasing weights so that ``p_x`` grows with the cable (a
   Bernstein polynomial with increasing weights is monotone: more pull, more bend);
3. fits ``p_z = Σ_{i=1..3} a_i sin(b_i p_x + c_i)`` by nonlinear least squares from several
   starts (scipy), with ``p_x`` from step 2.

It reports the RMS and maximum 3-D residual and the cross-validated RMS, and returns parameters
in the paper's form, valid over the sampled cable range.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.calibration.exceptions import CalibrationInputError, PoorFitWarning
from tandem.calibration.poses import SkippedRowsWarning
from tandem.errors import InvalidInputError
from tandem.io.csvfile import (
    format_value,
    lines_text,
    read_numeric_csv,
    repeated_row,
    write_numeric_csv,
)
from tandem.kinematics.cdm import CDMForm, CDMModel, CDMParameters

FloatArray = NDArray[np.float64]
SAMPLES_HEADER = ("cable_mm", "x_mm", "y_mm", "z_mm")
MIN_SAMPLES = 12
#: The least sideways motion of the tip over the samples' cable range [m]: less is no bend.
MIN_BEND_M = 5e-4
#: At or below this cable [m] the CDM is nearly straight (a fifth of its stand-in's 5 mm, about
#: 18 deg of bend): a tip that lies more sideways than along z there means swapped columns.
SWAP_REFUSE_CABLE_M = 0.001
#: A CDM whose every sampled tip lies this close to its base [m] was sampled in metres (the
#: paper's CDM is 35 mm long).
SHORTEST_CDM_M = 0.005
#: Residuals above these [m] mean a bad fit (a tracked tip of ~0.25 mm noise fits within tenths).
RMS_WARNING_M = 0.001
MAX_WARNING_M = 0.003


@dataclass(frozen=True)
class CDMFitResult:
    """The fitted model and how well it fits (SI)."""

    params: CDMParameters
    degree: int
    bend_plane_rad: float
    rms_m: float
    max_m: float
    cv_rms_m: float
    n_samples: int

    def predict(self, cable_m: FloatArray) -> FloatArray:
        """(N, 3) predicted tip positions in the CDM base frame (bending plane turned by φ)."""
        model = CDMModel(self.params)
        c, s = np.cos(self.bend_plane_rad), np.sin(self.bend_plane_rad)
        out = []
        for l in np.asarray(cable_m, dtype=np.float64):
            px, _, pz = model.position(float(l))
            out.append([c * px, s * px, pz])
        return np.array(out)


def read_samples_csv(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """Read ``cable_mm,x_mm,y_mm,z_mm``: (N,) cable [m] and (N, 3) tip [m]; NaN rows skipped.

    Raises:
        CalibrationInputError: a malformed file, an infinite value, or a negative cable length
            (the cable is pulled from the straight CDM, so ``cable_mm`` >= 0), naming the line.

    """
    try:
        needs = (
            "a sample needs its cable_mm (and x_mm, y_mm, z_mm, or nan where the tip was not "
            "visible)"
        )
        data, lines = read_numeric_csv(
            path, SAMPLES_HEADER, what="CDM sample file", row_needs=needs
        )
    except InvalidInputError as exc:
        raise CalibrationInputError(str(exc)) from None
    repeated = repeated_row(data, lines, f"CDM sample file {path}", "tip")
    if repeated is not None:
        raise CalibrationInputError(repeated)
    infinite = np.flatnonzero(np.any(np.isinf(data), axis=1))
    if infinite.size:
        i = int(infinite[0])
        raise CalibrationInputError(
            f"CDM sample file {path} line {lines[i]}: values must be finite numbers (or nan: tip "
            f"not visible); got {','.join(format_value(v) for v in data[i])}"
        )
    negative = np.flatnonzero(data[:, 0] < 0.0)
    if negative.size:
        i = int(negative[0])
        more = f" ({negative.size} rows are negative)" if negative.size > 1 else ""
        raise CalibrationInputError(
            f"CDM sample file {path} line {lines[i]}: cable_mm must be >= 0 (the cable length "
            f"pulled from the straight CDM); got {data[i, 0]:g}{more}"
        )
    no_cable = np.flatnonzero(np.isnan(data[:, 0]))
    if no_cable.size:  # the motor's encoder always gives the cable, tip seen or not
        i = int(no_cable[0])
        raise CalibrationInputError(
            f"CDM sample file {path} line {lines[i]}: cable_mm must be a number (the motor's "
            f"encoder gives it even when the tip is not visible: then x_mm, y_mm and z_mm are "
            f"nan); got {','.join(format_value(v) for v in data[i])}"
        )
    tip_nan = np.isnan(data[:, 1:])
    partial = np.flatnonzero(tip_nan.any(axis=1) & ~tip_nan.all(axis=1))
    if partial.size:  # a tip not visible is nan in x, y and z, and its cable is known
        i = int(partial[0])
        raise CalibrationInputError(
            f"CDM sample file {path} line {lines[i]}: some values are nan and others not (a tip "
            f"not visible is nan in x_mm, y_mm and z_mm, with its cable_mm); got "
            f"{','.join(format_value(v) for v in data[i])}"
        )
    ok = np.all(np.isfinite(data), axis=1)
    if (~ok).any():
        warnings.warn(
            f"CDM sample file {path}: {int((~ok).sum())} rows with NaN (tip not visible) were "
            f"skipped ({lines_text(lines[~ok])})",
            SkippedRowsWarning,
            stacklevel=2,
        )
    data = data[ok] / 1000.0
    return data[:, 0], data[:, 1:]


def write_samples_csv(path: str | Path, cable_m: FloatArray, tip_m: FloatArray) -> None:
    """Write samples as ``cable_mm,x_mm,y_mm,z_mm``."""
    write_numeric_csv(path, SAMPLES_HEADER, np.column_stack([cable_m, tip_m]) * 1000.0)


def _bernstein_design(l: FloatArray, degree: int, norm: float) -> FloatArray:
    """(N, degree + 1) Bernstein basis at every sample (vectorised ``bernstein_basis``)."""
    from scipy.special import comb  # on first use (SciPy start-up cost)

    s = (np.asarray(l, dtype=np.float64) / norm)[:, None]
    k = np.arange(degree + 1)[None, :]
    binom = comb(degree, np.arange(degree + 1))
    return np.asarray(binom[None, :] * s**k * (1.0 - s) ** (degree - k), dtype=np.float64)


_Fit = Callable[[FloatArray, FloatArray, int, float], FloatArray]


def _plain_fit(l: FloatArray, y: FloatArray, degree: int, norm: float) -> FloatArray:
    """Least-squares Bernstein weights."""
    w, *_ = np.linalg.lstsq(_bernstein_design(l, degree, norm), y, rcond=None)
    return np.asarray(w, dtype=np.float64)


def _rms(params: CDMParameters, phi: float, l: FloatArray, P: FloatArray) -> float:
    fit = CDMFitResult(params, 0, phi, 0.0, 0.0, 0.0, int(l.size))
    return float(np.sqrt(np.mean(np.sum((fit.predict(l) - P) ** 2, axis=1))))


def _monotone_fit(l: FloatArray, y: FloatArray, degree: int, norm: float) -> FloatArray:
    """Bernstein weights β_k = β_0 + Σ_{j≤k} δ_j with δ_j ≥ 0, least squares (scipy)."""
    from scipy.optimize import lsq_linear  # on first use (SciPy start-up cost)

    B = _bernstein_design(l, degree, norm)
    # Columns: β_0 (free), then δ_1..δ_n (≥ 0); β = C @ [β_0, δ].
    C = np.tril(np.ones((degree + 1, degree + 1)))
    lower = np.concatenate([[-np.inf], np.zeros(degree)])
    sol = lsq_linear(B @ C, y, bounds=(lower, np.full(degree + 1, np.inf)))
    return np.asarray(C @ sol.x, dtype=np.float64)


def _sine_fit(px: FloatArray, z: FloatArray) -> FloatArray:
    from scipy.optimize import least_squares  # on first use (SciPy start-up cost)

    span = max(float(np.ptp(px)), 1e-6)
    best: FloatArray | None = None
    best_cost = np.inf

    def jac(theta: FloatArray) -> FloatArray:
        return _sine_jacobian(theta, px)

    amp = float(np.max(np.abs(z)))
    for k in (0.5, 1.0, 1.5, 2.0, 3.0):
        b1 = k * np.pi / 2.0 / span
        x0 = np.array([amp, b1, np.pi / 2, 0.01 * amp, 2 * b1, 0.0, 0.01 * amp, 3 * b1, 0.0])
        sol = least_squares(
            lambda th: _sine_model(th, px) - z, x0, jac=jac, method="lm", max_nfev=2000
        )
        if sol.cost < best_cost:
            best, best_cost = sol.x, sol.cost
    assert best is not None
    return best.reshape(3, 3)


def _sine_model(theta: FloatArray, px: FloatArray) -> FloatArray:
    """(n,) the three-sine model's ``p_z`` at ``px`` (n,) [m]; ``θ`` is (a, b, c) per term."""
    a, b, c = theta[0::3], theta[1::3], theta[2::3]
    return np.asarray(np.sum(a[:, None] * np.sin(b[:, None] * px[None, :] + c[:, None]), axis=0))


def _sine_jacobian(theta: FloatArray, px: FloatArray) -> FloatArray:
    """(n, 9) the three-sine model's ``∂p_z/∂θ`` at ``px`` (n,) [m]; ``θ`` is (a, b, c) per term."""
    a, b, c = theta[0::3], theta[1::3], theta[2::3]
    arg = b[:, None] * px[None, :] + c[:, None]
    J = np.empty((px.size, 9))
    J[:, 0::3] = np.sin(arg).T
    J[:, 1::3] = (a[:, None] * px[None, :] * np.cos(arg)).T
    J[:, 2::3] = (a[:, None] * np.cos(arg)).T
    return J


def straight_length_sd(
    params: CDMParameters, l: FloatArray, xb: FloatArray, z: FloatArray, degree: int
) -> float:
    """Standard uncertainty [m] of the fitted straight length (``p_z`` at the smallest cable).

    First order, from the fit's own residuals: ``s² gᵀ (JᵀJ)⁺ g`` with ``J`` the Jacobian of
    ``p_z`` in its parameters at the samples, ``g`` the same at the smallest cable, ``s²`` the
    residual variance per degree of freedom; in the paper's form, plus ``(dp_z/dp_x)²`` times
    ``p_x``'s own variance there. The straight length lies at the end of the samples, where a
    fit is least certain: the usual ``σ √(parameters / samples)`` of a point well inside the
    data understated the simulated fits' error by half (0.06 against 0.12 mm).
    """
    norm = params.cable_norm_m
    first = int(np.argmin(l))

    def prediction_var(J: FloatArray, resid: FloatArray) -> float:
        s2 = float(resid @ resid) / max(resid.size - J.shape[1], 1)
        g = J[first]
        return max(float(s2 * g @ np.linalg.pinv(J.T @ J) @ g), 0.0)

    if params.form is CDMForm.BERNSTEIN:
        B = _bernstein_design(l, params.z_coeffs.size - 1, norm)
        return float(np.sqrt(prediction_var(B, z - B @ params.z_coeffs)))
    B = _bernstein_design(l, degree, norm)
    px = B @ params.x_coeffs
    theta = params.sine.reshape(-1)
    var_z = prediction_var(_sine_jacobian(theta, px), z - _sine_model(theta, px))
    a, b, c = theta[0::3], theta[1::3], theta[2::3]
    slope = float(np.sum(a * b * np.cos(b * px[first] + c)))  # dp_z/dp_x at the smallest cable
    var_x = prediction_var(B, xb - px)
    return float(np.sqrt(var_z + slope**2 * var_x))


#: The tip at the shortest cable may lie this factor nearer or farther from the CDM base than the
#: CDM's length (it bends: nearer), else the samples are probably in another frame.
LENGTH_AGREEMENT = 1.3


def fit_cdm(
    cable_m: FloatArray,
    tip_m: FloatArray,
    *,
    degrees: range = range(2, 9),
    folds: int = 5,
    length_m: float = 0.035,
    outer_diameter_m: float = 0.006,
    seed: int = 0,
) -> CDMFitResult:
    """Fit the CDM model to (N,) cable lengths [m] and (N, 3) tip positions [m].

    The paper's form is used unless the bends go past the point where ``p_x`` stops growing and
    the all-Bernstein form fits clearly better (RMS more than 1.2× lower).
    """
    l = np.asarray(cable_m, dtype=np.float64).reshape(-1)
    P = np.asarray(tip_m, dtype=np.float64)
    if P.shape != (l.size, 3):
        raise CalibrationInputError(
            f"CDM fit needs one (x, y, z) per cable length; got {l.size} lengths and shape {P.shape}"
        )
    ok = np.isfinite(l) & np.all(np.isfinite(P), axis=1)
    l, P = l[ok], P[ok]
    if np.any(l < 0.0):
        raise CalibrationInputError(
            f"CDM fit needs cable lengths >= 0 m (pulled from the straight CDM); {int((l < 0).sum())} "
            f"are negative, the smallest {float(l.min()) * 1e3:g} mm"
        )
    if l.size < MIN_SAMPLES:
        raise CalibrationInputError(f"CDM fit needs at least {MIN_SAMPLES} samples; got {l.size}")
    if np.ptp(l) < 1e-4:
        metres = " (are these metres? The cable column is in mm)" if 0 < np.ptp(l) < 1e-5 else ""
        raise CalibrationInputError(
            "CDM fit needs samples over a range of cable lengths; these span "
            f"{np.ptp(l) * 1e3:.3g} mm{metres}"
        )
    distinct = np.unique(l).size
    if distinct < MIN_SAMPLES:
        raise CalibrationInputError(
            f"CDM fit needs at least {MIN_SAMPLES} different cable lengths; these {l.size} "
            f"samples have {distinct} (repeated rows do not constrain the curve between them)"
        )
    reach = float(np.linalg.norm(P, axis=1).max())
    if reach < SHORTEST_CDM_M:
        raise CalibrationInputError(
            f"CDM fit: every tip lies within {SHORTEST_CDM_M * 1e3:g} mm of the CDM base (the "
            f"farthest {reach * 1e3:.3g} mm): are these metres? The tip columns are in mm"
        )
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    phi = 0.5 * float(np.arctan2(2.0 * np.sum(x * y), np.sum(x * x - y * y)))
    if np.mean(np.cos(phi) * x + np.sin(phi) * y) < 0:
        phi += np.pi
    xb = np.cos(phi) * x + np.sin(phi) * y
    if float(np.ptp(xb)) < MIN_BEND_M:
        raise CalibrationInputError(
            f"CDM fit: the tip does not bend with the cable: over {np.ptp(l) * 1e3:.3g} mm of "
            f"cable it moves {np.ptp(xb) * 1e3:.3g} mm sideways (at least {MIN_BEND_M * 1e3:g} "
            "mm expected); are these samples of the bending CDM, its tip marker tracked?"
        )
    first = int(np.argmin(l))
    if z[first] <= abs(xb[first]) and l[first] <= SWAP_REFUSE_CABLE_M:
        # Nearly straight, the tip lies along z: sideways, it cannot be (x and z swapped).
        raise CalibrationInputError(
            f"CDM fit: at the shortest cable ({l[first] * 1e3:.3g} mm, nearly straight) the tip "
            f"lies {abs(xb[first]) * 1e3:.3g} mm sideways and {z[first] * 1e3:.3g} mm along z: "
            "the straight CDM points along its base's z axis, so the x and z columns look "
            "swapped (or the samples are in another frame); check the file's columns"
        )
    if z[first] <= abs(xb[first]):
        warnings.warn(
            f"CDM fit: at the shortest cable ({l[first] * 1e3:.3g} mm) the tip lies "
            f"{abs(xb[first]) * 1e3:.3g} mm sideways and {z[first] * 1e3:.3g} mm along z: the "
            "straight CDM points along its base's z axis, so the x and z columns may be swapped",
            PoorFitWarning,
            stacklevel=2,
        )
    straight = float(np.linalg.norm(P[first]))
    if not 1.0 / LENGTH_AGREEMENT <= straight / length_m <= LENGTH_AGREEMENT:
        warnings.warn(
            f"CDM fit: at the shortest cable ({l[first] * 1e3:.3g} mm) the tip lies "
            f"{straight * 1e3:.3g} mm from the CDM base, though the CDM is "
            f"{length_m * 1e3:g} mm long: are the tips in the CDM base frame (its origin at the "
            "CDM's base, z along the straight CDM), not the tracker's or the flange's?",
            PoorFitWarning,
            stacklevel=2,
        )
    norm = float(l.max())
    fold = np.random.default_rng(seed).permutation(l.size) % folds

    def cv_degree(y: FloatArray, fit: _Fit) -> tuple[int, float]:
        cv: dict[int, float] = {}
        for n in degrees:
            if l.size - l.size // folds <= n + 1:
                continue
            err = []
            for k in range(folds):
                tr, te = fold != k, fold == k
                err.append(_bernstein_design(l[te], n, norm) @ fit(l[tr], y[tr], n, norm) - y[te])
            cv[n] = float(np.sqrt(np.mean(np.concatenate(err) ** 2)))
        if not cv:
            raise CalibrationInputError(
                "too few samples for any Bernstein degree; take more samples"
            )
        # The smallest degree within 2 % of the best cross-validated error (parsimony).
        best = min(cv.values())
        n = min(d for d, e in cv.items() if e <= 1.02 * best)
        return n, cv[n]

    common: dict[str, Any] = {
        "cable_norm_m": norm,
        "cable_min_m": float(l.min()),
        "cable_max_m": float(l.max()),
        "length_m": length_m,
        "outer_diameter_m": outer_diameter_m,
    }
    source = (
        f"{l.size} free-bending samples, cable {l.min() * 1e3:.2f}-{l.max() * 1e3:.2f} mm, "
        f"bending plane {np.rad2deg(phi):.2f} deg from x, degrees by {folds}-fold cross-validation"
    )
    # The paper's form: monotone p_x(l), then p_z as three sines of p_x.
    degree, cv_rms = cv_degree(xb, _monotone_fit)
    wx = _monotone_fit(l, xb, degree, norm)
    sine = _sine_fit(_bernstein_design(l, degree, norm) @ wx, z)
    params = CDMParameters(
        x_coeffs=wx,
        z_coeffs=np.zeros(0),
        sine=sine,
        form=CDMForm.PAPER,
        description=f"Fitted by tandem calibrate cdm (paper form, p_x degree {degree}) from {source}.",
        **common,
    )
    paper_rms = _rms(params, phi, l, P)
    # Past ≈ 134° of bend p_x stops growing and p_z is no function of p_x: then both coordinates
    # are fitted as Bernstein polynomials of l (tandem's form), when that fits clearly better.
    dx, cvx = cv_degree(xb, _plain_fit)
    dz, _ = cv_degree(z, _plain_fit)
    alt = CDMParameters(
        x_coeffs=_plain_fit(l, xb, dx, norm),
        z_coeffs=_plain_fit(l, z, dz, norm),
        sine=np.zeros((0, 3)),
        form=CDMForm.BERNSTEIN,
        description=(
            f"Fitted by tandem calibrate cdm (Bernstein form, degrees {dx} and {dz}: the paper's "
            f"form does not fit these bends) from {source}."
        ),
        **common,
    )
    if paper_rms > 1.2 * _rms(alt, phi, l, P) + 1e-5:
        params, degree, cv_rms = alt, dx, cvx
    params = dataclasses.replace(params, bend_plane_rad=phi)
    result = CDMFitResult(params, degree, phi, 0.0, 0.0, 0.0, int(l.size))
    # The samples' spread sideways is also the tracker's noise (0.35 mm RMS spreads 80 samples
    # over more than MIN_BEND_M): the fitted model's own bend is what tells a bending CDM.
    grid = np.linspace(float(l.min()), float(l.max()), 51)
    bend = float(np.ptp(result.predict(grid) @ np.array([np.cos(phi), np.sin(phi), 0.0])))
    if bend < MIN_BEND_M:
        raise CalibrationInputError(
            f"CDM fit: the tip does not bend with the cable: over {np.ptp(l) * 1e3:.3g} mm of "
            f"cable the fitted tip moves {bend * 1e3:.3g} mm sideways (at least "
            f"{MIN_BEND_M * 1e3:g} mm expected; the samples scatter {np.ptp(xb) * 1e3:.3g} mm, "
            "the tracker's noise); are these samples of the bending CDM, its cable pulling?"
        )
    resid = np.linalg.norm(result.predict(l) - P, axis=1)
    rms, worst = float(np.sqrt(np.mean(resid**2))), float(resid.max())
    if rms > RMS_WARNING_M or worst > MAX_WARNING_M:
        warnings.warn(
            f"CDM fit: RMS residual {rms * 1e3:.3g} mm, largest {worst * 1e3:.3g} mm, above "
            f"{RMS_WARNING_M * 1e3:g} mm or {MAX_WARNING_M * 1e3:g} mm: a bad fit (an outlier "
            "sample, a tip marker that slipped, or samples from two CDMs?); check the samples",
            PoorFitWarning,
            stacklevel=2,
        )
    # Recorded with the model: a run on this file tightens the wall by it (as the simulated setup).
    sd = straight_length_sd(params, l, xb, z, degree)
    return CDMFitResult(
        params=dataclasses.replace(params, straight_length_sd_m=sd),
        degree=degree,
        bend_plane_rad=phi,
        rms_m=rms,
        max_m=worst,
        cv_rms_m=cv_rms,
        n_samples=int(l.size),
    )
