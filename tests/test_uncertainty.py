"""The calibrations' uncertainties against the simulator's truth: the stated regions cover it.

The fixtures are tightened by margins computed from these covariances (``calibration.
uncertainty``), so the safety claim "the true fixture holds with the stated confidence" rests on
them. Each test draws many simulated calibrations and checks the share of seeds whose true error
lies inside the stated region with a binomial test: a covariance that is too small (the margins
too thin) fails.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import binomtest, chi2, f, t

from conftest import ONE_AXIS_PIVOT, one_axis_pivot_poses
from tandem.calibration import PivotMethod, pivot_calibration
from tandem.calibration.uncertainty import (
    MIN_DOF,
    MIN_HANDEYE_POSES,
    MIN_PIVOT_POSES,
    MIN_SPHERE_PIVOT_POSES,
    CalibrationUncertainty,
    handeye_dof,
    pivot_covariance,
    pivot_dof,
)
from tandem.errors import InvalidInputError
from tandem.kinematics.transforms import invert
from tandem.sim.calibrated import calibrate_setup
from tandem.sim.calibration_data import CalibrationDataParameters, pivot_poses
from tandem.sim.lesion import synthetic_lesion
from tandem.sim.scene import Scene

CONFIDENCE = 0.9
ALPHA = 1e-3


def covered_at_least(hits: int, n: int, rate: float) -> bool:
    """Not significantly below ``rate`` (one-sided binomial test at ``ALPHA``)."""
    return bool(binomtest(hits, n, rate, alternative="less").pvalue >= ALPHA)


def test_pivot_covariance_is_calibrated(scene: Scene) -> None:
    """The pivot's 90 % ellipsoid holds the true pivot on 90 % of seeds: not fewer, not more."""
    T = invert(scene.T_base_ref)
    truth = T[:3, :3] @ scene.p_rcm + T[:3, 3]
    n, d2 = 200, []
    for seed in range(n):
        poses = pivot_poses(scene, np.random.default_rng(seed))
        r = pivot_calibration(poses)
        C = pivot_covariance(poses[r.inliers], r.tip_offset, r.pivot_point)
        e = r.pivot_point - truth
        d2.append(float(e @ np.linalg.solve(C, e)))
    hits = int(np.sum(np.array(d2) <= chi2.ppf(CONFIDENCE, 3)))
    assert binomtest(hits, n, CONFIDENCE).pvalue >= ALPHA, hits  # two-sided: neither too wide
    assert np.mean(d2) == pytest.approx(3.0, rel=0.25)  # E[χ²₃] = 3


@pytest.mark.filterwarnings("ignore::tandem.calibration.exceptions.PoorFitWarning")
def test_the_sphere_fits_covariance_is_its_own(scene: Scene) -> None:
    """The sphere fit's covariance holds its true pivot at the stated rate.

    ``--method sphere`` once wrote the one-step fit's covariance: the true pivot lay outside the
    stated 90 % region on 83 % of seeds (the sphere's centre is several times less certain along
    the tool's mean direction), and the fixtures tightened by it were too loose. With an estimated variance (ν = n − 4) the region is Hotelling's; it holds at the stated rate.
    """
    T = invert(scene.T_base_ref)
    truth = T[:3, :3] @ scene.p_rcm + T[:3, 3]
    n, hits = 200, 0
    nu = pivot_dof(20, PivotMethod.SPHERE)
    bound = 3 * nu / (nu - 2) * f.ppf(CONFIDENCE, 3, nu - 2)
    for seed in range(n):
        poses = pivot_poses(scene, np.random.default_rng(seed))
        r = pivot_calibration(poses, PivotMethod.SPHERE)
        C = pivot_covariance(poses, r.tip_offset, r.pivot_point, PivotMethod.SPHERE)
        e = r.pivot_point - truth
        hits += int(e @ np.linalg.solve(C, e) <= bound)
    assert covered_at_least(hits, n, CONFIDENCE), hits
    assert pivot_dof(MIN_SPHERE_PIVOT_POSES, PivotMethod.SPHERE) == MIN_DOF


