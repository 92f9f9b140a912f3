"""The adaptive feedback's estimators: tip filter, the cable's play, the CDM column; in closed loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimation_reference import ReferenceAdaptiveFeedback
from tandem.control import ControllerMode, JacobianMode
from tandem.control.estimation import (
    AdaptiveFeedback,
    AdaptiveSettings,
    CDMColumnEstimator,
    JacobianSettings,
    PlayEstimator,
    PlaySettings,
    TipFilter,
    TipFilterSettings,
)
from tandem.kinematics import default_cdm
from tandem.sim.experiment import ExperimentSettings, build_trial, run_trial
from tandem.sim.paths import paper_path
from tandem.sim.truth_cdm import TruthCDM, TruthCDMParameters
from tandem.sim.world import SimDeviceSettings


# -- the CDM column ------------------------------------------------------------------------------
def test_column_estimator_recovers_a_known_jacobian():
    """Windows of excited motion with tracker noise recover the true column from a wrong model."""
    rng = np.random.default_rng(0)
    c_true = np.array([2.4, 0.1, -1.1])
    c_model = np.array([2.0, 0.0, -0.8])  # 20 % off and turned
    noise = 0.00035 / np.sqrt(3.0)
    est = CDMColumnEstimator(noise_var_m2=noise**2)
    for _ in range(400):
        de = rng.uniform(1e-4, 3e-4) * rng.choice([-1.0, 1.0])
        y = c_true * de + rng.normal(scale=noise * np.sqrt(2.0), size=3)
        residual = y - est.column(c_model) * de
        est.observe(residual, de, c_model, dt=0.2)
    assert np.linalg.norm(est.column(c_model) - c_true) < 0.1
    assert est.updates == 400 and est.fallbacks == 0


def test_column_estimator_needs_excitation():
    """Below the least cable motion per window nothing is learned (noise would dominate)."""
    est = CDMColumnEstimator(JacobianSettings(min_cable_m=3e-5), noise_var_m2=1e-8)
    c = np.array([2.0, 0.0, -1.0])
    assert not est.observe(np.array([1e-3, 0.0, 0.0]), 1e-5, c, dt=0.2)
    assert est.skipped_no_excitation == 1 and np.all(est.delta == 0.0)
    assert est.observe(np.array([1e-4, 0.0, 0.0]), 1e-4, c, dt=0.2)
    assert est.delta[0] > 0.0


def test_column_estimator_falls_back_on_inconsistent_data():
    """Residuals far beyond the noise model make the estimate fall back to the model."""
    rng = np.random.default_rng(1)
    est = CDMColumnEstimator(noise_var_m2=(0.0002) ** 2)
    c = np.array([2.0, 0.0, -1.0])
    for _ in range(200):
        est.observe(rng.normal(scale=0.01, size=3), 2e-4, c, dt=0.2)  # 10 mm: not a CDM
    assert est.fallbacks >= 1
    assert np.linalg.norm(est.delta) <= 0.5 * np.linalg.norm(c) + 1e-12  # bounded meanwhile


def test_column_estimate_stays_within_its_bound():
    """However consistent the data, the correction never exceeds its bound of the model column."""
    est = CDMColumnEstimator(JacobianSettings(max_fraction=0.3), noise_var_m2=1e-8)
    c = np.array([1.0, 0.0, 0.0])
    for _ in range(50):  # the data say 1.6 c: beyond the bound
        est.observe(1.6 * c * 2e-4 - est.column(c) * 2e-4, 2e-4, c, dt=0.2)
    assert np.linalg.norm(est.delta) == pytest.approx(0.3, rel=1e-9)
    assert est.bounded > 0


# -- the play ------------------------------------------------------------------------------------
@pytest.mark.parametrize("width", [0.00015, 0.0003, 0.0006])
def test_play_estimator_identifies_a_known_dead_band(width):
    """Offsets of a cable behind a play of known width, with noise, give that width back."""
    rng = np.random.default_rng(2)
    truth = TruthCDM(TruthCDMParameters(backlash_m=width))
    play = PlayEstimator(PlaySettings())
    t = np.arange(0.0, 120.0, 1 / 60)
    motor = 0.003 + 0.0008 * np.sin(2 * np.pi * t / 8.0)
    truth.reset(motor[0])
    model_error = 0.00005  # the same whichever way the cable goes
    for m in motor:
        truth.actuate(float(m))
        play.step(float(m))
        offset = truth._effective - m + model_error + rng.normal(scale=0.00004)
        play.observe(float(offset), float(m), 1 / 60)
    assert play.width_m == pytest.approx(width, abs=0.03e-3)


def test_play_crossing_moves_the_effective_length_only_after_the_play():
    """Reversing the motor leaves the effective length where it was until the play is crossed."""
    play = PlayEstimator(PlaySettings(known_width_m=0.0004))
    play.reset(0.003)
    for m in np.linspace(0.003, 0.0035, 20):  # pulling: taken up on the pull side
        play.step(float(m))
    assert play.side == 1 and play.effective_m == pytest.approx(0.0035 - 0.0002)
    for m in np.linspace(0.0035, 0.0032, 20):  # releasing by 0.3 mm: still inside the play
        play.step(float(m))
    assert play.side == 0 and play.effective_m == pytest.approx(0.0033)
    assert play.crossing_target() == pytest.approx(0.0031)
    for m in np.linspace(0.0032, 0.0029, 20):  # past it: taken up on the release side
        play.step(float(m))
    assert play.side == -1 and play.effective_m == pytest.approx(0.0031)


# -- the tip filter ------------------------------------------------------------------------------
def test_tip_filter_compensates_the_tracker_latency():
    """A tip moving at 2 mm/s seen 30 ms late: the naive reading lags 60 µm, the filter does not."""
    rng = np.random.default_rng(3)
    f = TipFilter(TipFilterSettings(measurement_noise_m=0.00035))
    v = np.array([0.002, 0.0, 0.0])
    dt, latency = 0.008, 0.03
    naive, filtered = [], []
    for k in range(1, 3000):
        t = k * dt
        f.predict(t, v * dt)  # the model knows the motion
        if k % 2 == 0 and t > latency:
            capture = t - latency
            z = v * capture + rng.normal(scale=0.00035 / np.sqrt(3), size=3)
            f.update(capture, z)
            naive.append(z[0] - v[0] * t)
        if f.p is not None and k > 500:
            filtered.append(f.p[0] - v[0] * t)
    assert np.mean(naive) == pytest.approx(-0.002 * latency, abs=1e-5)  # the lag
    assert abs(np.mean(filtered)) < 1e-5
    assert np.std(filtered) < 0.3 * np.std(naive)


def test_tip_filter_rejects_an_outlier_and_recovers_from_a_jump():
    """One wild frame is rejected; a lasting jump (the model was wrong) is taken after three."""
    f = TipFilter()
    for k in range(1, 200):
        f.predict(k * 0.008, np.zeros(3))
        if k % 2 == 0:
            f.update(k * 0.008, np.zeros(3))
    assert not f.update(1.6, np.array([0.01, 0.0, 0.0]))  # 10 mm off: an outlier
    assert f.rejected == 1 and np.linalg.norm(f.p) < 1e-6
    for _ in range(3):
        f.update(1.6, np.array([0.01, 0.0, 0.0]))
    assert f.p[0] == pytest.approx(0.01, abs=1e-6)


# -- closed loop ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def adaptive_run(scene):
    """A whole adaptive trial on paper2 with the paper's pure controller, and its estimates."""
    wp = paper_path("paper2", default_cdm())
    settings = ExperimentSettings(mode=ControllerMode.PAPER, jacobian=JacobianMode.ADAPTIVE)
    trial = build_trial(wp, seed=21, scene=scene, settings=settings)
    est, raw, truth = [], [], []
    R, t = np.linalg.inv(scene.T_base_cup)[:3, :3], np.linalg.inv(scene.T_base_cup)[:3, 3]

    class Probe:
        def on_start(self, context):
            pass

        def on_end(self, outcome):
            pass

        def on_tick(self, tick):
            if tick.step.tip_estimate is None or getattr(tick.step.goal, "index", 0) < 1:
                return
            est.append(R @ tick.step.tip_estimate + t)
            raw.append(R @ tick.marker_base + t)
            truth.append(trial.scorer.true_tip_cup)

    trial.runner.observers.append(Probe())
    outcome = trial.runner.run()
    return trial, outcome, np.array(est), np.array(raw), np.array(truth)


