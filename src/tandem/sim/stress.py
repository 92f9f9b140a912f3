"""Stress paths: each one loads a fixture, so the experiment exercises what the paper's fixtures do.

The paper's own paths keep the shaft on the entry axis, so with tandem's secondary objective no
fixture is ever active. These paths, in the cup frame and reachable by the controller's CDM
model, are built to need what a fixture limits:

* ``stress-cone`` — an arc far to the side that needs the shaft tilted to about 11° of the 12°
  cone (the true CDM bends less than the model, so feedback tilts it further, onto the cone);
* ``stress-wall`` — a sweep near the hole that puts the CDM base about 2.3 mm past it, 0.3 mm
  from the virtual wall (the true CDM ends deeper, so feedback pulls the base onto the wall);
* ``stress-cable`` — a sweep at nearly the whole 5 mm of cable (the true CDM needs more, so the
  cable runs into its position limit and the arm makes up the rest);
* the RCM is loaded by the paper's paths themselves under ``--controller paper``.

They are built-in names for ``--path``, like ``paper1`` and ``paper2``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tandem.anatomy import Anatomy
from tandem.kinematics import CDMModel
from tandem.sim.paths import STRESS_PATH_NAMES, Curve, curve_points, resample
from tandem.sim.workspace import reach

FloatArray = NDArray[np.float64]

#: Spacing of the stress paths' waypoints [m] (the paper's paths: about 0.7 mm).
SPACING_M = 0.0007


def _spaced(dense: FloatArray) -> FloatArray:
    length = float(np.linalg.norm(np.diff(dense, axis=0), axis=1).sum())
    return resample(dense, max(2, round(length / SPACING_M) + 1))


def _tilted_arc(
    cdm: CDMModel, anatomy: Anatomy, depth_z_m: float, tilt_rad: float, rolls_rad: FloatArray
) -> FloatArray:
    """Points at ``depth_z_m`` into the cup, as far to the side as ``tilt_rad`` of shaft tilt allows."""
    radii = np.linspace(0.0, 0.06, 1201)
    out = []
    for phi in rolls_rad:
        P = np.column_stack(
            [radii * np.cos(phi), radii * np.sin(phi), np.full(radii.size, depth_z_m)]
        )
        w = reach(P, cdm, anatomy)
        ok = w.reachable & (np.abs(w.tilt_rad) <= tilt_rad)
        if not ok.any():
            raise ValueError(f"no point {depth_z_m * 1e3:g} mm deep is reachable within the tilt")
        r = radii[np.flatnonzero(ok).max()]  # the farthest out this tilt reaches
        out.append([r * np.cos(phi), r * np.sin(phi), depth_z_m])
    return np.array(out)


def stress_path(name: str, cdm: CDMModel, anatomy: Anatomy) -> FloatArray:
    """(N, 3) waypoints [m] of a stress path (cup frame), for the given model and workspace."""
    lo, hi = anatomy.cable_range_m
    if name == "stress-cone":
        rolls = np.deg2rad(np.linspace(0.0, 40.0, 80))
        tilt = anatomy.theta_tol_rad - float(np.deg2rad(1.0))
        return _spaced(_tilted_arc(cdm, anatomy, 0.028, tilt, rolls))
    if name == "stress-wall":
        depth = anatomy.wall_depth_m + 0.0003
        curve = Curve(roll=(0.0, np.deg2rad(60.0)), cable=(0.0020, 0.0030), depth=(depth, depth))
        return _spaced(curve_points(curve, cdm))
    if name == "stress-cable":
        cable = lo + 0.97 * (hi - lo)
        curve = Curve(roll=(0.0, np.deg2rad(60.0)), cable=(cable, cable), depth=(0.006, 0.006))
        return _spaced(curve_points(curve, cdm))
    raise KeyError(name)


STRESS_PATHS = STRESS_PATH_NAMES
