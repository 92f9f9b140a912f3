"""Small triangle meshes (vertices (V, 3), faces (F, 3)) for the viewer, in the cup frame."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int32]


def _grid_faces(rows: int, cols: int, *, wrap: bool = True) -> IntArray:
    faces = []
    for i in range(rows - 1):
        for j in range(cols if wrap else cols - 1):
            a, b = i * cols + j, i * cols + (j + 1) % cols
            c, d = a + cols, b + cols
            faces += [(a, c, b), (b, c, d)]
    return np.array(faces, dtype=np.int32)


def cylinder(radius: float, z0: float, z1: float, n: int = 32) -> tuple[FloatArray, IntArray]:
    """Open cylinder around the z axis from ``z0`` to ``z1``."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack([radius * np.cos(t), radius * np.sin(t)])
    v = np.vstack([np.column_stack([ring, np.full(n, z)]) for z in (z0, z1)])
    return v, _grid_faces(2, n)


def cone(half_angle_rad: float, height: float, n: int = 48) -> tuple[FloatArray, IntArray]:
    """Cone with its apex at the origin opening along +z."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = height * np.tan(half_angle_rad)
    ring = np.column_stack([r * np.cos(t), r * np.sin(t), np.full(n, height)])
    v = np.vstack([np.zeros((1, 3)), ring])
    faces = np.array([(0, 1 + i, 1 + (i + 1) % n) for i in range(n)], dtype=np.int32)
    return v, faces


def cup_shell(
    radius: float, hole_radius: float, n_lat: int = 16, n_lon: int = 48
) -> tuple[FloatArray, IntArray]:
    """Hemispherical cup whose pole, with the screw hole, is at the origin and faces +z.

    The shell is the sphere of ``radius`` centred at (0, 0, -radius), from the hole's edge to
    the rim.
    """
    start = np.arcsin(min(hole_radius / radius, 1.0))
    polar = np.linspace(start, np.pi / 2, n_lat)
    t = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    pts = []
    for p in polar:
        pts.append(
            np.column_stack(
                [
                    radius * np.sin(p) * np.cos(t),
                    radius * np.sin(p) * np.sin(t),
                    np.full(n_lon, radius * np.cos(p) - radius),
                ]
            )
        )
    return np.vstack(pts), _grid_faces(n_lat, n_lon)


def plane(centre: FloatArray, normal: FloatArray, half_size: float) -> tuple[FloatArray, IntArray]:
    """A square of side ``2·half_size`` through ``centre`` perpendicular to ``normal``."""
    n = normal / np.linalg.norm(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    corners = [
        centre + half_size * (a * u + b * w) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))
    ]
    return np.array(corners), np.array([(0, 1, 2), (0, 2, 3)], dtype=np.int32)


def solid_cylinder(radius: float, z0: float, z1: float, n: int = 24) -> tuple[FloatArray, IntArray]:
    """Closed cylinder (side and both caps) around the z axis from ``z0`` to ``z1``."""
    v, f = cylinder(radius, z0, z1, n)
    f = f[:, ::-1]  # outward normals (the open cylinder's winding faces in)
    centres = np.array([[0.0, 0.0, z0], [0.0, 0.0, z1]])
    c0, c1 = 2 * n, 2 * n + 1
    caps = [(c0, (i + 1) % n, i) for i in range(n)] + [
        (c1, n + i, n + (i + 1) % n) for i in range(n)
    ]
    return np.vstack([v, centres]), np.vstack([f, np.array(caps, dtype=np.int32)])


def frame_along(direction: FloatArray) -> FloatArray:
    """(3, 3) rotation whose z column is the unit vector of ``direction`` (x, y completed)."""
    z = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def tube(p0: FloatArray, p1: FloatArray, radius: float, n: int = 24) -> tuple[FloatArray, IntArray]:
    """Closed cylinder of ``radius`` from point ``p0`` to point ``p1`` (a link between joints)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    length = float(np.linalg.norm(p1 - p0))
    v, f = solid_cylinder(radius, 0.0, length, n)
    return v @ frame_along(p1 - p0).T + p0, f


def merge(parts: list[tuple[FloatArray, IntArray]]) -> tuple[FloatArray, IntArray]:
    """One mesh of several (faces re-indexed)."""
    vs, fs, offset = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + offset)
        offset += v.shape[0]
    return np.vstack(vs), np.vstack(fs).astype(np.int32)
