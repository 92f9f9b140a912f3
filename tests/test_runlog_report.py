"""Run directories (round trip, interruption) and the HTML report."""

from __future__ import annotations

import dataclasses
import html
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tandem.cli.main import main
from tandem.control.setup import JacobianMode
from tandem.errors import InvalidInputError
from tandem.io.runlog import COLUMNS, DamagedLogWarning, RunLog, RunLogWriter, run_directories
from tandem.kinematics import default_cdm
from tandem.report import write_report
from tandem.sim.campaign import TrialSpec, run_plan
from tandem.sim.experiment import ExperimentSettings
from tandem.sim.paths import paper_path, save_path_csv
from tandem.viz.viewer import RecordedRun


def short_trial(scene, root, points, seed=1, calibration=None):
    """Record one trial of ``points`` under ``root`` (a short path: a second or two); its folder."""
    run_plan(
        [TrialSpec("short", points, seed)],
        scene=scene,
        settings=ExperimentSettings(),
        cdm=default_cdm(),
        calibration=calibration,
        log_root=root,
    )
    (run,) = run_directories([root])
    return run


def test_round_trip(tmp_path):
    """What is written is read back: meta, waypoints and every tick, in the file's units."""
    rng = np.random.default_rng(0)
    wp = rng.normal(scale=0.01, size=(4, 3))
    rows = []
    with RunLogWriter(tmp_path / "run", {"path": "p", "seed": 3}, wp) as w:
        for k in range(5):
            q = rng.normal(size=7) * [1, 1, 1, 1, 1, 1, 0.001]
            dq = rng.normal(size=7) * 1e-4
            rec = dict(
                time_s=0.008 * k,
                q=q,
                dq=dq,
                frame=10 + k,
                marker_cup_m=rng.normal(size=3) * 0.01,
                tip_cup_m=rng.normal(size=3) * 0.01,
                true_tip_cup_m=rng.normal(size=3) * 0.01,
                goal_index=k % 4,
                status="solved",
                supervision="run",
                active=("rcm", "wall") if k == 2 else (),
                solve_time_s=1e-5,
                iterations=1,
            )
            w.write(**rec)
            rows.append(rec)
        w.close({"mean_error_mm": 0.4})
    log = RunLog.read(tmp_path / "run")
    assert log.meta["status"] == "completed"
    assert log.meta["results"]["mean_error_mm"] == 0.4
    assert log.meta["seed"] == 3
    assert log.waypoints_mm == pytest.approx(wp * 1e3, abs=1e-5)
    assert len(log) == 5
    assert list(log.ticks) == list(COLUMNS)
    q = log.q()
    for k, rec in enumerate(rows):
        assert q[k] == pytest.approx(rec["q"], rel=1e-6, abs=1e-12)
        assert log.xyz("marker")[k] == pytest.approx(rec["marker_cup_m"] * 1e3, abs=1e-6)
        assert log.xyz("tip")[k] == pytest.approx(rec["tip_cup_m"] * 1e3, abs=1e-6)
        assert log.column("frame")[k] == rec["frame"]
        assert log.xyz("goal")[k] == pytest.approx(wp[rec["goal_index"]] * 1e3, abs=1e-5)
    assert log.ticks["active"][2] == "rcm;wall"
    frame = pd.read_csv(tmp_path / "run" / "ticks.csv")
    assert frame.shape == (5, len(COLUMNS))
    assert frame["solve_time_us"].iloc[0] == pytest.approx(10.0)


def test_json_written_atomically_gets_the_mode_of_any_other_file(tmp_path):
    """meta.json, results.json, sweep.json...: mkstemp's private 0600, unlike every other output."""
    import os

    from tandem.io.runlog import write_json_atomic

    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    written = tmp_path / "data.json"
    write_json_atomic(written, {"a": 1})
    assert os.stat(written).st_mode & 0o777 == os.stat(plain).st_mode & 0o777
    assert json.loads(written.read_text()) == {"a": 1}


def test_an_interrupted_run_leaves_a_readable_log(tmp_path):
    """Kill the writer (SIGKILL) mid-run: the ticks so far read back, meta says 'running'."""
    out = tmp_path / "runs"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tandem.cli.main",
            "experiment",
            "--path",
            "paper1",
            "--out",
            str(out),
            "--no-figures",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    ticks = out / "trial-01-paper1-seed0" / "ticks.csv"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not ticks.exists() or ticks.stat().st_size < 200_000):
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    log = RunLog.read(ticks.parent)
    assert log.meta["status"] == "running"
    assert len(log) > 500
    assert np.all(np.diff(log.ticks["time_s"]) > 0)
    frame = pd.read_csv(ticks)
    assert len(frame) >= len(log)


