"""`tandem compare`: two settings on the same paths and seeds, one JSON, one page."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tandem.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
SHORT = str(ROOT / "examples" / "short-path.csv")


def test_compare_runs_both_arms_on_the_same_seeds_and_writes_one_json_and_one_page(
    tmp_path: Path,
) -> None:
    out, js = tmp_path / "cmp", tmp_path / "cmp.json"
    argv = ["compare", "--path", SHORT, "--trials", "2", "--seed", "7"]
    code = main(
        [*argv, "--b", "controller.tip_speed_mm_s=1.0", "--out", str(out), "--json", str(js)]
    )
    assert code == 0
    data = json.loads(js.read_text())
    a, b = data["arms"]["A"], data["arms"]["B"]
    assert [t["seed"] for t in a["trials"]] == [t["seed"] for t in b["trials"]] == [7, 8]
    for trial in a["trials"] + b["trials"]:  # each arm has the experiment's keys
        for key in ("true_mean_error_mm", "fixture_active_ticks", "constraint_violations"):
            assert key in trial
        assert trial["constraint_violations"] == 0
    # The ratio is B's mean over A's, path by path.
    for key in ("traversal_s", "duration_s"):  # Table I's traversal, and the whole run
        ratio = data["ratio_b_over_a"]["short-path"][key]
        mean = {arm: sum(t[key] for t in data["arms"][arm]["trials"]) / 2 for arm in ("A", "B")}
        assert ratio == pytest.approx(mean["B"] / mean["A"])
        assert ratio < 0.8  # twice the tip speed: a shorter traversal
    page = (out / "compare.html").read_text()
    # Table I's traversal row carries its ratio (it lost it to a renamed key)
    row = page[page.index("Traversal (s, simulated)") :].split("</tr>")[0]
    assert f"{data['ratio_b_over_a']['short-path']['traversal_s']:.2f}" in row
    from tandem import __version__

    machine = data["machine"]  # what produced the figures
    assert machine["tandem"] == __version__ and machine["cores"] >= 1
    assert {"python", "numpy", "numba", "daqp", "commit", "cpu"} <= machine.keys()
    page = (out / "compare.html").read_text()
    assert page.count("data:image/png;base64,") == 1 and "short-path" in page
    assert len(list((out / "A").iterdir())) == len(list((out / "B").iterdir())) == 2


def test_compare_refuses_a_bad_setting_before_anything_runs(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    code = main(["compare", "--path", SHORT, "--b", "controller.nonsense=1", "--out", str(out)])
    assert code == 2
    assert not out.exists()


def test_a_setting_of_arm_b_that_cannot_run_is_refused_before_arm_a_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The short path needs more than 0.5 mm of cable: arm B's plan fails, and nothing ran.
    out = tmp_path / "cmp"
    code = main(["compare", "--path", SHORT, "--b", "fixtures.cable_max_mm=0.5", "--out", str(out)])
    assert code == 2
    assert not out.exists()
    assert "cable 0-0.5 mm" in capsys.readouterr().err  # the allowed range, as configured


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--jacobian", "adaptive"], "controller.jacobian is set for both arms"),
        (["--seed", "3", "--a", "run.seed=5", "--b", "run.seed=6"], "run.seed is set for both"),
        (["--a", "run.path='paper2'", "--b", "controller.kp=0.5"], "run.path is set for both"),
        (["--set", "calibration.source='simulated'"], "true calibration"),
        (["--set", "controller={jacobian='adaptive'}"], "controller.jacobian is set for both"),
        (["--a", "run.seed=5", "--b", "run.seed=6"], "the arms run different trials"),
    ],
)
def test_a_setting_an_arm_would_silently_override_is_refused(tmp_path, capsys, argv, words):
    """A setting an arm would silently override, or a calibration compare never runs: exit 2.

    A shared option that an arm sets too (or its default does) is named in both places, before
    anything runs.
    """
    out = tmp_path / "cmp"
    assert main(["compare", "--path", SHORT, *argv, "--out", str(out)]) == 2
    assert words in " ".join(capsys.readouterr().err.split())
    assert not out.exists()


def test_both_arms_take_the_configurations_seed_and_a_default_arm_cannot_override_it(
    tmp_path: Path, capsys
) -> None:
    """--config with run.seed = 5: both arms run seed 5 (they once ran 0).

    A config that sets controller.jacobian, which the default arms set, is refused (it was
    silently overridden); with explicit --a and --b it is the arms' shared setting.
    """
    cfg, js = tmp_path / "c.toml", tmp_path / "cmp.json"
    cfg.write_text("[run]\nseed = 5\n")
    argv = ["compare", "--path", SHORT, "--config", str(cfg)]
    assert main([*argv, "--json", str(js)]) == 0
    arms = json.loads(js.read_text())["arms"]
    assert (
        [t["seed"] for t in arms["A"]["trials"]] == [t["seed"] for t in arms["B"]["trials"]] == [5]
    )
    cfg.write_text("[controller]\njacobian = 'adaptive'\n")
    assert main(argv) == 2
    assert "--config" in capsys.readouterr().err
    assert main([*argv, "--a", "controller.kp=0.6", "--b", "controller.kp=0.7"]) == 0  # explicit


@pytest.mark.parametrize(
    ("a", "b"),
    [
        ("controller.kp=0.8", "controller.kp=0.80"),
        ("controller.jacobian=static", "controller.kp=0.8"),  # both are the defaults
    ],
)
def test_arms_that_give_the_same_settings_in_other_words_are_refused(tmp_path, capsys, a, b):
    """Both arms ran the same trials (B/A 1.00) when only the words differed."""
    out = tmp_path / "cmp"
    assert main(["compare", "--path", SHORT, "--a", a, "--b", b, "--out", str(out)]) == 2
    assert "give the same settings" in " ".join(capsys.readouterr().err.split())
    assert not out.exists()


def test_compare_says_why_a_run_is_not_clean(tmp_path, capsys):
    """Exit 1 came with the table only; it now names the arm, the trial and the stop."""
    code = main(
        ["compare", "--path", SHORT, "--b", "run.time_limit_s=3", "--out", str(tmp_path / "c")]
    )
    assert code == 1
    err_out = " ".join(capsys.readouterr().out.split())
    assert "not a clean run: B: run.time_limit_s=3: short-path seed 0: reached" in err_out
    assert "time limit of 3 s reached" in err_out


def test_the_ratios_pair_the_seeds_both_arms_completed() -> None:
    """A stopped or interrupted trial was averaged in: a traversal ratio of 0.82 for 1.6."""
    from tandem.cli.compare_cmd import RATIO_KEYS, _ratios

    def trial(seed: int, status: str, duration: float) -> dict:
        return {"seed": seed, "status": status, **dict.fromkeys(RATIO_KEYS, duration)}

    a = [trial(4, "completed", 14.0), trial(5, "completed", 15.0), trial(6, "completed", 16.0)]
    b = [trial(4, "stopped", 0.0), trial(5, "completed", 24.0), trial(6, "interrupted", 4.7)]
    r = _ratios(a, b)
    assert r["pairs"] == 1 and r["traversal_s"] == pytest.approx(24.0 / 15.0)
    none = _ratios(a[:1], b[:1])
    assert none["pairs"] == 0 and math.isnan(none["traversal_s"])


@pytest.mark.parametrize(
    "arms",
    [
        ["--a", "controller.tracker_noise_mm=0.2", "--b", "controller.tracker_noise_mm=0.5"],
        ["--a", "sim.calibration.pivot_poses=10", "--b", "sim.calibration.pivot_poses=20"],
        ["--a", "controller.tracking=waypoint", "--b", "controller.tracking=auto"],
    ],
    ids=["adaptive-key-static", "calibration-key-truth", "auto-is-waypoint"],
)
def test_arms_that_differ_only_in_what_has_no_effect_are_refused(tmp_path: Path, capsys, arms):
    """Every ratio printed 1.00, exit 0: the arms ran the same trials."""
    code = main(["compare", "--path", SHORT, *arms])
    assert code == 2
    err = " ".join(capsys.readouterr().err.split())
    if arms[1].startswith("sim.calibration."):  # refused in each arm already: truth reads none
        assert "sim.calibration.pivot_poses = 10 set with calibration.source = 'truth'" in err
        return
    assert "differ only in settings that have no effect here" in err


def test_a_shipped_run_file_that_sets_the_jacobian_is_refused_saying_what_to_do(capsys) -> None:
    """examples/sim.toml sets the static Jacobian: the message named arm A's equal default."""
    argv = ["compare", "--config", str(ROOT / "examples" / "sim.toml"), "--path", SHORT]
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "controller.jacobian is a setting the default arms make" in err
    assert "A controller.jacobian=static; B controller.jacobian=adaptive" in err
    assert "name both arms with --a and --b" in err


def test_one_arm_named_says_the_other_keeps_its_default(tmp_path: Path) -> None:
    """--a controller.kp=0.5 alone: B stayed adaptive at kp 0.8, two changes, without a word."""
    from rich.console import Console

    console = Console(record=True, width=300)
    argv = ["compare", "--path", SHORT, "--a", "controller.kp=0.5", "--set", "run.time_limit_s=2"]
    main(argv, console=console)
    text = " ".join(console.export_text().split())
    assert (
        "arm B keeps its default (controller.jacobian=adaptive), beside --a (controller.kp=0.5)"
        in text
    )
