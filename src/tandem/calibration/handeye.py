"""Hand-eye and robot-world calibration: F_Base and F_TR from one run (paper §IV-A).

A jig seated in the CDM channel is tracked while the robot moves through poses. With
``T_base_flange`` from the robot and ``T_ref_jig`` from the tracker,

    T_ref_jig,i = T_ref_base · T_base_flange,i · T_flange_jig       (AX = YB form)

gives ``X = T_flange_jig`` (the paper's F_Base, up to the jig's offset along the CDM) and
``Y = T_ref_base`` (F_TR). OpenCV's closed-form solvers give a first estimate; a nonlinear least
squares over all poses (scipy) refines both, weighting position and rotation residuals by their
own scatter. A fit whose RMS residual exceeds :data:`RMS_WARNING_M` or :data:`RMS_WARNING_RAD`
raises a :class:`~tandem.calibration.exceptions.PoorFitWarning` (mispaired rows, a jig that
slipped, poses in the wrong unit).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from tandem._validate import parse_enum
from tandem.calibration.exceptions import (
    CalibrationInputError,
    GrossFitError,
    PoorFitWarning,
    largest_residuals,
)
from tandem.kinematics.transforms import invert, rotation_log, scipy_rotation

FloatArray = NDArray[np.float64]
MIN_POSES = 3

#: RMS residuals above these [m, rad] mean a bad fit: a tracked jig on a UR5 (tracker noise
#: ~0.25 mm, arm repeatability ~0.1 mm) fits within a few tenths of a millimetre and degree.
RMS_WARNING_M = 0.002
RMS_WARNING_RAD = float(np.deg2rad(1.0))
#: RMS residuals above these [m, rad] are no calibration at all (quaternions in another order,
#: inverted poses, rows shifted by one gave 20-100 mm and 18-25 deg): refused, nothing written.
RMS_REFUSE_M = 0.005
RMS_REFUSE_RAD = float(np.deg2rad(5.0))


class HandEyeMethod(Enum):
    """OpenCV's initial solvers: robot-world (AX = YB) or hand-eye (AX = XB) then Y by averaging."""

    SHAH = "shah"
    LI = "li"
    TSAI = "tsai"
    PARK = "park"
    HORAUD = "horaud"
    ANDREFF = "andreff"
    DANIILIDIS = "daniilidis"

    @classmethod
    def parse(cls, name: str) -> HandEyeMethod:
        """Member by name, listing the known ones on error."""
        return parse_enum(cls, name, "hand-eye method")


@dataclass(frozen=True)
class HandEyeResult:
    """The calibration and its residuals (SI)."""

    T_flange_jig: FloatArray
    T_ref_base: FloatArray
    rms_m: float
    rms_rad: float
    n_poses: int
    method: HandEyeMethod
    refined: bool


def _valid_pairs(A: FloatArray, B: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.intp]]:
    """The visible pairs of poses, and each pair's index among those given."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    for name, T in (("robot flange poses", A), ("tracked jig poses", B)):
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise CalibrationInputError(f"{name} must be (N, 4, 4); got shape {T.shape}")
    if A.shape[0] != B.shape[0]:
        raise CalibrationInputError(
            f"hand-eye needs paired poses: {A.shape[0]} robot poses but {B.shape[0]} tracked poses "
            "(row i of one file pairs with row i of the other)"
        )
    rows = np.flatnonzero(
        np.all(np.isfinite(A.reshape(len(A), -1)), axis=1)
        & np.all(np.isfinite(B.reshape(len(B), -1)), axis=1)
    )
    A, B = A[rows], B[rows]
    if A.shape[0] < MIN_POSES:
        raise CalibrationInputError(
            f"hand-eye needs at least {MIN_POSES} visible pose pairs; got {A.shape[0]}"
        )
    _check_rotation_spread(A)
    # The jig turns with the flange (B = Y A X): where the robot's poses rotate and the tracked
    # ones do not, the tracker's file holds no orientation (OpenCV's solvers then fail).
    _check_rotation_spread(B, tracked=True)
    return A, B, rows


def _check_rotation_spread(A: FloatArray, *, tracked: bool = False) -> None:
    """The poses must rotate about at least two different axes between them."""
    axes = []
    for i in range(1, A.shape[0]):
        w = rotation_log(A[0, :3, :3].T @ A[i, :3, :3])
        if np.linalg.norm(w) > np.deg2rad(1.0):
            axes.append(w / np.linalg.norm(w))
    sv = np.linalg.svd(np.array(axes), compute_uv=False) if len(axes) >= 2 else None
    if tracked and (sv is None or sv[1] < 0.05 * sv[0]):
        raise CalibrationInputError(
            "the tracked jig poses (--tracker) do not rotate as the robot's do (at least 1° "
            "about two different axes), though the jig turns with the flange: a tool tracked "
            "without its orientation (quaternions all 1,0,0,0), a frozen tracker, or files that "
            "do not pair?"
        )
    if sv is None:
        raise CalibrationInputError(
            "hand-eye needs the robot to rotate between poses (at least 1° about two different "
            "axes); these poses barely rotate"
        )
    if sv[1] < 0.05 * sv[0]:
        raise CalibrationInputError(
            "hand-eye is degenerate: every rotation between the robot poses is about (nearly) "
            "the same axis; rotate about at least two different axes"
        )


def cv2_error() -> type[Exception]:
    """OpenCV's error class (imported on first use)."""
    import cv2

    error: type[Exception] = cv2.error
    return error