def test_report_has_the_table_and_the_figures(tmp_path, scene):
    """A short run gives an HTML report with Table I, the t-test and six embedded figures."""
    wp = paper_path("paper2", default_cdm())[:6]
    campaign = run_plan(
        [TrialSpec("short", wp, 1), TrialSpec("short", wp, 2)],
        scene=scene,
        settings=ExperimentSettings(),
        cdm=default_cdm(),
        log_root=tmp_path,
    )
    dirs = list(run_directories([tmp_path]))
    assert dirs == campaign.directories and len(dirs) == 2
    files = write_report(dirs, tmp_path / "report.html")
    page = (tmp_path / "report.html").read_text()
    for text in (
        "Mean Error (mm)",
        "Maximum Error (mm)",
        "Stdev of Error (mm)",
        "Trial 2",
        "t-test",
        "Active fixtures over time",
    ):
        assert text in page
    assert "did not complete" not in page  # both runs completed
    assert page.count("data:image/png;base64,") == 6
    assert all(f.exists() and f.stat().st_size > 1000 for f in files)
    assert 'src="http' not in page and "src='http" not in page  # self-contained
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "again.html")]) == 0


def test_a_run_never_closed_is_left_out_of_the_pooled_t_test(tmp_path, scene):
    """Table I shows a killed run (no results) as dashes: its partial ticks were still pooled."""
    import re

    wp = paper_path("paper2", default_cdm())[:4]
    run_plan(
        [TrialSpec("short", wp, 1), TrialSpec("short", wp, 2)],
        scene=scene,
        settings=ExperimentSettings(),
        cdm=default_cdm(),
        log_root=tmp_path / "runs",
    )
    dirs = list(run_directories([tmp_path / "runs"]))
    meta_file = dirs[1] / "meta.json"
    meta = json.loads(meta_file.read_text())
    del meta["results"]  # as a run killed mid-way leaves it (status "running")
    meta["status"] = "running"
    meta_file.write_text(json.dumps(meta))
    out = tmp_path / "r.html"
    assert main(["report", str(tmp_path / "runs"), "--out", str(out)]) == 0
    page = out.read_text()
    (n,) = re.findall(r"One-sided t-test[^<]*? mm: n = (\d+),", page)
    assert int(n) == RunLog.read(dirs[0]).tracked_errors()[2].size
    assert f"Left out, never closed (no results): {dirs[1].name}" in page


def test_a_trial_stopped_before_its_first_waypoint_is_reported_and_its_json_kept(tmp_path):
    """Nothing scored (the arm stops at once): the report shows dashes, the JSON is written."""
    out, summary = tmp_path / "out", tmp_path / "summary.json"
    argv = ["experiment", "--path", "paper2", "--set", "faults.arm_error_at_s=0"]
    assert main([*argv, "--out", str(out), "--json", str(summary)]) == 1  # not a clean run
    page = (out / "report.html").read_text()
    assert "Mean Error (mm)" in page and "<td>—</td>" in page
    assert summary.exists() and (out / "results.json").exists()
    for f in (summary, out / "results.json"):  # strict JSON: no bare NaN (other readers refuse it)
        record = json.loads(f.read_text(), parse_constant=_refuse_constant)
        assert record["trials"][0]["mean_error_mm"] is None


def test_the_report_names_why_a_run_stopped_and_leaves_it_out_of_the_t_test(tmp_path):
    """It listed "stopped, 375 ticks" without the reason, and pooled the stopped run's errors."""
    short = paper_path("paper2", default_cdm())[:12]
    csv = tmp_path / "p.csv"
    save_path_csv(csv, short)
    out = tmp_path / "out"
    argv = ["experiment", "--path", str(csv), "--trials", "2", "--jobs", "1", "--no-figures"]
    assert main([*argv, "--out", str(out)]) == 0
    stopped = tmp_path / "stopped"
    argv += ["--seed", "5", "--set", "faults.arm_error_at_s=3"]
    assert main([*argv, "--out", str(stopped)]) == 1
    dirs = sorted(p for p in out.iterdir() if p.is_dir()) + sorted(
        p for p in stopped.iterdir() if p.is_dir()
    )
    report = tmp_path / "r.html"
    write_report(dirs, report)
    page = html.unescape(report.read_text())
    assert "stopped (device error: sim_arm: protective_stop" in page
    assert f"Left out, did not complete: {dirs[2].name} (stopped)" in page


def _refuse_constant(name):
    raise ValueError(f"not JSON: {name}")


