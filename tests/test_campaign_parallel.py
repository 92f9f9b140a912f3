"""Trials in worker processes: the same results, logs and seeds as one after the other."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest

from tandem.cli.main import main
from tandem.io.runlog import COLUMNS, RunLog
from tandem.kinematics import default_cdm
from tandem.sim import pool
from tandem.sim.campaign import TrialSpec, run_plan
from tandem.sim.experiment import ExperimentSettings
from tandem.sim.paths import paper_path

#: What differs between two runs of the same trial: wall-clock times and when they ran.
_CLOCK_KEYS = {"wall_s", "mean_solve_ms"}
_CLOCK_COLUMNS = {"solve_time_us"}


def _campaign(scene, tmp_path, name: str, jobs: int, progress: list | None = None):
    wp = paper_path("paper2", default_cdm())[:5]
    specs = [TrialSpec("short", wp, seed) for seed in (1, 2, 3)]
    report = None if progress is None else (lambda i, reached: progress.append((i, reached)))
    return run_plan(
        specs,
        scene=scene,
        settings=ExperimentSettings(),
        cdm=default_cdm(),
        log_root=tmp_path / name,
        jobs=jobs,
        on_progress=report,
    )


def _without_clocks(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in _CLOCK_KEYS}


@pytest.mark.slow
@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_parallel_trials_give_the_serial_results_and_logs(scene, tmp_path, monkeypatch, method):
    """Three trials on two workers: every result, trace and log value as when run serially."""
    if method not in multiprocessing.get_all_start_methods():
        pytest.skip(f"no {method} here")
    monkeypatch.setattr(pool, "start_method", lambda: method)
    progress: list[tuple[int, int]] = []
    serial = _campaign(scene, tmp_path, "serial", jobs=1)
    parallel = _campaign(scene, tmp_path, "parallel", jobs=2, progress=progress)
    assert not serial.interrupted and not parallel.interrupted
    assert [d.name for d in serial.directories] == [d.name for d in parallel.directories]
    assert len(parallel.results) == 3
    for a, b in zip(serial.results, parallel.results, strict=True):
        assert _without_clocks(a.summary()) == _without_clocks(b.summary())
        for f in dataclasses.fields(a):
            va, vb = getattr(a, f.name), getattr(b, f.name)
            if isinstance(va, np.ndarray):
                assert np.array_equal(va, vb), f.name
        assert b.timing is not None and b.timing.ticks > 0
    for da, db in zip(serial.directories, parallel.directories, strict=True):
        la, lb = RunLog.read(da), RunLog.read(db)
        assert la.meta["settings"] == lb.meta["settings"] and la.meta["seed"] == lb.meta["seed"]
        assert _without_clocks(la.meta["results"]) == _without_clocks(lb.meta["results"])
        for name in COLUMNS:
            if name in _CLOCK_COLUMNS:
                continue
            a, b = la.ticks[name], lb.ticks[name]
            assert list(a) == list(b) if a.dtype == object else np.array_equal(a, b, True), name
    # Progress came back from the workers: every trial up to its last waypoint.
    assert {i for i, _ in progress} == {0, 1, 2}
    assert all(max(r for j, r in progress if j == i) == 5 for i in range(3))


def test_different_seeds_give_different_trials_in_parallel(scene, tmp_path):
    """The workers do not share a generator: each trial has its own seed's noise."""
    c = _campaign(scene, tmp_path, "p", jobs=3)
    errors = [r.errors_m for r in c.results]
    assert not np.array_equal(errors[0], errors[1])
    assert [r.seed for r in c.results] == [1, 2, 3]


