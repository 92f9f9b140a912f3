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