def test_the_3d_figures_drawn_alongside_are_the_ones_drawn_here(
    tmp_path, scene, monkeypatch, capfd
):
    """Fig. 7 and Fig. 9 from the forked child are byte for byte those drawn in this process.

    A child that fails leaves them to this process, which draws them without a word of the
    child's error.
    """
    from tandem.report import html as report_html
    from tandem.viz import figures

    wp = paper_path("paper2", default_cdm())[:4]
    campaign = run_plan(
        [TrialSpec("short", wp, 3)],
        scene=scene,
        settings=ExperimentSettings(),
        cdm=default_cdm(),
        log_root=tmp_path / "runs",
    )
    dirs = campaign.directories
    names = ("-fig7-workspace.png", "-fig9-paths.png")
    forked: list[bool] = []

    class Counted(report_html.Alongside):
        def __init__(self, work):
            super().__init__(work)
            forked.append(self.forked)

    monkeypatch.setattr(report_html, "Alongside", Counted)
    # As on the 2-core machine with no other thread (another test's may still be winding down).
    monkeypatch.setattr("tandem.sim.pool.start_method", lambda: "fork")
    monkeypatch.setattr("tandem.sim.pool.available_cores", lambda: 2)
    write_report(dirs, tmp_path / "a.html")
    assert forked == [True]
    monkeypatch.setattr("tandem.sim.pool.start_method", lambda: "spawn")
    write_report(dirs, tmp_path / "b.html")
    assert forked == [True, False]
    for name in names:
        assert (tmp_path / f"a{name}").read_bytes() == (tmp_path / f"b{name}").read_bytes()
    parent, real_fig9 = os.getpid(), figures.figure9_paths

    def fails_in_the_child(*args, **kwargs):
        if os.getpid() != parent:
            raise RuntimeError("the child's failure")
        return real_fig9(*args, **kwargs)

    monkeypatch.setattr("tandem.sim.pool.start_method", lambda: "fork")
    monkeypatch.setattr(figures, "figure9_paths", fails_in_the_child)
    capfd.readouterr()
    write_report(dirs, tmp_path / "c.html")
    assert forked == [True, False, True]
    assert (tmp_path / "c-fig9-paths.png").read_bytes() == (
        tmp_path / "b-fig9-paths.png"
    ).read_bytes()
    assert (tmp_path / "c.html").read_text().count("data:image/png;base64,") == 6
    out, err = capfd.readouterr()
    assert "the child's failure" not in out + err


def test_not_a_run_directory_is_a_clear_error(tmp_path):
    from tandem.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match=r"meta\.json"):
        RunLog.read(tmp_path)
    with pytest.raises(InvalidInputError, match="no tandem run directory"):
        list(run_directories([tmp_path]))


#: The row format of the writer that formatted each row whole (tandem-run-v2 as first written).
_REFERENCE_ROW = (
    "%.4f,"
    + "%.9g," * 6
    + "%.7g,"
    + "%.6g," * 6
    + "%.6g,"
    + "%d,"
    + "%.6f," * 9
    + "%d,"
    + "%.5f," * 3
    + "%.5g," * 6
    + "%s,%s,%s,%.2f,%d\n"
)


def reference_row(waypoints: np.ndarray, rec: dict) -> str:
    """One row as the first tandem-run-v2 writer wrote it (one %-format of every value)."""
    nan3 = (float("nan"),) * 3
    n = waypoints.shape[0]
    goal = waypoints[min(rec["goal_index"], n - 1)] if n else np.full(3, np.nan)
    tip, true_tip = rec["tip_cup_m"], rec["true_tip_cup_m"]
    command, force = rec.get("command_mps"), rec.get("force_n")
    values = (
        rec["time_s"],
        *rec["q"][:6].tolist(),
        rec["q"][6] * 1e3,
        *rec["dq"][:6].tolist(),
        rec["dq"][6] * 1e3,
        rec["frame"],
        *(rec["marker_cup_m"] * 1e3).tolist(),
        *(nan3 if tip is None else (tip * 1e3).tolist()),
        *(nan3 if true_tip is None else (true_tip * 1e3).tolist()),
        rec["goal_index"],
        *(goal * 1e3).tolist(),
        *(nan3 if command is None else (command * 1e3).tolist()),
        *(nan3 if force is None else force.tolist()),
        rec["status"],
        rec["supervision"],
        ";".join(rec["active"]),
        rec["solve_time_s"] * 1e6,
        rec["iterations"],
    )
    return _REFERENCE_ROW % values


def random_ticks(rng: np.random.Generator, n: int):
    """Ticks like a run's: frames and goals that repeat, a lost marker, holds, teleoperation."""
    marker = rng.normal(size=3) * 0.01
    frame, goal = 0, 0
    for k in range(n):
        if rng.random() < 0.5:  # a new tracker frame (sometimes with the marker lost)
            frame += 1
            marker = np.full(3, np.nan) if rng.random() < 0.05 else rng.normal(size=3) * 0.01
        elif rng.random() < 0.05:  # the same frame seen in another cup frame
            marker = marker + 1e-4
        if rng.random() < 0.02:
            goal += 1
        moving = rng.random() < 0.9
        yield dict(
            time_s=0.008 * (k + 1),
            q=rng.normal(size=7) * [1, 1, 1, 1, 1, 1, 0.001],
            dq=rng.normal(size=7) * 1e-4 if moving else np.zeros(7),
            frame=frame,
            marker_cup_m=marker,
            tip_cup_m=rng.normal(size=3) * 0.01 if rng.random() < 0.95 else None,
            true_tip_cup_m=rng.normal(size=3) * 0.01 if rng.random() < 0.9 else None,
            goal_index=goal,
            status=str(rng.choice(["solved", "tracker_lost", "softened"])),
            supervision="run" if moving else "hold",
            active=tuple(rng.choice(["rcm", "wall", "axis_cone"], size=rng.integers(0, 3))),
            solve_time_s=float(rng.uniform(1e-6, 1e-3)),
            iterations=int(rng.integers(0, 4)),
            command_mps=rng.normal(size=3) * 1e-3 if k % 7 == 0 else None,
            force_n=rng.normal(size=3) if k % 11 == 0 else None,
        )


