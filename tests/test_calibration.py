"""Calibration: accuracy over many seeds, agreement with independent solutions, bad input."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import binomtest

from conftest import one_axis_pivot_poses
from tandem.calibration import (
    HandEyeMethod,
    PivotMethod,
    fit_cdm,
    hand_eye,
    pivot_calibration,
    read_poses_csv,
    write_poses_csv,
)
from tandem.calibration.cdm_fit import read_samples_csv, write_samples_csv
from tandem.calibration.exceptions import CalibrationInputError, GrossFitError
from tandem.calibration.pivot import PoorFitWarning
from tandem.calibration.poses import SkippedRowsWarning
from tandem.cli.main import main
from tandem.kinematics import CDMModel, CDMParameters
from tandem.kinematics.transforms import invert, make_transform, rotation_angle
from tandem.sim.calibration_data import cdm_samples, handeye_poses, pivot_poses

SEEDS = range(40)
#: A claimed success rate is refused when the seeds make it this unlikely (one-sided binomial).
ALPHA = 0.01


def assert_rate(successes: int, n: int, claimed: float, *, at_least: bool = True) -> None:
    """The seeds are consistent with a success rate >= (or <=) ``claimed`` at level ``ALPHA``.

    A statistical bound, not a threshold set at the measured share: the test fails only when
    the observed count is improbable (p < ALPHA) under the claimed rate.
    """
    test = binomtest(int(successes), n, claimed, alternative="less" if at_least else "greater")
    assert test.pvalue >= ALPHA, (
        f"{successes} of {n} ({successes / n:.0%}) is inconsistent with a rate "
        f"{'>=' if at_least else '<='} {claimed:.0%} (p = {test.pvalue:.2g})"
    )


def true_pivot(scene):
    T = invert(scene.T_base_ref)
    return T[:3, :3] @ scene.p_rcm + T[:3, 3]


def independent_one_step(T):
    """Yaniv's one-step solution through the normal equations (a second implementation)."""
    M = np.zeros((6, 6))
    v = np.zeros(6)
    for Ti in T:
        A = np.hstack([Ti[:3, :3], -np.eye(3)])
        M += A.T @ A
        v += A.T @ (-Ti[:3, 3])
    return np.linalg.solve(M, v)


def test_pivot_accuracy_over_seeds(scene):
    """20 poses over ±30° at 0.35 mm: the pivot within 0.6 mm with probability ≥ 90 %; = one-step."""
    truth = true_pivot(scene)
    ok = 0
    for seed in SEEDS:
        T = pivot_poses(scene, np.random.default_rng(seed))
        r = pivot_calibration(T, PivotMethod.AOS)
        ok += np.linalg.norm(r.pivot_point - truth) < 0.0006
        x = independent_one_step(T)
        assert np.linalg.norm(r.pivot_point - x[3:]) < 1e-5  # 0.01 mm
        assert np.linalg.norm(r.tip_offset - x[:3]) < 1e-5
    assert_rate(ok, len(SEEDS), 0.9)


def test_two_step_and_sphere_find_the_pivot_without_noise(scene):
    """Every method recovers the exact pivot and tip from noise-free poses."""
    from tandem.sim.calibration_data import CalibrationDataParameters

    exact = CalibrationDataParameters(noise_rms_m=0.0, rotation_noise_rms_rad=0.0)
    T = pivot_poses(scene, np.random.default_rng(0), exact)
    for m in PivotMethod:
        r = pivot_calibration(T, m)
        assert np.linalg.norm(r.pivot_point - true_pivot(scene)) < 1e-9
        assert r.tip_offset == pytest.approx([0.0, 0.0, -0.160], abs=1e-9)
        assert r.rms_m < 1e-9


def test_ransac_rejects_gross_outliers(scene):
    """With 3 of 20 poses off by centimetres, RANSAC finds the 17 good ones.

    Its answer then equals the one-step solution on the clean poses (so it keeps the accuracy the
    17 good poses allow: ≈ 86 % of seeds within 0.6 mm, against 94 % for 20 good poses), while
    the plain one-step solution on all 20 is ruined.
    """
    truth = true_pivot(scene)
    same = ok = bad_aos = 0
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        T = pivot_poses(scene, rng)
        outliers = rng.choice(len(T), 3, replace=False)
        for i in outliers:
            T[i, :3, 3] += rng.normal(scale=0.02, size=3)
        clean = np.ones(len(T), dtype=bool)
        clean[outliers] = False
        r = pivot_calibration(T, PivotMethod.RANSAC, seed=seed)
        oracle = pivot_calibration(T[clean])
        same += np.linalg.norm(r.pivot_point - oracle.pivot_point) < 1e-5
        ok += np.linalg.norm(r.pivot_point - truth) < 0.0006
        # The ruined fit is flagged: warned of, or refused as no calibration at all.
        with warnings.catch_warnings(record=True) as said:
            warnings.simplefilter("always", PoorFitWarning)
            try:
                aos = pivot_calibration(T)
            except GrossFitError as exc:
                refused = str(exc)
            else:
                refused = ""
        if refused:
            assert "For outliers: --method ransac" in refused
            bad_aos += 1
        else:
            assert any("bad fit" in str(w.message) for w in said)
            bad_aos += np.linalg.norm(aos.pivot_point - truth) > 0.0006
    assert_rate(same, len(SEEDS), 0.95)
    assert_rate(ok, len(SEEDS), 0.8)
    assert_rate(bad_aos, len(SEEDS), 0.5)


