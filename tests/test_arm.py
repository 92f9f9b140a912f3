"""Arm kinematics: DH forward kinematics, Jacobians, limits and bad input."""

from __future__ import annotations

import re

import numpy as np
import pytest

import tandem
from conftest import numeric_jacobian
from tandem.errors import InvalidInputError, UnknownNameError
from tandem.kinematics import UR5E, UR10, arm_model


def dh_reference(a, d, alpha, q):
    """Independent textbook standard-DH forward kinematics."""
    T = np.eye(4)
    for ai, di, al, th in zip(a, d, alpha, q, strict=True):
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        A = np.array(
            [
                [ct, -st * ca, st * sa, ai * ct],
                [st, ct * ca, -ct * sa, ai * st],
                [0.0, sa, ca, di],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        T = T @ A
    return T


UR5_A = [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0]
UR5_D = [0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823]
UR5_ALPHA = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]


def test_zero_pose_by_hand():
    """At q = 0 the flange sits at (a2 + a3, -(d4 + d6), d1 - d5), rotated by Rx(α1 + α4 + α5)."""
    T = tandem.UR5().forward(np.zeros(6))
    assert T[:3, 3] == pytest.approx([-0.81725, -0.19145, 0.089159 - 0.09465], abs=1e-12)
    assert T[:3, :3] == pytest.approx(np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), abs=1e-12)


@pytest.mark.parametrize("seed", range(20))
def test_forward_matches_independent_dh(seed):
    """FK agrees with an independent DH implementation to 1e-12 at random configurations."""
    q = np.random.default_rng(seed).uniform(-2 * np.pi, 2 * np.pi, 6)
    ref = dh_reference(UR5_A, UR5_D, UR5_ALPHA, q)
    assert np.abs(tandem.UR5().forward(q) - ref).max() < 1e-12


@pytest.mark.parametrize("factory", [tandem.UR5, UR5E, UR10])
@pytest.mark.parametrize("seed", range(10))
def test_jacobian_matches_finite_differences(factory, seed):
    """The geometric Jacobian at the flange and at an offset point matches central differences."""
    arm = factory()
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, 6)
    point = rng.normal(scale=0.1, size=3)

    def pose(qq):
        T = arm.forward(qq)
        T[:3, 3] = T[:3, :3] @ point + T[:3, 3]
        return T

    assert np.abs(arm.jacobian(q, point) - numeric_jacobian(pose, q)).max() < 1e-7
    assert np.abs(arm.jacobian(q) - numeric_jacobian(arm.forward, q)).max() < 1e-7


def test_frames_are_rigid_and_end_at_flange():
    """Every joint frame is a rotation with det +1 and the last frame is the flange pose."""
    arm = tandem.UR5()
    q = np.array([0.1, -1.2, 1.3, -0.4, 0.5, 0.6])
    frames = arm.frames(q)
    assert frames.shape == (7, 4, 4)
    for T in frames:
        R = T[:3, :3]
        assert pytest.approx(np.eye(3), abs=1e-12) == R.T @ R
        assert np.linalg.det(R) == pytest.approx(1.0)
    assert frames[6] == pytest.approx(arm.forward(q))


def test_limits_come_with_the_models():
    """UR5: ±360° and 180°/s on every joint; UR10's base joints are slower."""
    ur5 = tandem.UR5()
    assert ur5.limits.upper == pytest.approx(np.full(6, 2 * np.pi))
    assert ur5.limits.speed == pytest.approx(np.full(6, np.pi))
    assert UR10().limits.speed[0] < UR10().limits.speed[5]


@pytest.mark.parametrize(
    ("q", "fragment"),
    [
        (np.zeros(5), re.escape("shape (6,)")),
        (np.array([0, 0, np.nan, 0, 0, 0]), "finite"),
        ("abc", "numeric"),
    ],
)
def test_bad_joint_input_is_named(q, fragment):
    """Bad joint vectors raise an error that says what was wrong."""
    with pytest.raises(InvalidInputError, match=fragment):
        tandem.UR5().forward(q)


def test_limits_are_checked_where_the_robot_is_commanded(kin):
    """Kinematics works at any angle; the controller's configuration check enforces ±360°."""
    arm = tandem.UR5()
    q = np.array([0, 0, 7.0, 0, 0, 0])
    assert np.all(np.isfinite(arm.forward(q)))
    with pytest.raises(InvalidInputError, match="joint 3 angle 7"):
        arm.check_q(q)
    with pytest.raises(InvalidInputError, match="joint 3 angle 7"):
        kin.state(np.append(q, 0.001))


def test_unknown_arm_lists_known_ones():
    """An unknown arm name lists the arms that exist."""
    with pytest.raises(UnknownNameError, match="ur10, ur5, ur5e"):
        arm_model("ur3")


def test_ik_unwinds_whole_turns_and_refuses_a_pose_only_outside_the_limits():
    """A solution wound turns away from the seed comes back within half a turn of it.

    It is the same pose; limits that exclude the solution give a clear IKError naming the joint.
    """
    import dataclasses

    from tandem.kinematics import arm_model
    from tandem.kinematics.ik import IKError, _within_limits, solve_flange_pose

    arm = arm_model("ur5")
    seed = np.array([0.3, -1.6, 1.7, -1.6, -1.5, 0.4])
    wound = seed + np.array([4 * np.pi + 0.1, 0.0, -2 * np.pi, 0.0, 0.0, 0.0])
    q = _within_limits(arm, seed, wound)
    assert np.allclose(q, seed + [0.1, 0, 0, 0, 0, 0], atol=1e-12)
    assert np.allclose(arm.forward(q), arm.forward(wound), atol=1e-9)
    target = arm.forward(seed)
    upper = arm.limits.upper.copy()
    upper[0] = 0.1  # joint 1 may not reach 0.3 rad
    narrow = dataclasses.replace(arm, limits=dataclasses.replace(arm.limits, upper=upper))
    with pytest.raises(IKError, match=r"joint 1 at 0\.3 rad, outside its limits"):
        solve_flange_pose(narrow, target, seed + 0.01)