def test_the_writer_writes_the_reference_rows_byte_for_byte(tmp_path):
    """The batched, piecewise-formatted rows are the whole-row reference's, byte for byte."""
    rng = np.random.default_rng(5)
    wp = rng.normal(scale=0.01, size=(20, 3))
    expected = [",".join(COLUMNS) + "\n"]
    with RunLogWriter(tmp_path / "run", {}, wp) as w:
        for rec in random_ticks(rng, 3000):
            w.write(**rec)
            expected.append(reference_row(wp, rec))
    assert (tmp_path / "run" / "ticks.csv").read_text() == "".join(expected)
    log = RunLog.read(tmp_path / "run")
    assert len(log) == 3000


def test_rows_reach_the_file_while_the_run_goes(tmp_path, monkeypatch):
    """Rows are handed to the OS within the flush interval, and all of them at close."""
    from tandem.io import runlog

    monkeypatch.setattr(runlog, "FLUSH_INTERVAL_S", 0.0)
    rng = np.random.default_rng(6)
    ticks = tmp_path / "run" / "ticks.csv"
    w = RunLogWriter(tmp_path / "run", {}, np.zeros((2, 3)))
    recs = list(random_ticks(rng, 5))
    for k, rec in enumerate(recs):
        w.write(**rec)
        assert ticks.read_text().count("\n") == k + 2  # header + every row so far
    monkeypatch.setattr(runlog, "FLUSH_INTERVAL_S", 3600.0)
    for rec in recs:
        w.write(**rec)
    assert ticks.read_text().count("\n") == 6  # waiting in the writer
    w.close()
    assert ticks.read_text().count("\n") == 11


def test_a_log_of_the_first_v2_writer_reads_as_a_new_one(tmp_path):
    """RunLog.read gives the same table for a file in the first writer's bytes and a new one."""
    rng = np.random.default_rng(7)
    wp = rng.normal(scale=0.01, size=(5, 3))
    recs = list(random_ticks(rng, 200))
    with RunLogWriter(tmp_path / "new", {"path": "p"}, wp) as w:
        for rec in recs:
            w.write(**rec)
    with RunLogWriter(tmp_path / "old", {"path": "p"}, wp):
        pass
    (tmp_path / "old" / "ticks.csv").write_text(
        ",".join(COLUMNS) + "\n" + "".join(reference_row(wp, r) for r in recs)
    )
    new, old = RunLog.read(tmp_path / "new"), RunLog.read(tmp_path / "old")
    assert list(new.ticks) == list(old.ticks) == list(COLUMNS)
    for name in COLUMNS:
        a, b = new.ticks[name], old.ticks[name]
        if a.dtype == object:
            assert list(a) == list(b)
        else:
            assert np.array_equal(a, b, equal_nan=True)


@pytest.mark.parametrize("reader", ["numpy", "arrow"])
def test_the_fast_readers_read_what_the_csv_reader_reads(tmp_path, reader):
    """Numpy's and Arrow's parse of a plain table equal the csv module's.

    Values, dtypes, empty texts, NaN and inf; a torn last line dropped by all three; anything
    unusual left to the csv module.
    """
    from tandem.io.runlog import _arrow_ticks, _csv_ticks, _plain_ticks

    fast_reader = _plain_ticks if reader == "numpy" else _arrow_ticks
    rng = np.random.default_rng(8)
    wp = rng.normal(scale=0.01, size=(5, 3))
    recs = list(random_ticks(rng, 300))
    recs[17]["q"] = np.array([np.inf, -np.inf, 0.0, -0.0, 1e-300, 1e300, 0.001])
    recs[18]["active"] = ()
    with RunLogWriter(tmp_path / "run", {}, wp) as w:
        for rec in recs:
            w.write(**rec)
    path = tmp_path / "run" / "ticks.csv"
    text = path.read_text()
    for table in (text, text + "12.5,0.1,0.2"):  # the second as a kill leaves it
        fast, slow = fast_reader(table), _csv_ticks(path, table)
        assert fast is not None and list(fast) == list(slow) == list(COLUMNS)
        for name in COLUMNS:
            a, b = fast[name], slow[name]
            assert len(a) == 300 and a.dtype == b.dtype, name
            assert list(a) == list(b) if a.dtype == object else np.array_equal(a, b, True), name
            if a.dtype != object:
                assert np.array_equal(np.signbit(a), np.signbit(b)), name
            assert a.flags.writeable, name  # as the csv module's, whatever Arrow's buffers
    assert fast_reader(text.replace("solved", '"solved"')) is None  # left to the csv module
    assert fast_reader(text.replace("\n1", "\nx", 1)) is None  # the csv reader names the line
    assert fast_reader(text.replace("\n1", "\nnan(1)", 1)) is None  # not a number to the others
    row = text.split("\n")[1]
    empty = row.replace(row.split(",")[1], "", 1)
    assert fast_reader(text.replace(row, empty, 1)) is None  # an empty number is not NaN
    with pytest.raises(InvalidInputError, match="column q1_rad must be a number; got ''"):
        _csv_ticks(path, text.replace(row, empty, 1))


