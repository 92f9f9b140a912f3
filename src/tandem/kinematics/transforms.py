"""Rigid-transform helpers (SI units; ``T_a_b`` maps coordinates in frame b into frame a).

Rotations off the control tick's hot path go through ``scipy.spatial.transform.Rotation``; the
tick itself never calls these (its kinematics are written out in :mod:`tandem.kinematics.arm`).
SciPy's ``spatial`` package is imported on first use (:func:`scipy_rotation`): a third of a
second that a process needing no general rotation does not pay (a command that only reads files,
a sweep's driver, a simulated trial: the rotations about one axis that build a scene are written
out here, bit for bit SciPy's).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem._validate import all_finite

FloatArray = NDArray[np.float64]


def scipy_rotation() -> Any:
    """``scipy.spatial.transform.Rotation`` (imported on first use)."""
    from scipy.spatial.transform import Rotation

    return Rotation


def _axis_rotation(axis: int, angle_rad: float) -> FloatArray:
    """Rotation by ``angle_rad`` about base axis ``axis`` (0, 1, 2), without importing SciPy.

    The same operations as SciPy's ``Rotation.from_rotvec(...).as_matrix()`` (the rotation
    vector's quaternion, then the quaternion's matrix), so the same bits, signed zeros included:
    a scene built here is the scene built with SciPy. ``tests/test_transforms.py`` compares them.
    An infinite, NaN or huge angle (|a| >= 1e150) goes to SciPy itself.
    """
    angle = abs(angle_rad)  # the rotation vector's norm: sqrt(a * a) is |a| exactly
    if not angle < 1e150:  # inf, NaN, or a norm whose square overflows in SciPy
        vector = np.zeros(3)
        vector[axis] = angle_rad
        return np.asarray(scipy_rotation().from_rotvec(vector).as_matrix(), dtype=np.float64)
    if angle <= 1e-3:
        a2 = angle**2
        scale = 0.5 - a2 / 48 + a2**2 / 3840
    else:
        scale = math.sin(angle / 2) / angle
    rotvec = [0.0, 0.0, 0.0]
    rotvec[axis] = angle_rad
    x, y, z = (v * scale for v in rotvec)
    w = math.cos(angle / 2)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array(
        [
            [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
            [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
            [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2],
        ]
    )


def rot_x(angle_rad: float) -> FloatArray:
    """(3, 3) rotation about x by ``angle_rad``."""
    return _axis_rotation(0, float(angle_rad))


def rot_z(angle_rad: float) -> FloatArray:
    """(3, 3) rotation about z by ``angle_rad``."""
    return _axis_rotation(2, float(angle_rad))


def make_transform(R: npt.ArrayLike, p: npt.ArrayLike) -> FloatArray:
    """(4, 4) transform from a rotation (3, 3) and a translation (3,) in metres."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def invert(T: npt.ArrayLike) -> FloatArray:
    """Inverse of a rigid transform: ``invert(T_a_b) == T_b_a``."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def rotation_log(R: npt.ArrayLike) -> FloatArray:
    """(3,) rotation vector (axis × angle, radians) of a (3, 3) rotation matrix.

    A matrix orthogonal to 1e-13 is converted here with SciPy's own operations (Shepperd's
    quaternion, normalised, then its rotation vector), so the same bits without importing SciPy;
    any other input (not orthogonal, left-handed, not (3, 3)) goes to SciPy, which projects it
    onto a rotation or raises. ``tests/test_transforms.py`` compares the two.
    """
    m = np.asarray(R, dtype=np.float64)
    if m.shape == (3, 3) and all_finite(m):
        rows = m.tolist()
        q = _orthogonal_quaternion(rows)
        if q is not None:
            return np.array(_quaternion_rotvec(q))
    return np.asarray(scipy_rotation().from_matrix(m).as_rotvec())


def _orthogonal_quaternion(m: list[list[float]]) -> list[float] | None:
    """SciPy's unit quaternion (x, y, z, w) of a right-handed matrix orthogonal to 1e-13, or None.

    Within that bound SciPy converts the matrix as it is (its orthogonality test, ``isclose``
    with ``atol=1e-12``, passes): Shepperd's method on the largest of the diagonal and the trace.
    """
    for i in range(3):
        for j in range(i, 3):
            g = m[i][0] * m[j][0] + m[i][1] * m[j][1] + m[i][2] * m[j][2]
            if abs(g - (1.0 if i == j else 0.0)) > 1e-13:
                return None
    (a, b, c), (d, e, f), (g, h, k) = m
    if a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g) <= 0:
        return None  # left-handed: SciPy raises
    trace = m[0][0] + m[1][1] + m[2][2]
    decision = (m[0][0], m[1][1], m[2][2], trace)
    choice = 0
    for n in range(1, 4):
        if decision[n] > decision[choice]:
            choice = n
    q = [0.0, 0.0, 0.0, 0.0]
    if choice != 3:
        i = choice
        j = (i + 1) % 3
        k = (j + 1) % 3
        q[i] = 1 - trace + 2 * m[i][i]
        q[j] = m[j][i] + m[i][j]
        q[k] = m[k][i] + m[i][k]
        q[3] = m[k][j] - m[j][k]
    else:
        q[0] = m[2][1] - m[1][2]
        q[1] = m[0][2] - m[2][0]
        q[2] = m[1][0] - m[0][1]
        q[3] = 1 + trace
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return [v / norm for v in q]


def _quaternion_rotvec(q: list[float]) -> list[float]:
    """SciPy's rotation vector of a unit quaternion (x, y, z, w): the angle in [0, π]."""
    x, y, z, w = q
    if w < 0 or (w == 0 and (x < 0 or (x == 0 and (y < 0 or (y == 0 and z < 0))))):
        x, y, z, w = -x, -y, -z, -w
    angle = 2 * math.atan2(math.sqrt(x * x + y * y + z * z), w)
    if angle <= 1e-3:
        angle2 = angle * angle
        scale = 2 + angle2 / 12 + 7 * angle2 * angle2 / 2880
    else:
        scale = angle / math.sin(angle / 2)
    return [scale * x, scale * y, scale * z]


def rotation_angle(R: npt.ArrayLike) -> float:
    """Angle of a rotation matrix in radians, in [0, π]."""
    return float(scipy_rotation().from_matrix(np.asarray(R, dtype=np.float64)).magnitude())