def _handeye_errors(scene, r):
    X = scene.T_flange_cdmbase @ make_transform(np.eye(3), [0, 0, 0.035])
    Y = invert(scene.T_base_ref)
    return (
        np.linalg.norm(r.T_flange_jig[:3, 3] - X[:3, 3]),
        np.rad2deg(rotation_angle(r.T_flange_jig[:3, :3].T @ X[:3, :3])),
        np.linalg.norm(r.T_ref_base[:3, 3] - Y[:3, 3]),
    )


def test_handeye_accuracy_over_seeds_and_better_than_linear(scene):
    """15 poses: F_Base ≤ 0.6 mm and 0.1°, F_TR ≤ 1 mm with probability ≥ 90 %; beats OpenCV alone."""
    ok = 0
    refined_t, linear_t = [], []
    for seed in SEEDS:
        A, B = handeye_poses(scene, np.random.default_rng(seed))
        et, er, ey = _handeye_errors(scene, hand_eye(A, B))
        ok += et < 0.0006 and er < 0.1 and ey < 0.001
        refined_t.append(et)
        linear_t.append(_handeye_errors(scene, hand_eye(A, B, refine=False))[0])
    assert_rate(ok, len(SEEDS), 0.9)
    assert np.median(refined_t) < np.median(linear_t)
    assert np.percentile(refined_t, 90) < np.percentile(linear_t, 90)


@pytest.mark.parametrize("method", list(HandEyeMethod), ids=lambda m: m.value)
def test_every_handeye_method_is_exact_without_noise(scene, method):
    """With noise-free poses each OpenCV method (mapped to this setup) recovers X and Y exactly."""
    from tandem.sim.calibration_data import CalibrationDataParameters

    exact = CalibrationDataParameters(
        noise_rms_m=0.0, rotation_noise_rms_rad=0.0, robot_error_m=0.0, robot_error_rad=0.0
    )
    A, B = handeye_poses(scene, np.random.default_rng(1), exact)
    et, er, ey = _handeye_errors(scene, hand_eye(A, B, method, refine=False))
    assert et < 1e-9 and er < 1e-5 and ey < 1e-9  # er in degrees


def test_cdm_fit_held_out_error_is_at_the_noise(tmp_path):
    """Held-out RMS within 1.5× the tracker noise; the file loads and gives the same model."""
    for seed in range(5):
        cable, tips = cdm_samples(np.random.default_rng(seed))
        test = np.zeros(len(cable), dtype=bool)
        test[2:-2:4] = True
        fit = fit_cdm(cable[~test], tips[~test])
        held = np.linalg.norm(fit.predict(cable[test]) - tips[test], axis=1)
        assert np.sqrt(np.mean(held**2)) < 1.5 * 0.00035
        assert fit.max_m >= fit.rms_m
    path = tmp_path / "cdm.json"
    fit.params.save(path)
    loaded = CDMModel(CDMParameters.load(path))
    assert loaded.position(0.003) == pytest.approx(CDMModel(fit.params).position(0.003))


def test_cdm_fit_recovers_an_exact_paper_form_model():
    """Noise-free samples of a model in the paper's form are fitted to (nearly) zero error."""
    cable = np.linspace(0.0, 0.005, 60)
    arc = []
    for l in cable:
        th = np.deg2rad(90.0) * l / 0.005
        px = 0.035 * (1 - np.cos(th)) / max(th, 1e-9) if th > 0 else 0.0
        pz = 0.035 * np.sin(th) / th if th > 0 else 0.035
        arc.append([px, 0.0, pz])
    fit = fit_cdm(cable, np.array(arc))
    assert fit.rms_m < 2e-5
    assert abs(fit.bend_plane_rad) < 1e-9