def test_long_tables_are_read_by_arrow(tmp_path, monkeypatch):
    """RunLog.read picks Arrow for a long table (or once it is imported), numpy otherwise."""
    from tandem.io import runlog

    calls: list[str] = []
    monkeypatch.setattr(runlog, "_arrow_ticks", lambda t: calls.append("arrow"))
    monkeypatch.setattr(runlog, "_plain_ticks", lambda t: calls.append("numpy"))
    monkeypatch.delitem(sys.modules, "pyarrow.csv", raising=False)
    with RunLogWriter(tmp_path / "run", {}, np.zeros((2, 3))) as w:
        for rec in random_ticks(np.random.default_rng(9), 20):
            w.write(**rec)
    path = tmp_path / "run" / "ticks.csv"
    runlog._read_ticks(path)
    monkeypatch.setattr(runlog, "ARROW_MIN_CHARS", 10)
    runlog._read_ticks(path)
    assert calls == ["numpy", "arrow"]


def test_meta_records_the_settings_in_effect_beside_the_inputs(tmp_path, scene):
    """``in_effect``: what the trial ran with; ``settings`` keeps the inputs.

    The simulated servo's lag the controller and supervisor are told, the tracking mode the
    Jacobian chose and the fixtures as the controller holds them.
    """
    import dataclasses
    import math

    from tandem.sim.devices import ArmSimParameters
    from tandem.sim.world import SimDeviceSettings

    tau = 0.004
    devices = SimDeviceSettings(arm=ArmSimParameters(velocity_time_constant_s=tau))
    settings = ExperimentSettings(devices=devices, jacobian=JacobianMode.ADAPTIVE)
    campaign = run_plan(
        [TrialSpec("short", paper_path("paper2", default_cdm())[:3], 1)],
        scene=scene,
        settings=settings,
        cdm=default_cdm(),
        log_root=tmp_path / "runs",
    )
    meta = RunLog.read(campaign.directories[0]).meta
    dt = settings.step.dt
    lag = tau * (1 - math.exp(-dt / tau)) / dt  # ArmSimParameters' docstring
    assert meta["settings"]["controller"]["servo_lag"] == 0.0  # the input
    assert meta["in_effect"]["controller"]["servo_lag"] == pytest.approx(lag, rel=1e-12)
    assert meta["in_effect"]["supervisor"]["servo_lag"] == pytest.approx(lag, rel=1e-12)
    assert meta["settings"]["tracking"] is None
    assert meta["in_effect"]["tracking"] == "path"  # the adaptive Jacobian's default
    wall = meta["in_effect"]["fixtures"]["wall_depth_m"]
    assert wall == dataclasses.asdict(settings.fixtures)["wall_depth_m"]  # truth: not tightened


def test_a_folder_of_experiment_folders_is_reported_with_runs_told_apart(tmp_path, scene):
    """runs/a and runs/b each hold trial-01-short-seed3: both found two levels down, both named."""
    from tandem.io.runlog import unique_names

    wp = paper_path("paper2", default_cdm())[:3]
    for arm in ("a", "b"):
        short_trial(scene, tmp_path / "runs" / arm, wp, seed=3)
    found = list(run_directories([tmp_path / "runs"]))
    assert [d.parent.name for d in found] == ["a", "b"] and found[0].name == found[1].name
    assert unique_names(found) == [f"a/{found[0].name}", f"b/{found[1].name}"]
    assert unique_names(found[:1]) == [found[0].name]
    out = tmp_path / "r.html"
    assert main(["report", str(tmp_path / "runs"), "--out", str(out)]) == 0
    page = out.read_text()
    assert f"a/{found[0].name}" in page and f"b/{found[1].name}" in page
    (tmp_path / "empty" / "x" / "y").mkdir(parents=True)
    with pytest.raises(InvalidInputError, match=r"no tandem run directory .*3 levels down"):
        list(run_directories([tmp_path / "empty"]))


def test_runs_beside_a_campaign_folder_are_all_found(tmp_path, scene):
    """A run one level down beside a campaign's two levels down: both are found.

    The search stopped at the first depth that had a run, and the report silently left the
    campaign's runs out.
    """
    wp = paper_path("paper2", default_cdm())[:3]
    alone = short_trial(scene, tmp_path / "runs", wp, seed=1)
    nested = short_trial(scene, tmp_path / "runs" / "paper", wp, seed=2)
    assert list(run_directories([tmp_path / "runs"])) == [alone, nested]