def test_an_adaptive_run_completes_without_violations(adaptive_run):
    """Every waypoint, zero true violations, the play found, the fixtures still active."""
    trial, outcome, *_ = adaptive_run
    assert outcome.status.value == "completed"
    assert outcome.waypoints_reached == outcome.waypoints_total
    assert sum(trial.scorer.violation_kinds.values()) == 0
    assert trial.runner.feedback.play.width_m == pytest.approx(0.0004, abs=0.05e-3)
    assert trial.scorer.active_ticks["rcm"] > 1000  # the pure controller leans on the RCM


def test_the_tip_estimate_is_closer_to_the_truth_than_the_raw_marker(adaptive_run):
    """The filtered tip is at least twice as close to the true tip as each raw tracker reading."""
    _, _, est, raw, truth = adaptive_run
    ok = np.all(np.isfinite(raw), axis=1)
    err_est = np.sqrt(np.mean(np.sum((est - truth) ** 2, axis=1)))
    err_raw = np.sqrt(np.mean(np.sum((raw[ok] - truth[ok]) ** 2, axis=1)))
    assert err_est < 0.5 * err_raw
    assert err_est < 0.0002


def test_adaptive_beats_static_on_the_same_seed(scene):
    """The same truth, noise and seed: adaptive's true mean and max below static's."""
    wp = paper_path("paper1", default_cdm())[:40]
    results = {}
    for mode in (JacobianMode.STATIC, JacobianMode.ADAPTIVE):
        s = ExperimentSettings(jacobian=mode)
        results[mode] = run_trial("p", wp, seed=13, scene=scene, settings=s).summary()
    a, b = results[JacobianMode.STATIC], results[JacobianMode.ADAPTIVE]
    assert b["constraint_violations"] == 0 and b["waypoints_reached"] == b["waypoints_total"]
    assert b["true_mean_error_mm"] < 0.5 * a["true_mean_error_mm"]
    assert b["true_max_error_mm"] < a["true_max_error_mm"]
    # Each record says what the estimators found (static: none) and how far the offset moved.
    assert a["adaptive"] is None
    found = b["adaptive"]
    assert 0.0 < found["play_width_mm"] < 1.0 and not found["play_at_bound"]
    assert found["filter_updates"] > 10 * max(found["filter_rejected"], 1)
    assert 0.0 < b["max_tip_drift_mm"] < 6.0 and 0.0 < a["max_tip_drift_mm"] < 6.0


