"""The simulator's compiled kernels (tandem.sim.kernels) give the Python arithmetic's bits.

The flange pose, the arm servo's period, its encoder reading and speed clamp, and the true CDM's
tip run compiled where numba is installed; each is checked here against the same arithmetic in
Python or numpy (the reference it replaced), bit for bit. The CDM's pose on the flange and the
tracker's marker pose use matrix products, which numba and numpy both hand to BLAS (scipy's
OpenBLAS and numpy's): they are checked to rounding, since the two libraries may pick different
kernels on another CPU (on the 2-core VM they give the same bits, and ``make demo``'s trials are
unchanged by them).
"""

from __future__ import annotations

import numpy as np
import pytest

from tandem.hardware.interfaces import TIP_TOOL
from tandem.kinematics.arm import UR5, ArmModel, DHParameters
from tandem.kinematics.jit import NUMBA_AVAILABLE
from tandem.sim.devices import (
    ArmSimParameters,
    SimulatedArm,
    SimulatedTracker,
    TrackerSimParameters,
)
from tandem.sim.true_arm import FlangePose
from tandem.sim.truth_cdm import TruthCDM, TruthCDMParameters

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
    qd0, cmd = arm.qd, arm._qd_cmd
    arm.qd = qd0 + arm._alpha * (cmd - qd0)
    arm.q = arm.q + (cmd * arm._dt + (qd0 - cmd) * arm._lag_s)


def test_a_period_moves_the_joints_by_the_exact_first_order_lag():
    """The period's motion against the lag's closed form, and its carried-over share."""
    params = ArmSimParameters()
    arm = SimulatedArm(np.zeros(6), params)
    tau, dt = params.velocity_time_constant_s, 1.0 / params.rate_hz
    t = np.linspace(0.0, dt, 200_001)
    qd0, u = 0.2, -0.1
    arm.qd = np.full(6, qd0)
    arm.command_velocity(np.full(6, u))
    arm.step()
    v = u + (qd0 - u) * np.exp(-t / tau)  # the velocity over the period
    moved = float(np.sum((v[1:] + v[:-1]) * 0.5 * np.diff(t)))
    assert arm.q[0] == pytest.approx(moved, rel=1e-8)
    c = arm.servo_lag
    assert 0.0 < c < 1.0
    assert arm.q[0] == pytest.approx((1.0 - c) * u * dt + c * qd0 * dt, rel=1e-12)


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


def python_reading(arm: SimulatedArm) -> np.ndarray:
    """SimulatedArm.read's encoder rounding as numpy evaluates it."""
    res = arm.params.encoder_resolution_rad
    return np.rint(arm.q / res) * res


def test_the_compiled_encoder_reading_and_speed_clamp_are_numpys_to_the_last_bit():
    """Readings after a period, readings of set joints, and clamped commands (NaN, ±0, limits)."""
    rng = np.random.default_rng(8)
    arm = SimulatedArm(rng.uniform(-3, 3, 6), ArmSimParameters())
    lim = arm.params.speed_limit_rad_s
    specials = np.array([np.nan, -0.0, 0.0, lim, -lim, np.inf, -np.inf, 1e300])
    for k in range(3000):
        qd = rng.normal(scale=rng.choice([0.01, 1.0, 5.0]), size=6)
        if k % 7 == 0:
            qd[rng.integers(6)] = rng.choice(specials)
        arm.command_velocity(qd)
        want = np.minimum(np.maximum(qd, -lim), lim)
        assert np.array_equal(arm._qd_cmd, want, equal_nan=True)
        assert np.array_equal(np.signbit(arm._qd_cmd), np.signbit(want))
        if np.isnan(qd).any():
            arm.command_velocity(np.zeros(6))
        arm.step()
        first, second = arm.read().q, arm.read().q
        assert np.array_equal(first, python_reading(arm)) and np.array_equal(second, first)
        assert first is not second  # each reading its own array
        if k % 100 == 0:  # joints set from outside: read from them, not from the period's
            arm.q = (
                rng.uniform(-3, 3, 6)
                + rng.integers(-4, 4, 6) * arm.params.encoder_resolution_rad / 2
            )
            assert np.array_equal(arm.read().q, python_reading(arm))


def python_tip(truth: TruthCDM) -> tuple[np.ndarray, np.ndarray]:
    """TruthCDM.tip in Python (its reference): the tip and its rotation."""
    ref = TruthCDM(truth.params, compiled=False)
    ref._effective = truth._effective
    return ref.tip(), ref.tip_rotation()


