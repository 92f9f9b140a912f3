"""Pivot calibration (Yaniv, "Which pivot calibration?", SPIE 9415, 2015).

A tool whose tip (here: the centre of the digitizer's 5 mm ball seated in the screw hole) stays at
a fixed point while the tool is pivoted gives, for every tracked pose ``(R_i, t_i)``,
``R_i t_tip + t_i = p_pivot``: the tip offset in the tool frame and the pivot point in the
tracker frame.

Every method refuses poses that cannot determine the answer (too few, or rotations about a single
axis or none at all). A fit whose RMS residual exceeds :data:`RMS_WARNING_M` raises a
:class:`PoorFitWarning`: the tip probably moved in the hole, or some poses are outliers.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem._validate import parse_enum
from tandem.calibration.exceptions import (
    CalibrationInputError,
    GrossFitError,
    PoorFitWarning,
    largest_residuals,
)

FloatArray = NDArray[np.float64]
MIN_POSES = 3
#: The sphere fit has four unknowns (centre and radius): it needs at least this many poses.
MIN_SPHERE_POSES = 4
#: An RMS residual above this [m] means a bad fit (a seated 5 mm ball on a tracker of ~0.25 mm
#: RMS noise fits within a few tenths of a millimetre): it is reported with a warning.
RMS_WARNING_M = 0.001
#: An RMS residual above this [m] is no calibration at all (quaternions in another order gave
#: 20 mm): refused, nothing written.
RMS_REFUSE_M = 0.005
#: A pivot point whose standard uncertainty (its worst direction) exceeds this is warned about
#: [m]: twice a well-tilted calibration's (0.2-0.3 mm in the simulator, 22-28° of tilt).
PIVOT_SD_WARNING_M = 0.0005
#: Relative (and, for a zero matrix, absolute) floor of the smallest singular value.
_RANK_TOLERANCE = 1e-9
_NOT_CONSTRAINED = (
    "pivot poses do not constrain the pivot: the tool must be pivoted about at least two "
    "different axes (the poses' rotations are (nearly) about a single axis, or the same)"
)


def _rank_deficient(sv: NDArray[np.floating[Any]]) -> bool:
    """Whether singular values ``sv`` (descending) leave the system under-determined.

    The floor is relative to the largest value but never below ``_RANK_TOLERANCE`` itself, so an
    all-zero matrix (every pose the same) counts as rank-deficient.
    """
    return bool(sv[-1] < _RANK_TOLERANCE * max(float(sv[0]), 1.0))


class PivotMethod(Enum):
    """Which algorithm."""

    AOS = "aos"  # algebraic one-step
    TWO_STEP = "two-step"  # algebraic two-step
    SPHERE = "sphere"  # sphere fit of the tool origins
    RANSAC = "ransac"  # algebraic one-step inside RANSAC, for outliers

    @classmethod
    def parse(cls, name: str) -> PivotMethod:
        """Member by name, listing the known ones on error."""
        return parse_enum(cls, name, "pivot method")


@dataclass(frozen=True)
class PivotResult:
    """Pivot point (tracker frame [m]), tip offset (tool frame [m]), residuals."""

    pivot_point: FloatArray
    tip_offset: FloatArray
    rms_m: float
    residuals_m: FloatArray
    inliers: NDArray[np.bool_]
    method: PivotMethod

    @property
    def n_poses(self) -> int:
        """Poses used (inliers)."""
        return int(self.inliers.sum())


def _check(T: FloatArray) -> tuple[FloatArray, NDArray[np.intp]]:
    """The visible poses, and each one's index among those given."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise CalibrationInputError(f"pivot calibration needs (N, 4, 4) poses; got shape {T.shape}")
    rows = np.flatnonzero(np.all(np.isfinite(T.reshape(T.shape[0], -1)), axis=1))
    T = T[rows]
    if T.shape[0] < MIN_POSES:
        raise CalibrationInputError(
            f"pivot calibration needs at least {MIN_POSES} visible poses; got {T.shape[0]}"
        )
    return T, rows


def _residuals(T: FloatArray, tip: FloatArray, pivot: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.norm(T[:, :3, :3] @ tip + T[:, :3, 3] - pivot, axis=1))


