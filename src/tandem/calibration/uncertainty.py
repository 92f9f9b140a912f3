"""How uncertain a calibration is, and how much that must tighten the fixtures built from it.

The controller keeps the fixtures it *believes* in. A calibration error moves them in the patient:
a p_RCM 0.4 mm off lets the true shaft pass 0.4 mm further from the true hole centre than the
controller thinks. So tandem propagates each calibration's uncertainty to what the fixtures use
and tightens them by a documented multiple of it:

* **covariances from the residuals** — the pivot's linear least squares,
  ``Cov = σ² (AᵀA)⁻¹`` with ``σ²`` from its residuals; the hand-eye refinement's
  ``Cov = s² (JᵀJ)⁻¹`` with ``J`` the Jacobian of its weighted residuals (right perturbations
  ``X = X̂ Exp(δ)``, ``Y = Ŷ Exp(δ)``) and ``s²`` their variance per degree of freedom;
* **propagated** (numerical Jacobians) to three quantities at the nominal insertion, in the CDM
  base frame: p_RCM's offset from the shaft axis (x, y: the RCM), its position along the shaft
  (z: the wall, whose depth is counted from p_RCM), and the entry axis' tilt from the shaft
  (the cone); the F_Base, F_TR (tracker-to-robot registration) and pivot errors all enter;
* **margins** — the RCM radius is reduced by ``k₂ √λ_max(Cov_xy)``, the cone by
  ``k₂ √λ_max(Cov_tilt)``, the wall moved in by ``k₁ σ_z``, with ``k₂ = √χ²₂(c)`` (a 2-D radius
  that holds with confidence c) and ``k₁ = Φ⁻¹(c)`` (one-sided), c = 0.999 by default: each fixture
  holds on the true setup with probability c under the Gaussian error model. The variances are
  estimated from residuals, so with few poses the quantiles are those of an estimated variance
  with ν degrees of freedom: ``k₂ = √(2 F₂,ν(c))`` and ``k₁ = t_ν⁻¹(c)``, ν the smaller of the
  hand-eye's ``6n − 12`` and the pivot's ``3n − 6`` (``n − 4`` for its sphere fit; three hand-eye poses, ν = 6: ``k₂`` 7.4
  against 3.7; fifteen, ν = 78: 3.9).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem.calibration.pivot import PivotMethod
from tandem.errors import InvalidInputError
from tandem.kinematics.transforms import invert, make_transform, scipy_rotation

FloatArray = NDArray[np.float64]

#: The fewest residual degrees of freedom whose variance estimate tightens the fixtures: with
#: three hand-eye pose pairs (6) the linearised covariance missed a cone error 1.65 times the
#: 99.9 % margin in 1 of 193 simulated calibrations (none in 200 with four or six).
MIN_DOF = 12
#: The fewest hand-eye pose pairs and pivot poses that give :data:`MIN_DOF`.
MIN_HANDEYE_POSES = 4
MIN_PIVOT_POSES = 6
#: ... and the fewest pivot poses for the sphere fit, whose residuals are one per pose.
MIN_SPHERE_PIVOT_POSES = 16

#: Finite-difference step of the numerical Jacobians [rad or m].
_H = 1e-7


def _exp(delta: FloatArray) -> FloatArray:
    """``Exp([ω, t])``: a small rigid motion (rotation vector ω [rad], translation t [m])."""
    return make_transform(scipy_rotation().from_rotvec(delta[:3]).as_matrix(), delta[3:])


def _jacobian(f: object, x0: FloatArray) -> FloatArray:
    fn = f  # typed loosely: a callable of x
    y0 = np.asarray(fn(x0))  # type: ignore[operator]
    J = np.empty((y0.size, x0.size))
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = _H
        J[:, i] = (np.asarray(fn(x0 + e)) - np.asarray(fn(x0 - e))) / (2 * _H)  # type: ignore[operator]
    return J


def _handeye_residuals(A: FloatArray, B: FloatArray, X: FloatArray, Y: FloatArray) -> FloatArray:
    pred = Y @ A @ X
    dp = pred[:, :3, 3] - B[:, :3, 3]
    dr = (
        scipy_rotation()
        .from_matrix(np.transpose(B[:, :3, :3], (0, 2, 1)) @ pred[:, :3, :3])
        .as_rotvec()
    )
    return np.concatenate([dp, dr], axis=1)


def handeye_covariance(
    T_base_flange: FloatArray, T_ref_jig: FloatArray, X: FloatArray, Y: FloatArray
) -> FloatArray:
    """(12, 12) covariance of ``[δX (rotation, translation), δY (rotation, translation)]``.

    ``X = T_flange_jig``, ``Y = T_ref_base`` as calibrated from the paired poses (NaN pairs are
    skipped); position and rotation residuals are weighted by their own scatter.
    """
    A = np.asarray(T_base_flange, dtype=np.float64)
    B = np.asarray(T_ref_jig, dtype=np.float64)
    ok = np.all(np.isfinite(A.reshape(len(A), -1)), axis=1) & np.all(
        np.isfinite(B.reshape(len(B), -1)), axis=1
    )
    A, B = A[ok], B[ok]
    r = _handeye_residuals(A, B, X, Y)
    sp = max(float(np.sqrt(np.mean(r[:, :3] ** 2))), 1e-12)
    sr = max(float(np.sqrt(np.mean(r[:, 3:] ** 2))), 1e-12)
    scale = np.array([sp] * 3 + [sr] * 3)

    def weighted(delta: FloatArray) -> FloatArray:
        res = _handeye_residuals(A, B, X @ _exp(delta[:6]), Y @ _exp(delta[6:]))
        return np.asarray((res / scale).ravel(), dtype=np.float64)

    J = _jacobian(weighted, np.zeros(12))
    dof = max(J.shape[0] - 12, 1)
    res0 = weighted(np.zeros(12))
    s2 = float(np.sum(res0**2)) / dof
    bread = np.linalg.pinv(J.T @ J)
    alike = np.asarray(bread * s2, dtype=np.float64)
    n = len(A)
    if n < 3:
        return alike
    # As the pivot's: each pose's six residuals share its errors (the robot's and the tracker's
    # orientation, turned by the lever arms into positions): the pose-clustered sandwich, and the
    # larger of the two along every direction.
    g = np.einsum("nki,nk->ni", J.reshape(n, 6, 12), res0.reshape(n, 6))
    small_sample = n / (n - 1) * (6 * n - 1) / max(6 * n - 12, 1)
    return _covering(alike, bread @ (g.T @ g) @ bread * small_sample)


def handeye_dof(n_poses: int) -> int:
    """Degrees of freedom of the hand-eye residuals: 6 per pose pair less the 12 unknowns."""
    return 6 * int(n_poses) - 12


def pivot_dof(n_poses: int, method: PivotMethod = PivotMethod.AOS) -> int:
    """Degrees of freedom of the pivot residuals: 3 per pose less the 6 unknowns.

    The sphere fit has one residual per pose (its distance from the sphere) and 4 unknowns.
    """
    if method is PivotMethod.SPHERE:
        return int(n_poses) - 4
    return 3 * int(n_poses) - 6


def pivot_covariance(
    T_tracker_tool: FloatArray,
    tip: FloatArray,
    pivot: FloatArray,
    method: PivotMethod = PivotMethod.AOS,
) -> FloatArray:
    """(3, 3) covariance of the pivot point [m²] from the residuals of ``method``'s fit.

    The one-step least squares' (aos, two-step and ransac give the same estimate), or, for the
    sphere fit of the tool origins, the sphere's: that fit ignores the rotations, so its centre
    is several times less certain along the tool's mean direction than the one-step's. It is
    never taken as more certain than the one-step fit of the same poses (worst direction): a
    tool turned about its own axis leaves its origins in a cluster that a small sphere fits
    closely, 160 mm from the pivot, which only the rotations show undetermined.
    """
    T = np.asarray(T_tracker_tool, dtype=np.float64)
    T = T[np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)]
    n = T.shape[0]
    if method is not PivotMethod.SPHERE:
        return _one_step_covariance(T, tip, pivot)
    d = T[:, :3, 3] - np.asarray(pivot, dtype=np.float64)
    radii = np.linalg.norm(d, axis=1)
    res = radii - radii.mean()
    # Gauss-Newton on |t_i - c| - r: the centre's and the radius' covariance.
    J = np.column_stack([-d / radii[:, None], -np.ones(n)])
    s2_sphere = float(res @ res) / max(n - 4, 1)
    sphere = np.asarray((np.linalg.pinv(J.T @ J) * s2_sphere)[:3, :3], dtype=np.float64)
    one_step = one_step_covariance(T)
    worse = np.linalg.eigvalsh(one_step)[-1] > np.linalg.eigvalsh(sphere)[-1]
    return one_step if worse else sphere


def one_step_covariance(T_tracker_tool: FloatArray) -> FloatArray:
    """(3, 3) covariance [m²] of the pivot point the one-step fit finds from these poses."""
    T = np.asarray(T_tracker_tool, dtype=np.float64)
    T = T[np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)]
    x, *_ = np.linalg.lstsq(_one_step_matrix(T), -T[:, :3, 3].reshape(3 * len(T)), rcond=None)
    x = np.asarray(x, dtype=np.float64)
    return _one_step_covariance(T, x[:3], x[3:])


def _one_step_matrix(T: FloatArray) -> FloatArray:
    """The one-step system's (3n, 6) matrix: ``R_i tip - pivot = -t_i``."""
    n = T.shape[0]
    A = np.zeros((3 * n, 6))
    A[:, :3] = T[:, :3, :3].reshape(3 * n, 3)
    A[:, 3:] = -np.tile(np.eye(3), (n, 1))
    return A


