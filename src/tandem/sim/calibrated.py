"""Calibrate the simulated setup end to end, as the paper's §IV does.

The controller's :class:`~tandem.calibration.system.SystemCalibration` is then built from the results
instead of the simulator's truth.

* F_Base and F_TR: hand-eye with the jig in the CDM channel (robot-world form, refined).
* p_RCM: pivot calibration of the ball-tipped digitizer seated in the screw hole.
* The CDM model: the free-bending fit in the paper's form.

Assumption: the cup frame's orientation in the reference-body frame comes from planning and
registration (not simulated); its origin is the calibrated ``p_RCM``. Errors of F_TR therefore
move the believed cup, as they would on the real setup.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem.calibration import (
    CDMFitResult,
    HandEyeResult,
    PivotResult,
    fit_cdm,
    hand_eye,
    pivot_calibration,
)
from tandem.calibration.system import SystemCalibration, compose, jig_to_cdmbase
from tandem.calibration.uncertainty import (
    fixture_uncertainty,
    handeye_covariance,
    handeye_dof,
    pivot_covariance,
    pivot_dof,
)
from tandem.kinematics import CDMModel
from tandem.kinematics.transforms import invert, make_transform, rotation_angle
from tandem.sim.calibration_data import (
    CalibrationDataParameters,
    cdm_samples,
    handeye_poses,
    pivot_poses,
)
from tandem.sim.scene import Scene
from tandem.sim.truth_cdm import TruthCDMParameters

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SetupCalibration:
    """The calibration the controller will use, the raw results, and their errors vs the truth."""

    calibration: SystemCalibration
    pivot: PivotResult
    handeye: HandEyeResult
    cdm_fit: CDMFitResult | None
    f_base_error_mm: float
    f_base_error_deg: float
    f_tr_error_mm: float
    f_tr_error_deg: float
    p_rcm_error_mm: float

    def summary(self) -> dict[str, float | int]:
        """Errors against the simulator's truth and the fits' own residuals (mm, deg)."""
        return {
            "f_base_error_mm": self.f_base_error_mm,
            "f_base_error_deg": self.f_base_error_deg,
            "f_tr_error_mm": self.f_tr_error_mm,
            "f_tr_error_deg": self.f_tr_error_deg,
            "p_rcm_error_mm": self.p_rcm_error_mm,
            "pivot_rms_mm": self.pivot.rms_m * 1e3,
            "handeye_rms_mm": self.handeye.rms_m * 1e3,
            "handeye_rms_deg": float(np.rad2deg(self.handeye.rms_rad)),
            **(
                {
                    "cdm_degree": self.cdm_fit.degree,
                    "cdm_rms_mm": self.cdm_fit.rms_m * 1e3,
                    "cdm_max_mm": self.cdm_fit.max_m * 1e3,
                }
                if self.cdm_fit is not None
                else {}
            ),
            **self.uncertainty_summary(),
        }

    def uncertainty_summary(self) -> dict[str, float]:
        """The calibration's own uncertainty as the fixtures see it (1 σ; mm, deg)."""
        u = self.calibration.uncertainty
        if u is None:  # pragma: no cover - simulated calibrations always carry it
            return {}
        return {
            "rcm_offset_sd_mm": float(np.sqrt(np.linalg.eigvalsh(u.offset_cov_m2).max()) * 1e3),
            "rcm_depth_sd_mm": u.depth_sd_m * 1e3,
            "entry_tilt_sd_deg": float(
                np.rad2deg(np.sqrt(np.linalg.eigvalsh(u.tilt_cov_rad2).max()))
            ),
        }


def calibrate_setup(
    scene: Scene,
    *,
    seed: int,
    data: CalibrationDataParameters | None = None,
    truth: TruthCDMParameters | None = None,
    cdm: CDMModel | None = None,
) -> SetupCalibration:
    """Simulate the three calibration runs with their noise and calibrate from them.

    ``cdm`` skips the CDM calibration run and uses that model, with the straight-length
    uncertainty its file recorded (none for the stand-in; ``cdm_fit`` is then None).
    """
    rng = np.random.default_rng(seed)
    data = data or CalibrationDataParameters()
    flange, jig = handeye_poses(scene, rng, data)
    # Simulated noise, however large (sim.calibration allows 10 mm): a poor fit, not wrong poses.
    he = hand_eye(flange, jig, refuse_gross=False)
    digitizer = pivot_poses(scene, rng, data)
    piv = pivot_calibration(digitizer, refuse_gross=False)
    fit = None
    if cdm is None:
        cable, tips = cdm_samples(rng, truth, data)
        fit = fit_cdm(cable, tips)
        model = CDMModel(fit.params)
    else:
        model = cdm
    T_ref_cup_true = invert(scene.T_base_ref) @ scene.T_base_cup
    uncertainty = fixture_uncertainty(
        X=he.T_flange_jig,
        Y=he.T_ref_base,
        cov_handeye=handeye_covariance(flange, jig, he.T_flange_jig, he.T_ref_base),
        pivot_ref=piv.pivot_point,
        cov_pivot=pivot_covariance(digitizer[piv.inliers], piv.tip_offset, piv.pivot_point),
        entry_axis_ref=T_ref_cup_true[:3, 2],
        T_jig_cdmbase=jig_to_cdmbase(model),
        insertion_m=scene.insertion_m,
        straight_length_sd_m=model.params.straight_length_sd_m or 0.0,
        dof=min(handeye_dof(he.n_poses), pivot_dof(piv.n_poses)),
    )
    calibration = compose(
        cdm=model,
        T_flange_jig=he.T_flange_jig,
        T_ref_base=he.T_ref_base,
        T_ref_cup=make_transform(T_ref_cup_true[:3, :3], piv.pivot_point),
        uncertainty=uncertainty,
    )
    T_flange_jig_true = scene.T_flange_cdmbase @ make_transform(np.eye(3), [0, 0, 0.035])
    T_ref_base_true = invert(scene.T_base_ref)
    pivot_true = T_ref_base_true[:3, :3] @ scene.p_rcm + T_ref_base_true[:3, 3]
    return SetupCalibration(
        calibration=calibration,
        pivot=piv,
        handeye=he,
        cdm_fit=fit,
        f_base_error_mm=float(
            np.linalg.norm(he.T_flange_jig[:3, 3] - T_flange_jig_true[:3, 3]) * 1e3
        ),
        f_base_error_deg=float(
            np.rad2deg(rotation_angle(he.T_flange_jig[:3, :3].T @ T_flange_jig_true[:3, :3]))
        ),
        f_tr_error_mm=float(np.linalg.norm(he.T_ref_base[:3, 3] - T_ref_base_true[:3, 3]) * 1e3),
        f_tr_error_deg=float(
            np.rad2deg(rotation_angle(he.T_ref_base[:3, :3].T @ T_ref_base_true[:3, :3]))
        ),
        p_rcm_error_mm=float(np.linalg.norm(piv.pivot_point - pivot_true) * 1e3),
    )