def test_pose_files_round_trip_and_skip_hidden_rows(tmp_path):
    """Poses survive the CSV (mm, quaternions); NaN rows are skipped with a warning."""
    rng = np.random.default_rng(0)
    T = np.array(
        [
            make_transform(Rotation.random(random_state=i).as_matrix(), rng.normal(size=3))
            for i in range(5)
        ]
    )
    T[2] = np.nan
    f = tmp_path / "poses.csv"
    write_poses_csv(f, T)
    with pytest.warns(SkippedRowsWarning, match="1 of 5"):
        back, visible = read_poses_csv(f)
    assert visible.tolist() == [True, True, False, True, True]
    assert back[visible] == pytest.approx(T[visible], abs=1e-8)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("qw,qx,qy,qz,x,y,z\n1,0,0,0,0,0,0\n", "header"),
        ("qw,qx,qy,qz,x_mm,y_mm,z_mm\n1,0,0,0,0,0\n", "7 values"),
        ("qw,qx,qy,qz,x_mm,y_mm,z_mm\n2,0,0,0,0,0,0\n", "norm 2"),
        ("qw,qx,qy,qz,x_mm,y_mm,z_mm\n1,0,0,a,0,0,0\n", "numbers"),
        # A spreadsheet's export in a locale with a decimal comma: say how the file is read.
        ("qw;qx;qy;qz;x_mm;y_mm;z_mm\n1;0;0;0;0;0;0\n", "separated by ';': tandem reads comma-"),
        ("qw\tqx\tqy\tqz\tx_mm\ty_mm\tz_mm\n", r"separated by '\\t'"),
    ],
)
def test_bad_pose_files(tmp_path, text, fragment):
    """Bad headers, short rows, non-rotation quaternions and text are refused by name."""
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(CalibrationInputError, match=fragment):
        read_poses_csv(f)


def test_bad_calibration_inputs(scene):
    """Too few poses, no rotation, single-axis rotation and mismatched rows are refused."""
    T = pivot_poses(scene, np.random.default_rng(0))
    with pytest.raises(CalibrationInputError, match="at least 3"):
        pivot_calibration(T[:2])
    same = np.repeat(T[:1], 5, axis=0)
    with pytest.raises(CalibrationInputError, match="two"):
        pivot_calibration(same)
    A, B = handeye_poses(scene, np.random.default_rng(0))
    with pytest.raises(CalibrationInputError, match="at least 3"):
        hand_eye(A[:2], B[:2])
    with pytest.raises(CalibrationInputError, match="15 robot poses but 14"):
        hand_eye(A, B[:14])
    single = np.array(
        [
            A[0] @ make_transform(Rotation.from_rotvec([0, 0, a]).as_matrix(), [0.01 * a, 0, 0])
            for a in np.linspace(-0.5, 0.5, 8)
        ]
    )
    with pytest.raises(CalibrationInputError, match="same axis"):
        hand_eye(single, B[:8])
    with pytest.raises(CalibrationInputError, match="rotate"):
        hand_eye(np.repeat(A[:1], 6, axis=0), B[:6])
    with pytest.raises(CalibrationInputError, match="at least 12"):
        fit_cdm(np.linspace(0, 0.005, 5), np.zeros((5, 3)))
    with pytest.raises(CalibrationInputError, match="range of cable"):
        fit_cdm(np.full(20, 0.002), np.zeros((20, 3)))


def test_cli_writes_the_documented_json(tmp_path, capsys):
    """Calibrate pivot/handeye/cdm produce the JSON keys of the issue from simulated files."""
    assert main(["calibrate", "simulate", "--out", str(tmp_path), "--seed", "3"]) == 0
    out = tmp_path / "r.json"
    assert (
        main(
            ["calibrate", "pivot", "--poses", str(tmp_path / "pivot_poses.csv"), "--json", str(out)]
        )
        == 0
    )
    p = json.loads(out.read_text())
    truth = json.loads((tmp_path / "truth.json").read_text())
    assert set(p) >= {"pivot_point_mm", "tip_offset_mm", "rms_mm"}
    assert np.linalg.norm(np.array(p["pivot_point_mm"]) - truth["pivot_point_mm"]) < 1.0
    args = ["calibrate", "handeye", "--robot", str(tmp_path / "flange_poses.csv")]
    args += ["--tracker", str(tmp_path / "jig_poses.csv"), "--json", str(out)]
    assert main(args) == 2  # the pivot's result is not overwritten without --force
    assert json.loads(out.read_text()) == p
    assert main([*args, "--force"]) == 0
    h = json.loads(out.read_text())
    assert set(h) >= {"T_flange_jig", "T_tracker_base", "rms_mm", "rms_deg"}
    assert np.abs(np.array(h["T_flange_jig"]) - truth["T_flange_jig"])[:3, 3].max() < 1.0
    params = tmp_path / "cdm.json"
    args = [
        "calibrate",
        "cdm",
        "--samples",
        str(tmp_path / "cdm_samples.csv"),
        "--out",
        str(params),
    ]
    assert main([*args, "--json", str(out), "--force"]) == 0
    c = json.loads(out.read_text())
    assert set(c) >= {"degree", "rms_mm", "max_mm"}
    assert CDMParameters.load(params).form.value == "paper"