def test_a_smaller_play_is_identified_in_closed_loop(scene):
    """With 0.2 mm of backlash in the simulated cable the adaptive feedback finds 0.2 mm."""
    wp = paper_path("paper2", default_cdm())[:45]
    devices = dataclasses.replace(SimDeviceSettings(), truth=TruthCDMParameters(backlash_m=0.0002))
    s = ExperimentSettings(jacobian=JacobianMode.ADAPTIVE, devices=devices)
    trial = build_trial(wp, seed=4, scene=scene, settings=s)
    trial.runner.run()
    assert trial.runner.feedback.play.width_m == pytest.approx(0.0002, abs=0.05e-3)


# -- the fast implementation against the reference -----------------------------------------------
def _estimator_inputs(kin, scene, seed: int, n_ticks: int = 2500) -> list[tuple]:
    """``AdaptiveFeedback.estimate`` arguments over a synthetic open-loop run.

    The motor pulls and releases (reversals every second or so) behind a 0.4 mm play; the true
    tip lies on a CDM 20 % longer than the model's, so the column is wrong; the arm sways. A
    tracker frame every second tick (8 ms ticks), captured 30 ms earlier, 0.2 mm noise; runs of
    lost frames (NaN), single outliers (10 mm), and no marker at all for the first ticks.
    """
    rng = np.random.default_rng(seed)
    dt, latency, width = 0.008, 0.03, 0.0004
    q0 = np.array(scene.q_home)
    sway = rng.uniform(0.2, 1.0, size=6)
    e, truth, out = None, [], []
    frame, marker, marker_time, lost_for = 0, None, 0.0, 0
    for k in range(n_ticks):
        t = k * dt
        m = 0.0026 + 0.0012 * np.sin(2 * np.pi * t / 2.5) + 0.0003 * np.sin(2 * np.pi * 1.7 * t)
        e = m - width / 2 if e is None else min(max(e, m - width / 2), m + width / 2)
        q = q0.copy()
        q[:6] += 0.01 * np.sin(sway * t)
        q[6] = m
        qe = q.copy()
        qe[6] = e
        st_e = kin.state(qe)
        truth.append(st_e.p_base + 1.2 * (st_e.p_tip - st_e.p_base))
        if k >= 5 and k % 2 == 0:
            frame += 1
            marker_time = t - latency
            z = truth[max(k - round(latency / dt), 0)] + rng.normal(
                scale=0.0002 / np.sqrt(3), size=3
            )
            if lost_for > 0:
                lost_for -= 1
                z = np.full(3, np.nan)
            elif rng.random() < 0.01:
                lost_for = int(rng.integers(1, 20))
            elif rng.random() < 0.01:
                z = z + np.array([0.01, 0.0, 0.0])
            marker = z
        out.append((kin.state(q), t, marker, frame, marker_time, dt))
    return out


