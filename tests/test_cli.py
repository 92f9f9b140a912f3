"""The command line: version, experiment on a user path, bad input, and the benchmark's keys."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import types
import warnings

import pytest
from rich.console import Console

import tandem
import tandem.cli.main as cli_main
from tandem import __version__
from tandem.cli import launch
from tandem.cli.launch import EXIT_INTERRUPTED
from tandem.cli.main import main
from tandem.kinematics import default_cdm
from tandem.sim.paths import paper_path, save_path_csv


def run(args, capsys=None):
    console = Console(record=True, width=120)
    code = main(args, console=console)
    return code, console.export_text()


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_import_tandem_loads_nothing_heavy():
    """``import tandem`` imports no numpy (its names load on use), so the launcher guards early."""
    code = (
        "import sys, tandem; heavy = sorted(m for m in ('numpy', 'numba', 'tandem.kinematics') "
        "if m in sys.modules); print(heavy); print(tandem.UR5.__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["[]", "UR5"]
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        tandem.nope  # noqa: B018


def test_ctrl_c_while_the_command_line_loads_exits_130_without_a_traceback(monkeypatch, capsys):
    """An interrupt during the launcher's import of the commands, or while the parser is built."""

    class Loading(types.ModuleType):
        def __getattr__(self, name):
            raise KeyboardInterrupt

    monkeypatch.setitem(sys.modules, "tandem.cli.main", Loading("tandem.cli.main"))
    assert launch.main() == EXIT_INTERRUPTED
    monkeypatch.undo()

    def parser():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli_main, "_parser", parser)
    assert main(["--version"]) == EXIT_INTERRUPTED
    err = capsys.readouterr().err
    assert err == "interrupted\ninterrupted\n"