def test_the_live_view_runs_one_trial_at_a_time(capsys):
    """--view with --jobs N > 1 is refused before anything runs."""
    assert main(["experiment", "--path", "paper2", "--trials", "2", "--view", "--jobs", "2"]) == 2
    assert "--view shows one trial at a time" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize(
    ("sig", "group"),
    [(signal.SIGINT, True), (signal.SIGTERM, False)],
    ids=["Ctrl-C to the process group", "SIGTERM to the command"],
)
def test_a_signal_stops_parallel_trials_cleanly(tmp_path, sig, group):
    """Exit 130; the running trials' logs closed as interrupted; the queued trial never starts."""
    out = tmp_path / "runs"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tandem.cli.main",
            "experiment",
            "--path",
            "paper1",
            "--trials",
            "3",
            "--jobs",
            "2",
            "--out",
            str(out),
            "--no-figures",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        first = out / "trial-01-paper1-seed0" / "ticks.csv"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (
            not first.is_file() or first.read_text().count("\n") < 300
        ):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        if group:  # as a terminal's Ctrl-C: the command and its workers all get it
            os.killpg(proc.pid, sig)
        else:
            os.kill(proc.pid, sig)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    record = json.loads((out / "results.json").read_text())
    assert record["interrupted"] is True and record["jobs"] == 2
    dirs = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert dirs == ["trial-01-paper1-seed0", "trial-02-paper1-seed1"]
    for name in dirs:
        log = RunLog.read(out / name)
        assert log.meta["status"] == "interrupted" and "ended" in log.meta
        assert log.meta["results"]["waypoints_reached"] < 100
    assert [t["status"] for t in record["trials"]] == ["interrupted", "interrupted"]
    assert {t["stop_reason"] for t in record["trials"]} == {f"{sig.name} received"}


@pytest.mark.slow
def test_workers_whose_driver_was_killed_close_their_logs_and_exit(tmp_path):
    """Kill -9 of the command: each worker stops its trial and exits.

    They ran their trials out, then waited for ever (200 MB each) on the pipes to a driver that
    was gone.
    """
    out = tmp_path / "runs"
    argv = ["experiment", "--path", "paper1", "--trials", "2", "--jobs", "2", "--out", str(out)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "tandem.cli.main", *argv, "--no-figures"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    workers: list[int] = []
    try:
        first = out / "trial-01-paper1-seed0" / "ticks.csv"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (
            not first.is_file() or first.read_text().count("\n") < 300
        ):
            assert proc.poll() is None
            time.sleep(0.05)
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
        workers = [int(pid) for pid in children.read_text().split()]
        assert len(workers) == 2
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(os.path.exists(f"/proc/{p}") for p in workers):
            time.sleep(0.1)
        alive = [p for p in workers if os.path.exists(f"/proc/{p}")]
        assert not alive, "the orphaned workers did not exit"
    finally:
        for pid in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
    for run in sorted(p for p in out.iterdir() if p.is_dir()):
        meta = json.loads((run / "meta.json").read_text())
        assert meta["status"] == "interrupted", (run.name, meta["status"])


class _Worker:
    """A pool worker as ``end_broken`` sees it: its sentinel, its exit code, whether it was killed.

    ``codes`` are what successive reads of ``exitcode`` give: None first, for a worker the pool's
    own thread is reaping at that moment (it read None and broke the sweep's attribution).
    """

    def __init__(self, ended: bool, codes: list[int | None]) -> None:
        read, write = os.pipe()
        if ended:
            os.close(write)  # a sentinel is ready once its process has ended
        self._fds = [read] if ended else [read, write]
        self.sentinel = read
        self._codes = codes
        self.killed = False

    @property
    def exitcode(self) -> int | None:
        return self._codes.pop(0) if len(self._codes) > 1 else self._codes[0]

    def kill(self) -> None:
        self.killed = True

    def close(self) -> None:
        for fd in self._fds:
            os.close(fd)


def test_a_broken_pools_dead_worker_is_named_even_while_the_pool_reaps_it():
    """The killed worker's code is read again until the pool's own thread has reaped it.

    It read None once: not attributed, its trial ran again in every new pool and the whole
    sweep failed (seen once in CI).
    """
    dead, alive = _Worker(True, [None, None, -9]), _Worker(False, [None])
    broken = types.SimpleNamespace(_processes={101: dead, 102: alive})
    try:
        assert pool.end_broken(broken) == {101: -9, 102: None}  # type: ignore[arg-type]
        assert alive.killed and not dead.killed
    finally:
        dead.close()
        alive.close()
