"""Calibration: pivot (p_RCM), hand-eye (F_Base and F_TR) and the CDM free-bending fit."""

from tandem.calibration.cdm_fit import CDMFitResult, fit_cdm
from tandem.calibration.handeye import HandEyeMethod, HandEyeResult, hand_eye
from tandem.calibration.pivot import PivotMethod, PivotResult, pivot_calibration
from tandem.calibration.poses import read_poses_csv, write_poses_csv

__all__ = [
    "CDMFitResult",
    "HandEyeMethod",
    "HandEyeResult",
    "PivotMethod",
    "PivotResult",
    "fit_cdm",
    "hand_eye",
    "pivot_calibration",
    "read_poses_csv",
    "write_poses_csv",
]
