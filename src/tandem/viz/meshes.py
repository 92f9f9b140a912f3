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