@pytest.mark.parametrize(
    ("what", "flag"),
    [("pivot", "--json"), ("handeye", "--json"), ("cdm", "--out"), ("cdm", "--json")],
)
def test_a_calibration_result_is_not_overwritten_without_force(tmp_path, capsys, what, flag):
    """An existing output file is refused before anything is read; --force replaces it."""
    data = tmp_path / "data"
    assert main(["calibrate", "simulate", "--out", str(data)]) == 0
    inputs = {
        "pivot": ["--poses", str(data / "pivot_poses.csv")],
        "handeye": ["--robot", str(data / "flange_poses.csv")]
        + ["--tracker", str(data / "jig_poses.csv")],
        "cdm": ["--samples", str(data / "cdm_samples.csv")],
    }[what]
    outputs = {"--json": tmp_path / "result.json", "--out": tmp_path / "cdm.json"}
    argv = ["calibrate", what, *inputs, "--json", str(outputs["--json"])]
    if what == "cdm":
        argv += ["--out", str(outputs["--out"])]
    kept = outputs[flag]
    kept.write_text("an earlier calibration\n")
    capsys.readouterr()
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"{flag} {kept} exists already; give {flag} another file or --force" in err
    assert kept.read_text() == "an earlier calibration\n"
    assert not [f for f in outputs.values() if f != kept and f.exists()]  # nothing was written
    assert main([*argv, "--force"]) == 0
    assert json.loads(kept.read_text())


def test_sample_file_round_trip(tmp_path):
    """CDM samples survive the CSV; NaN rows are skipped with a warning."""
    cable, tips = cdm_samples(np.random.default_rng(0))
    tips[3] = np.nan
    f = tmp_path / "s.csv"
    write_samples_csv(f, cable, tips)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        c2, t2 = read_samples_csv(f)
    assert any(issubclass(x.category, SkippedRowsWarning) for x in w)
    assert len(c2) == len(cable) - 1
    assert t2[:3] == pytest.approx(tips[:3], abs=1e-8)


def test_calibrated_run_matches_the_run_on_true_parameters(scene):
    """Calibrating first changes the (tracked) mean error by less than 0.1 mm."""
    from tandem.kinematics import default_cdm
    from tandem.sim.calibrated import calibrate_setup
    from tandem.sim.experiment import run_trial
    from tandem.sim.paths import paper_path

    wp = paper_path("paper2", default_cdm())[:20]
    setup = calibrate_setup(scene, seed=5)
    assert setup.p_rcm_error_mm < 1.5
    a = run_trial("p", wp, seed=5, scene=scene).summary()
    b = run_trial("p", wp, seed=5, scene=scene, calibration=setup.calibration).summary()
    assert b["waypoints_reached"] == b["waypoints_total"]
    assert b["constraint_violations"] == 0
    assert abs(a["mean_error_mm"] - b["mean_error_mm"]) < 0.1


def test_cdm_fit_switches_form_past_the_fold():
    """Samples to 18 mm (≈180°) cannot be fitted in the paper's form; the Bernstein form can."""
    from tandem.sim.calibration_data import CalibrationDataParameters

    far = CalibrationDataParameters(cdm_cable_max_m=0.018)
    cable, tips = cdm_samples(np.random.default_rng(1), p=far)
    fit = fit_cdm(cable, tips)
    assert fit.params.form.value == "bernstein"
    assert fit.rms_m < 1.5 * 0.00035
    near = fit_cdm(*cdm_samples(np.random.default_rng(1)))
    assert near.params.form.value == "paper"


def test_a_handeye_fit_of_mispaired_poses_is_refused(scene, tmp_path, capsys):
    """Tracker rows shifted by one against the robot's: no calibration, exit 2, nothing written.

    It was warned of (exit 0), and its file written. A good fit of the same poses gives no
    warning; a fit a few millimetres off is warned of (:func:`test_a_poor_handeye_fit_is_warned`).
    """
    import io

    from rich.console import Console

    A, B = handeye_poses(scene, np.random.default_rng(4))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        good = hand_eye(A, B)
    assert good.rms_m < 1e-3
    shifted = np.roll(B, 1, axis=0)
    with pytest.raises(GrossFitError, match=r"hand-eye calibration \(shah\): RMS residual"):
        hand_eye(A, shifted)
    robot, tracker = tmp_path / "robot.csv", tmp_path / "tracker.csv"
    write_poses_csv(robot, A)
    write_poses_csv(tracker, shifted)
    out = tmp_path / "he.json"
    argv = ["calibrate", "handeye", "--robot", str(robot), "--tracker", str(tracker)]
    assert main([*argv, "--json", str(out)], console=Console(file=io.StringIO())) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "these poses give no calibration" in err and "not shifted by a row" in err
    assert "qx,qy,qz,qw" not in err  # no other order fits them
    assert not out.exists()


def test_a_poor_handeye_fit_is_warned(scene):
    """Tracked positions off by 1.5 mm: a bad fit under the refusal's 5 mm, warned of."""
    A, B = handeye_poses(scene, np.random.default_rng(4))
    B = B.copy()
    B[:, :3, 3] += np.random.default_rng(5).normal(scale=0.0015, size=(len(B), 3))
    with pytest.warns(PoorFitWarning, match=r"hand-eye calibration \(shah\): RMS residual"):
        r = hand_eye(A, B)
    assert 0.002 < r.rms_m < 0.005


