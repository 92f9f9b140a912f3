"""Combined arm + CDM kinematics: tip pose, the 6×7 Jacobian and the fixtures' Jacobians."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import inserted_configs, numeric_jacobian
from tandem.errors import InvalidInputError


def test_tip_pose_is_the_frame_chain(kin, scene):
    """T_base_tip = T_base_flange · T_flange_cdmbase · T_cdmbase_tip."""
    for q in inserted_configs(scene, 5, seed=1):
        expected = kin.arm.forward(q[:6]) @ kin.T_flange_cdmbase @ kin.cdm.tip_frame(q[6])
        assert kin.forward(q) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("seed", range(8))
def test_combined_jacobian_matches_finite_differences(kin, scene, seed):
    """The 6×7 tip Jacobian matches central differences of the tip pose."""
    for q in inserted_configs(scene, 5, seed=seed):
        q[6] = np.clip(q[6], 1e-5, 0.018 - 1e-5)
        J = kin.jacobian(q)
        assert J.shape == (6, 7)
        assert np.abs(J - numeric_jacobian(kin.forward, q, h=1e-7)).max() < 2e-6


@pytest.mark.parametrize("offset", [0.0, -0.006, 0.01])
def test_base_and_axis_point_jacobians(kin, scene, offset):
    """Jacobians at the CDM base and at points on the shaft axis match finite differences."""

    def axis_point_pose(q):
        T = kin.arm.forward(q[:6]) @ kin.T_flange_cdmbase
        T[:3, 3] += offset * T[:3, 2]
        return T

    for q in inserted_configs(scene, 4, seed=3):
        fd = numeric_jacobian(axis_point_pose, q, h=1e-7)
        J = kin.axis_point_jacobian(q, offset)
        assert np.abs(J - fd).max() < 1e-6
        assert np.all(J[:, 6] == 0.0)
        if offset == 0.0:
            assert kin.base_jacobian(q) == pytest.approx(J)


def test_straight_cdm_tip_lies_on_the_shaft_axis(kin, scene):
    """At l = 0 the tip is on the shaft axis, one CDM length past the base."""
    q = np.array(scene.q_home)
    q[6] = 0.0
    st = kin.state(q)
    assert st.p_tip == pytest.approx(st.p_base + 0.035 * st.axis, abs=1e-12)


@pytest.mark.parametrize(
    ("q", "fragment"),
    [
        (np.zeros(6), "shape"),
        (np.array([0, -1, 1, 0, 0, 0, 0.02]), "valid range"),
        (np.array([0, -1, 1, 0, np.inf, 0, 0.001]), "finite"),
    ],
)
def test_bad_configurations(kin, q, fragment):
    """Wrong length, cable outside the model, or inf joints raise clear errors."""
    with pytest.raises(InvalidInputError, match=fragment):
        kin.state(q)


def test_a_mount_offset_in_millimetres_is_refused():
    """F_Base's translation 0.15 given as 150 (mm): the model tip lay 150 m from the robot."""
    from tandem.kinematics import CoupledKinematics, arm_model, default_cdm
    from tandem.kinematics.transforms import make_transform

    with pytest.raises(InvalidInputError, match=r"CDM base 150 m from the flange.*millimetres"):
        CoupledKinematics(arm_model("ur5"), default_cdm(), make_transform(np.eye(3), [0, 0, 150]))
