"""Run directories (round trip, interruption) and the HTML report."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from tandem.cli.main import main
from tandem.io.runlog import COLUMNS, RunLog, RunLogWriter, run_directories
from tandem.kinematics import default_cdm
from tandem.report import write_report
from tandem.sim.campaign import TrialSpec, run_plan
from tandem.sim.experiment import ExperimentSettings
from tandem.sim.paths import paper_path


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
    """A short run gives an HTML report with Table I, the t-test and five embedded figures."""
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
    ):
        assert text in page
    assert page.count("data:image/png;base64,") == 5
    assert all(f.exists() and f.stat().st_size > 1000 for f in files)
    assert 'src="http' not in page and "src='http" not in page  # self-contained
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "again.html")]) == 0


def test_not_a_run_directory_is_a_clear_error(tmp_path):
    from tandem.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match=r"meta\.json"):
        RunLog.read(tmp_path)
    with pytest.raises(InvalidInputError, match="no tandem run directory"):
        list(run_directories([tmp_path]))
