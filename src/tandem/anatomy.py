"""The surgical geometry around the screw hole: the cup and the workspace the fixtures leave.

Shared by the simulator, the reachability checks, the viewer and the reports (cup frame: origin
at p_RCM, the centre of the screw hole; z along the entry axis into the cup; metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Anatomy:
    """Cup and workspace geometry (cup frame, metres).

    Attributes:
        cup_radius_m: outer radius of the hemispherical shell.
        hole_diameter_m: inner diameter of the screw hole (paper: 10 mm).
        wall_depth_m: the virtual wall's depth past the hole along the entry axis.
        base_sphere_m: the CDM base stays within this distance of ``p_RCM`` (Fig. 7).
        theta_tol_rad: shaft tilt allowed from the entry axis.
        cable_range_m: cable operating range.

    """

    cup_radius_m: float = 0.027
    hole_diameter_m: float = 0.010
    wall_depth_m: float = 0.002
    base_sphere_m: float = 0.010
    theta_tol_rad: float = float(np.deg2rad(12.0))
    cable_range_m: tuple[float, float] = (0.0, 0.005)