def _one_step_covariance(T: FloatArray, tip: FloatArray, pivot: FloatArray) -> FloatArray:
    """(3, 3) covariance of the one-step fit's pivot point [m²] from its residuals.

    The larger, along every direction, of two estimates: the least squares' own (residuals
    independent, of one variance) and the pose-clustered sandwich (each pose's three residuals
    share its orientation's error, which the 160 mm tip offset turns into a residual across the
    tool: the first alone gave a mean z^2 of 1.65-1.75 along the tool's axis, where 1 is
    honest, under 0.25-0.3 deg of orientation noise; the larger of the two, 1.2-1.3; a review's
    Monte Carlo and ``tests/test_uncertainty.py``).
    """
    n = T.shape[0]
    A = _one_step_matrix(T)
    r = T[:, :3, :3] @ tip + T[:, :3, 3] - pivot  # (n, 3) each pose's residual
    resid = r.ravel()
    s2 = float(resid @ resid) / max(3 * n - 6, 1)
    bread = np.linalg.pinv(A.T @ A)
    alike = (bread * s2)[3:, 3:]
    if n < 3:
        return np.asarray(alike, dtype=np.float64)
    g = np.einsum("nki,nk->ni", A.reshape(n, 3, 6), r)  # (n, 6): each pose's A_i^T r_i
    small_sample = n / (n - 1) * (3 * n - 1) / max(3 * n - 6, 1)
    sandwich = (bread @ (g.T @ g) @ bread * small_sample)[3:, 3:]
    return _covering(alike, sandwich)


