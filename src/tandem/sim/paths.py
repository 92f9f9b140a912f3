"""Goal paths behind the cup: the two paper-like paths and user paths from CSV.

Paths are in the cup frame (origin ``p_RCM``, z into the cup), metres inside, millimetres in
files. The paper's paths are unpublished; ``paper1`` (3 curves, 100 waypoints) and ``paper2``
(2 curves, 66 waypoints) are made here from tip poses the CDM can take: shaft along the entry
axis, roll, bend and insertion varying along each curve, so they need a range of bend angles and
lie outside what a rigid tool pivoting in the hole could reach.
"""

from __future__ import annotations

import dataclasses
import difflib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tandem.anatomy import Anatomy
from tandem.errors import InvalidInputError, UnknownNameError
from tandem.io.csvfile import format_number, format_value, read_numeric_csv, write_numeric_csv
from tandem.kinematics import CDMModel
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


#: The stress paths' names (:mod:`tandem.sim.stress` builds them).
STRESS_PATH_NAMES: tuple[str, ...] = ("stress-cone", "stress-wall", "stress-cable")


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


#: Paths that need bends past the paper's 90 deg (cable 5.5-8.8 mm, about 95-130 deg): run them
#: with ``--cable-max-mm 10`` (the model and the stand-in reach about 140 deg at 10 mm).
WIDE_PATHS: dict[str, tuple[tuple[Curve, ...], int]] = {
    "wide1": (
        (
            Curve(_deg((-20.0, 40.0)), (0.0055, 0.0075), (0.006, 0.006), (0.0004, 1.5)),
            Curve(_deg((40.0, 90.0)), (0.0075, 0.0088), (0.006, 0.007), (0.0003, 1.0)),
        ),
        80,
    ),
}

#: Every name ``--path`` knows besides a CSV file.
BUILTIN_PATHS: tuple[str, ...] = (*PAPER_PATHS, *WIDE_PATHS, *STRESS_PATH_NAMES)


def curve_points(curve: Curve, cdm: CDMModel, n: int = 400) -> FloatArray:
    """(n, 3) points along a curve (cup frame [m])."""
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
        curves, n = {**PAPER_PATHS, **WIDE_PATHS}[name]
    except KeyError:
        raise UnknownNameError(
            f"unknown path {name!r}; built-in paths: {', '.join(BUILTIN_PATHS)} (or a CSV file)"
        ) from None
    dense = np.vstack([curve_points(c, cdm) for c in curves])
    return resample(dense, n)


def path_length(points: FloatArray) -> float:
    """Length of the polyline [m]."""
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


#: The most waypoints a path may have (a dense 0.1 mm path of 1 m has 10,000).
MAX_WAYPOINTS = 10_000
#: Waypoint coordinates beyond this [mm] are refused as the file is read: the reachable workspace
#: spans a few centimetres, and absurd values (1e308) would overflow the workspace arithmetic.
MAX_COORDINATE_MM = 1000.0
#: Path segments are checked for reachability at points this far apart at most [m].
SEGMENT_CHECK_STEP_M = 0.00025


