"""Shared fixtures and helpers for the tests."""

from __future__ import annotations

import numpy as np
import pytest

from tandem.kinematics import CoupledKinematics, default_cdm
from tandem.kinematics.transforms import rotation_log
from tandem.sim.scene import Scene, default_scene


@pytest.fixture(scope="session")
def scene() -> Scene:
    return default_scene()


@pytest.fixture(scope="session")
def kin(scene: Scene) -> CoupledKinematics:
    return scene.kinematics(default_cdm())


def numeric_jacobian(pose_fn, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """(6, n) central-difference Jacobian of a pose function q -> (4, 4), rows [v; ω]."""
    q = np.asarray(q, dtype=float)
    J = np.zeros((6, q.size))
    for i in range(q.size):
        dq = np.zeros_like(q)
        dq[i] = h
        Tp, Tm = pose_fn(q + dq), pose_fn(q - dq)
        J[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        J[3:, i] = rotation_log(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)
    return J


def inserted_configs(scene: Scene, n: int, seed: int) -> list[np.ndarray]:
    """Random configurations near the inserted home pose (cable in 0-5 mm)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = np.array(scene.q_home, dtype=float)
        q[:6] += rng.normal(scale=0.02, size=6)
        q[6] = rng.uniform(0.0, 0.005)
        out.append(q)
    return out


#: The pivot point of :func:`one_axis_pivot_poses` [m].
ONE_AXIS_PIVOT = np.array([0.1, 0.2, 0.3])


def one_axis_pivot_poses(axis: tuple[float, float, float], seed: int = 0) -> np.ndarray:
    """(20, 4, 4) poses of a tool pivoted ±0.5 rad about one ``axis`` [m].

    With a tracker's noise: 0.05° RMS on each rotation, 0.2 mm on each position. The tip is
    160 mm down the tool's z; the pivot is :data:`ONE_AXIS_PIVOT`.
    """
    from scipy.spatial.transform import Rotation

    from tandem.kinematics.transforms import make_transform

    rng = np.random.default_rng(seed)
    tip, pivot = np.array([0.0, 0.0, -0.16]), ONE_AXIS_PIVOT
    poses = []
    for a in np.linspace(-0.5, 0.5, 20):
        noise = Rotation.from_rotvec(rng.normal(scale=np.deg2rad(0.05), size=3))
        R = (Rotation.from_rotvec(np.array(axis) * a) * noise).as_matrix()
        poses.append(make_transform(R, pivot - R @ tip + rng.normal(scale=2e-4, size=3)))
    return np.array(poses)


#: A convex island (cup frame [m]) 3.5 mm from the tip at ``q_home`` with 1 mm of cable, in the
#: synthetic lesion of seed 0, about 3.5 mm from its wall on the other side.
ISLAND_CENTRE_M = (1.75e-3, 0.3e-3, 40.3e-3)
ISLAND_RADIUS_M = 1.5e-3


def with_island(mesh, centre_m=ISLAND_CENTRE_M, radius_m=ISLAND_RADIUS_M, *, dent=0.0):
    """``mesh`` (a :class:`LesionMesh`) with an icosphere island.

    ``dent`` > 0 pushes one of its vertices that share of the radius inward (then the island is
    not convex).
    """
    import trimesh

    from tandem.fixtures import LesionMesh

    ball = trimesh.creation.icosphere(subdivisions=2, radius=radius_m)
    v = np.array(ball.vertices)
    v[0] *= 1.0 - dent
    V = np.vstack([mesh.vertices_m, v + np.asarray(centre_m)])
    F = np.vstack([mesh.faces, np.asarray(ball.faces) + len(mesh.vertices_m)])
    return LesionMesh(V, F)


def rough_sphere(seed=0):
    """A 20 mm sphere about (0, 0, 25) mm with ±0.3 mm on each vertex: a CT segmentation's wall."""
    import trimesh

    from tandem.fixtures import LesionMesh

    s = trimesh.creation.icosphere(subdivisions=4)
    u = np.asarray(s.vertices)
    r = 20.0 + np.random.default_rng(seed).uniform(-0.3, 0.3, len(u))
    return LesionMesh((np.array([0.0, 0.0, 25.0]) + u * r[:, None]) * 1e-3, np.asarray(s.faces))