@pytest.mark.parametrize("axis", [(0.0, 0.0, 1.0), (1.0, 0.0, 0.0)])
def test_a_sphere_fit_of_one_axis_poses_is_not_taken_as_certain(axis) -> None:
    """Poses turned about one axis, with 0.05° of rotation noise: not taken as certain.

    The rank check passes them, and the sphere fitted the clustered tool origins with a 1σ of
    0.05 mm, 160 mm off, with no warning. Its covariance is never below the one-step fit's of the same poses (which finds them
    undetermined: tens of millimetres).
    """
    T = one_axis_pivot_poses(axis)
    r = pivot_calibration(T, PivotMethod.SPHERE)
    C = pivot_covariance(T, r.tip_offset, r.pivot_point, PivotMethod.SPHERE)
    assert np.sqrt(np.linalg.eigvalsh(C)[-1]) > 0.01
    e = r.pivot_point - ONE_AXIS_PIVOT
    assert e @ np.linalg.solve(C, e) < 100  # within 10σ (it was 3,000σ)


@pytest.fixture(scope="module")
def setups(scene: Scene) -> list[tuple[np.ndarray, np.ndarray, object, np.ndarray, float]]:
    """Per seed: the errors of p_RCM and of the entry axis in the CDM base frame, and margins.

    The CDM calibration run is skipped (the true CDM model is used), since it costs seconds per
    seed; the straight length's uncertainty is then zero on both sides.
    """
    model = scene.kinematics(None).cdm
    q = np.asarray(scene.q_home)
    out = []
    for seed in range(40):
        cal = calibrate_setup(scene, seed=seed, cdm=model).calibration
        believed = invert(cal.kinematics(scene.arm_name).state(q).T_base_cdmbase)
        true = invert(scene.kinematics(model).state(q).T_base_cdmbase)
        e_p = (believed[:3, :3] @ cal.p_rcm + believed[:3, 3]) - (
            true[:3, :3] @ scene.p_rcm + true[:3, 3]
        )
        e_a = believed[:3, :3] @ cal.entry_axis - true[:3, :3] @ scene.entry_axis
        # A lesion's vertices (cup frame): where the controller believes them against the truth,
        # relative to the CDM base, each within the calibration's 3-D point margin?
        e_v = np.linalg.norm(
            _in(believed, cal.base_from_cup(VERTICES)) - _in(true, _base_from(scene, VERTICES)),
            axis=1,
        )
        margins = cal.margins(CONFIDENCE)
        out.append((e_p, e_a, margins, e_v, margins.lesion_m))
    return out