def _initial(A: FloatArray, B: FloatArray, method: HandEyeMethod) -> tuple[FloatArray, FloatArray]:
    import cv2

    if method in (HandEyeMethod.SHAH, HandEyeMethod.LI):
        flag = {
            HandEyeMethod.SHAH: cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
            HandEyeMethod.LI: cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
        }[method]
        Binv = np.array([invert(b) for b in B])  # world2cam = T_jig_ref
        Ainv = np.array([invert(a) for a in A])  # base2gripper = T_flange_base
        R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
            list(Binv[:, :3, :3]),
            list(Binv[:, :3, 3]),
            list(Ainv[:, :3, :3]),
            list(Ainv[:, :3, 3]),
            method=flag,
        )
        T_jig_flange = np.eye(4)
        T_jig_flange[:3, :3], T_jig_flange[:3, 3] = R_gc, np.ravel(t_gc)
        Y = np.eye(4)
        Y[:3, :3], Y[:3, 3] = R_bw, np.ravel(t_bw)  # base2world = T_ref_base
        return invert(T_jig_flange), Y
    flag = {
        HandEyeMethod.TSAI: cv2.CALIB_HAND_EYE_TSAI,
        HandEyeMethod.PARK: cv2.CALIB_HAND_EYE_PARK,
        HandEyeMethod.HORAUD: cv2.CALIB_HAND_EYE_HORAUD,
        HandEyeMethod.ANDREFF: cv2.CALIB_HAND_EYE_ANDREFF,
        HandEyeMethod.DANIILIDIS: cv2.CALIB_HAND_EYE_DANIILIDIS,
    }[method]
    Binv = np.array([invert(b) for b in B])  # target2cam = T_jig_ref
    R_cg, t_cg = cv2.calibrateHandEye(
        list(A[:, :3, :3]),
        list(A[:, :3, 3]),
        list(Binv[:, :3, :3]),
        list(Binv[:, :3, 3]),
        method=flag,
    )
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R_cg, np.ravel(t_cg)
    # Y from every pose: T_base_ref,i = A_i X B_i⁻¹, averaged (rotation by the chordal mean).
    Ys = np.array([a @ X @ bi for a, bi in zip(A, Binv, strict=True)])
    T_base_ref = np.eye(4)
    T_base_ref[:3, :3] = scipy_rotation().from_matrix(Ys[:, :3, :3]).mean().as_matrix()
    T_base_ref[:3, 3] = Ys[:, :3, 3].mean(axis=0)
    return X, invert(T_base_ref)


def _errors(
    A: FloatArray, B: FloatArray, X: FloatArray, Y: FloatArray
) -> tuple[FloatArray, FloatArray]:
    pred = Y @ A @ X
    dp = pred[:, :3, 3] - B[:, :3, 3]
    dr = np.array([rotation_log(b[:3, :3].T @ p[:3, :3]) for p, b in zip(pred, B, strict=True)])
    return dp, dr


def _pack(X: FloatArray, Y: FloatArray) -> FloatArray:
    return np.concatenate([rotation_log(X[:3, :3]), X[:3, 3], rotation_log(Y[:3, :3]), Y[:3, 3]])


def _unpack(x: FloatArray) -> tuple[FloatArray, FloatArray]:
    out = []
    for k in (0, 6):
        T = np.eye(4)
        T[:3, :3] = scipy_rotation().from_rotvec(x[k : k + 3]).as_matrix()
        T[:3, 3] = x[k + 3 : k + 6]
        out.append(T)
    return out[0], out[1]