def test_a_last_row_torn_after_a_comma_is_dropped_not_refused(tmp_path):
    """A row without its end of line is torn, however many fields it has.

    Cut after its last comma, the torn row has every field (the last one empty): it was read as
    a row, and its empty number refused the whole log.
    """
    rng = np.random.default_rng(3)
    with RunLogWriter(tmp_path / "run", {}, np.zeros((2, 3))) as w:
        for rec in random_ticks(rng, 40):
            w.write(**rec)
    path = tmp_path / "run" / "ticks.csv"
    text = path.read_text()
    last = text.rstrip("\n").rsplit("\n", 1)[1]
    for cut in (last[: last.rindex(",") + 1], last[:-1]):  # the empty field; "125" cut to "12"
        path.write_text(text.rstrip("\n")[: -len(last)] + cut)
        log = RunLog.read(tmp_path / "run")
        assert len(log) == 39


def test_a_run_named_twice_is_reported_once(tmp_path, scene):
    """The same folder twice, or a run and its folder: one run (it was counted twice)."""
    run = short_trial(scene, tmp_path, paper_path("paper2", default_cdm())[:4])
    assert list(run_directories([tmp_path, tmp_path])) == [run]
    assert list(run_directories([run, tmp_path, str(run) + "/"])) == [run]


def test_runs_of_different_controllers_are_tabled_and_tested_apart(tmp_path, scene):
    """A compare's A/B folders: one Table I and one t-test per setup, titled by what differs."""
    import re

    wp = paper_path("paper2", default_cdm())[:3]
    arms = {"A": ExperimentSettings(), "B": ExperimentSettings(jacobian=JacobianMode.ADAPTIVE)}
    for arm, settings in arms.items():
        run_plan(
            [TrialSpec("short", wp, 3), TrialSpec("short", wp, 4)],
            scene=scene,
            settings=settings,
            cdm=default_cdm(),
            log_root=tmp_path / "runs" / arm,
        )
    out = tmp_path / "r.html"
    assert main(["report", str(tmp_path / "runs"), "--out", str(out)]) == 0
    page = out.read_text()
    titles = re.findall(r"<h3>([^<]*)</h3>", page)
    assert titles == [
        "Path short (settings.jacobian = static)",
        "Path short (settings.jacobian = adaptive)",
    ]
    for table in re.findall(r"<table>.*?</table>", page):
        assert table.count("<th>Trial") == 2  # each setup's two trials, not four of one path
    tests = re.findall(
        r"<p>(settings\.jacobian = \w+): One-sided t-test[^<]*? mm: n = (\d+),", page
    )
    assert [w for w, _ in tests] == ["settings.jacobian = static", "settings.jacobian = adaptive"]
    for (_, n), arm in zip(tests, arms, strict=True):  # each test pools its own arm's samples
        runs = run_directories([tmp_path / "runs" / arm])
        assert int(n) == sum(RunLog.read(d).tracked_errors()[2].size for d in runs)
    same = tmp_path / "same.html"  # one setup: the titles and the test as before
    assert main(["report", str(tmp_path / "runs" / "A"), "--out", str(same)]) == 0
    assert re.findall(r"<h3>([^<]*)</h3>", same.read_text()) == ["Path short"]


def test_runs_of_two_paths_of_one_name_or_two_calibrations_are_tabled_apart(tmp_path, scene):
    """Same file name, other waypoints (or another calibration): they were pooled in one table."""
    import re

    from tandem.sim.experiment import true_calibration

    wp = paper_path("paper2", default_cdm())
    believed = true_calibration(scene, default_cdm())
    T_moved = believed.T_base_cup.copy()
    T_moved[0, 3] += 1e-4  # the screw hole believed 0.1 mm away
    shifted = dataclasses.replace(believed, T_base_cup=T_moved)
    runs = [("one", wp[:3], believed), ("two", wp[5:8], believed), ("three", wp[:3], shifted)]
    for folder, points, calibration in runs:
        short_trial(scene, tmp_path / folder, points, calibration=calibration)
    out = tmp_path / "r.html"
    assert main(["report", str(tmp_path / "one"), str(tmp_path / "two"), "--out", str(out)]) == 0
    titles = re.findall(r"<h3>([^<]*)</h3>", out.read_text())
    assert len(titles) == 2 and all(
        t.startswith("Path short (waypoints = 3, sha256 ") for t in titles
    )
    out = tmp_path / "r2.html"
    assert main(["report", str(tmp_path / "one"), str(tmp_path / "three"), "--out", str(out)]) == 0
    titles = re.findall(r"<h3>([^<]*)</h3>", out.read_text())
    assert len(titles) == 2 and all("controller_calibration" in t for t in titles)