@pytest.mark.parametrize("which", ["--tracker", "--robot", "both"])
def test_quaternions_written_scalar_last_are_named_as_such(scene, tmp_path, capsys, which):
    """A file exported as qx,qy,qz,qw under a qw,... header fitted with 26 mm, exit 0 (a review)."""
    import io

    from rich.console import Console

    A, B = handeye_poses(scene, np.random.default_rng(4))
    files = {"--robot": tmp_path / "robot.csv", "--tracker": tmp_path / "tracker.csv"}
    for (flag, f), T in zip(files.items(), (A, B), strict=True):
        write_poses_csv(f, T)
        if which in (flag, "both"):  # the same numbers, the scalar moved last
            lines = f.read_text().splitlines()
            rows = [lines[0]] + [
                ",".join([*r.split(",")[1:4], r.split(",")[0], *r.split(",")[4:]])
                for r in lines[1:]
            ]
            f.write_text("\n".join(rows) + "\n")
    argv = ["calibrate", "handeye", "--robot", str(files["--robot"]), "--tracker"]
    assert main([*argv, str(files["--tracker"])], console=Console(file=io.StringIO())) == 2
    err = " ".join(capsys.readouterr().err.split())
    named = "--robot and --tracker files fit" if which == "both" else f"the {which} file fits"
    assert "Read with its quaternions as qx,qy,qz,qw (the scalar last)" in err and named in err


def test_a_pose_file_in_metres_is_refused_naming_the_unit(scene, tmp_path):
    """Positions written in metres read as tenths of a millimetre: refused, not fitted."""
    from tandem.calibration.poses import read_poses_csv

    A, _ = handeye_poses(scene, np.random.default_rng(2))
    mm = tmp_path / "mm.csv"
    write_poses_csv(mm, A)
    T, visible = read_poses_csv(mm)
    assert visible.all() and np.allclose(T, A, atol=1e-9)
    text = mm.read_text().splitlines()
    rows = [
        ",".join([*r.split(",")[:4], *(f"{float(v) / 1000:.9g}" for v in r.split(",")[4:])])
        for r in text[1:]
    ]
    metres = tmp_path / "m.csv"
    metres.write_text("\n".join([text[0], *rows]) + "\n")
    with pytest.raises(CalibrationInputError, match="are these metres"):
        read_poses_csv(metres)


def test_a_row_of_empty_fields_is_a_pose_not_seen_and_a_blank_line_no_row(scene, tmp_path):
    """``,,,,,,`` (a spreadsheet's empty cells) is a pose not seen; a blank line is no row.

    The empty fields were skipped as a blank line, without a word: in a hand-eye pair the
    robot's and the tracker's rows then no longer matched.
    """
    from tandem.calibration.poses import read_poses_csv

    A, _ = handeye_poses(scene, np.random.default_rng(2))
    f = tmp_path / "p.csv"
    write_poses_csv(f, A)
    lines = f.read_text().splitlines()
    lines[3] = ",,,,,,"
    lines.insert(5, "")  # a blank line: no row at all
    f.write_text("\n".join(lines) + "\n")
    with pytest.warns(SkippedRowsWarning, match=rf"1 of {len(A)} rows are NaN .*\(line 4\)"):
        T, visible = read_poses_csv(f)
    assert len(T) == len(A) and visible.tolist() == [i != 2 for i in range(len(A))]


def test_a_pose_row_only_partly_nan_is_refused_naming_its_line(scene, tmp_path):
    """All nan: the tool was not visible (skipped, warned); one nan among numbers: a bad row."""
    from tandem.calibration.poses import read_poses_csv

    A, _ = handeye_poses(scene, np.random.default_rng(2))
    f = tmp_path / "p.csv"
    write_poses_csv(f, A)
    lines = f.read_text().splitlines()
    hidden = lines.copy()
    hidden[3] = ",".join(["nan"] * 7)
    f.write_text("\n".join(hidden) + "\n")
    with pytest.warns(SkippedRowsWarning, match="line 4"):
        _, visible = read_poses_csv(f)
    assert visible.sum() == len(A) - 1
    partial = lines.copy()
    partial[3] = ",".join([*lines[3].split(",")[:6], "nan"])
    f.write_text("\n".join(partial) + "\n")
    with pytest.raises(CalibrationInputError, match="line 4: some values are nan and others not"):
        read_poses_csv(f)


