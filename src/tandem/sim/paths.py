"""Goal paths behind the cup: the two paper-like paths and user paths from CSV.

Paths are in the cup frame (origin ``p_RCM``, z into the cup), metres inside, millimetres in
files. The paper's paths are unpublished; ``paper1`` (3 curves, 100 waypoints) and ``paper2``
(2 curves, 66 waypoints) are made here from tip poses the CDM can take: shaft along the entry
axis, roll, bend and insertion varying along each curve, so they need a range of bend angles and
lie outside what a rigid tool pivoting in the hole could reach.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tandem.errors import InvalidInputError, UnknownNameError
from tandem.io.csvfile import read_numeric_csv, write_numeric_csv
from tandem.kinematics import CDMModel
from tandem.sim.scene import Anatomy
from tandem.sim.workspace import reach

FloatArray = NDArray[np.float64]
PATH_HEADER = ("x_mm", "y_mm", "z_mm")


@dataclass(frozen=True)
class Curve:
    """A curve given by ramps of roll [rad], cable [m] and CDM-base depth [m].

    ``wave`` adds ``amplitude · sin(2π · cycles · t)`` [m] to the cable ramp, so that the bend
    goes back and forth along the curve (the cable reverses direction ``2 · cycles`` times).
    """

    roll: tuple[float, float]
    cable: tuple[float, float]
    depth: tuple[float, float]
    wave: tuple[float, float] = (0.0, 0.0)


def _deg(pair: tuple[float, float]) -> tuple[float, float]:
    return float(np.deg2rad(pair[0])), float(np.deg2rad(pair[1]))


PAPER_PATHS: dict[str, tuple[tuple[Curve, ...], int]] = {
    "paper1": (
        (
            Curve(_deg((-40.0, 45.0)), (0.0014, 0.0030), (0.006, 0.006), (0.0004, 1.5)),
            Curve(_deg((45.0, 100.0)), (0.0030, 0.0042), (0.006, 0.005), (0.0003, 1.0)),
            Curve(_deg((100.0, 45.0)), (0.0042, 0.0024), (0.005, 0.007), (0.0004, 1.5)),
        ),
        100,
    ),
    "paper2": (
        (
            Curve(_deg((195.0, 255.0)), (0.0020, 0.0038), (0.006, 0.006), (0.0004, 1.5)),
            Curve(_deg((255.0, 315.0)), (0.0038, 0.0024), (0.006, 0.008), (0.0003, 1.0)),
        ),
        66,
    ),
}


def _curve_points(curve: Curve, cdm: CDMModel, n: int = 400) -> FloatArray:
    t = np.linspace(0.0, 1.0, n)
    out = np.empty((n, 3))
    for i, ti in enumerate(t):
        roll = curve.roll[0] + ti * (curve.roll[1] - curve.roll[0])
        amplitude, cycles = curve.wave
        l = curve.cable[0] + ti * (curve.cable[1] - curve.cable[0])
        l += amplitude * np.sin(2.0 * np.pi * cycles * ti)
        d = curve.depth[0] + ti * (curve.depth[1] - curve.depth[0])
        px, _, pz = cdm.position(l)
        out[i] = [px * np.cos(roll), px * np.sin(roll), d + pz]
    return out


def resample(polyline: FloatArray, n: int) -> FloatArray:
    """``n`` points equally spaced in arc length along a (M, 3) polyline."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    targets = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(targets, s, polyline[:, k]) for k in range(3)])


def paper_path(name: str, cdm: CDMModel) -> FloatArray:
    """(N, 3) waypoints of ``paper1`` or ``paper2`` in the cup frame [m]."""
    try:
        curves, n = PAPER_PATHS[name]
    except KeyError:
        raise UnknownNameError(
            f"unknown path {name!r}; built-in paths: {', '.join(PAPER_PATHS)} (or a CSV file)"
        ) from None
    dense = np.vstack([_curve_points(c, cdm) for c in curves])
    return resample(dense, n)


def path_length(points: FloatArray) -> float:
    """Length of the polyline [m]."""
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def load_path_csv(path: str | Path) -> FloatArray:
    """Read ``x_mm,y_mm,z_mm`` rows (cup frame) into (N, 3) metres; malformed files raise."""
    values, lines = read_numeric_csv(path, PATH_HEADER, what="path file")
    bad = ~np.all(np.isfinite(values), axis=1)
    if bad.any():
        raise InvalidInputError(
            f"path file {path} line {lines[bad][0]}: values must be finite; got {values[bad][0].tolist()}"
        )
    if len(values) < 2:
        raise InvalidInputError(
            f"path file {path}: a path needs at least 2 waypoints; got {len(values)}"
        )
    return values / 1000.0


def save_path_csv(path: str | Path, points_cup: FloatArray) -> None:
    """Write (N, 3) cup-frame points [m] as ``x_mm,y_mm,z_mm``."""
    write_numeric_csv(path, PATH_HEADER, np.asarray(points_cup) * 1000.0, "{:.4f}")


def check_reachable(points_cup: FloatArray, cdm: CDMModel, anatomy: Anatomy) -> None:
    """Raise ``InvalidInputError`` naming the waypoints the CDM cannot reach."""
    r = reach(points_cup, cdm, anatomy)
    bad = np.flatnonzero(~r.reachable)
    if bad.size:
        shown = ", ".join(
            f"#{i + 1} ({', '.join(f'{v * 1e3:.2f}' for v in points_cup[i])}) mm, "
            f"{r.violation_m[i] * 1e3:.2f} mm outside"
            for i in bad[:5]
        )
        more = f" and {bad.size - 5} more" if bad.size > 5 else ""
        raise InvalidInputError(
            f"{bad.size} of {len(points_cup)} waypoints lie outside the reachable workspace "
            f"(shaft within {np.rad2deg(anatomy.theta_tol_rad):.0f} deg of the entry axis, CDM base "
            f"{anatomy.wall_depth_m * 1e3:.0f}-{anatomy.base_sphere_m * 1e3:.0f} mm past the hole, "
            f"cable {anatomy.cable_range_m[0] * 1e3:.0f}-{anatomy.cable_range_m[1] * 1e3:.0f} mm): "
            f"{shown}{more}"
        )