def test_damaged_logs_are_refused_or_warned_about_as_view_does(tmp_path, scene):
    """Header-only ticks are refused by report as by view; a junk row is warned about.

    All-nan ticks but their times (a run stopped before its first reading logs one such; its
    time is the runner's clock) are reported without a numpy warning, and not replayed.
    """
    import shutil
    import warnings

    from tandem.io.runlog import DamagedLogWarning

    run = short_trial(scene, tmp_path / "e", paper_path("paper2", default_cdm())[:3])
    lines = (run / "ticks.csv").read_text().splitlines()
    header = lines[0].split(",")
    text_columns = {"status", "supervision", "active"}
    cases = {
        "header": [lines[0]],
        "nan": [lines[0]]
        + [
            ",".join(
                v if c in text_columns or c == "time_s" else "nan"
                for c, v in zip(header, row.split(","), strict=True)
            )
            for row in lines[1:]
        ],
    }
    for name, rows in cases.items():
        damaged = tmp_path / name
        shutil.copytree(run, damaged)
        (damaged / "ticks.csv").write_text("\n".join(rows) + "\n")
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no numpy warning
            if name == "header":
                with pytest.raises(InvalidInputError, match="has no ticks to report"):
                    write_report([damaged], tmp_path / f"{name}.html")
            else:
                write_report([damaged], tmp_path / f"{name}.html")
            with pytest.raises(InvalidInputError, match="to replay"):
                RecordedRun.read(damaged)
    junk = tmp_path / "junk"
    shutil.copytree(run, junk)
    middle = len(lines) // 2
    (junk / "ticks.csv").write_text("\n".join([*lines[:middle], "x,y", *lines[middle:]]) + "\n")
    with pytest.warns(DamagedLogWarning, match=rf"1 damaged row\(s\) skipped \(line {middle + 1}:"):
        log = RunLog.read(junk)
    assert len(log) == len(lines) - 1
    torn = tmp_path / "torn"  # a crash's torn last line is expected: no warning
    shutil.copytree(run, torn)
    (torn / "ticks.csv").write_text("\n".join(lines) + "\n" + lines[-1][:10])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(RunLog.read(torn)) == len(lines) - 1


def test_a_table_cut_short_is_warned_about(tmp_path, scene):
    """58 of 1,654 rows: the report showed meta's Table I beside a t-test on 23 samples, silently."""
    import shutil

    from tandem.io.runlog import DamagedLogWarning

    run = short_trial(scene, tmp_path / "runs", paper_path("paper2", default_cdm())[:3])
    RunLog.read(run)  # whole: no warning (warnings are errors here)
    cut = tmp_path / "cut"
    shutil.copytree(run, cut)
    lines = (cut / "ticks.csv").read_text().splitlines()
    (cut / "ticks.csv").write_text("\n".join(lines[:60]) + "\n")
    with pytest.warns(DamagedLogWarning, match=r"59 rows, but meta.json's results count \d+ ticks"):
        RunLog.read(cut)


def test_two_paths_of_one_name_are_both_drawn_with_their_digests(tmp_path):
    """Keyed by the name alone, run A's trace was drawn against run B's path (Fig. 7, Fig. 9)."""
    from tandem.report.html import _goal_paths

    wp = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0]])

    def log(name: str, waypoints_mm: np.ndarray, path: str = "p") -> RunLog:
        return RunLog(tmp_path / name, {"path": path}, waypoints_mm, {})

    same = _goal_paths([log("a", wp), log("b", wp.copy())])
    assert list(same) == ["p"]  # one path, twice
    goals = _goal_paths([log("a", wp), log("b", wp + [0.0, 0.0, 1.0]), log("c", wp, "q")])
    assert len(goals) == 3 and "q" in goals
    shifted = [k for k in goals if k.startswith("p (sha256 ")]
    assert len(shifted) == 2
    np.testing.assert_allclose(goals[shifted[1]] - goals[shifted[0]], [[0.0, 0.0, 0.001]] * 2)


class _FullDisk:
    """A text file that takes ``room`` characters, then fails as a full disk does (ENOSPC)."""

    def __init__(self, file, room: int) -> None:
        self._file, self._room = file, room

    def write(self, text: str) -> int:
        if len(text) > self._room:
            raise OSError(28, "No space left on device")
        self._room -= len(text)
        return self._file.write(text)

    def __getattr__(self, name):
        return getattr(self._file, name)


def _full_after(room: int):
    """``open`` for the run log, whose ``ticks.csv`` fills the disk after ``room`` characters."""
    real = open

    def fake_open(path, mode="r", *args, **kwargs):
        file = real(path, mode, *args, **kwargs)
        return _FullDisk(file, room) if str(path).endswith("ticks.csv") and "w" in mode else file

    return fake_open