def hand_eye(
    T_base_flange: FloatArray,
    T_ref_jig: FloatArray,
    method: HandEyeMethod = HandEyeMethod.SHAH,
    *,
    refine: bool = True,
    refuse_gross: bool = True,
) -> HandEyeResult:
    """``T_flange_jig`` and ``T_ref_base`` from paired (N, 4, 4) poses [m]; NaN pairs are skipped.

    A fit above :data:`RMS_REFUSE_M` or :data:`RMS_REFUSE_RAD` raises :class:`GrossFitError`
    (unless not ``refuse_gross``: the simulator's studies of very noisy trackers, warned of).
    """
    from scipy.optimize import least_squares  # on first use (SciPy start-up cost)

    A, B, rows = _valid_pairs(T_base_flange, T_ref_jig)
    if np.array_equal(A, B):
        raise CalibrationInputError(
            "the robot's flange poses and the tracked jig's poses are the same poses (one file "
            "given for both?): they come from two devices; the fit would be the identity with "
            "no residual"
        )
    try:
        X, Y = _initial(A, B, method)
    except (np.linalg.LinAlgError, cv2_error()) as exc:
        raise CalibrationInputError(
            f"OpenCV's {method.value} solver found no solution for these poses ({exc}); check "
            "that row i of --robot and row i of --tracker are the same moment, or try another "
            "--method"
        ) from None
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
        raise CalibrationInputError(f"OpenCV's {method.value} solver returned no solution")
    if refine:
        # Weighted by the residuals' own scatter, re-estimated once after the first pass (the
        # closed-form start inflates it); floored so that a perfect start stays well posed.
        for _ in range(2):
            dp, dr = _errors(A, B, X, Y)
            sp = max(float(np.sqrt(np.mean(dp**2))), 1e-9)
            sr = max(float(np.sqrt(np.mean(dr**2))), 1e-9)

            def residual(x: FloatArray, sp: float = sp, sr: float = sr) -> FloatArray:
                Xi, Yi = _unpack(x)
                ep, er = _errors(A, B, Xi, Yi)
                return np.concatenate([ep.ravel() / sp, er.ravel() / sr])

            sol = least_squares(residual, _pack(X, Y), method="lm", x_scale="jac")
            X, Y = _unpack(sol.x)
    dp, dr = _errors(A, B, X, Y)
    rms_m = float(np.sqrt(np.mean(np.sum(dp**2, axis=1))))
    rms_rad = float(np.sqrt(np.mean(np.sum(dr**2, axis=1))))
    worst = largest_residuals(np.linalg.norm(dp, axis=1), rows)
    if refuse_gross and (rms_m > RMS_REFUSE_M or rms_rad > RMS_REFUSE_RAD):
        raise GrossFitError(
            f"hand-eye calibration ({method.value}): RMS residual {rms_m * 1e3:.3g} mm and "
            f"{np.rad2deg(rms_rad):.3g} deg, above {RMS_REFUSE_M * 1e3:g} mm or "
            f"{np.rad2deg(RMS_REFUSE_RAD):g} deg: these poses give no calibration (noise gives "
            "tenths of a mm). Is row i of the robot and tracker files the same pose (not shifted "
            "by a row)? Are the robot's T_base_flange and the tracker's T_ref_jig, not their "
            f"inverses? Are both in mm, and the quaternions in the header's qw,qx,qy,qz order? "
            f"{worst}"
        )
    if rms_m > RMS_WARNING_M or rms_rad > RMS_WARNING_RAD:
        warnings.warn(
            f"hand-eye calibration ({method.value}): RMS residual {rms_m * 1e3:.3g} mm and "
            f"{np.rad2deg(rms_rad):.3g} deg, above {RMS_WARNING_M * 1e3:g} mm or "
            f"{np.rad2deg(RMS_WARNING_RAD):g} deg: a bad fit (are row i of the robot and tracker "
            "files the same pose, did the jig slip, are both in mm, are the quaternions in "
            f"the qw,qx,qy,qz order of the header?); check the poses. {worst}",
            PoorFitWarning,
            stacklevel=2,
        )
    return HandEyeResult(
        T_flange_jig=X,
        T_ref_base=Y,
        rms_m=rms_m,
        rms_rad=rms_rad,
        n_poses=int(A.shape[0]),
        method=method,
        refined=refine,
    )
