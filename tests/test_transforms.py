"""Rotations written out in :mod:`tandem.kinematics.transforms` against SciPy's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tandem.kinematics.transforms import rot_x, rot_z, rotation_log

# Large and small angles (SciPy's series below 1e-3 rad), both signs, signed zeros, turns.
_ANGLES = np.concatenate(
    [
        np.random.default_rng(7).uniform(-7.0, 7.0, 2000),
        np.random.default_rng(8).uniform(-2e-3, 2e-3, 500),
        [0.0, -0.0, 1e-3, -1e-3, np.nextafter(1e-3, 1.0), np.pi, -np.pi, 2 * np.pi, 1e-300],
    ]
)


@pytest.mark.parametrize(("rot", "axis"), [(rot_x, 0), (rot_z, 2)])
def test_axis_rotations_are_scipys_bit_for_bit(rot, axis) -> None:
    """The same bits as ``Rotation.from_rotvec(...).as_matrix()``, signed zeros included."""
    for angle in _ANGLES:
        rotvec = np.zeros(3)
        rotvec[axis] = angle
        expected = Rotation.from_rotvec(rotvec).as_matrix()
        got = rot(float(angle))
        assert got.shape == (3, 3) and got.dtype == np.float64
        assert got.tobytes() == expected.tobytes(), f"angle {angle!r}"
        assert np.signbit(got).tolist() == np.signbit(expected).tolist()


@pytest.mark.parametrize(("rot", "axis"), [(rot_x, 0), (rot_z, 2)])
@pytest.mark.parametrize("angle", [np.inf, -np.inf, np.nan, 1e150, -1.4e154, 1e300])
def test_axis_rotations_of_angles_scipy_cannot_square_are_scipys(rot, axis, angle) -> None:
    """Infinite, NaN or huge angles: SciPy's answer (NaN where its norm overflows), no error."""
    rotvec = np.zeros(3)
    rotvec[axis] = angle
    np.testing.assert_array_equal(rot(angle), Rotation.from_rotvec(rotvec).as_matrix())


def test_axis_rotation_is_a_rotation_about_its_axis() -> None:
    R = rot_z(0.3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(R @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=0)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [np.cos(0.3), np.sin(0.3), 0.0], atol=1e-15)
    np.testing.assert_allclose(rot_x(np.pi / 2) @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-15)


def _rotation_cases() -> list[np.ndarray]:
    rng = np.random.default_rng(11)
    a = Rotation.random(1500, random_state=12).as_matrix()
    b = Rotation.random(1500, random_state=13).as_matrix()
    axes = rng.normal(size=(300, 3))
    axes /= np.linalg.norm(axes, axis=1)[:, None]
    near_pi = Rotation.from_rotvec(axes * (np.pi - rng.uniform(0, 1e-6, (300, 1)))).as_matrix()
    small = Rotation.from_rotvec(rng.normal(size=(300, 3)) * 1e-4).as_matrix()
    turns = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0])]
    return [*a, *(x @ y.T for x, y in zip(a, b, strict=True)), *near_pi, *small, *turns]


def test_rotation_log_is_scipys_bit_for_bit() -> None:
    """SciPy's bits on every branch of Shepperd's method, small angles and ones near π."""
    for R in _rotation_cases():
        assert rotation_log(R).tobytes() == Rotation.from_matrix(R).as_rotvec().tobytes()


def test_rotation_log_hands_other_matrices_to_scipy() -> None:
    """Not orthogonal: projected onto a rotation as SciPy does. Left-handed: SciPy's error."""
    R = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    skewed = R + 1e-6 * np.random.default_rng(3).normal(size=(3, 3))
    np.testing.assert_array_equal(rotation_log(skewed), Rotation.from_matrix(skewed).as_rotvec())
    assert np.linalg.norm(rotation_log(skewed) - [0.1, -0.2, 0.3]) < 1e-5
    with pytest.raises(ValueError, match="determinant"):
        rotation_log(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="shape"):
        rotation_log(np.eye(4))