#: Vertices of the synthetic lesion (cup frame [m], p_RCM its origin): the farthest one from
#: p_RCM, the nearest and one between.
_LESION = synthetic_lesion(0).vertices_m
_ORDER = np.argsort(np.linalg.norm(_LESION, axis=1))
VERTICES = _LESION[[_ORDER[-1], _ORDER[0], _ORDER[len(_ORDER) // 2]]]


def _in(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def _base_from(scene: Scene, points_cup: np.ndarray) -> np.ndarray:
    return _in(np.asarray(scene.T_base_cup), points_cup)


def test_lesion_margin_covers_each_vertex(
    setups: list[tuple[np.ndarray, np.ndarray, object, np.ndarray, float]],
    scene: Scene,
) -> None:
    """A lesion vertex's true error (relative to the CDM) lies within the lesion's margin.

    The margin is the larger of the RCM and wall margins; the vertices farthest from p_RCM also
    carry the entry axis' tilt (45 mm away here): each is covered at the stated rate.
    """
    for k in range(VERTICES.shape[0]):
        hits = sum(e_v[k] <= m_v for *_, e_v, m_v in setups)
        assert covered_at_least(int(hits), len(setups), CONFIDENCE), (k, hits)
    thin = sum(e_v.max() <= m_v / 3.0 for *_, e_v, m_v in setups)
    assert not covered_at_least(int(thin), len(setups), CONFIDENCE), thin  # the test has power


def test_rcm_margin_covers_the_true_offset(
    setups: list[tuple[np.ndarray, np.ndarray, object, np.ndarray, float]],
) -> None:
    hits = sum(np.linalg.norm(e[:2]) <= m.rcm_m for e, _, m, *_ in setups)  # type: ignore[attr-defined]
    assert covered_at_least(int(hits), len(setups), CONFIDENCE), hits


def test_wall_margin_covers_the_true_depth(
    setups: list[tuple[np.ndarray, np.ndarray, object, np.ndarray, float]],
) -> None:
    # The base's depth past p_RCM is -z of p_RCM in the base frame; the wall is one-sided: the
    # danger is a true depth shallower than believed, i.e. -e_z > 0.
    hits = sum(-e[2] <= m.wall_m for e, _, m, *_ in setups)  # type: ignore[attr-defined]
    assert covered_at_least(int(hits), len(setups), CONFIDENCE), hits


def test_cone_margin_covers_the_true_tilt(
    setups: list[tuple[np.ndarray, np.ndarray, object, np.ndarray, float]],
) -> None:
    hits = sum(np.linalg.norm(a[:2]) <= m.cone_rad for _, a, m, *_ in setups)  # type: ignore[attr-defined]
    assert covered_at_least(int(hits), len(setups), CONFIDENCE), hits


def test_thinner_margins_would_be_caught(
    setups: list[tuple[np.ndarray, np.ndarray, object, np.ndarray, float]],
) -> None:
    """The test has power: margins at a third of their size fail the same coverage check."""
    hits = sum(np.linalg.norm(e[:2]) <= m.rcm_m / 3.0 for e, _, m, *_ in setups)  # type: ignore[attr-defined]
    assert not covered_at_least(int(hits), len(setups), CONFIDENCE), hits


def test_with_an_estimated_variance_the_margins_still_cover_at_the_stated_rate() -> None:
    """A 2-D error whose variance is estimated from ν residuals: Hotelling's radius covers.

    The Gaussian radius √χ²₂(c) takes the estimate for the truth, so with ν = 12 (four hand-eye
    pose pairs) it covers measurably less than c; the margins use √(2 F₂,ν(c)).
    """
    rng = np.random.default_rng(7)
    n, nu, sigma = 20_000, 12, 1e-4
    errors = rng.normal(0.0, sigma, size=(n, 2))
    s2 = sigma**2 * rng.chisquare(nu, size=n) / nu  # each draw's estimated variance
    radius = np.linalg.norm(errors, axis=1)
    hits, gaussian_hits = 0, 0
    for i in range(0, n, 2000):  # the margins as CalibrationUncertainty states them
        for j in range(i, i + 2000):
            cov = np.eye(2) * s2[j]
            u = CalibrationUncertainty(cov, float(np.sqrt(s2[j])), cov, dof=nu)
            g = CalibrationUncertainty(cov, float(np.sqrt(s2[j])), cov)
            hits += radius[j] <= u.margins(CONFIDENCE).rcm_m
            gaussian_hits += radius[j] <= g.margins(CONFIDENCE).rcm_m
    assert binomtest(hits, n, CONFIDENCE).pvalue >= ALPHA, hits
    assert binomtest(gaussian_hits, n, CONFIDENCE, alternative="less").pvalue < ALPHA


def test_the_margins_quantiles_and_the_fewest_poses() -> None:
    """Student and F quantiles with ν; Gaussian ones without (and in the limit); too few is refused."""
    cov = np.diag([4e-8, 1e-8])
    u = CalibrationUncertainty(cov, 1e-4, cov, dof=12)
    m = u.margins(0.999)
    assert m.rcm_m == pytest.approx(np.sqrt(2 * f.ppf(0.999, 2, 12)) * 2e-4, rel=1e-12)
    assert m.wall_m == pytest.approx(t.ppf(0.999, 12) * 1e-4, rel=1e-12)
    known = CalibrationUncertainty(cov, 1e-4, cov).margins(0.999)
    assert known.rcm_m == pytest.approx(np.sqrt(chi2.ppf(0.999, 2)) * 2e-4, rel=1e-12)
    many = CalibrationUncertainty(cov, 1e-4, cov, dof=1e7).margins(0.999)
    assert many.rcm_m == pytest.approx(known.rcm_m, rel=1e-5)
    assert handeye_dof(MIN_HANDEYE_POSES) == pivot_dof(MIN_PIVOT_POSES) == MIN_DOF
    with pytest.raises(InvalidInputError, match=r"6 degrees of freedom, too few.*4 hand-eye pose"):
        CalibrationUncertainty(cov, 1e-4, cov, dof=handeye_dof(3))


def test_a_simulated_calibration_counts_its_poses(scene: Scene) -> None:
    """The simulated calibration's margins use the smaller of its two residual dofs."""
    model = scene.kinematics(None).cdm
    data = CalibrationDataParameters(handeye_poses=5)
    u = calibrate_setup(scene, seed=3, cdm=model, data=data).calibration.uncertainty
    assert u is not None and u.dof == handeye_dof(5)  # 18, below the pivot's 20 poses' 54


@pytest.mark.parametrize(
    ("offset_sd_m", "depth_sd_m", "tilt_sd_rad"),
    [(6e-4, 1e-4, 1e-4), (1e-4, 1e-4, 0.06), (1e-4, 3e-3, 1e-4)],
    ids=["rcm", "cone", "wall"],
)
def test_a_too_uncertain_calibration_is_refused_before_anything_moves(
    scene: Scene, offset_sd_m: float, depth_sd_m: float, tilt_sd_rad: float
) -> None:
    """Margins that leave no RCM, no cone, or no room between the wall and the base's reach.

    A wall moved in past the CDM base's 10 mm reach (3 mm SD of depth: 9.6 mm of margin) was
    not refused: the start pose broke it, and the refusal blamed fixtures.arm_speed_scale.
    """
    from tandem.sim.experiment import build_trial, true_calibration
    from tandem.sim.paths import paper_path

    cdm = scene.kinematics(None).cdm
    u = CalibrationUncertainty(
        np.eye(2) * offset_sd_m**2, depth_sd_m, np.eye(2) * tilt_sd_rad**2, dof=54
    )
    cal = dataclasses.replace(true_calibration(scene, cdm), uncertainty=u)
    with pytest.raises(InvalidInputError, match=r"too uncertain for the fixtures.*recalibrate"):
        build_trial(paper_path("paper2", cdm)[:3], seed=0, scene=scene, calibration=cal)


def test_a_calibration_that_leaves_too_little_rcm_is_named_in_the_refusal(scene: Scene) -> None:
    """An RCM margin that leaves 0.03 mm of the 2 mm: no step holds it, and the refusal says so.

    It was refused as a matter of fixtures.arm_speed_scale and run.rate_hz alone (a simulated
    calibration with 0.7 mm of tracker noise, seed 40, left 0.035 mm), which no change of theirs
    within reason fixes; the calibration's share is named now.
    """
    from tandem.sim.experiment import build_trial, true_calibration
    from tandem.sim.paths import paper_path

    cdm = scene.kinematics(None).cdm
    unit = CalibrationUncertainty(np.eye(2) * 1e-8, 1e-4, np.eye(2) * 1e-8, dof=54)
    sd = 1e-4 * 1.97e-3 / unit.margins(0.999).rcm_m  # the RCM margin: 1.97 of its 2 mm
    u = CalibrationUncertainty(np.eye(2) * sd**2, 1e-4, np.eye(2) * 1e-8, dof=54)
    cal = dataclasses.replace(true_calibration(scene, cdm), uncertainty=u)
    with pytest.raises(
        InvalidInputError,
        match=r"arm_speed_scale.*calibration's uncertainty took too much.*"
        r"leaves 0\.030 mm of the 2 mm RCM radius.*recalibrate with more poses or lower "
        r"calibration\.confidence; nothing moved",
    ):
        build_trial(paper_path("paper2", cdm)[:3], seed=0, scene=scene, calibration=cal)


def test_the_too_uncertain_refusal_shows_the_confidence_as_given() -> None:
    """A confidence of 0.99999999999 read "at 1 confidence", and blamed the poses alone."""
    from tandem.control import FixtureSettings

    cov = np.eye(2) * 9e-8  # 0.3 mm: 1.2 mm of margin at 0.999, 2.8 mm at 0.99999999999
    margins = CalibrationUncertainty(cov, 1e-4, cov * 1e-2, dof=54).margins(0.99999999999)
    with pytest.raises(
        InvalidInputError,
        match=r"at calibration\.confidence = 0\.99999999999 it needs .*more poses or lower "
        r"calibration\.confidence",
    ):
        FixtureSettings(calibration_confidence=0.99999999999).tightened(margins)


def test_the_pivot_covariance_covers_orientation_noise_along_the_tool_axis(scene):
    """The pivot's variance along the tool's axis is not understated under orientation noise.

    Orientation noise times the 160 mm tip offset: one variance for every residual gave a mean
    z^2 of 1.65 along the axis, where 1 is honest (a review found 1.75). The pose-clustered
    sandwich bounds it: the mean squared standardised error there is near 1 or below.
    """
    p = CalibrationDataParameters(
        noise_rms_m=0.0001, rotation_noise_rms_rad=float(np.deg2rad(0.25))
    )
    T_ref_base = invert(scene.T_base_ref)
    truth = T_ref_base[:3, :3] @ scene.p_rcm + T_ref_base[:3, 3]
    z2 = []
    for seed in range(300):
        T = pivot_poses(scene, np.random.default_rng(seed), p)
        r = pivot_calibration(T)
        C = pivot_covariance(T, r.tip_offset, r.pivot_point, r.method)
        axis = T[:, :3, 2].mean(axis=0)
        axis /= np.linalg.norm(axis)
        z2.append(float((r.pivot_point - truth) @ axis) ** 2 / float(axis @ C @ axis))
    assert np.mean(z2) < 1.3, np.mean(z2)


def test_the_handeye_covariance_covers_the_pose_clustered_sandwich(scene, monkeypatch):
    """The hand-eye covariance is at least the equal-variance estimate, and larger somewhere.

    Each pose pair's six residuals share its errors: the sandwich clustered by pose widens the
    estimate along some direction. (The equal-variance estimate alone let a review's Monte
    Carlo exceed the wall's 99.9 % margin 4 times in 1000 and the cone's twice, where about 2
    and 1 are expected; with the sandwich, 2 and 0.)
    """
    from tandem.calibration import hand_eye
    from tandem.calibration import uncertainty as u
    from tandem.sim.calibration_data import handeye_poses

    p = CalibrationDataParameters(rotation_noise_rms_rad=float(np.deg2rad(0.3)))
    A, B = handeye_poses(scene, np.random.default_rng(2), p)
    r = hand_eye(A, B)
    C = u.handeye_covariance(A, B, r.T_flange_jig, r.T_ref_base)
    monkeypatch.setattr(u, "_covering", lambda alike, sandwich: alike)
    alike = u.handeye_covariance(A, B, r.T_flange_jig, r.T_ref_base)
    extra = np.linalg.eigvalsh(C - alike)
    assert extra[0] > -1e-12 * np.abs(C).max()  # at least the equal-variance estimate
    assert extra[-1] > 0.05 * np.linalg.eigvalsh(alike)[-1]  # and wider along some direction
