"""What the controller believes about the setup: the CDM model and the frames from calibration."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem.calibration.uncertainty import CalibrationMargins, CalibrationUncertainty
from tandem.errors import InvalidInputError
from tandem.kinematics import CDMModel, CoupledKinematics, arm_model
from tandem.kinematics.transforms import invert, make_transform, rot_z

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SystemCalibration:
    """The controller's picture of the setup (from calibration, or the simulator's truth).

    Attributes:
        cdm: the CDM model.
        T_flange_cdmbase: F_Base [m].
        T_base_ref: F_TR, the tracker's reference body in the robot base frame [m].
        T_base_cup: the cup frame [m]: origin at p_RCM, z along the entry axis into the cup.
        uncertainty: what the calibration's residuals say about its errors, as they affect the
            fixtures (None: exact, e.g. the simulator's truth).

    """

    cdm: CDMModel
    T_flange_cdmbase: FloatArray
    T_base_ref: FloatArray
    T_base_cup: FloatArray
    uncertainty: CalibrationUncertainty | None = None

    def margins(self, confidence: float) -> CalibrationMargins | None:
        """How much to tighten the fixtures for ``confidence`` (None without an uncertainty)."""
        return None if self.uncertainty is None else self.uncertainty.margins(confidence)

    @property
    def p_rcm(self) -> FloatArray:
        """(3,) believed centre of the screw hole, base frame."""
        return self.T_base_cup[:3, 3]

    @property
    def entry_axis(self) -> FloatArray:
        """(3,) believed entry axis, base frame."""
        return self.T_base_cup[:3, 2]

    def base_from_cup(self, points_cup: FloatArray) -> FloatArray:
        """Cup-frame points (…, 3) into the base frame as the controller believes the cup lies."""
        T = self.T_base_cup
        return np.asarray(points_cup @ T[:3, :3].T + T[:3, 3], dtype=np.float64)

    def cup_from_base(self, points_base: FloatArray) -> FloatArray:
        """Base-frame points (…, 3) into the believed cup frame (the inverse of ``base_from_cup``)."""
        T = self.T_base_cup
        return np.asarray((points_base - T[:3, 3]) @ T[:3, :3], dtype=np.float64)

    def kinematics(self, arm_name: str) -> CoupledKinematics:
        """The believed kinematics of the arm ``arm_name`` with this CDM and F_Base."""
        return CoupledKinematics(arm_model(arm_name), self.cdm, self.T_flange_cdmbase)


def cup_frame_ref(
    pivot_ref: FloatArray, entry_axis_ref: FloatArray, x_hint_ref: FloatArray | None = None
) -> FloatArray:
    """``T_ref_cup``: origin at the pivot (p_RCM), z along the entry axis, x from ``x_hint_ref``.

    ``x_hint_ref`` (default: the reference frame's x, or y when that is nearly the axis) is made
    perpendicular to the axis; a given hint within 1e-3 rad of the axis is refused (it would
    leave x to chance), never replaced.
    """
    z = np.asarray(entry_axis_ref, dtype=np.float64)
    norm = float(np.linalg.norm(z))
    if not np.isfinite(norm) or norm < 1e-9:
        raise InvalidInputError(f"the entry axis must be a non-zero direction; got {z.tolist()}")
    z = z / norm
    given = x_hint_ref is not None
    hints = [np.asarray(x_hint_ref, dtype=np.float64)] if given else []
    hints += [] if given else [np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])]
    for h in hints:
        x = h - (h @ z) * z
        if np.linalg.norm(x) > 1e-3 * max(float(np.linalg.norm(h)), 1e-12):
            x = x / np.linalg.norm(x)
            return make_transform(np.column_stack([x, np.cross(z, x), z]), pivot_ref)
    raise InvalidInputError(
        f"the cup's x direction {hints[0].tolist()} is parallel to the entry axis "
        f"{z.tolist()}: give a direction across the axis"
    )


def jig_to_cdmbase(cdm: CDMModel) -> FloatArray:
    """``T_jig_cdmbase``: the jig's origin is the straight CDM's tip; its base is back along z.

    The frame turns about z by the fitted bending-plane angle so that x is the bending direction.
    """
    p = cdm.params
    straight_length = float(cdm.position(p.cable_min_m)[2])
    return make_transform(np.eye(3), [0.0, 0.0, -straight_length]) @ make_transform(
        rot_z(p.bend_plane_rad), np.zeros(3)
    )


def compose(
    *,
    cdm: CDMModel,
    T_flange_jig: FloatArray,
    T_ref_base: FloatArray,
    T_ref_cup: FloatArray,
    uncertainty: CalibrationUncertainty | None = None,
) -> SystemCalibration:
    """The system calibration from the three calibrations (paper §IV).

    The hand-eye jig's origin is the tip of the straight CDM: F_Base steps back along its z by the
    straight CDM's length (the model at its smallest cable), and turns so that x is the fitted
    bending direction (``cdm.params.bend_plane_rad``).
    """
    T_flange_cdmbase = T_flange_jig @ jig_to_cdmbase(cdm)
    T_base_ref = invert(T_ref_base)
    return SystemCalibration(
        cdm=cdm,
        T_flange_cdmbase=T_flange_cdmbase,
        T_base_ref=T_base_ref,
        T_base_cup=T_base_ref @ T_ref_cup,
        uncertainty=uncertainty,
    )