def load_path_csv(path: str | Path, *, builtins: tuple[str, ...] = ()) -> FloatArray:
    """Read ``x_mm,y_mm,z_mm`` rows (cup frame) into (N, 3) metres; malformed files raise.

    ``builtins`` are the names of built-in paths, suggested when ``path`` is not a file.
    """
    p = Path(path)
    if builtins and not p.exists():
        close = difflib.get_close_matches(str(path), builtins, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise InvalidInputError(
            f"cannot read path file {path}: no such file; built-in paths are "
            f"{', '.join(builtins)}{hint}"
        )
    values, lines = read_numeric_csv(
        path, PATH_HEADER, what="path file", row_needs="a waypoint needs x_mm, y_mm and z_mm"
    )
    bad = ~np.all(np.isfinite(values), axis=1)
    if bad.any():
        shown = ", ".join(format_value(v) for v in values[bad][0])
        raise InvalidInputError(
            f"path file {path} line {lines[bad][0]}: values must be finite; got ({shown})"
        )
    far = np.any(np.abs(values) > MAX_COORDINATE_MM, axis=1)
    if far.any():
        shown = ", ".join(format_value(v) for v in values[far][0])
        raise InvalidInputError(
            f"path file {path} line {lines[far][0]}: each coordinate must lie within "
            f"{MAX_COORDINATE_MM:g} mm of the hole centre (the reachable workspace spans a few "
            f"centimetres); got ({shown}) mm"
        )
    if len(values) < 2:
        raise InvalidInputError(
            f"path file {path}: a path needs at least 2 waypoints; got {len(values)}"
        )
    if len(values) > MAX_WAYPOINTS:
        raise InvalidInputError(
            f"path file {path} has {len(values)} waypoints; at most {MAX_WAYPOINTS} are allowed "
            "(resample it: waypoints 0.1 mm apart are far denser than the 1 mm tolerance needs)"
        )
    length_mm = path_length(values)
    if length_mm < 1e-3:  # mm here: every waypoint within a micrometre
        same = (
            f"all {len(values)} waypoints are the same point"
            if length_mm == 0.0
            else f"its {len(values)} waypoints span {length_mm * 1e3:.3g} µm in all"
        )
        raise InvalidInputError(f"path file {path} has zero length: {same}{_metres_hint(values)}")
    step = np.linalg.norm(np.diff(values, axis=0), axis=1)
    repeated = np.flatnonzero(step < 1e-3)  # mm: within a micrometre of the waypoint before
    if repeated.size:
        i = int(repeated[0])
        more = f" (and {repeated.size - 1} more)" if repeated.size > 1 else ""
        raise InvalidInputError(
            f"path file {path} lines {lines[i]} and {lines[i + 1]}: the same waypoint twice in a "
            f"row{more}: it would count as reached twice; remove the repeat"
        )
    return values / 1000.0


def save_path_csv(path: str | Path, points_cup: FloatArray) -> None:
    """Write (N, 3) cup-frame points [m] as ``x_mm,y_mm,z_mm``."""
    write_numeric_csv(path, PATH_HEADER, np.asarray(points_cup) * 1000.0, "{:.4f}")


def _workspace_text(anatomy: Anatomy) -> str:
    return (
        f"shaft within {np.rad2deg(anatomy.theta_tol_rad):.3g} deg of the entry axis, CDM base "
        f"{anatomy.wall_depth_m * 1e3:.3g}-{anatomy.base_sphere_m * 1e3:.3g} mm past the hole, "
        f"cable {anatomy.cable_range_m[0] * 1e3:.3g}-{anatomy.cable_range_m[1] * 1e3:.3g} mm"
    )


def _point_text(p: FloatArray) -> str:
    return f"({', '.join(format_number(v * 1e3) for v in p)}) mm"


def check_reachable(
    points_cup: FloatArray, cdm: CDMModel, anatomy: Anatomy, *, path: bool = True
) -> None:
    """Raise ``InvalidInputError`` naming the waypoints the CDM cannot reach.

    ``path=False``: the points are not a path's (a teleoperation's start): the message says
    "point" and gives no hint about path files.
    """
    r = reach(points_cup, cdm, anatomy)
    bad = np.flatnonzero(~r.reachable)
    if not bad.size:
        return
    # What the waypoints would need with the model's whole cable range (to say "more cable").
    lo, hi = cdm.params.cable_min_m, cdm.params.cable_max_m
    wide = reach(points_cup[bad[:5]], cdm, dataclasses.replace(anatomy, cable_range_m=(lo, hi)))

    def needs(k: int) -> str:
        cable = float(wide.cable_m[k])
        if wide.reachable[k] and cable > anatomy.cable_range_m[1]:
            return f", needs {cable * 1e3:.2f} mm of cable (fixtures.cable_max_mm, --cable-max-mm)"
        return ""

    shown = ", ".join(
        f"#{i + 1} {_point_text(points_cup[i])}, "
        f"{format_number(r.violation_m[i] * 1e3)} mm outside{needs(k)}"
        for k, i in enumerate(bad[:5])
    )
    more = f" and {bad.size - 5} more" if bad.size > 5 else ""
    if not path and len(points_cup) == 1:
        near = float(np.linalg.norm(points_cup[0])) < 1e-3
        raise InvalidInputError(
            f"the point lies {format_number(r.violation_m[0] * 1e3)} mm outside the reachable "
            f"workspace ({_workspace_text(anatomy)}){needs(0)}"
            + ("; it lies within 1 mm of the hole centre: are these metres?" if near else "")
        )
    hint = _metres_hint(points_cup * 1e3) if path else ""
    raise InvalidInputError(
        f"{bad.size} of {len(points_cup)} {'waypoints' if path else 'points'} lie outside the "
        f"reachable workspace ({_workspace_text(anatomy)}): {shown}{more}{hint}"
    )


def _metres_hint(points_mm: FloatArray) -> str:
    """A message's ending when every waypoint lies within 1 mm of the hole centre, else ""."""
    if points_mm.size and np.all(np.linalg.norm(points_mm, axis=1) < 1.0):
        return (
            "; every waypoint lies within 1 mm of the hole centre: are these metres? "
            "Path files are in millimetres"
        )
    return ""


def check_segments(points_cup: FloatArray, cdm: CDMModel, anatomy: Anatomy) -> None:
    """Raise ``InvalidInputError`` naming the segments between waypoints that leave the workspace.

    The tip follows the straight chord between two waypoints, not only the waypoints, so each
    segment is checked at points ``SEGMENT_CHECK_STEP_M`` apart.
    """
    P = np.asarray(points_cup, dtype=np.float64)
    chunks: list[FloatArray] = []
    owner: list[NDArray[np.intp]] = []
    for i in range(P.shape[0] - 1):
        n = int(np.ceil(np.linalg.norm(P[i + 1] - P[i]) / SEGMENT_CHECK_STEP_M))
        if n < 2:
            continue
        t = np.linspace(0.0, 1.0, n + 1)[1:-1, None]
        chunks.append(P[i] + t * (P[i + 1] - P[i]))
        owner.append(np.full(n - 1, i))
    worst: dict[int, tuple[float, FloatArray]] = {}
    if chunks:
        samples = np.vstack(chunks)
        seg = np.concatenate(owner)
        r = reach(samples, cdm, anatomy)
        for k in np.flatnonzero(~r.reachable):
            i, v = int(seg[k]), float(r.violation_m[k])
            if v > worst.get(i, (0.0,))[0]:
                worst[i] = (v, samples[k])
    if not worst:
        return
    items = sorted(worst.items())
    shown = ", ".join(
        f"segment {i + 1}->{i + 2} by {format_number(v * 1e3)} mm (at {_point_text(p)})"
        for i, (v, p) in items[:5]
    )
    more = f" and {len(items) - 5} more" if len(items) > 5 else ""
    raise InvalidInputError(
        f"{len(items)} path segment{'s' * (len(items) > 1)} "
        f"leave{'s' * (len(items) == 1)} the reachable workspace between reachable waypoints "
        f"({_workspace_text(anatomy)}): {shown}{more}; add waypoints along the way"
    )


def check_path(points_cup: FloatArray, cdm: CDMModel, anatomy: Anatomy) -> None:
    """Every waypoint and every straight segment between them within reach, else a clear error."""
    check_reachable(points_cup, cdm, anatomy)
    check_segments(points_cup, cdm, anatomy)


class ShortPathWarning(UserWarning):
    """A path whose every waypoint lies within the waypoint tolerance of its first one."""


def warn_if_within_tolerance(points_cup: FloatArray, tolerance_m: float, name: str) -> None:
    """Warn when the whole path lies within ``tolerance_m`` of its first waypoint.

    The run then counts every waypoint as reached at once, without moving, and its Table I rests
    on a tracker sample or two.
    """
    P = np.asarray(points_cup, dtype=np.float64).reshape(-1, 3)
    far = float(np.max(np.linalg.norm(P - P[0], axis=1))) if len(P) else 0.0
    if far < tolerance_m:
        warnings.warn(
            f"path {name}: every waypoint lies within the waypoint tolerance "
            f"(controller.waypoint_tolerance_mm = {tolerance_m * 1e3:g}) of the first, at most "
            f"{far * 1e3:.3g} mm away: the run counts them all as reached at once, without "
            "moving; lower the tolerance or give a longer path",
            ShortPathWarning,
            stacklevel=2,
        )