def test_cdm_fit_refuses_repeated_or_metre_samples_and_warns_of_a_bad_fit():
    """Six cable lengths repeated thrice, tips in metres: refused. One outlier: a bad-fit warning."""
    cable, tips = cdm_samples(np.random.default_rng(6))
    with pytest.raises(CalibrationInputError, match="12 different cable lengths"):
        fit_cdm(np.tile(cable[:6], 3), np.tile(tips[:6], (3, 1)))
    with pytest.raises(CalibrationInputError, match="are these metres"):
        fit_cdm(cable, tips / 1000.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit_cdm(cable, tips)  # the simulated samples fit well: no warning
    bad = tips.copy()
    bad[3, 2] += 0.5  # one tip 500 mm off
    with pytest.warns(PoorFitWarning, match="CDM fit: RMS residual"):
        fit_cdm(cable, bad)


def test_cdm_fit_refuses_a_tip_that_does_not_bend_or_swapped_columns():
    """A tip that does not move is refused; so are x and z swapped (the straight CDM along x).

    The first fitted with RMS 0 into a file every run refused; the second fitted silently, then
    with a warning, and wrote its file (a review). Samples that begin bent (at 3 mm of cable)
    cannot tell: a warning.
    """
    cable, tips = cdm_samples(np.random.default_rng(6))
    with pytest.raises(CalibrationInputError, match="the tip does not bend with the cable"):
        fit_cdm(cable, np.tile([0.0, 0.0, 0.035], (cable.size, 1)))
    assert cable.min() <= 0.001
    with pytest.raises(CalibrationInputError, match="the x and z columns look swapped"):
        fit_cdm(cable, tips[:, ::-1])
    late = cable >= 0.003
    with pytest.warns(PoorFitWarning, match="the x and z columns may be swapped"):
        fit_cdm(cable[late], tips[late][:, ::-1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cdm_fit_refuses_a_straight_tip_seen_through_the_trackers_noise(seed):
    """A CDM that does not bend, its tip tracked with the simulator's 0.35 mm RMS noise.

    The noise alone spread the samples over more than 0.5 mm sideways, so the "does not bend"
    refusal passed: the fit wrote a model whose tip moved 0.00-0.07 mm over 5 mm of cable, with
    no warning (RMS 0.34 mm).
    """
    rng = np.random.default_rng(seed)
    cable = np.linspace(0.0, 0.005, 80)
    tips = np.tile([0.0, 0.0, 0.035], (cable.size, 1))
    tips = tips + rng.normal(scale=0.00035 / np.sqrt(3.0), size=tips.shape)
    with pytest.raises(CalibrationInputError, match=r"does not bend.*the fitted tip moves"):
        fit_cdm(cable, tips)


def test_a_cdm_sample_row_only_partly_nan_is_refused_naming_its_line(tmp_path):
    """A tip not visible is nan in x, y and z (skipped); one nan among numbers is a bad row.

    So is a nan cable. Both were skipped as 'tip not visible'.
    """
    cable, tips = cdm_samples(np.random.default_rng(6))
    f = tmp_path / "s.csv"
    write_samples_csv(f, cable, tips)
    lines = f.read_text().splitlines()
    cases = [
        ([lines[3].split(",")[0], "nan", "1.0", "35.0"], "some values are nan and others"),
        # every value nan: it said "some values are nan and others not"
        (["nan", "nan", "nan", "nan"], "no values .*needs its cable_mm .*tip was not visible"),
    ]
    for bad, words in cases:
        lines_bad = [*lines[:3], ",".join(bad), *lines[4:]]
        f.write_text("\n".join(lines_bad) + "\n")
        with pytest.raises(CalibrationInputError, match=f"line 4: {words}"):
            read_samples_csv(f)
    hidden = [*lines[:3], ",".join([lines[3].split(",")[0], "nan", "nan", "nan"]), *lines[4:]]
    f.write_text("\n".join(hidden) + "\n")
    with pytest.warns(SkippedRowsWarning):
        assert read_samples_csv(f)[0].size == cable.size - 1


def test_a_pivot_from_poses_tilted_too_little_is_warned_about(scene, tmp_path, capsys):
    """Poses within 1° of each other: the pivot point is known to millimetres only; warned.

    It fitted with RMS 0.5 mm and no word, 6.6 mm off the truth; a run then needed 23.8 mm of
    the 2 mm RCM radius. The simulated calibration's poses (30° of spread) give no warning.
    """
    from tandem.sim.calibration_data import CalibrationDataParameters

    narrow = pivot_poses(
        scene, np.random.default_rng(3), CalibrationDataParameters(pivot_spread_rad=np.deg2rad(1.0))
    )
    f = tmp_path / "narrow.csv"
    write_poses_csv(f, narrow)
    code = main(["calibrate", "pivot", "--poses", str(f)])
    assert code == 0  # a warning, not a refusal: the data are what they are
    err = " ".join(capsys.readouterr().err.split())
    assert "the pivot point is poorly determined, 1σ" in err and "wider cone" in err
    wide = tmp_path / "wide.csv"
    write_poses_csv(wide, pivot_poses(scene, np.random.default_rng(3)))
    assert main(["calibrate", "pivot", "--poses", str(wide)]) == 0
    assert "poorly determined" not in capsys.readouterr().err


def test_a_sphere_pivot_poorly_determined_from_a_wide_cone_is_pointed_to_aos(
    scene, tmp_path, capsys
):
    """A sphere fit's 1σ of 1.1 mm from 25° of tilt: the hint names aos, not just the cone.

    "Pivot it over a wider cone (20° or more)" was all it said: the cone was wide, the method
    is what lost the pivot.
    """
    wide = tmp_path / "wide.csv"
    write_poses_csv(wide, pivot_poses(scene, np.random.default_rng(3)))
    assert main(["calibrate", "pivot", "--poses", str(wide), "--method", "sphere"]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert "poorly determined" in err and "use --method aos (1σ 0." in err
    assert "wider cone" not in err and "fan" not in err  # (tilted 20° or more, around a cone)


@pytest.mark.parametrize(
    ("axis", "advice"),
    [
        ((1.0, 0.0, 0.0), "tilt it in every direction (a cone, not a fan)"),
        ((0.0, 0.0, 1.0), "wider"),
    ],
    ids=["a fan", "the tool's own axis"],
)
@pytest.mark.parametrize("method", ["sphere", "aos"])
def test_poses_turned_about_one_axis_get_advice_that_helps(tmp_path, capsys, axis, advice, method):
    """Poses turned about one axis get advice that would determine the pivot.

    A fan of poses (28.7° of tilt, in one plane) was told to pivot over a wider cone (20° or
    more); the sphere fit of them, to use --method aos, whose pivot is as undetermined (36 mm).
    """
    f = tmp_path / "fan.csv"
    write_poses_csv(f, one_axis_pivot_poses(axis))
    assert main(["calibrate", "pivot", "--poses", str(f), "--method", method]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert "poorly determined" in err and advice in err and "--method aos" not in err


def test_the_sphere_methods_file_carries_the_sphere_fits_covariance(scene, tmp_path):
    """--method sphere wrote the one-step fit's covariance, several times too small for it."""
    from tandem.calibration.uncertainty import pivot_covariance

    poses = pivot_poses(scene, np.random.default_rng(0))
    f = tmp_path / "p.csv"
    write_poses_csv(f, poses)
    worst = {}
    for method in ("aos", "sphere"):
        out = tmp_path / f"{method}.json"
        argv = ["calibrate", "pivot", "--poses", str(f), "--method", method, "--json", str(out)]
        assert main(argv) == 0
        record = json.loads(out.read_text())
        worst[method] = float(np.linalg.eigvalsh(np.array(record["pivot_covariance_mm2"])).max())
    r = pivot_calibration(poses, PivotMethod.SPHERE)
    own = pivot_covariance(poses, r.tip_offset, r.pivot_point, PivotMethod.SPHERE)
    assert worst["sphere"] == pytest.approx(float(np.linalg.eigvalsh(own).max()) * 1e6, rel=1e-6)
    assert worst["sphere"] > 4 * worst["aos"]


@pytest.mark.parametrize("axis", [None, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)])
def test_the_sphere_fit_refuses_poses_that_do_not_rotate_about_two_axes(axis):
    """Identical poses, or rotations about one axis, with 0.2 mm of noise on the positions.

    aos and two-step refused them; sphere fitted a pivot 65-160 mm off with RMS 0.2-0.4 mm.
    """
    rng = np.random.default_rng(0)
    tip, pivot = np.array([0.0, 0.0, -0.16]), np.array([0.1, 0.2, 0.3])
    poses = []
    for a in np.linspace(-0.5, 0.5, 10):
        R = Rotation.from_rotvec(np.zeros(3) if axis is None else np.array(axis) * a).as_matrix()
        poses.append(make_transform(R, pivot - R @ tip + rng.normal(scale=2e-4, size=3)))
    with pytest.raises(CalibrationInputError, match="pivoted about at least two different axes"):
        pivot_calibration(np.array(poses), PivotMethod.SPHERE)


def test_the_straight_lengths_uncertainty_covers_its_error():
    """The fitted straight length's stated SD is its error's: z-scores of RMS about 1.

    It tightens the wall. The straight length is the model at the smallest cable, the end of the
    samples, where a fit is least certain; the SD of a point well inside the data
    (``σ √(parameters / samples)``) was half the error there (z-scores of RMS 2.0 over 60 seeds),
    so the wall's margin was thinner than its confidence said.
    """
    from scipy.stats import chi2

    from tandem.kinematics import CDMModel

    z = []
    for seed in range(20):
        fit = fit_cdm(*cdm_samples(np.random.default_rng(300 + seed)))
        p = fit.params
        length = float(CDMModel(p).position(p.cable_min_m)[2])
        z.append((length - 0.035) / p.straight_length_sd_m)  # the calibrated CDM is 35 mm straight
    stat = float(np.sum(np.square(z)))  # χ²₂₀ if the SDs are right
    assert chi2.ppf(0.001, 20) < stat < chi2.ppf(0.999, 20), z


def test_a_tracker_file_without_orientation_or_with_repeats_is_refused(tmp_path, capsys):
    """A jig tracked without its orientation crashed three of OpenCV's solvers (a traceback).

    Rows copied twice counted as more measurements: the covariance shrank and the run's
    minimum-pose checks passed. Both refused, naming what is wrong; a robot's file may repeat.
    """
    assert main(["calibrate", "simulate", "--out", str(tmp_path), "--seed", "4"]) == 0
    robot, jig = tmp_path / "flange_poses.csv", tmp_path / "jig_poses.csv"
    header, *rows = jig.read_text().splitlines()
    flat = tmp_path / "flat.csv"
    flat.write_text("\n".join([header, *("1,0,0,0," + r.split(",", 4)[4] for r in rows)]) + "\n")
    for method in ("shah", "park", "tsai"):
        argv = ["calibrate", "handeye", "--robot", str(robot), "--tracker", str(flat)]
        assert main([*argv, "--method", method]) == 2, method
        err = " ".join(capsys.readouterr().err.split())
        assert "do not rotate as the robot's do" in err and "Traceback" not in err
    twice = tmp_path / "twice.csv"
    twice.write_text("\n".join([header, *rows, *rows]) + "\n")
    robot_twice = tmp_path / "robot_twice.csv"
    r_header, *r_rows = robot.read_text().splitlines()
    robot_twice.write_text("\n".join([r_header, *r_rows, *r_rows]) + "\n")
    argv = ["calibrate", "handeye", "--robot", str(robot_twice), "--tracker", str(twice)]
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"line {len(rows) + 2} repeats line 2 to every digit" in err and str(twice) in err
    samples = tmp_path / "cdm_samples.csv"
    s_header, *s_rows = samples.read_text().splitlines()
    samples.write_text("\n".join([s_header, *s_rows, s_rows[0]]) + "\n")
    assert (
        main(["calibrate", "cdm", "--samples", str(samples), "--out", str(tmp_path / "c.json")])
        == 2
    )
    assert "repeats line 2 to every digit" in " ".join(capsys.readouterr().err.split())


def test_cdm_samples_in_another_frame_are_warned_about(tmp_path, capsys):
    """Tips 100 mm off along z (not in the CDM base frame) fitted silently, RMS unchanged."""
    assert main(["calibrate", "simulate", "--out", str(tmp_path), "--seed", "5"]) == 0
    samples = tmp_path / "cdm_samples.csv"
    header, *rows = samples.read_text().splitlines()
    moved = []
    for row in rows:
        cable, x, y, z = row.split(",")
        moved.append(",".join([cable, x, y, z if z.strip() == "nan" else str(float(z) + 100.0)]))
    samples.write_text("\n".join([header, *moved]) + "\n")
    with pytest.warns(PoorFitWarning, match=r"135 mm from the CDM base, though the CDM is 35 mm"):
        fit_cdm(*read_samples_csv(samples))


def test_the_hand_eye_help_states_the_pose_pairs_needed():
    """The help's counts are the calibration's and the run's (written out: no import at start)."""
    from tandem.calibration.handeye import MIN_POSES
    from tandem.calibration.uncertainty import MIN_HANDEYE_POSES
    from tandem.cli.calibrate_cmd import HANDEYE_LEAST, RUN_LEAST

    assert (HANDEYE_LEAST, RUN_LEAST) == (MIN_POSES, MIN_HANDEYE_POSES)


def test_a_bad_fit_names_the_poses_it_most_disagrees_with(scene):
    """Two tracked poses off by 20 and 15 mm gave an RMS but named no row (a review)."""
    T = pivot_poses(scene, np.random.default_rng(3))
    T = T.copy()
    T[[4, 11], :3, 3] += np.array([[0.02, 0.0, 0.0], [0.0, 0.015, 0.0]])
    T[7] = np.nan  # not visible: the poses are still counted as in the file
    with pytest.raises(GrossFitError) as info:
        pivot_calibration(T)
    said = str(info.value)
    assert "The largest residuals (the files' poses counted from 1): pose 5 (" in said
    assert "pose 12 (" in said
    A, B = handeye_poses(scene, np.random.default_rng(4))
    B = B.copy()
    B[2, :3, 3] += 0.006  # one pose 10 mm off: a bad fit, warned of
    with pytest.warns(PoorFitWarning, match=r"The largest residuals .*: pose 3 \("):
        hand_eye(A, B)


def test_ransac_names_the_poses_it_left_out(scene, tmp_path):
    """It printed "28 poses" but not which two it rejected (a review)."""
    import io

    from rich.console import Console

    T = pivot_poses(scene, np.random.default_rng(3)).copy()
    T[[3, 11], :3, 3] += 0.02
    f = tmp_path / "pivot.csv"
    write_poses_csv(f, T)
    console = Console(file=io.StringIO(), width=200)
    argv = ["calibrate", "pivot", "--poses", str(f), "--method", "ransac"]
    assert main(argv, console=console) == 0
    out = console.file.getvalue()
    (row,) = [line for line in out.splitlines() if "left out as outliers" in line]
    assert row.split("│")[-2].strip() == "4, 12"


def test_a_simulated_calibration_of_a_very_noisy_tracker_is_warned_of_not_refused(scene):
    """sim.calibration allows 10 mm of noise: 8 mm gave a 7.7 mm hand-eye fit, then refused."""
    from tandem.kinematics import default_cdm
    from tandem.sim.calibrated import calibrate_setup
    from tandem.sim.calibration_data import CalibrationDataParameters

    data = CalibrationDataParameters(noise_rms_m=8e-3)
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", PoorFitWarning)
        cal = calibrate_setup(scene, seed=0, data=data, cdm=default_cdm())
    assert cal is not None
    assert any("hand-eye calibration" in str(w.message) for w in said)
