"""The simulator's fast paths give exactly what the straightforward ones gave.

Each fast path is checked against a reference: the arm model's own forward kinematics, the true
CDM's tip as it was first written (kept below), ``np.sum``, ``CoupledState.build``, and the
scorer as it judged every tick on its own (kept below as ``ReferenceScorer``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import inserted_configs
from tandem.control import paper_fixtures
from tandem.fixtures import (
    HalfSpace,
    InsertionCone,
    RemoteCenterOfMotion,
    TrackedPoint,
    VirtualWall,
)
from tandem.fixtures.joint_limits import JointPositionLimits, JointVelocityLimits
from tandem.kinematics import default_cdm
from tandem.kinematics.arm import UR5, UR5E, UR10, ArmModel, DHParameters
from tandem.kinematics.coupled import CoupledState
from tandem.runtime.observers import TrackedError
from tandem.sim import scoring
from tandem.sim.experiment import TrialParts, build_trial
from tandem.sim.paths import paper_path
from tandem.sim.scoring import VIOLATION_TOLERANCE
from tandem.sim.true_arm import FlangePose
from tandem.sim.true_margins import BatchMargin, TrueStates, batch_margin
from tandem.sim.truth_cdm import TruthCDM, TruthCDMParameters, _numpy_sum


def skewed_arm() -> ArmModel:
    """An arm with offsets and lengths on every link and twists other than 0 and ±90°."""
    rng = np.random.default_rng(9)
    ur = UR5()
    return ArmModel(
        name="skewed",
        dh=DHParameters(
            a=rng.uniform(-0.4, 0.4, 6), d=rng.uniform(-0.2, 0.2, 6), alpha=rng.uniform(-3, 3, 6)
        ),
        limits=ur.limits,
    )


@pytest.mark.parametrize(
    "make_arm", [UR5, UR5E, UR10, skewed_arm], ids=["UR5", "UR5e", "UR10", "skewed"]
)
def test_the_flange_pose_is_the_arm_models_to_the_last_bit(make_arm):
    """FlangePose(q) equals ArmModel.chain(q)'s pose exactly, at any angles."""
    arm = make_arm()
    pose = FlangePose(arm)
    rng = np.random.default_rng(0)
    for q in rng.uniform(-2 * np.pi, 2 * np.pi, size=(500, 6)):
        assert np.array_equal(pose(q.tolist()), arm.chain(q)[0])