def _one_step_system(T: FloatArray) -> FloatArray:
    """The one-step system's matrix; refused when the rotations leave it under-determined."""
    n = T.shape[0]
    A = np.zeros((3 * n, 6))
    A[:, :3] = T[:, :3, :3].reshape(3 * n, 3)
    A[:, 3:] = -np.tile(np.eye(3), (n, 1))
    if _rank_deficient(np.linalg.svd(A, compute_uv=False)):
        raise CalibrationInputError(_NOT_CONSTRAINED)
    return A


def _aos(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    A = _one_step_system(T)
    b = -T[:, :3, 3].reshape(3 * T.shape[0])
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    return x[:3], x[3:]


def _two_step(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    R, t = T[:, :3, :3], T[:, :3, 3]
    i, j = np.triu_indices(T.shape[0], k=1)
    A = (R[i] - R[j]).reshape(-1, 3)
    b = (t[j] - t[i]).reshape(-1)
    # Every row is a difference of two rotations: all zero when the poses do not rotate.
    sv = np.linalg.svd(A, compute_uv=False)
    if _rank_deficient(sv):
        raise CalibrationInputError(_NOT_CONSTRAINED)
    tip, *_ = np.linalg.lstsq(A, b, rcond=None)
    pivot = np.asarray(np.mean(R @ tip + t, axis=0), dtype=np.float64)
    return np.asarray(tip, dtype=np.float64), pivot


def _sphere(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    if T.shape[0] < MIN_SPHERE_POSES:
        raise CalibrationInputError(
            f"the sphere fit needs at least {MIN_SPHERE_POSES} visible poses (a sphere has four "
            f"unknowns); got {T.shape[0]}; take more poses or use --method aos"
        )
    # The tool origins of poses that do not rotate about two axes lie on a circle or at a point,
    # which noise turns into a sphere anywhere (a pivot 160 mm off, RMS 0.3 mm): refused as aos.
    _one_step_system(T)
    t = T[:, :3, 3]
    # |t|² = 2 c·t + k with k = r² - |c|²: linear in (c, k).
    A = np.column_stack([2.0 * t, np.ones(t.shape[0])])
    b = np.einsum("ij,ij->i", t, t)
    sv = np.linalg.svd(A, compute_uv=False)
    if _rank_deficient(sv):
        raise CalibrationInputError(
            "tool origins do not span a sphere: pivot the tool about at least two different axes"
        )
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    centre = x[:3]
    tip = np.mean(np.einsum("nji,nj->ni", T[:, :3, :3], centre - t), axis=0)
    return tip, centre


_SOLVERS = {PivotMethod.AOS: _aos, PivotMethod.TWO_STEP: _two_step, PivotMethod.SPHERE: _sphere}


def pivot_calibration(
    T_tracker_tool: FloatArray,
    method: PivotMethod = PivotMethod.AOS,
    *,
    ransac_threshold_m: float = 0.0015,
    ransac_iterations: int = 200,
    seed: int = 0,
    refuse_gross: bool = True,
) -> PivotResult:
    """Pivot point and tip offset from (N, 4, 4) tool poses [m] (NaN poses are ignored).

    RANSAC fits the one-step model to random triples of poses, keeps the largest set whose
    residuals are below ``ransac_threshold_m``, then refits on that set and re-selects the poses
    within the threshold until the set no longer changes.

    Args:
        T_tracker_tool: (N, 4, 4) tool poses in the tracker frame [m]; NaN poses are ignored.
        method: the algorithm.
        ransac_threshold_m: RANSAC's inlier threshold [m].
        ransac_iterations: RANSAC's random triples.
        seed: RANSAC's random seed.
        refuse_gross: raise :class:`GrossFitError` above :data:`RMS_REFUSE_M` (False: the
            simulator's studies of very noisy trackers, warned of).

    Returns:
        The pivot point, the tip offset and the residuals.

    Raises:
        CalibrationInputError: the poses cannot determine the pivot (too few, or not rotating
            about two different axes).
        GrossFitError: the RMS residual exceeds :data:`RMS_REFUSE_M` (with ``refuse_gross``).

    Warns:
        PoorFitWarning: the RMS residual exceeds :data:`RMS_WARNING_M`.

    """
    T, rows = _check(T_tracker_tool)
    if method is not PivotMethod.RANSAC:
        tip, pivot = _SOLVERS[method](T)
        res = _residuals(T, tip, pivot)
        inliers = np.ones(T.shape[0], dtype=bool)
    else:
        rng = np.random.default_rng(seed)
        best = np.zeros(T.shape[0], dtype=bool)
        for _ in range(ransac_iterations):
            idx = rng.choice(T.shape[0], size=MIN_POSES, replace=False)
            try:
                tip, pivot = _aos(T[idx])
            except CalibrationInputError:
                continue
            inl = _residuals(T, tip, pivot) < ransac_threshold_m
            if inl.sum() > best.sum():
                best = inl
        if best.sum() < MIN_POSES:
            raise CalibrationInputError(
                f"RANSAC found no {MIN_POSES} poses that agree within {ransac_threshold_m * 1e3:g} mm"
            )
        # Local optimisation: refit on the consensus set and re-select until it settles.
        inliers = best
        for _ in range(10):
            tip, pivot = _aos(T[inliers])
            res = _residuals(T, tip, pivot)
            new = res < ransac_threshold_m
            if new.sum() < MIN_POSES or np.array_equal(new, inliers):
                break
            inliers = new
    rms = float(np.sqrt(np.mean(res[inliers] ** 2)))
    worst = largest_residuals(res[inliers], rows[inliers]) if rms > RMS_WARNING_M else ""
    if refuse_gross and rms > RMS_REFUSE_M:
        hint = "" if method is PivotMethod.RANSAC else " For outliers: --method ransac."
        raise GrossFitError(
            f"pivot calibration ({method.value}): RMS residual {rms * 1e3:.3g} mm, above "
            f"{RMS_REFUSE_M * 1e3:g} mm: these poses give no calibration (noise gives tenths of "
            "a mm). Did the tip stay seated in the hole? Are the poses the tracker's T_ref_tool "
            f"in mm, and the quaternions in the header's qw,qx,qy,qz order?{hint} {worst}"
        )
    if rms > RMS_WARNING_M:
        hint = "" if method is PivotMethod.RANSAC else " or --method ransac for outliers"
        warnings.warn(
            f"pivot calibration ({method.value}): RMS residual {rms * 1e3:.3g} mm is above "
            f"{RMS_WARNING_M * 1e3:g} mm, a bad fit (did the tip move in the hole, are some "
            "poses outliers, are the quaternions in the qw,qx,qy,qz order of the header?); check "
            f"the poses{hint}. {worst}",
            PoorFitWarning,
            stacklevel=2,
        )
    return PivotResult(pivot, tip, rms, res, inliers, method)


def warn_if_ill_conditioned(
    T_tracker_tool: FloatArray, covariance_m2: FloatArray, method: PivotMethod = PivotMethod.AOS
) -> float:
    """Warn when the pivot point is poorly determined (the tool tilted too little); its 1σ [m].

    ``covariance_m2``: the pivot point's (3, 3) covariance
    (:func:`tandem.calibration.uncertainty.pivot_covariance`) from ``method``'s fit; the
    fixtures are tightened by it, so a pivot known to millimetres leaves no RCM.
    """
    sd = float(np.sqrt(max(float(np.linalg.eigvalsh(covariance_m2).max()), 0.0)))
    if sd > PIVOT_SD_WARNING_M:
        T = np.asarray(T_tracker_tool, dtype=np.float64)
        z = T[np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)][:, :3, 2]
        mean = z.mean(axis=0)
        tilt = float(np.degrees(np.arccos(np.clip(z @ (mean / np.linalg.norm(mean)), -1, 1))).max())
        wider = "pivot it over a wider cone (20° or more)"
        # Tilted far, yet undetermined: the tilts lie in one plane (a fan), not around a cone.
        advice = wider if tilt < 20.0 else "tilt it in every direction (a cone, not a fan)"
        if method is PivotMethod.SPHERE:
            from tandem.calibration.uncertainty import one_step_covariance

            # aos is the cure only where the rotations determine the pivot.
            aos = float(np.sqrt(max(float(np.linalg.eigvalsh(one_step_covariance(T)).max()), 0)))
            if aos <= PIVOT_SD_WARNING_M:
                advice = (f"{wider} or " if tilt < 20.0 else "") + (
                    f"use --method aos (1σ {aos * 1e3:.3g} mm from these poses: the sphere fit "
                    "ignores the rotations)"
                )
        warnings.warn(
            f"pivot calibration: the pivot point is poorly determined, 1σ {sd * 1e3:.3g} mm in its "
            f"worst direction (above {PIVOT_SD_WARNING_M * 1e3:g} mm): the tool was tilted at most "
            f"{tilt:.3g}° from its mean; {advice}, or the fixtures tightened by this "
            "uncertainty leave little or no RCM",
            PoorFitWarning,
            stacklevel=2,
        )
    return sd