def _covering(C1: FloatArray, C2: FloatArray) -> FloatArray:
    """A covariance at least as large as both along every direction (Loewner: above both).

    In the frame where ``C1`` is the identity, the larger of its and ``C2``'s variance along
    each of ``C2``'s principal axes; ``C1 + C2`` where ``C1`` is singular.
    """
    w1, V1 = np.linalg.eigh(C1)
    if w1[0] <= 1e-12 * max(float(w1[-1]), 1e-300):
        return np.asarray(C1 + C2, dtype=np.float64)
    root = V1 @ np.diag(np.sqrt(w1)) @ V1.T
    inv_root = V1 @ np.diag(1.0 / np.sqrt(w1)) @ V1.T
    w, V = np.linalg.eigh(inv_root @ C2 @ inv_root)
    out = root @ V @ np.diag(np.maximum(w, 1.0)) @ V.T @ root
    return np.asarray((out + out.T) / 2.0, dtype=np.float64)


@dataclass(frozen=True)
class CalibrationMargins:
    """How much the fixtures are tightened: RCM radius and wall [m], cone angle [rad]."""

    confidence: float
    rcm_m: float
    wall_m: float
    cone_rad: float

    @property
    def lesion_m(self) -> float:
        """The lesion's tightening [m]: the larger of the RCM and wall margins.

        A lesion's wall can face any way; ``tests/test_uncertainty.py`` checks that this covers
        its vertices, the farthest from p_RCM included.
        """
        return max(self.rcm_m, self.wall_m)