@pytest.mark.parametrize(
    "settings",
    [
        AdaptiveSettings(play=PlaySettings(min_samples=10)),
        AdaptiveSettings(play=PlaySettings(known_width_m=0.0004), window_s=0.1),
        AdaptiveSettings(),
    ],
    ids=["identified-play", "known-play", "defaults"],
)
@pytest.mark.parametrize("seed", [0, 1])
def test_the_fast_estimator_gives_the_reference_outputs(kin, scene, settings, seed):
    """Every tick's tip, column, prior and crossing, and the final estimates, equal the frozen copy's.

    The run must reach every branch the speed-ups touched: crossings, column corrections,
    lost frames, outliers, the play's identification.
    """
    inputs = _estimator_inputs(kin, scene, seed)
    fast, ref = AdaptiveFeedback(settings), ReferenceAdaptiveFeedback(settings)
    for args in inputs:
        a, b = fast.estimate(*args), ref.estimate(*args)
        assert a.crossing == b.crossing
        for x, y in ((a.tip, b.tip), (a.column, b.column), (a.prior, b.prior)):
            assert (x is None) == (y is None)
            if x is not None:
                assert x.shape == y.shape and np.abs(x - y).max() <= 1e-12
    assert fast.crossing_ticks == ref.crossing_ticks > 0
    assert fast.jacobian.updates == ref.jacobian.updates > 0
    assert np.abs(fast.jacobian.delta - ref.jacobian.delta).max() <= 1e-12
    assert fast.filter.rejected == ref.filter.rejected > 0
    assert fast.filter.updates == ref.filter.updates
    assert pytest.approx(ref.filter.P, rel=1e-12) == fast.filter.P
    assert fast.play.width_m == pytest.approx(ref.play.width_m, abs=1e-15)
    assert fast.play.width_m > 0.0002  # found (or given)
    assert fast.play.effective_m == pytest.approx(ref.play.effective_m, abs=1e-15)
    assert fast.play.samples == ref.play.samples


def test_a_play_estimate_held_at_its_bound_says_so(scene):
    """The true play (0.4 mm) wider than ``max_width_m`` (0.3 mm): the record says at bound.

    The width is taken only when it changes by 1 µm, so the estimate sat 0.9 µm under the bound
    and ``play_at_bound`` read False (an independent review).
    """
    from tandem.control.estimation.adaptive import AdaptiveSettings
    from tandem.control.estimation.backlash import PlaySettings

    wp = paper_path("paper2", default_cdm())
    adaptive = AdaptiveSettings(play=PlaySettings(max_width_m=0.0003))
    s = ExperimentSettings(jacobian=JacobianMode.ADAPTIVE, adaptive=adaptive)
    found = run_trial("p", wp, seed=0, scene=scene, settings=s).summary()["adaptive"]
    assert found["play_width_mm"] == pytest.approx(0.3, abs=1e-3) and found["play_at_bound"]
