"""The simulated surgical setup: robot, CDM mount, acetabular cup, tracker reference body.

Frames: ``base`` (robot base), ``flange``, ``cdmbase`` (CDM base, z along the shaft), ``cup``
(origin at ``p_RCM`` = centre of the screw hole, z along the desired entry axis into the cup),
``ref`` (the tracker's reference body, fixed to the table). User paths are given in the cup frame.
All numbers here are assumptions of the simulator (docs/simulator.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tandem._validate import readonly
from tandem.anatomy import Anatomy
from tandem.kinematics import CDMModel, CoupledKinematics, arm_model, default_cdm
from tandem.kinematics.transforms import make_transform, rot_x, rot_z

FloatArray = np.typing.NDArray[np.float64]


@dataclass(frozen=True)
class Scene:
    """Where everything is. ``q_home`` puts the straight CDM's base ``insertion_m`` past the hole."""

    arm_name: str
    T_flange_cdmbase: FloatArray
    q_home: FloatArray
    insertion_m: float
    T_base_cup: FloatArray
    T_base_ref: FloatArray
    anatomy: Anatomy = field(default_factory=Anatomy)

    def __post_init__(self) -> None:
        for name in ("T_flange_cdmbase", "q_home", "T_base_cup", "T_base_ref"):
            object.__setattr__(self, name, readonly(getattr(self, name)))

    @property
    def p_rcm(self) -> FloatArray:
        """(3,) centre of the screw hole, base frame."""
        return self.T_base_cup[:3, 3]

    @property
    def entry_axis(self) -> FloatArray:
        """(3,) desired insertion direction, base frame."""
        return self.T_base_cup[:3, 2]

    def kinematics(self, cdm: CDMModel | None = None) -> CoupledKinematics:
        """Kinematics of this setup with the given (or the stand-in) CDM model."""
        return CoupledKinematics(
            arm_model(self.arm_name), cdm or default_cdm(), self.T_flange_cdmbase
        )


def default_scene(*, insertion_m: float = 0.006) -> Scene:
    """A UR5 above a table-mounted cup, the CDM entering roughly downwards.

    The CDM base sits 150 mm along the flange z axis (actuation unit and rigid shaft). At
    ``q_home`` the straight CDM's base is ``insertion_m`` past the hole centre.
    """
    T_flange_cdmbase = make_transform(np.eye(3), [0.0, 0.0, 0.15])
    q_home = np.array([0.25, -1.75, 1.85, -1.67, -1.5708, 0.4, 0.0])
    kin = CoupledKinematics(arm_model("ur5"), default_cdm(), T_flange_cdmbase)
    T_base_cdmbase = kin.state(q_home).T_base_cdmbase
    axis = T_base_cdmbase[:3, 2]
    p_rcm = T_base_cdmbase[:3, 3] - insertion_m * axis
    # Cup frame: z along the entry axis, x along the CDM's bending direction at home.
    T_base_cup = make_transform(T_base_cdmbase[:3, :3], p_rcm)
    # Reference body on the table, 0.3 m from the cup, turned like a real mount would be.
    T_base_ref = make_transform(rot_z(0.7) @ rot_x(0.2), p_rcm + np.array([0.05, 0.3, -0.1]))
    return Scene(
        arm_name="ur5",
        T_flange_cdmbase=T_flange_cdmbase,
        q_home=q_home,
        insertion_m=insertion_m,
        T_base_cup=T_base_cup,
        T_base_ref=T_base_ref,
    )