@dataclass(frozen=True)
class CalibrationUncertainty:
    """Covariances of what the fixtures use, in the CDM base frame at the nominal insertion.

    Attributes:
        offset_cov_m2: (2, 2) p_RCM's offset from the shaft axis (x, y).
        depth_sd_m: standard deviation of p_RCM's position along the shaft.
        tilt_cov_rad2: (2, 2) the entry axis' tilt from the shaft axis.
        dof: degrees of freedom of the residuals the variances were estimated from (the
            smallest of the calibrations'); None: taken as known (Gaussian quantiles).

    """

    offset_cov_m2: FloatArray
    depth_sd_m: float
    tilt_cov_rad2: FloatArray
    dof: float | None = None

    def __post_init__(self) -> None:
        if self.dof is not None and not (math.isfinite(self.dof) and self.dof >= MIN_DOF):
            raise InvalidInputError(
                f"the calibration's residuals have {self.dof!r} degrees of freedom, too few to "
                f"estimate its uncertainty (at least {MIN_DOF}: {MIN_HANDEYE_POSES} hand-eye pose "
                f"pairs and {MIN_PIVOT_POSES} pivot poses); calibrate with more poses"
            )

    def margins(self, confidence: float) -> CalibrationMargins:
        """The tightening that keeps each fixture with probability ``confidence``."""
        if not 0.5 < confidence < 1.0:
            raise InvalidInputError(
                f"calibration.confidence must be in (0.5, 1); got {confidence!r}"
            )
        from scipy.stats import chi2, f, norm, t  # on first use: SciPy's stats take half a second

        if self.dof is None:
            k2 = float(np.sqrt(chi2.ppf(confidence, 2)))
            k1 = float(norm.ppf(confidence))
        else:  # the variances are estimates: Hotelling's radius and Student's quantile
            k2 = float(np.sqrt(2.0 * f.ppf(confidence, 2, self.dof)))
            k1 = float(t.ppf(confidence, self.dof))
        return CalibrationMargins(
            confidence=confidence,
            rcm_m=k2 * float(np.sqrt(max(np.linalg.eigvalsh(self.offset_cov_m2).max(), 0.0))),
            wall_m=k1 * self.depth_sd_m,
            cone_rad=k2 * float(np.sqrt(max(np.linalg.eigvalsh(self.tilt_cov_rad2).max(), 0.0))),
        )

    def to_dict(self) -> dict[str, object]:
        """JSON-ready (mm and degrees)."""
        return {
            "rcm_offset_sd_mm": (np.sqrt(np.diag(self.offset_cov_m2)) * 1e3).tolist(),
            "rcm_depth_sd_mm": self.depth_sd_m * 1e3,
            "entry_tilt_sd_deg": np.rad2deg(np.sqrt(np.diag(self.tilt_cov_rad2))).tolist(),
        }


