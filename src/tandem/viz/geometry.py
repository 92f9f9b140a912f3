"""What the viewer draws, in SI: kinematics, cup frame, anatomy, path; and poses as quaternions."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics import CDMModel, CDMParameters, CoupledKinematics, arm_model
from tandem.kinematics.transforms import invert

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SceneGeometry:
    """What the view needs to draw: kinematics, frames and the anatomy (SI)."""

    kinematics: CoupledKinematics
    T_cup_base: FloatArray
    anatomy: dict[str, Any]
    waypoints_cup_m: FloatArray

    @classmethod
    def from_meta(cls, meta: dict[str, Any], waypoints_cup_m: FloatArray) -> SceneGeometry:
        """Geometry of a recorded run (the scene of ``meta.json``, the controller's CDM model)."""
        scene = meta["scene"]
        cdm = CDMModel(CDMParameters.from_dict(meta["controller_calibration"]["cdm"]))
        kin = CoupledKinematics(arm_model(scene["arm"]), cdm, np.array(scene["T_flange_cdmbase"]))
        return cls(kin, invert(np.array(scene["T_base_cup"])), scene["anatomy"], waypoints_cup_m)

    @classmethod
    def for_scene(cls, scene: Any, cdm: CDMModel, waypoints_cup_m: FloatArray) -> SceneGeometry:
        """Geometry of a simulated scene with the controller's CDM model."""
        from dataclasses import asdict

        return cls(
            scene.kinematics(cdm),
            invert(np.asarray(scene.T_base_cup)),
            asdict(scene.anatomy),
            waypoints_cup_m,
        )

    def to_cup(self, p_base: FloatArray) -> FloatArray:
        """Points (…, 3) from the base to the cup frame."""
        T = self.T_cup_base
        return np.asarray(p_base @ T[:3, :3].T + T[:3, 3], dtype=np.float64)

    def robot_points(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Arm polyline (joint origins → flange) and the shaft + CDM shape, cup frame."""
        q = np.array(q, dtype=np.float64)
        p = self.kinematics.cdm.params
        q[6] = float(np.clip(q[6], p.cable_min_m, p.cable_max_m))  # drawing only
        st = self.kinematics.state(q)
        arm = np.vstack([st.O, st.T_base_flange[:3, 3]])
        shape = self.kinematics.cdm.shape(q[6], n=24)
        # The CDM drawn from the flange: the rigid shaft, then the bending section.
        cdm = np.vstack([st.T_base_flange[:3, 3], shape @ st.T_base_cdmbase[:3, :3].T + st.p_base])
        return self.to_cup(arm), self.to_cup(cdm)


def wxyz_from_matrix(R: FloatArray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix (Shepperd's method; w ≥ 0)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    trace = r00 + r11 + r22
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    sign = -1.0 if q[0] < 0.0 else 1.0
    n = sign / math.sqrt(sum(c * c for c in q))
    return (q[0] * n, q[1] * n, q[2] * n, q[3] * n)
