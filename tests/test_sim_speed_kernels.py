"""The simulator's compiled kernels (tandem.sim.kernels) give the Python arithmetic's bits.

The flange pose and the arm servo's period run compiled where numba is installed; each is
checked here against the same arithmetic in Python (the reference it replaced), bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from tandem.kinematics.arm import UR5, ArmModel, DHParameters
from tandem.kinematics.jit import NUMBA_AVAILABLE
from tandem.sim.devices import ArmSimParameters, SimulatedArm
from tandem.sim.true_arm import FlangePose

pytestmark = pytest.mark.skipif(not NUMBA_AVAILABLE, reason="the kernels need numba")


def skewed_arm() -> ArmModel:
    """Offsets and lengths on every link and twists other than 0 and ±90°."""
    rng = np.random.default_rng(11)
    return ArmModel(
        name="skewed",
        dh=DHParameters(
            a=rng.uniform(-0.4, 0.4, 6), d=rng.uniform(-0.2, 0.2, 6), alpha=rng.uniform(-3, 3, 6)
        ),
        limits=UR5().limits,
    )


@pytest.mark.parametrize("make_arm", [UR5, skewed_arm], ids=["UR5", "skewed"])
def test_the_compiled_flange_pose_is_the_python_one_to_the_last_bit(make_arm):
    """FlangePose compiled and in Python: the same pose, from an array or a list."""
    arm = make_arm()
    compiled, python = FlangePose(arm), FlangePose(arm, compiled=False)
    rng = np.random.default_rng(4)
    for q in rng.uniform(-2 * np.pi, 2 * np.pi, size=(2000, 6)):
        want = python(q.tolist())
        assert np.array_equal(compiled(q), want)
        assert np.array_equal(compiled(q.tolist()), want)
    with pytest.raises(ValueError, match="shorter"):
        compiled([0.0] * 5)  # the wrong number of joints is refused, not read past


def python_step(arm: SimulatedArm) -> None:
    """SimulatedArm.step as numpy evaluates it (the reference of the compiled servo period)."""
    qd0 = arm.qd
    qd1 = qd0 + arm._alpha * (arm._qd_cmd - qd0)
    arm.q = arm.q + (qd0 + qd1) * arm._half_dt
    arm.qd = qd1


def test_the_compiled_arm_period_is_numpys_to_the_last_bit():
    """Random commands (some beyond the speed limit): the same joints and velocities each period."""
    rng = np.random.default_rng(5)
    q0 = rng.uniform(-3, 3, 6)
    fast, ref = SimulatedArm(q0, ArmSimParameters()), SimulatedArm(q0, ArmSimParameters())
    for _ in range(3000):
        qd = rng.normal(scale=rng.choice([0.01, 1.0, 5.0]), size=6)
        fast.command_velocity(qd)
        ref.command_velocity(qd)
        q_before, qd_before = fast.q, fast.qd
        fast.step()
        python_step(ref)
        assert fast.q is not q_before and fast.qd is not qd_before  # new arrays each period
        assert np.array_equal(fast.q, ref.q) and np.array_equal(fast.qd, ref.qd)
        assert np.array_equal(fast.read().q, ref.read().q)