def test_python_m_tandem_is_the_command():
    out = subprocess.run(
        [sys.executable, "-m", "tandem", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"tandem {__version__}"


def test_experiment_on_a_csv_path_writes_json(tmp_path):
    """A user path from CSV runs end to end; the JSON holds the trials with the documented keys."""
    f = tmp_path / "mine.csv"
    save_path_csv(f, paper_path("paper1", default_cdm())[40:46])
    out = tmp_path / "out.json"
    code, text = run(["experiment", "--path", str(f), "--trials", "1", "--json", str(out)])
    assert code == 0
    assert "Mean Error (mm)" in text and "t-test" in text
    data = json.loads(out.read_text())
    (trial,) = data["trials"]
    assert trial["path"] == "mine"
    assert trial["waypoints_reached"] == trial["waypoints_total"] == 6
    assert trial["constraint_violations"] == 0
    from tandem import __version__

    assert data["machine"]["tandem"] == __version__  # what produced the figures


def test_a_path_named_with_dollars_gets_its_report(tmp_path):
    """Matplotlib read 'cost $x$' in a legend as a formula: the report failed after the run."""
    f = tmp_path / "cost $\\frac$ x.csv"
    save_path_csv(f, paper_path("paper1", default_cdm())[40:44])
    out = tmp_path / "out"
    code, _ = run(["experiment", "--path", str(f), "--out", str(out)])
    assert code == 0
    assert "cost $\\frac$ x" in (out / "report.html").read_text()


def test_bad_path_file_is_an_error_before_anything_runs(tmp_path, capsys):
    """A malformed CSV exits with status 2 and names the problem."""
    f = tmp_path / "bad.csv"
    f.write_text("x_mm,y_mm,z_mm\n1,2\n")
    code, _ = run(["experiment", "--path", str(f)])
    assert code == 2
    assert "line 2" in capsys.readouterr().err


def test_bench_json_has_the_keys(capsys):
    """`tandem bench --json` prints one JSON object with the documented keys and no violations."""
    code = main(["bench", "--ticks", "300", "--baseline-ticks", "20", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0
    for key in (
        "ticks",
        "tick_median_us",
        "tick_p99_us",
        "solve_median_us",
        "baseline_solve_median_us",
        "violations",
    ):
        assert key in data
    assert data["ticks"] == 300
    assert data["violations"] == 0
    # cvxpy solved the same QPs: the same tip motion to its own solver tolerance.
    assert data["baseline_max_tip_motion_diff_rel"] < 1e-4
    assert "estimator" not in data  # only with --jacobian adaptive


@pytest.mark.parametrize(
    ("flag", "value"),
    [("--peer-ticks", "500"), ("--baseline-ticks", "500"), ("--baseline-ticks", "-1")],
)
def test_bench_refuses_more_peer_or_baseline_ticks_than_ticks(capsys, flag, value):
    """Asked for more than --ticks (they time the same states): refused, not quietly cut."""
    code = main(["bench", "--ticks", "100", flag, value, "--json"])
    assert code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"{flag} must be in 0..--ticks (100)" in err and f"got {value}" in err


@pytest.mark.parametrize("ticks", ["99", "1", "0", "1000001"])
def test_bench_refuses_fewer_ticks_than_a_p99_needs_or_hours_of_them(capsys, ticks):
    code = main(["bench", "--ticks", ticks, "--json"])
    assert code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "--ticks must be in 100..1000000 (the p99 of fewer ticks is their largest" in err
    assert f"got {ticks}" in err


def test_bench_table_says_which_figures_were_skipped(capsys):
    """No nan in the table: a figure not measured says why (and no numpy warning)."""
    argv = ["bench", "--ticks", "100", "--baseline-ticks", "0", "--peer-ticks", "0"]
    assert main([*argv, "--compile-timing", "cached"]) == 0
    out, err = capsys.readouterr()
    assert "nan" not in out and "warning" not in err
    assert out.count("skipped (--baseline-ticks 0)") == 3
    assert "skipped: --compile-timing cached" in out


def test_bench_without_cvxpy_says_so_instead_of_a_traceback(capsys, monkeypatch):
    """The cvxpy baseline is optional (the bench extra), like mink: its figures say why not."""
    monkeypatch.setitem(sys.modules, "cvxpy", None)  # import cvxpy: ImportError
    argv = ["bench", "--ticks", "100", "--peer-ticks", "0", "--compile-timing", "cached"]
    assert main([*argv, "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["baseline_ticks"] == 0 and data["baseline_solve_median_us"] is None
    assert "cvxpy baseline unavailable" in data["baseline_note"]
    assert "pip install 'cvxpy>=1.5,<2'" in data["baseline_note"]
    assert main(argv) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "0 cvxpy solves" in out and "cvxpy baseline unavailable" in out


def test_bench_with_the_adaptive_jacobian_reports_what_the_estimator_adds(capsys):
    argv = ["bench", "--ticks", "300", "--baseline-ticks", "0", "--peer-ticks", "0"]
    code = main([*argv, "--compile-timing", "cached", "--jacobian", "adaptive", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0
    added = data["estimator_added_median_us"]
    assert added == data["estimator"]["tick_median_us"] > 0.0
    assert data["tick_with_estimator_median_us"] == data["tick_median_us"] + added
    # The estimator really ran on its recorded inputs: tracker frames and bend reversals.
    assert 0.0 < data["estimator"]["frame_share"] < 1.0 and data["estimator"]["crossing_ticks"] > 0


def test_bench_with_the_adaptive_jacobian_times_the_estimator_on_the_seed_given(monkeypatch):
    """--seed changed the tick's random states but not the estimator's inputs (always 0)."""
    from tandem.bench import estimator

    seeds = []

    def recorded(*args, **kwargs):
        seeds.append(kwargs.get("seed", 0))
        return {"tick_median_us": 1.0}

    monkeypatch.setattr(estimator, "run", recorded)
    argv = ["bench", "--ticks", "100", "--baseline-ticks", "0", "--peer-ticks", "0"]
    argv += ["--compile-timing", "cached", "--jacobian", "adaptive", "--seed", "3", "--json"]
    assert main(argv) == 0
    assert seeds == [3]


@pytest.mark.parametrize(
    ("module", "argv", "message"),
    [
        ("estimator", ["--ticks", "1"], "--ticks must be at least 2; got 1"),
        ("estimator", ["--ticks", "-5"], "--ticks must be at least 2; got -5"),
        ("estimator", ["--repeats", "0"], "--repeats must be at least 1; got 0"),
        ("estimator", ["--trial", "paper1", "--waypoints", "0"], "--waypoints must be at least 2"),
        ("estimator", ["--trial", "stress-cone"], "invalid choice: 'stress-cone'"),
        ("lesion", ["--repeats", "0"], "--repeats must be in 1..2147483647; got 0"),
        ("lesion", ["--subdivisions", "7"], "--subdivisions must be in 1..6; got 7"),
        ("lesion", ["--seed", "-1"], "--seed must be in 0..9223372036854775807; got -1"),
        # The sweep benchmark (they failed after the serial run; --workers 0 meant every core).
        ("sweep", ["--waypoints", "1"], "--waypoints must be 0 (the whole path) or 2..66"),
        ("sweep", ["--waypoints", "67"], "--waypoints must be 0 (the whole path) or 2..66"),
        ("sweep", ["--trials", "0"], "--trials must be >= 1; got 0"),
        ("sweep", ["--workers", "0"], "--workers must be >= 1 (default: every core); got 0"),
        ("sweep", ["--workers", "-1"], "--workers must be >= 1"),
        ("sweep", ["--start-methods", "spawn,bogus"], "--start-methods: 'bogus' is not one of"),
    ],
)
def test_the_bench_modules_refuse_bad_arguments_before_they_run(
    capsys, monkeypatch, module, argv, message
):
    """They failed with a traceback, or printed NaN (not JSON) with numpy's warnings."""
    import importlib

    sweep = module == "sweep"
    name, runs = ("tandem.sweep.bench", "bench") if sweep else (f"tandem.bench.{module}", "run")
    bench_module = importlib.import_module(name)

    def ran(*args, **kwargs):
        raise AssertionError("the benchmark ran")

    monkeypatch.setattr(bench_module, runs, ran)
    with pytest.raises(SystemExit) as exc:
        bench_module.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_the_path_help_names_every_built_in_path(capsys):
    """experiment, run and compare list the same built-in paths as the simulator has."""
    from tandem.cli.common import BUILTIN_PATH_NAMES
    from tandem.sim.paths import BUILTIN_PATHS

    assert BUILTIN_PATH_NAMES == BUILTIN_PATHS
    for command in ("experiment", "run", "compare"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert ", ".join(BUILTIN_PATHS) + ", or a CSV file" in text, command


def test_a_completed_simulated_run_with_true_violations_exits_1():
    """As tandem experiment: the simulator saw a violation, so the run is not a clean one."""
    from tandem.cli.common import exit_status

    assert exit_status({"status": "completed", "constraint_violations": 0}) == 0
    assert exit_status({"status": "completed"}) == 0  # hardware: no truth to judge on
    assert exit_status({"status": "completed", "constraint_violations": 3}) == 1
    assert exit_status({"status": "stopped", "constraint_violations": 0}) == 1
    assert exit_status({"status": "interrupted", "constraint_violations": 3}) == 130


def test_a_configuration_table_the_experiment_does_not_read_is_warned_about(tmp_path, capsys):
    """``[igtl] port`` in a --config streamed nothing in ``tandem experiment``, without a word."""
    from tandem.config.loading import UnreadSettingWarning

    f = tmp_path / "mine.csv"
    save_path_csv(f, paper_path("paper1", default_cdm())[40:46])
    config = tmp_path / "run.toml"
    config.write_text("[igtl]\nport = 18944\n")
    with warnings.catch_warnings():
        warnings.simplefilter("always", UnreadSettingWarning)  # shown, not raised
        code, _ = run(["experiment", "--config", str(config), "--path", str(f), "--jobs", "1"])
    assert code == 0
    err = " ".join(capsys.readouterr().err.split())
    assert "warning: igtl.port = 18944 has no effect in tandem experiment" in err


@pytest.mark.parametrize("command", ["experiment", "compare"])
def test_an_empty_path_is_refused_not_replaced_by_the_default(command, capsys):
    """``--path ''`` (an unset shell variable) ran the default path, paper1, without a word."""
    assert main([command, "--path", ""]) == 2
    assert "--path is empty ('')" in " ".join(capsys.readouterr().err.split())


def test_seeds_past_the_largest_are_refused_before_anything_runs(tmp_path, capsys):
    """--seed 2^63-1 --trials 2 ran a trial of seed 2^63, which no later --seed can give."""
    top = 2**63 - 1
    assert main(["experiment", "--path", "paper1", "--trials", "2", "--seed", str(top)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"gives seeds up to {top + 1}" in err and f"at most {top - 1}" in err
    config = tmp_path / "top.toml"  # the configuration's seed: not named as --seed
    config.write_text(f"[run]\nseed = {top}\n")
    assert main(["experiment", "--config", str(config), "--trials", "2"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"(--seed, or run.seed) {top} with 2 trials" in err


def test_paper_runs_its_own_paths_in_compare_too_and_a_files_path_is_warned_about(capsys):
    """``compare --paper --set run.path=...`` is refused; a config's run.path is warned about.

    compare ran paper1 and paper2 without a word; a file may serve other commands, so its
    run.path is said to have no effect, not refused.
    """
    from tandem.cli.common import warn_path_under_paper
    from tandem.config import load_config
    from tandem.config.loading import UnreadSettingWarning

    assert main(["compare", "--paper", "--set", "run.path=paper2"]) == 2
    assert "cannot be combined with --set run.path" in " ".join(capsys.readouterr().err.split())
    with pytest.warns(UnreadSettingWarning, match=r"run\.path = 'paper2' has no effect in x --"):
        warn_path_under_paper(load_config(None, ["run.path='paper2'"]), "x")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_path_under_paper(load_config(None), "x")  # the default path: nothing to say


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (
            ["teleop", "--input", "script:a.csv", "--lesion", "a.stl", "--lesion", "b.ply"],
            "--lesion",
        ),
        (["teleop", "--input", "script:a.csv", "--input", "script:b.csv"], "--input"),
        (["experiment", "--seed", "1", "--seed", "2"], "--seed"),
        (["run", "--path", "paper1", "--path", "paper2"], "--path"),
    ],
)
def test_an_option_given_twice_with_two_values_is_refused(capsys, argv, option):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"argument {option}: given twice" in err and "give it once" in err


def test_a_run_option_a_command_lacks_names_its_key(capsys):
    """`tandem sweep ... --jacobian adaptive` said only "unrecognized arguments" (a review)."""
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--config", "x.toml", "--jacobian", "adaptive", "--tip-speed-mm-s=2"])
    assert exc.value.code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "--jacobian stands for controller.jacobian: give --set controller.jacobian=VALUE" in err
    assert "--tip-speed-mm-s stands for controller.tip_speed_mm_s" in err


def test_an_option_given_twice_with_one_value_and_repeated_set_items_are_kept(tmp_path):
    from tandem.cli.main import _parser

    args = _parser().parse_args(
        ["experiment", "--seed", "3", "--seed", "3", "--set", "a=1", "--set", "b=2"]
    )
    assert args.seed == 3 and args.set == ["a=1", "b=2"]
    assert not any(key.startswith("_tandem") for key in vars(args))


def test_a_run_that_cuts_the_path_by_more_than_the_tolerance_is_not_clean(capsys):
    """At 20 mm/s the joint speed limits make the path tracker cut paper2's corners by ~2.5 mm.

    Every waypoint was counted reached and the run exited 0 (an independent review).
    """
    import io

    from rich.console import Console

    out = io.StringIO()
    argv = ["experiment", "--path", "paper2", "--seed", "211", "--jacobian", "adaptive"]
    code = main([*argv, "--tip-speed-mm-s", "20", "--jobs", "1"], console=Console(file=out))
    text = " ".join((out.getvalue() + capsys.readouterr().err).split())
    assert code == 1
    assert re.search(r"reached \d+ of 66 waypoints \(completed: \d+ passed farther than", text)