@pytest.mark.parametrize("n_joints", [3, 7, 8, 14, 16, 23, 40, 127])
def test_the_compiled_true_tip_is_the_python_one_to_the_last_bit(n_joints):
    """Every cable length (and chains whose sums take each of numpy's paths): the same tip bits."""
    rng = np.random.default_rng(n_joints)
    params = TruthCDMParameters(n_joints=n_joints, twist_rad=float(rng.uniform(-0.1, 0.1)))
    truth = TruthCDM(params)
    assert truth._kernel is not None
    for length in [0.0, params.cable_max_m, *rng.uniform(-0.001, 0.03, 1500)]:
        truth.actuate(float(length))
        tip, rotation = truth.tip(), truth.tip_rotation()
        want_tip, want_rotation = python_tip(truth)
        assert np.array_equal(tip, want_tip) and np.array_equal(rotation, want_rotation)
        assert np.array_equal(np.signbit(rotation), np.signbit(want_rotation))
    assert TruthCDM(TruthCDMParameters(n_joints=200))._kernel is None  # numpy sums past 128


def same_to_rounding(got: np.ndarray, want: np.ndarray) -> None:
    """Equal to a few units in the last place of values of order 1 (a BLAS product's rounding)."""
    np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-15)


@pytest.mark.parametrize("make_arm", [UR5, skewed_arm], ids=["UR5", "skewed"])
def test_the_compiled_pose_on_the_flange_is_numpys(make_arm):
    """FlangePose.mounted compiled and in numpy: the tool's pose and its point, new arrays each call."""
    arm = make_arm()
    compiled, python = FlangePose(arm), FlangePose(arm, compiled=False)
    assert compiled._mounted_kernel is not None
    rng = np.random.default_rng(6)
    T_flange_tool = np.eye(4)
    T_flange_tool[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T_flange_tool[:3, 3] = rng.normal(scale=0.1, size=3)
    for q in rng.uniform(-2 * np.pi, 2 * np.pi, size=(1000, 6)):
        p_tool = rng.normal(scale=0.05, size=3)
        T, p = compiled.mounted(q, T_flange_tool, p_tool)
        T_want, p_want = python.mounted(q, T_flange_tool, p_tool)
        same_to_rounding(T, T_want)
        same_to_rounding(p, p_want)
        assert T[3].tolist() == [0.0, 0.0, 0.0, 1.0]
        same_to_rounding(p, T[:3, :3] @ p_tool + T[:3, 3])
        again = compiled.mounted(q, T_flange_tool, p_tool)
        assert again[0] is not T and again[1] is not p
    # A non-contiguous tool pose takes the numpy path: the same pose.
    T_f = np.asfortranarray(T_flange_tool)
    same_to_rounding(compiled.mounted(q, T_f, p_tool)[0], T_want)


def test_the_compiled_marker_pose_is_numpys():
    """SimulatedTracker's published pose, compiled and in numpy, from the same noise."""
    rng = np.random.default_rng(8)
    T_ref_base = np.eye(4)
    T_ref_base[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T_ref_base[:3, 3] = rng.normal(size=3)
    poses = []
    for compiled in (True, False):
        tracker = SimulatedTracker(T_ref_base, np.random.default_rng(1), TrackerSimParameters())
        if not compiled:
            tracker._pose_kernel = None
        assert (tracker._pose_kernel is not None) == compiled
        states = np.random.default_rng(2)
        frames = []
        for k in range(600):
            T_bc = np.eye(4)
            T_bc[:3, :3] = np.linalg.qr(states.normal(size=(3, 3)))[0]
            R_ct = np.linalg.qr(states.normal(size=(3, 3)))[0]
            tracker.observe(k * 0.008, states.normal(scale=0.3, size=3), T_bc[:3, :3], R_ct)
            tool = tracker.read().tool(TIP_TOOL)
            frames.append(tool.T_ref_tool if tool.visible else np.full((4, 4), np.nan))
        poses.append(np.array(frames))
    fast, ref = poses
    assert np.isfinite(ref).all(axis=(1, 2)).sum() > 300  # most frames visible
    assert np.array_equal(np.isnan(fast), np.isnan(ref))
    same_to_rounding(np.nan_to_num(fast), np.nan_to_num(ref))
