"""A UR-type arm drawn as link meshes built from its DH frames (for the viewer).

Each mesh is rigid in one DH frame ``k`` (0 = base … 6 = flange), so moving the arm only moves
the meshes: the pose of a mesh of frame ``k`` is ``T_cup_base @ ArmModel.frames(q)[k]``:

* ``joint{k+1}`` (k = 0 … 5), the housing of joint ``k + 1``: a closed cylinder along ``z_k``
  centred on the origin ``O_k`` (joint ``k + 1`` turns about ``z_k``);
* ``link{k}`` (k = 1 … 6), the link from the joint origin ``O_{k-1}`` to ``O_k``. It is rigid in
  frame ``k``: with standard DH, ``O_{k-1}`` in frame ``k`` is
  ``(-a_k, -d_k sin α_k, -d_k cos α_k)`` whatever the joint angle.

The flange also carries the rigid shaft from the flange origin to the CDM base
(``T_flange_cdmbase``). Radii are UR5-like (joint housings 45–60 mm); the DH table hides the
real arm's shoulder and elbow offsets, so the drawing is schematic, not a CAD model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem.kinematics.arm import ArmModel
from tandem.kinematics.transforms import invert
from tandem.viz import meshes

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int32]

#: Joint housings 1–6: (radius [m], length [m]) along the joint axis.
JOINT_HOUSINGS_M = (
    (0.060, 0.120),
    (0.060, 0.140),
    (0.055, 0.120),
    (0.045, 0.100),
    (0.045, 0.100),
    (0.045, 0.090),
)
#: Links O_{k-1} → O_k, k = 1 … 6: radius [m].
LINK_RADII_M = (0.058, 0.050, 0.040, 0.042, 0.042, 0.040)
LINK_COLOR = (190, 195, 205)
HOUSING_COLOR = (70, 95, 130)
SHAFT_COLOR = (150, 155, 165)


@dataclass(frozen=True)
class LinkMesh:
    """One rigid piece of the robot: a triangle mesh in DH frame ``frame``.

    Attributes:
        name: scene name (``joint1`` … ``joint6``, ``link1`` … ``link6``, ``shaft``).
        frame: the DH frame (0 base … 6 flange) the vertices are expressed in.
        vertices: (V, 3) [m] in that frame.
        faces: (F, 3) vertex indices, outward winding.
        color: RGB.

    """

    name: str
    frame: int
    vertices: FloatArray
    faces: IntArray
    color: tuple[int, int, int]


def arm_link_meshes(
    arm: ArmModel, T_flange_cdmbase: npt.ArrayLike, *, shaft_radius_m: float = 0.003
) -> tuple[LinkMesh, ...]:
    """The joint housings and links of ``arm`` and the shaft from the flange to the CDM base."""
    F = arm.frames(np.zeros(6))  # the links' shapes do not depend on q (see the module doc)
    out = []
    for k in range(6):
        radius, length = JOINT_HOUSINGS_M[k]
        z0 = 0.0 if k == 0 else -length / 2  # the base stands on its mounting plane
        v, f = meshes.solid_cylinder(radius, z0, z0 + length)
        out.append(LinkMesh(f"joint{k + 1}", k, v, f, HOUSING_COLOR))
    for k in range(1, 7):
        prev = (invert(F[k]) @ F[k - 1])[:3, 3]
        if np.linalg.norm(prev) > 1e-9:
            v, f = meshes.tube(prev, np.zeros(3), LINK_RADII_M[k - 1])
            out.append(LinkMesh(f"link{k}", k, v, f, LINK_COLOR))
    p_cdmbase = np.asarray(T_flange_cdmbase, dtype=np.float64)[:3, 3]
    v, f = meshes.tube(np.zeros(3), p_cdmbase, shaft_radius_m, n=16)
    out.append(LinkMesh("shaft", 6, v, f, SHAFT_COLOR))
    return tuple(out)


def link_poses(
    arm: ArmModel, links: tuple[LinkMesh, ...], q_arm: npt.ArrayLike, T_cup_base: FloatArray
) -> FloatArray:
    """(len(links), 4, 4) poses ``T_cup_link`` of the link meshes at joint angles ``q_arm`` (6,)."""
    F = arm.frames(q_arm)
    return np.stack([T_cup_base @ F[link.frame] for link in links])