def reference_tip(p: TruthCDMParameters, effective: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """The true CDM's tip and tip rotation as TruthCDM first computed them (numpy throughout).

    And whether numpy's exponential, sine and cosine gave libm's values, which the compiled
    kernel and TruthCDM's ``math.exp`` take: on a CPU with AVX-512 numpy has its own SIMD code
    (for one value too), which may differ from libm's in the last bit.
    """
    share = np.exp(-p.friction * np.arange(p.n_joints) / p.n_joints)
    share = share / share.sum()
    tau = p.tau_m * (1.0 + p.manufacturing)
    scale = 1.0 - np.exp(-p.cable_max_m / tau)

    exponents: list[float] = []

    def law(l: float) -> float:
        exponents.append(-max(l, 0.0) / tau)
        return float(np.pi * (1.0 - np.exp(exponents[-1])) / scale)

    th = law(effective)
    bend = law(effective - p.plastic_per_rad2 * th * th)
    heading = np.concatenate([[0.0], np.cumsum(share * bend)])
    half = 0.5 * p.length_m / p.n_joints
    sin_h, cos_h = np.sin(heading), np.cos(heading)
    x = half * float(sin_h[:-1].sum() + sin_h[1:].sum())
    z = half * float(cos_h[:-1].sum() + cos_h[1:].sum())
    ct, st = np.cos(p.twist_rad), np.sin(p.twist_rad)
    c, s = np.cos(bend), np.sin(bend)
    rotation = np.array([[ct * c, -st, ct * s], [st * c, ct, st * s], [-s, 0.0, c]])
    angles = [*heading.tolist(), float(bend)]
    libm = (
        np.sin(angles).tolist() == [math.sin(a) for a in angles]
        and np.cos(angles).tolist() == [math.cos(a) for a in angles]
        and [float(np.exp(e)) for e in exponents] == [math.exp(e) for e in exponents]
    )
    return np.array([ct * x, st * x, z]), rotation, libm


def test_the_true_tip_is_the_reference_computation_to_the_last_bit():
    """Any joint count, friction and cable length: the same tip and rotation, bit for bit.

    Where numpy's functions are not libm's (AVX-512), to the last bits of the sums: within
    4e-15 of the CDM's length, 4e-15 in the rotation (measured: 5.5e-16 and 8.6e-16, in 50 of
    2,000 cases on an AVX-512 host).
    """
    rng = np.random.default_rng(1)
    exact = 0
    for k in range(400):
        p = (
            TruthCDMParameters()
            if k % 2
            else TruthCDMParameters(
                n_joints=int(rng.integers(1, 40)), friction=float(rng.uniform(0.0, 1.0))
            )
        )
        cdm = TruthCDM(p)
        motor = float(rng.uniform(0.0, p.cable_max_m))
        cdm.reset(motor)
        tip, rotation, libm = reference_tip(p, max(0.0, motor - 0.5 * p.backlash_m))
        if libm:
            exact += 1
            assert np.array_equal(cdm.tip(), tip)
            assert np.array_equal(cdm.tip_rotation(), rotation)
        else:
            assert np.allclose(cdm.tip(), tip, rtol=0.0, atol=4e-15 * p.length_m)
            assert np.allclose(cdm.tip_rotation(), rotation, rtol=0.0, atol=4e-15)
    assert exact >= 200  # most cases: the same functions give the same bits on any CPU


def test_numpy_sum_adds_in_numpys_order():
    """_numpy_sum(v) == np.sum(v) exactly, for every length up to and past numpy's block."""
    rng = np.random.default_rng(2)
    for n in [*range(0, 140), 200, 301]:
        for _ in range(20):
            v = rng.normal(size=n) * rng.uniform(0.0, 10.0, size=n)
            v[rng.random(n) < 0.1] = -0.0
            got, want = _numpy_sum(v.tolist()), float(np.sum(v))
            assert got == want and math.copysign(1.0, got) == math.copysign(1.0, want)


def test_the_worlds_true_state_is_built_as_before(scene):
    """After some periods of motion: true_state and the true tip as CoupledState.build gives them."""
    trial = build_trial(paper_path("paper2", default_cdm())[:3], seed=0, scene=scene)
    world = trial.world
    rng = np.random.default_rng(3)
    for _ in range(40):
        world.arm.command_velocity(rng.normal(scale=0.05, size=6))
        world.cable.command_length(world.cable.position + float(rng.normal(scale=2e-5)))
        world.begin()
        want = CoupledState.build(world.kin_true, world.true_q())
        got = world.true_state
        assert np.array_equal(got.T_base_cdmbase, want.T_base_cdmbase)
        assert np.array_equal(got.q, want.q)
        # The world's own pose: numba's BLAS product where numpy's is used above, so to
        # rounding (the same bits on the 2-core VM; tests/test_sim_speed_kernels.py).
        atol = 1e-15
        np.testing.assert_allclose(world.T_base_cdmbase, want.T_base_cdmbase, rtol=0, atol=atol)
        R, p = want.T_base_cdmbase[:3, :3], want.T_base_cdmbase[:3, 3]
        np.testing.assert_allclose(
            world.true_tip_base(), R @ world.truth.tip() + p, rtol=0, atol=atol
        )


def judge_fixtures(kin_true, scene):
    """Tight fixtures, so a trial violates them: batched kinds, and kinds judged tick by tick.

    Along the first waypoints of paper2 the true shaft stays within 1.3 µm of the hole's centre
    and 0.02° of the entry axis, the CDM base 5.87 mm deep, the cable within 2.3 mm.
    """

    class WiderRCM(RemoteCenterOfMotion):  # redefines its margin: judged tick by tick
        def margin(self, state):
            return super().margin(state) + 1e-4

    axis = np.asarray(scene.entry_axis)
    side = np.cross(axis, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    off_centre = scene.p_rcm + 0.00041 * side  # the axis passes 0.41 mm ± 1.3 µm from it
    lo = np.concatenate([kin_true.arm.limits.lower, [0.0]])
    hi = np.concatenate([kin_true.arm.limits.upper, [0.0022]])
    return [
        RemoteCenterOfMotion(off_centre, radius_m=0.0004, name="offset_rcm"),
        WiderRCM(off_centre, radius_m=0.0004, name="wider_rcm"),
        InsertionCone(axis, theta_tol_rad=np.deg2rad(0.01), name="tight_cone"),
        VirtualWall(scene.p_rcm + 0.0059 * axis, axis, name="deep_wall"),
        HalfSpace(scene.p_rcm + 0.0374 * axis, axis, tracked=TrackedPoint.TIP, name="tip_plane"),
        JointPositionLimits(lo, hi, name="tight_limits"),
    ]


class ReferenceScorer:
    """The scorer as it was: every fixture's margin on the true state, every tick."""

    def __init__(self, world, judge):
        self.world = world
        self.judged = [f for f in judge if not isinstance(f, JointVelocityLimits)]
        self.speed = next(f for f in judge if isinstance(f, JointVelocityLimits))
        self.violation_kinds = {f.name: 0 for f in judge}
        self.min_margins: dict[str, float] = {}
        self.tracked = TrackedError()

    def _record(self, margins):
        for key, value in margins.items():
            if value < self.min_margins.get(key, math.inf):
                self.min_margins[key] = value

    def on_start(self, context):
        self.tracked.on_start(context)

    def on_tick(self, tick):
        self.tracked.on_tick(tick)
        st = CoupledState.build(self.world.kin_true, self.world.true_q())
        for f in self.judged:
            m = f.margin(st)
            if m < -VIOLATION_TOLERANCE:
                self.violation_kinds[f.name] += 1
            self._record(f.named_margins(st, m))
        lim, tol = self.speed, VIOLATION_TOLERANCE
        speed = np.append(self.world.arm.qd, self.world.cable_speed_mps)
        if np.any(speed > lim.upper_speed + tol) or np.any(speed < lim.lower_speed - tol):
            self.violation_kinds[lim.name] += 1
        spare = np.minimum(lim.upper_speed - speed, speed - lim.lower_speed)
        self._record(
            {
                f"{lim.name}_deg_s": float(np.rad2deg(spare[:6].min())),
                f"{lim.name}_cable_mm_s": float(spare[6] * 1e3),
            }
        )

    def on_end(self, outcome):
        del outcome


def scored_trial(scene, monkeypatch, batch_ticks: int, more_judges=()):
    """A short trial whose scorer judges in small batches, with the reference beside it."""
    monkeypatch.setattr(scoring, "BATCH_TICKS", batch_ticks)
    kin_true = scene.kinematics(default_cdm())
    extra = [*judge_fixtures(kin_true, scene), *more_judges]
    wp = paper_path("paper2", default_cdm())[:6]
    judge = [*paper_fixtures(kin_true, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis), *extra]
    trial = build_trial(wp, seed=5, scene=scene, parts=TrialParts(judge=extra))
    reference = ReferenceScorer(trial.world, judge)
    trial.runner.observers.append(reference)
    outcome = trial.runner.run()
    assert outcome.error is None and outcome.status.value == "completed"
    return trial.scorer, reference


@pytest.mark.slow
@pytest.mark.parametrize("batch_ticks", [37, 1024])
def test_the_batched_scorer_counts_and_minima_are_the_per_tick_ones(
    scene, monkeypatch, batch_ticks
):
    """Violations per kind and the smallest margins, exactly; the tight fixtures are violated."""
    scorer, reference = scored_trial(scene, monkeypatch, batch_ticks)
    assert scorer.violation_kinds == reference.violation_kinds
    assert list(scorer.min_margins) == list(reference.min_margins)
    assert scorer.min_margins == reference.min_margins
    for name in ("offset_rcm", "tight_cone", "deep_wall", "tip_plane", "tight_limits"):
        assert reference.violation_kinds[name] > 0, name
    assert reference.violation_kinds["rcm"] == 0


class HoveringRCM(RemoteCenterOfMotion):
    """A fixture whose margin hovers within 3e-10 of the violation threshold."""

    def margin(self, state):
        return -VIOLATION_TOLERANCE + 3e-10 * math.sin(1e6 * float(state.q[0]))


@pytest.mark.slow
def test_ticks_near_a_decision_are_judged_by_the_fixture_itself(scene, monkeypatch):
    """Batched margins off by less than the recheck band still give the exact results."""
    rng = np.random.default_rng(4)
    real = batch_margin

    def noisy(f):
        """Each batched margin off by up to 4e-10 (the hovering one too, now batched)."""
        if isinstance(f, HoveringRCM):

            def exact(s: TrueStates) -> np.ndarray:
                return -VIOLATION_TOLERANCE + 3e-10 * np.sin(1e6 * s.q[:, 0])

            batch = BatchMargin(exact)
        else:
            batch = real(f)
        if batch is None or batch.named is not None:
            return batch
        margins = batch.margins
        return BatchMargin(lambda s: margins(s) + rng.uniform(-4e-10, 4e-10, size=len(s.q)))

    monkeypatch.setattr(scoring, "batch_margin", noisy)
    hover = HoveringRCM(scene.p_rcm, radius_m=0.001, name="hovering")
    scorer, reference = scored_trial(scene, monkeypatch, 64, [hover])
    assert 0 < reference.violation_kinds["hovering"] < 745
    assert scorer.violation_kinds == reference.violation_kinds
    assert scorer.min_margins == reference.min_margins


@pytest.mark.parametrize("seed", [0, 1])
def test_batched_margins_agree_with_each_fixtures_own(scene, kin, seed):
    """Every paper fixture with a batched form: its margins within 1e-12, limits exactly."""
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    fixtures += judge_fixtures(kin, scene)
    states = [kin.state(q) for q in inserted_configs(scene, 50, seed)]
    batch = TrueStates(
        q=np.array([s.q for s in states]),
        p_base=np.array([s.p_base for s in states]),
        axis=np.array([s.axis for s in states]),
    )
    kinds = set()
    for f in fixtures:
        b = batch_margin(f)
        if b is None:
            continue
        kinds.add(type(f).__name__)
        own = np.array([f.margin(s) for s in states])
        np.testing.assert_allclose(b.margins(batch), own, rtol=0, atol=1e-12)
        if b.named is not None:
            assert np.array_equal(b.margins(batch), own)
            want: dict[str, float] = {}
            for s in states:
                for key, value in f.named_margins(s).items():
                    want[key] = min(want.get(key, math.inf), value)
            assert b.named(batch) == want
    assert kinds == {"RemoteCenterOfMotion", "InsertionCone", "VirtualWall", "JointPositionLimits"}


def test_a_simulated_tracker_noisier_than_the_fit_error_limit_is_refused_in_the_api():
    """No frame of a 1.5 mm tracker would be believed at a 1 mm limit: refused, naming both."""
    from tandem.errors import InvalidInputError
    from tandem.runtime.supervisor import SupervisorSettings
    from tandem.sim.devices import TrackerSimParameters
    from tandem.sim.experiment import ExperimentSettings
    from tandem.sim.world import SimDeviceSettings

    noisy = SimDeviceSettings(tracker=TrackerSimParameters(noise_rms_m=0.0015))
    with pytest.raises(InvalidInputError, match=r"noise_rms_m = 0\.0015 m.*fit_error_m = 0\.001"):
        ExperimentSettings(devices=noisy)
    unchecked = SupervisorSettings(tracker_max_fit_error_m=None, tip_jump_m=0.008)
    assert ExperimentSettings(devices=noisy, supervisor=unchecked).devices is noisy
