"""Pose files as optical trackers export them: ``qw,qx,qy,qz,x_mm,y_mm,z_mm``, one pose a row.

A row of NaN means the tool was not visible; such rows are skipped with a warning. Quaternions may
be slightly un-normalised (NDI reports them so); one whose norm is not within 1 ± 0.01 is not a
rotation and is refused. Errors name the file line (the header is line 1), as path errors do.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tandem.calibration.exceptions import CalibrationInputError
from tandem.errors import InvalidInputError
from tandem.io.csvfile import (
    format_value,
    lines_text,
    read_numeric_csv,
    repeated_row,
    write_numeric_csv,
)
from tandem.kinematics.transforms import scipy_rotation

FloatArray = NDArray[np.float64]
HEADER = ("qw", "qx", "qy", "qz", "x_mm", "y_mm", "z_mm")
QUATERNION_NORM_TOLERANCE = 0.01


class SkippedRowsWarning(UserWarning):
    """Rows of a pose file were skipped because the tool was not visible."""


def transforms_from_rows(
    rows: FloatArray, *, source: str = "poses", lines: NDArray[np.int64] | None = None
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """(N, 7) rows → (N, 4, 4) transforms in metres and a mask of the visible rows.

    Invisible rows (all NaN) give NaN transforms and ``False`` in the mask.

    Args:
        rows: (N, 7) ``qw,qx,qy,qz,x_mm,y_mm,z_mm``.
        source: what the rows are, for error messages (e.g. ``pose file F``).
        lines: (N,) the file line of each row, named in errors ("line 3"); without it errors
            name the row ("row 1", counting from 1).

    Returns:
        (N, 4, 4) transforms [m] (NaN where not visible) and the (N,) visible mask.

    Raises:
        CalibrationInputError: wrong shape, an infinite value, a row only partly NaN, or a
            quaternion that is not a rotation.

    """
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 7:
        raise CalibrationInputError(
            f"{source}: expected 7 columns {','.join(HEADER)}; got {rows.shape}"
        )

    def where(i: int) -> str:
        return f"{source} line {int(lines[i])}" if lines is not None else f"{source} row {i + 1}"

    infinite = np.flatnonzero(np.any(np.isinf(rows), axis=1))
    if infinite.size:
        raise CalibrationInputError(
            f"{where(int(infinite[0]))}: values must be finite numbers (or nan: tool not "
            f"visible); got {','.join(format_value(v) for v in rows[infinite[0]])}"
        )
    nan = np.isnan(rows)
    partial = np.flatnonzero(nan.any(axis=1) & ~nan.all(axis=1))
    if partial.size:
        raise CalibrationInputError(
            f"{where(int(partial[0]))}: some values are nan and others not "
            f"({','.join(format_value(v) for v in rows[partial[0]])}); a row is all numbers, "
            "or all nan (tool not visible)"
        )
    visible: NDArray[np.bool_] = np.logical_not(nan.any(axis=1))
    T = np.full((rows.shape[0], 4, 4), np.nan)
    for i in np.flatnonzero(visible):
        qw, qx, qy, qz = rows[i, :4]
        norm = float(np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise CalibrationInputError(
                f"{where(int(i))}: quaternion ({qw:g}, {qx:g}, {qy:g}, {qz:g}) has norm "
                f"{norm:.4g}; a rotation needs norm 1 (within {QUATERNION_NORM_TOLERANCE})"
            )
        T[i] = np.eye(4)
        T[i, :3, :3] = scipy_rotation().from_quat([qx, qy, qz, qw]).as_matrix()
        T[i, :3, 3] = rows[i, 4:] / 1000.0
    return T, visible


def rows_from_transforms(T: FloatArray) -> FloatArray:
    """(N, 4, 4) transforms [m] → (N, 7) rows ``qw,qx,qy,qz,x_mm,y_mm,z_mm``."""
    T = np.asarray(T, dtype=np.float64)
    q = scipy_rotation().from_matrix(T[:, :3, :3]).as_quat()  # x, y, z, w
    return np.column_stack([q[:, 3], q[:, :3], T[:, :3, 3] * 1000.0])


#: A pose file whose positions all lie this close to the origin [m] was written in metres: a
#: robot's flange, or a tool seen by a tracker, is tens to thousands of millimetres away.
METRES_SUSPECT_M = 0.005


def read_poses_csv(
    path: str | Path, *, tracked: bool = True
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Read a pose file: (N, 4, 4) transforms [m] (NaN where not visible) and the visible mask.

    ``tracked``: the poses are a tracker's, whose noise never repeats a pose: a row that repeats
    another to every digit (a frozen tracker, rows copied twice) is refused. A robot's poses
    (hand-eye's ``--robot``) may repeat.
    """
    try:
        values, lines = read_numeric_csv(path, HEADER, what="pose file")
    except InvalidInputError as exc:
        raise CalibrationInputError(str(exc)) from None
    repeated = repeated_row(values, lines, f"pose file {path}", "pose") if tracked else None
    if repeated is not None:
        raise CalibrationInputError(repeated)
    T, visible = transforms_from_rows(values, source=f"pose file {path}", lines=lines)
    if visible.any():
        farthest = float(np.linalg.norm(T[visible, :3, 3], axis=1).max())
        if farthest < METRES_SUSPECT_M:
            raise CalibrationInputError(
                f"pose file {path}: every position lies within {METRES_SUSPECT_M * 1e3:g} mm of "
                f"the origin (the farthest {farthest * 1e3:.3g} mm): are these metres? Positions "
                "are in millimetres (x_mm, y_mm, z_mm)"
            )
    hidden = int((~visible).sum())
    if hidden:
        warnings.warn(
            f"pose file {path}: {hidden} of {len(visible)} rows are NaN (tool not visible) and "
            f"were skipped ({lines_text(lines[~visible])})",
            SkippedRowsWarning,
            stacklevel=2,
        )
    return T, visible


def write_poses_csv(path: str | Path, T: FloatArray) -> None:
    """Write (N, 4, 4) transforms [m] as a pose file (NaN transforms as rows of NaN)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.full((T.shape[0], 7), np.nan)
    ok = np.all(np.isfinite(T.reshape(T.shape[0], -1)), axis=1)
    if ok.any():
        out[ok] = rows_from_transforms(T[ok])
    write_numeric_csv(path, HEADER, out, "{:.9g}")