def test_a_full_disk_mid_run_stops_it_says_why_and_keeps_what_was_written(tmp_path, monkeypatch):
    """The table's write failed: a traceback, no --json, and meta.json left "running".

    Now the run stops at that tick (nothing more is commanded), the error is one line naming
    the file (exit 1), the --json (elsewhere) and meta.json say "stopped" and why, and the rows
    handed over before stay readable.
    """
    from tandem.io import runlog

    monkeypatch.setattr(runlog, "FLUSH_ROWS", 50)
    monkeypatch.setattr(runlog, "open", _full_after(60_000), raising=False)
    out, summary = tmp_path / "out", tmp_path / "summary.json"
    argv = ["run", "--config", "examples/sim.toml", "--path", "examples/short-path.csv"]
    assert main([*argv, "--out", str(out), "--json", str(summary)]) == 1
    record = json.loads(summary.read_text())
    assert record["status"] == "stopped"
    assert "ticks.csv: No space left on device" in record["stop_reason"]
    (run,) = run_directories([out])
    meta = json.loads((run / "meta.json").read_text())
    assert meta["status"] == "stopped" and "No space left" in meta["stop_reason"]
    with pytest.warns(DamagedLogWarning, match=r"the table is cut short"):  # (said on reading)
        log = RunLog.read(run)
    assert 0 < len(log) < record["ticks"]  # the rows before, whole; none after
    times = log.column("time_s")  # every row kept is whole, and none is missing between
    assert np.isfinite(times).all() and np.allclose(np.diff(times), times[0])


def test_a_run_directory_that_cannot_be_written_is_refused_and_left_nowhere(tmp_path, monkeypatch):
    """A disk full at the start left an empty run directory, with a traceback (exit 1)."""
    from tandem.io import runlog

    def no_room(path, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(runlog, "write_json_atomic", no_room)
    with pytest.raises(InvalidInputError, match=r"cannot write the run directory .*No space"):
        RunLogWriter(tmp_path / "run", {}, np.zeros((2, 3)))
    assert not (tmp_path / "run").exists()


def test_a_long_path_name_makes_a_short_run_directory(tmp_path):
    """A path file of a 250-character name: File name too long, a traceback, an --out left."""
    from tandem.io.runlog import MAX_NAME, file_name

    name = "b" * 250
    path = tmp_path / f"{name}.csv"
    path.write_bytes(Path("examples/short-path.csv").read_bytes())
    out = tmp_path / "out"
    argv = ["experiment", "--path", str(path), "--no-figures", "--out", str(out)]
    assert main([*argv, "--set", "run.time_limit_s=1"]) in (0, 1)
    (run,) = run_directories([out])
    assert run.name == f"trial-01-{file_name(name)}-seed0"
    assert len(file_name(name).encode()) == MAX_NAME and file_name(name) != file_name(name + "c")
    assert file_name("paper1") == "paper1"


def test_a_full_disk_at_the_last_rows_says_so_in_the_json(tmp_path, monkeypatch):
    """The table's last rows failed at close: meta.json said so, the --json "completed" only."""
    from tandem.io import runlog

    monkeypatch.setattr(runlog, "FLUSH_ROWS", 10**9)  # every row waits for the close
    monkeypatch.setattr(runlog, "FLUSH_INTERVAL_S", 3600.0)
    monkeypatch.setattr(runlog, "open", _full_after(2_000), raising=False)
    summary = tmp_path / "summary.json"
    argv = ["run", "--config", "examples/sim.toml", "--path", "examples/short-path.csv"]
    assert main([*argv, "--out", str(tmp_path / "out"), "--json", str(summary)]) == 1
    record = json.loads(summary.read_text())
    assert record["status"] == "completed"  # the run did; its log did not
    assert "ticks.csv: No space left on device" in record["log_error"]


@pytest.mark.parametrize(
    ("damage", "words"),
    [
        ("drop marker_y_mm", "its header lacks marker_y_mm"),
        ("nan time_s", "time_s is nan on line 2"),
    ],
)
def test_a_damaged_column_is_refused_not_a_traceback(tmp_path, capsys, damage, words):
    """One of a point's three columns missing, or no time in any row: report and view crashed."""
    import csv

    out = tmp_path / "out"
    argv = ["run", "--config", "examples/sim.toml", "--path", "examples/short-path.csv"]
    assert main([*argv, "--out", str(out), "--set", "run.time_limit_s=1"]) in (0, 1)
    (run,) = run_directories([out])
    with (run / "ticks.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    if damage.startswith("drop"):
        i = rows[0].index("marker_y_mm")
        rows = [r[:i] + r[i + 1 :] for r in rows]
    else:
        for r in rows[1:]:
            r[0] = "nan"
    with (run / "ticks.csv").open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    capsys.readouterr()
    assert main(["report", str(run), "--out", str(tmp_path / "r.html")]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert words in err and "Traceback" not in err


def test_a_run_recorded_before_traversal_s_shows_its_traversal(tmp_path, scene):
    """Its results' duration_s was the traversal: Table I's row showed a dash for it."""
    run = short_trial(scene, tmp_path / "runs", paper_path("paper2", default_cdm())[:4])
    meta = json.loads((run / "meta.json").read_text())
    traversal = meta["results"].pop("traversal_s")
    meta["results"]["duration_s"] = traversal  # as such a run recorded it
    (run / "meta.json").write_text(json.dumps(meta))
    report = tmp_path / "r.html"
    write_report([run], report)
    row = report.read_text().split("Traversal (s, simulated)")[1].split("</tr>")[0]
    assert f"<td>{traversal:.0f}</td>" in row