def fixture_uncertainty(
    *,
    X: FloatArray,
    Y: FloatArray,
    cov_handeye: FloatArray,
    pivot_ref: FloatArray,
    cov_pivot: FloatArray,
    entry_axis_ref: FloatArray,
    T_jig_cdmbase: FloatArray,
    insertion_m: float = 0.006,
    entry_axis_sd_rad: float = 0.0,
    straight_length_sd_m: float = 0.0,
    dof: float | None = None,
) -> CalibrationUncertainty:
    """Propagate the calibrations' covariances to what the fixtures use.

    Args:
        X: ``T_flange_jig`` from the hand-eye calibration.
        Y: ``T_ref_base`` (F_TR) from the same.
        cov_handeye: (12, 12) covariance of their perturbations (:func:`handeye_covariance`).
        pivot_ref: (3,) p_RCM in the reference frame [m].
        cov_pivot: (3, 3) its covariance [m²] (:func:`pivot_covariance`).
        entry_axis_ref: (3,) the entry axis in the reference frame (from planning).
        T_jig_cdmbase: the CDM base in the jig frame (the straight CDM's length back, the bend
            plane's turn).
        insertion_m: the CDM base's nominal depth past p_RCM along the entry axis.
        entry_axis_sd_rad: standard uncertainty of the planned entry axis itself (per axis).
        straight_length_sd_m: standard uncertainty of the straight CDM's length (from the CDM
            fit), which places the CDM base along the shaft.
        dof: the residuals' degrees of freedom (:func:`handeye_dof`, :func:`pivot_dof`: the
            smaller); None takes the covariances as known.

    """
    a_ref = np.asarray(entry_axis_ref, dtype=np.float64)
    a_ref = a_ref / np.linalg.norm(a_ref)
    base_from_ref = invert(Y)
    # The nominal CDM base: on the entry axis, insertion_m past p_RCM, its x as the cup's.
    T_ref_cdmbase_nominal = _frame_on_axis(pivot_ref + insertion_m * a_ref, a_ref)
    T_base_cdmbase0 = base_from_ref @ T_ref_cdmbase_nominal
    # q fixed: F_Base perturbed moves the CDM base with it (T_base_flange = T0 · C⁻¹ · X⁻¹).
    T_base_flange = T_base_cdmbase0 @ invert(T_jig_cdmbase) @ invert(X)

    def quantities(delta: FloatArray) -> FloatArray:
        Xd = X @ _exp(delta[:6])
        Yd = Y @ _exp(delta[6:12])
        p_ref = pivot_ref + delta[12:15]
        T_bc = T_base_flange @ Xd @ T_jig_cdmbase
        T_cb = invert(T_bc)
        Yinv = invert(Yd)
        v = T_cb[:3, :3] @ (Yinv[:3, :3] @ p_ref + Yinv[:3, 3]) + T_cb[:3, 3]
        a = T_cb[:3, :3] @ (Yinv[:3, :3] @ a_ref)
        return np.concatenate([v, a[:2]])

    G = _jacobian(quantities, np.zeros(15))
    cov_in = np.zeros((15, 15))
    cov_in[:12, :12] = cov_handeye
    cov_in[12:, 12:] = cov_pivot
    cov = G @ cov_in @ G.T
    tilt = cov[3:, 3:] + np.eye(2) * entry_axis_sd_rad**2
    return CalibrationUncertainty(
        offset_cov_m2=cov[:2, :2],
        depth_sd_m=float(np.sqrt(max(cov[2, 2], 0.0) + straight_length_sd_m**2)),
        tilt_cov_rad2=tilt,
        dof=dof,
    )


def _frame_on_axis(origin: FloatArray, z: FloatArray) -> FloatArray:
    hint = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = hint - (hint @ z) * z
    x = x / np.linalg.norm(x)
    return make_transform(np.column_stack([x, np.cross(z, x), z]), origin)
