"""The 26 rows of docs/bad-input.md: each repro, and the behaviour a user expects.

Every test is named after its row. A refusal exits with status 2, names the field, the value and
what is allowed, shows no traceback, and leaves nothing written or run. Where a regression could
only show as a traceback or a hang (signals, ports, concurrent runs), the command runs in a
subprocess with a timeout; elsewhere ``tandem.cli.main.main`` runs in-process.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import tracemalloc
import urllib.request
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tandem.analysis.tracking import distance_to_polyline
from tandem.calibration import (
    PivotMethod,
    fit_cdm,
    pivot_calibration,
    read_poses_csv,
    write_poses_csv,
)
from tandem.calibration.cdm_fit import write_samples_csv
from tandem.calibration.exceptions import CalibrationInputError
from tandem.calibration.pivot import PoorFitWarning
from tandem.cli.main import main
from tandem.config.model import NoEffectWarning
from tandem.control import Status, TickResult
from tandem.errors import InvalidInputError
from tandem.io.runlog import COLUMNS, RunLog, RunLogWriter
from tandem.kinematics import default_cdm
from tandem.kinematics.jit import NUMBA_AVAILABLE
from tandem.sim.calibration_data import cdm_samples, pivot_poses
from tandem.sim.campaign import TrialSpec, run_plan
from tandem.sim.experiment import ExperimentSettings
from tandem.sim.paths import load_path_csv, paper_path, save_path_csv
from tandem.sim.workspace import reach

REPO = Path(__file__).resolve().parents[1]
TANDEM = [sys.executable, "-m", "tandem.cli.main"]
#: Long enough that no regression hangs the suite, short enough to notice one.
TIMEOUT_S = 60
#: Wide consoles, so that rich and argparse do not wrap the messages the tests look for.
WIDE = {"COLUMNS": "400"}


@pytest.fixture(autouse=True)
def _wide_console(monkeypatch):
    for key, value in WIDE.items():
        monkeypatch.setenv(key, value)


def cli(capsys, *args) -> tuple[int, str, str]:
    """``tandem ARGS`` in-process: exit status, stdout, stderr (argparse's exits included)."""
    try:
        code = main([str(a) for a in args])
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return code, out, err


def tandem(
    *args, cwd: Path | None = None, timeout: float = TIMEOUT_S
) -> subprocess.CompletedProcess:
    """``tandem ARGS`` in a subprocess, with a timeout."""
    return subprocess.run(
        [*TANDEM, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env={**os.environ, **WIDE},
        check=False,
    )


def flat(text: str) -> str:
    """Whitespace collapsed, so that wrapped lines read as one."""
    return " ".join(text.split())


def write_path(f: Path, n: int = 3, start: int = 0) -> Path:
    save_path_csv(f, paper_path("paper2", default_cdm())[start : start + n])
    return f


def write_rows(f: Path, header: str, rows: list[str]) -> Path:
    f.write_text("\n".join([header, *rows]) + "\n")
    return f


@pytest.fixture
def short3(tmp_path) -> Path:
    return write_path(tmp_path / "short3.csv", 3)


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory, scene) -> Path:
    root = tmp_path_factory.mktemp("runs")
    run_plan(
        [TrialSpec("short", paper_path("paper2", default_cdm())[:4], 1)],
        scene=scene,
        settings=ExperimentSettings(),
        cdm=default_cdm(),
        log_root=root,
    )
    (run,) = list(root.iterdir())
    return run


@pytest.fixture(scope="module")
def pivot_T(scene) -> np.ndarray:
    return pivot_poses(scene, np.random.default_rng(0))


def read_ticks_with_pandas(run: Path) -> pd.DataFrame:
    """ticks.csv as pandas reads it: every row with exactly the header's fields."""
    frame = pd.read_csv(run / "ticks.csv")
    assert list(frame.columns) == list(COLUMNS)
    return frame


# --- 1 ------------------------------------------------------------------------------------------


def test_row_01_two_runs_into_one_out_are_refused(tmp_path, short3):
    """Two experiments started at once into one --out: one runs, the other is refused (exit 2)."""
    out = tmp_path / "conc"
    cmd = [*TANDEM, "experiment", "--path", str(short3), "--out", str(out), "--no-figures"]
    env = {**os.environ, **WIDE}
    procs = [
        subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        for _ in range(2)
    ]
    results = [(p.wait(timeout=TIMEOUT_S), *p.communicate()) for p in procs]
    assert sorted(code for code, *_ in results) == [0, 2]
    (loser,) = [flat(err) for code, _, err in results if code == 2]
    assert "already exists" in loser or "is not empty" in loser
    assert all("Traceback" not in out + err for _, out, err in results)
    (run,) = [d for d in out.iterdir() if d.is_dir()]
    assert run.name == "trial-01-short3-seed0"
    frame = read_ticks_with_pandas(run)
    assert len(frame) == len(RunLog.read(run)) > 0  # no torn rows: pandas and RunLog agree
    assert json.loads((out / "results.json").read_text())["trials"][0]["path"] == "short3"
    assert not list(run.glob("*.tmp"))  # meta.json's temporary file is private and removed


def test_row_01_a_run_directory_is_claimed_once(tmp_path, short3, capsys):
    """An existing run directory is refused by the writer; a second, different run is refused."""
    taken = tmp_path / "taken"
    taken.mkdir()
    with pytest.raises(InvalidInputError, match="already exists"):
        RunLogWriter(taken, {}, np.zeros((2, 3)))
    out = tmp_path / "C"
    assert cli(capsys, "experiment", "--path", short3, "--out", out, "--no-figures")[0] == 0
    before = sorted(p.name for p in out.iterdir())
    code, stdout, err = cli(
        capsys, "experiment", "--path", short3, "--out", out, "--calibrated", "--no-figures"
    )
    assert code == 2
    assert f"--out {out} is not empty" in flat(err)
    assert "Calibration" not in stdout  # refused before calibrating
    assert sorted(p.name for p in out.iterdir()) == before


# --- 2 ------------------------------------------------------------------------------------------


def test_row_02_a_path_over_10000_waypoints_is_refused_quickly(tmp_path, capsys):
    """huge.csv (10^5 rows) is refused with the count and the limit, in seconds, before a run."""
    wp = paper_path("paper2", default_cdm())[:2] * 1e3
    huge = tmp_path / "huge.csv"
    rows = [",".join(f"{v:.4f}" for v in wp[i % 2]) for i in range(100_000)]
    write_rows(huge, "x_mm,y_mm,z_mm", rows)
    t0 = time.perf_counter()
    code, _, err = cli(capsys, "experiment", "--path", huge, "--out", tmp_path / "o")
    assert time.perf_counter() - t0 < 20
    assert code == 2
    assert "has 100000 waypoints; at most 10000 are allowed" in flat(err)
    assert not (tmp_path / "o").exists()


COMPILED = [
    False,
    pytest.param(True, marks=pytest.mark.skipif(not NUMBA_AVAILABLE, reason="needs numba")),
]


@pytest.mark.parametrize("compiled", COMPILED, ids=["numpy", "compiled"])
@pytest.mark.parametrize(("n_points", "n_waypoints"), [(100_000, 100), (1_000, 10_000)])
def test_row_02_scoring_memory_stays_bounded(n_points, n_waypoints, compiled):
    """10^5 markers, or 10^4 waypoints: peak memory stays far below one markers × segments array."""
    rng = np.random.default_rng(0)
    P = rng.normal(size=(n_points, 3))
    W = np.cumsum(rng.normal(size=(n_waypoints, 3)), axis=0)
    unchunked = n_points * (n_waypoints - 1) * 3 * 8  # bytes of one (N, M, 3) array
    assert unchunked > 200e6
    tracemalloc.start()
    try:
        d = distance_to_polyline(P, W, compiled=compiled)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert d.shape == (n_points,) and np.all(np.isfinite(d)) and np.all(d >= 0)
    assert peak < 100e6


@pytest.mark.parametrize("compiled", COMPILED, ids=["numpy", "compiled"])
def test_row_02_scoring_memory_grows_linearly_with_the_run(compiled):
    """Ten times the markers adds memory per marker, not per marker × waypoint."""
    rng = np.random.default_rng(1)
    W = np.cumsum(rng.normal(size=(200, 3)), axis=0)
    peaks = []
    for n in (10_000, 100_000):
        P = rng.normal(size=(n, 3))
        tracemalloc.start()
        try:
            distance_to_polyline(P, W, compiled=compiled)
            peaks.append(tracemalloc.get_traced_memory()[1])
        finally:
            tracemalloc.stop()
    per_marker = (peaks[1] - peaks[0]) / 90_000
    assert per_marker < 100  # bytes; one row of the unchunked array would be 199 × 24 = 4776


def test_row_02_chunked_distance_agrees_with_brute_force(monkeypatch):
    """In chunks of 5 elements or all at once, the distance equals dense sampling of each segment."""
    rng = np.random.default_rng(2)
    W = np.cumsum(rng.normal(size=(7, 3)), axis=0)
    P = rng.normal(size=(40, 3)) * 2.0 + W.mean(axis=0)
    s = np.linspace(0.0, 1.0, 20_001)[:, None]
    dense = np.vstack([W[i] + s * (W[i + 1] - W[i]) for i in range(len(W) - 1)])
    brute = np.array([np.min(np.linalg.norm(dense - p, axis=1)) for p in P])
    whole = distance_to_polyline(P, W, compiled=False)
    monkeypatch.setattr("tandem.analysis.tracking._CHUNK_ELEMENTS", 5)
    chunked = distance_to_polyline(P, W, compiled=False)
    step = np.max(np.linalg.norm(np.diff(W, axis=0), axis=1)) / 20_000
    assert whole == pytest.approx(brute, abs=step)
    assert chunked == pytest.approx(whole, abs=1e-12)


@pytest.mark.skipif(not NUMBA_AVAILABLE, reason="the compiled distance needs numba")
def test_row_02_the_compiled_distance_is_the_numpy_reference():
    """Random polylines (repeated waypoints, one segment, far points, NaN): the reference's values.

    To rounding (numpy may sum a dot product's three terms in another order elsewhere), and NaN
    exactly where the reference gives NaN.
    """
    rng = np.random.default_rng(3)
    for case in range(60):
        W = np.cumsum(rng.normal(size=(int(rng.integers(2, 40)), 3)), axis=0) * 1e-3
        if case % 3 == 0:
            W[1:3] = W[1]  # a zero-length segment
        P = W[rng.integers(0, len(W), 300)] + rng.normal(size=(300, 3)) * 10.0 ** rng.uniform(-6, 0)
        if case % 4 == 0:
            P[rng.integers(0, 300, 5), rng.integers(0, 3, 5)] = np.nan
        if case % 10 == 0:
            W[-1, 0] = np.nan  # a waypoint that is NaN: every distance is NaN
        want = distance_to_polyline(P, W, compiled=False)
        got = distance_to_polyline(P, W, compiled=True)
        assert np.array_equal(np.isnan(got), np.isnan(want))
        assert got == pytest.approx(want, rel=1e-14, abs=0.0, nan_ok=True)


def test_row_02_reach_works_in_chunks(scene):
    """Reachability of 5·10^4 points stays below 100 MB and answers every point alike."""
    p = paper_path("paper2", default_cdm())[:1]
    P = np.repeat(p, 50_000, axis=0)
    reach(P[:3], default_cdm(), scene.anatomy)  # the CDM table, once
    tracemalloc.start()
    try:
        r = reach(P, default_cdm(), scene.anatomy)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 100e6
    assert r.reachable.all() and r.reachable.shape == (50_000,)


# --- 3 ------------------------------------------------------------------------------------------


def test_row_03_a_segment_leaving_the_workspace_is_refused(tmp_path, capsys):
    """chord.csv: both waypoints reachable, the chord between them not: refused, by how much."""
    chord = write_rows(
        tmp_path / "chord.csv", "x_mm,y_mm,z_mm", ["22.288,0,26.2857", "-22.288,0,26.2857"]
    )
    code, out, err = cli(capsys, "experiment", "--path", chord, "--out", tmp_path / "o")
    assert code == 2
    assert "segment 1->2 by 10.53 mm" in flat(err)  # the wall: a plane ⟂ the entry axis
    assert "add waypoints along the way" in flat(err)
    assert "Mean Error" not in out and not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("setting", "words"),
    [
        (["--cable-max-mm", "1"], "needs 2.71 mm of cable (fixtures.cable_max_mm, --cable-max-mm)"),
        (["--set", "fixtures.wall_depth_mm=9.5"], "mm outside"),
    ],
)
def test_row_03_a_built_in_path_outside_the_workspace_is_refused(tmp_path, capsys, setting, words):
    """paper2 with 1 mm of cable, or a wall 9.5 mm deep: refused before anything moves.

    Built-in paths were not checked: the run moved, into the wall (4 true violations) or until
    the time limit; the same waypoints as a CSV file were refused.
    """
    code, out, err = cli(
        capsys, "experiment", "--path", "paper2", *setting, "--out", tmp_path / "o"
    )
    assert code == 2
    assert "outside the reachable workspace" in flat(err) and words in flat(err)
    assert not (tmp_path / "o").exists()


def test_row_03_exit_1_says_why(tmp_path, capsys):
    """A run that does not reach every waypoint exits 1 with a line saying which and why."""
    f = write_path(tmp_path / "short5.csv", 5)
    code, out, _ = cli(
        capsys, "experiment", "--path", f, "--set", "faults.arm_error_at_s=0.5", "--no-figures"
    )
    assert code == 1
    assert "not a clean run: short5 seed 0: reached 1 of 5 waypoints" in flat(out)
    assert "protective" in out


# --- 4 ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("target", ["nodir/sub/out.json", "."])
@pytest.mark.parametrize("command", ["experiment", "run", "pivot", "handeye"])
def test_row_04_an_output_file_is_checked_before_anything_runs(
    tmp_path, short3, pivot_T, capsys, monkeypatch, command, target
):
    """--json into a missing folder, or at a directory: refused at once, nothing computed."""
    monkeypatch.chdir(tmp_path)
    poses = tmp_path / "poses.csv"
    write_poses_csv(poses, pivot_T)
    argv = {
        "experiment": ["experiment", "--path", short3, "--out", tmp_path / "o"],
        "run": ["run", "--config", REPO / "examples" / "sim.toml", "--path", short3],
        "pivot": ["calibrate", "pivot", "--poses", poses],
        "handeye": ["calibrate", "handeye", "--robot", poses, "--tracker", poses],
    }[command]
    code, out, err = cli(capsys, *argv, "--json", target)
    assert code == 2
    expected = "the folder nodir/sub does not exist" if "/" in target else "is a directory"
    assert f"--json {target}: {expected}" in flat(err)
    assert out == ""  # no table, no progress: nothing ran
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("command", ["experiment", "run", "teleop", "compare"])
def test_row_04_an_existing_json_file_is_not_replaced_without_force(
    tmp_path, short3, capsys, command
):
    """--json over an existing file: refused before anything runs, as calibrate refuses it.

    Every run command replaced it silently; --force replaces it (experiment, run here).
    """
    victim = tmp_path / "keep.json"
    victim.write_text("keep")
    argv = {
        "experiment": ["experiment", "--path", short3, "--no-figures"],
        "run": ["run", "--config", REPO / "examples" / "sim.toml", "--path", short3],
        "teleop": ["teleop", "--input", "script:" + str(REPO / "examples" / "teleop-scrape.csv")],
        "compare": ["compare", "--path", short3],
    }[command]
    code, out, err = cli(capsys, *argv, "--json", victim)
    assert code == 2
    assert f"--json {victim} exists already; give --json another file or --force" in flat(err)
    assert victim.read_text() == "keep" and "waypoints" not in out
    if command in ("experiment", "run"):
        assert cli(capsys, *argv, "--json", victim, "--force")[0] == 0
        assert json.loads(victim.read_text())


@pytest.mark.parametrize("command", ["experiment", "run"])
def test_row_04_a_json_file_inside_out_is_refused(tmp_path, short3, capsys, command):
    """--json OUT/results.json: refused naming both, before --out is made.

    It said 'the folder OUT does not exist' (--out would create it) and would have collided
    with the command's own results.json there.
    """
    argv = {
        "experiment": ["experiment", "--path", short3, "--no-figures"],
        "run": ["run", "--config", REPO / "examples" / "sim.toml", "--path", short3],
    }[command]
    out = tmp_path / "od"
    code, _, err = cli(capsys, *argv, "--out", out, "--json", out / "results.json")
    assert code == 2
    assert f"--json {out / 'results.json'} lies inside --out {out}" in flat(err)
    assert not out.exists()


# --- 5 ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "flag", "value", "reason"),
    [
        (["experiment", "--path", "{short3}"], "--out", "/proc/x", "cannot create it"),
        (
            ["experiment", "--path", "{short3}"],
            "--out",
            "existing_file",
            "exists and is not a directory",
        ),
        (
            ["run", "--config", str(REPO / "examples" / "sim.toml")],
            "--out",
            "/proc/x",
            "cannot create it",
        ),
        (["calibrate", "simulate"], "--out", "/proc/x", "cannot create it"),
        (["calibrate", "simulate"], "--out", "existing_file", "exists and is not a directory"),
        (
            ["calibrate", "cdm", "--samples", "{samples}"],
            "--out",
            "nodir/x.json",
            "the folder nodir does not exist",
        ),
        (
            ["calibrate", "pivot", "--poses", "{poses}"],
            "--json",
            "nodir/x.json",
            "the folder nodir does not exist",
        ),
    ],
)
def test_row_05_an_output_path_that_cannot_be_created_is_refused_first(
    tmp_path, short3, pivot_T, capsys, monkeypatch, argv, flag, value, reason
):
    """/proc/x, an existing file, a missing folder: exit 2 naming the flag, before computing."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "existing_file").write_text("keep me\n")
    poses = tmp_path / "poses.csv"
    write_poses_csv(poses, pivot_T)
    samples = tmp_path / "samples.csv"
    write_samples_csv(samples, *cdm_samples(np.random.default_rng(0)))
    names = {"short3": short3, "samples": samples, "poses": poses}
    argv = [a.format(**{k: str(v) for k, v in names.items()}) for a in argv]
    before = sorted(p.name for p in tmp_path.iterdir())
    code, out, err = cli(capsys, *argv, flag, value)
    assert code == 2
    assert f"error: {flag} {value}: {reason}" in flat(err)
    assert out == ""  # the fit, the calibration, the run: none of them ran
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert (tmp_path / "existing_file").read_text() == "keep me\n"


# --- 6 ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["experiment", "--path", "{short3}", "--out", "seedm1"],
        ["calibrate", "simulate", "--out", "seedm1"],
    ],
)
def test_row_06_a_negative_seed_is_refused_up_front(tmp_path, short3, capsys, monkeypatch, argv):
    """--seed -1: an argparse error naming the value and the bound; no run directory left."""
    monkeypatch.chdir(tmp_path)
    argv = [a.format(short3=short3) for a in argv]
    code, out, err = cli(capsys, *argv, "--seed", "-1")
    assert code == 2
    assert "argument --seed: must be >= 0; got -1" in flat(err)
    assert out == ""
    assert not (tmp_path / "seedm1").exists()


def test_row_06_a_huge_seed_works_up_to_64_bits(tmp_path, capsys):
    """--seed 2**63 - 1 is a valid seed for calibrate simulate; 2**70 is refused, naming the bound.

    Seeds are 64-bit integers wherever they are stored: a sweep with a larger one ran every trial
    and then failed writing its table.
    """
    code, out, _ = cli(
        capsys, "calibrate", "simulate", "--out", tmp_path / "s", "--seed", 2**63 - 1
    )
    assert code == 0
    assert (tmp_path / "s" / "truth.json").is_file() and "wrote" in out
    code, _, err = cli(capsys, "calibrate", "simulate", "--out", tmp_path / "t", "--seed", 2**70)
    assert code == 2
    assert "--seed: must be at most 9223372036854775807" in flat(err)
    assert not (tmp_path / "t").exists()


# --- 7 ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "port"),
    [(["view", "RUN"], "70000"), (["view", "RUN"], "-1"), (["experiment", "--view"], "70000")],
)
def test_row_07_a_port_out_of_range_is_an_argparse_error(tmp_path, argv, port):
    """--port 70000 / -1: argparse refuses it (exit 2, the range named) and nothing hangs."""
    argv = [str(tmp_path) if a == "RUN" else a for a in argv]
    r = tandem(*argv, "--port", port)
    assert r.returncode == 2
    assert f"argument --port: a port must be in 0-65535; got {port}" in flat(r.stderr)
    assert "Traceback" not in r.stderr and "http://" not in r.stdout


def test_row_07_an_unknown_host_is_refused(recorded_run):
    """--host 999.0.0.1: a one-line error naming the host, instead of a silent hang."""
    r = tandem("view", recorded_run, "--host", "999.0.0.1", "--port", "0")
    assert r.returncode == 2
    assert "cannot listen on host '999.0.0.1'" in flat(r.stderr)
    assert "Traceback" not in r.stderr and "http://" not in r.stdout


# --- 8 ------------------------------------------------------------------------------------------


@pytest.fixture
def busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def test_row_08_a_port_in_use_is_refused_by_view(recorded_run, busy_port):
    """`tandem view RUN --port P` with P taken: "port P ... is in use", no URL, exit 2."""
    r = tandem("view", recorded_run, "--port", busy_port)
    assert r.returncode == 2
    assert f"port {busy_port} on 127.0.0.1 is in use; choose another --port" in flat(r.stderr)
    assert "http://" not in r.stdout and "Traceback" not in r.stderr


def test_row_08_a_port_in_use_is_refused_by_experiment_view(tmp_path, short3, busy_port):
    """`experiment --view --port P` with P taken: refused before --out is created or a run starts."""
    out = tmp_path / "o"
    r = tandem("experiment", "--path", short3, "--view", "--port", busy_port, "--out", out)
    assert r.returncode == 2
    assert f"port {busy_port} on 127.0.0.1 is in use" in flat(r.stderr)
    assert "Traceback" not in r.stderr and "waypoints" not in r.stdout
    assert not out.exists()


def test_row_08_port_0_prints_the_url_actually_bound(recorded_run):
    """With --port 0 the URL names the port the server listens on, and that port answers."""
    from tandem.viz.viewer import replay

    stop = threading.Event()
    seen: list[tuple[str, int]] = []

    def ready(url: str) -> None:
        port = int(url.rsplit(":", 1)[1])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as page:
            seen.append((url, page.status))
        stop.set()

    timer = threading.Timer(TIMEOUT_S, stop.set)  # a regression cannot hang the suite
    timer.start()
    try:
        replay(recorded_run, port=0, stop=stop, on_ready=ready)
    finally:
        timer.cancel()
    ((url, status),) = seen
    assert re.fullmatch(r"http://127\.0\.0\.1:\d+", url) and not url.endswith(":0")
    assert status == 200


# --- 9 ------------------------------------------------------------------------------------------


#: Damage to meta.json's values that crashed report or view (TypeError, KeyError, ...).
_META_DAMAGE: dict[str, Callable[[dict], object]] = {
    "anatomyextra": lambda m: m["scene"]["anatomy"].update(bogus=1),
    "cablerangetext": lambda m: m["scene"]["anatomy"].update(cable_range_m="abc"),
    "pathlist": lambda m: m.update(path=[1]),
    "teleoptext": lambda m: m.update(teleop="yes"),
    "posetext": lambda m: m["scene"].update(T_base_cup="x"),
    "cdmtext": lambda m: m["controller_calibration"].update(cdm="hello"),
    "seedhtml": lambda m: m.update(seed="<b>x</b>"),
}


def _damage(run: Path, kind: str) -> None:
    if kind == "badmeta":
        (run / "meta.json").write_text('{\n"format": ,\n}\n')
    elif kind == "zeroticks":
        (run / "ticks.csv").write_text("")
    elif kind == "noticks":
        (run / "ticks.csv").unlink()
    elif kind in ("noscene", "nopath", "nocdm"):
        meta = json.loads((run / "meta.json").read_text())
        if kind == "nocdm":
            del meta["controller_calibration"]["cdm"]
        else:
            del meta[kind[2:]]
        (run / "meta.json").write_text(json.dumps(meta))
    elif kind == "resultslist":
        meta = json.loads((run / "meta.json").read_text())
        meta["results"] = []
        (run / "meta.json").write_text(json.dumps(meta))
    elif kind == "hugefield":
        (run / "waypoints.csv").write_text("x_mm,y_mm,z_mm\n" + "a" * 200_000 + "\n")
    elif kind in _META_DAMAGE:
        meta = json.loads((run / "meta.json").read_text())
        _META_DAMAGE[kind](meta)
        (run / "meta.json").write_text(json.dumps(meta))
    elif kind == "nosolvetime":
        text = (run / "ticks.csv").read_text().split("\n")
        j = text[0].split(",").index("solve_time_us")
        rows = [",".join(v for i, v in enumerate(line.split(",")) if i != j) for line in text]
        (run / "ticks.csv").write_text("\n".join(rows))
    elif kind == "nanwaypoint":
        (run / "waypoints.csv").write_text("x_mm,y_mm,z_mm\nnan,nan,nan\n1,2,3\n")
    else:
        (run / "waypoints.csv").unlink()


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("badmeta", "meta.json is not valid JSON (line 2"),
        ("zeroticks", "ticks.csv is empty: it has no header line"),
        ("noticks", "cannot read {run}/ticks.csv: No such file or directory"),
        ("nowp", "cannot read run waypoints {run}/waypoints.csv: No such file or directory"),
        ("noscene", "{run}/meta.json is damaged: it has no 'scene'"),
        ("nopath", "{run}/meta.json is damaged: it has no 'path'"),
        ("nocdm", "{run}/meta.json is damaged: it has no 'controller_calibration.cdm'"),
        ("hugefield", "waypoints.csv is not a CSV file of numbers: field larger than field"),
        ("resultslist", "{run}/meta.json is damaged: its 'results' must be the run's record"),
        ("anatomyextra", "unexpected keyword argument 'bogus'"),
        ("cablerangetext", "its cable_range_m must be two numbers [m]; got 'abc'"),
        ("pathlist", "{run}/meta.json is damaged: path = [1]: a path's name is a text"),
        ("teleoptext", "teleop = 'yes': a teleoperation's settings are a JSON object"),
        ("posetext", "scene.T_base_cup = 'x': a pose is a finite 4x4 matrix"),
        ("cdmtext", "controller_calibration.cdm = 'hello'"),
        ("seedhtml", "seed = '<b>x</b>': a seed is a whole number"),
        ("nosolvetime", "{run}/ticks.csv is damaged: its header lacks the column solve_time_us"),
        ("nanwaypoint", "{run}/waypoints.csv is damaged: a waypoint is not finite"),
    ],
)
@pytest.mark.parametrize("command", ["view", "report"])
def test_row_09_a_damaged_run_directory_is_a_clear_error(
    tmp_path, recorded_run, capsys, monkeypatch, command, kind, message
):
    """Invalid or incomplete meta.json, bad ticks.csv or waypoints.csv: one line, exit 2.

    A meta.json without a key the readers need, and a field over the csv module's limit, gave
    tracebacks (KeyError, _csv.Error).
    """
    import shutil

    run = tmp_path / f"{kind}_run"
    shutil.copytree(recorded_run, run)
    _damage(run, kind)

    def no_server(*args, **kwargs):
        raise AssertionError("the viewer started a server for a damaged run")

    monkeypatch.setattr("tandem.viz.viewer.SceneView", no_server)
    argv = (
        [command, run, "--port", "0"]
        if command == "view"
        else [command, run, "--out", tmp_path / "r.html"]
    )
    code, out, err = cli(capsys, *argv)
    assert code == 2
    assert message.format(run=run) in flat(err)
    assert "http://" not in out
    assert not (tmp_path / "r.html").exists()


def test_row_09_a_result_the_report_cannot_show_is_refused_before_anything_is_written(
    tmp_path, recorded_run, capsys
):
    """A text where Table I wants a number: a traceback, after the PNG figures were written."""
    import shutil

    run = tmp_path / "texted"
    shutil.copytree(recorded_run, run)
    meta = json.loads((run / "meta.json").read_text())
    meta["results"]["mean_error_mm"] = "x"
    (run / "meta.json").write_text(json.dumps(meta))
    code, _, err = cli(capsys, "report", run, "--out", tmp_path / "r.html")
    assert code == 2
    assert "results.mean_error_mm must be a number or null; got 'x'" in flat(err)
    assert not list(tmp_path.glob("r*"))


# --- 10 -----------------------------------------------------------------------------------------

PATH_TEXT = "x_mm,y_mm,z_mm\n-11.9112,-3.1916,37.9050\n-12.3608,-3.5886,37.6061\n"


@pytest.mark.parametrize(
    ("name", "data", "message"),
    [
        ("utf16.csv", PATH_TEXT.encode("utf-16"), "is UTF-16 text; save it as UTF-8"),
        ("binary.csv", bytes(range(256)) * 4, "is not a text file (it holds binary data)"),
        (
            "latin1.csv",
            PATH_TEXT.replace("x_mm", "x_mm\xb5").encode("latin-1"),
            "is not UTF-8 text",
        ),
    ],
)
def test_row_10_a_file_that_is_not_utf8_text_is_refused(tmp_path, capsys, name, data, message):
    """UTF-16 (Excel "Unicode text"), binary and Latin-1 files: a clear error, exit 2."""
    f = tmp_path / name
    f.write_bytes(data)
    code, _, err = cli(capsys, "experiment", "--path", f)
    assert code == 2
    assert f"path file {f} {message}" in flat(err)
    code, _, err = cli(capsys, "calibrate", "handeye", "--robot", f, "--tracker", f)
    assert code == 2
    assert f"pose file {f} {message}" in flat(err)


def test_row_10_a_utf8_file_with_a_bom_is_read(tmp_path):
    """Excel's "CSV UTF-8" (a byte-order mark first) reads like plain UTF-8."""
    bom = tmp_path / "bom.csv"
    bom.write_bytes(PATH_TEXT.encode("utf-8-sig"))
    plain = tmp_path / "plain.csv"
    plain.write_text(PATH_TEXT)
    assert load_path_csv(bom) == pytest.approx(load_path_csv(plain))


# --- 11 -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["all", "one"])
def test_row_11_negative_cable_lengths_are_refused_by_line(tmp_path, capfd, which):
    """cdm_neg.csv (all negative) and cdm_someneg.csv (one): "cable_mm must be >= 0", the line."""
    cable, tips = cdm_samples(np.random.default_rng(0))
    if which == "all":
        cable = -np.abs(cable) - 1e-4
        line, value = 2, f"{cable[0] * 1e3:g}"
    else:
        cable = cable.copy()
        cable[4] = -0.001
        line, value = 6, "-1"
    f = tmp_path / f"cdm_{which}neg.csv"
    write_samples_csv(f, cable, tips)
    out_file = tmp_path / "x.json"
    code, out, err = cli(capfd, "calibrate", "cdm", "--samples", f, "--out", out_file)
    assert code == 2
    assert f"CDM sample file {f} line {line}: cable_mm must be >= 0" in flat(err)
    assert f"got {value}" in flat(err)
    assert "DLASCL" not in out + err  # LAPACK never sees the data
    assert not out_file.exists()
    with pytest.raises(CalibrationInputError, match="cable lengths >= 0"):
        fit_cdm(cable, tips)


# --- 12 -----------------------------------------------------------------------------------------


def test_row_12_identical_poses_are_refused_by_every_method(tmp_path, pivot_T, capsys):
    """pivot_ident.csv (ten identical poses): every method refuses it with the same message.

    Read from a file, the repeats are refused as such (a tracker's noise never repeats a pose);
    given as arrays, every method says the tool did not pivot.
    """
    f = tmp_path / "pivot_ident.csv"
    write_poses_csv(f, np.repeat(pivot_T[:1], 10, axis=0))
    errors = {}
    for method in ("aos", "two-step", "sphere", "ransac"):
        code, out, err = cli(capsys, "calibrate", "pivot", "--poses", f, "--method", method)
        assert code == 2, method
        assert "Pivot calibration" not in out
        errors[method] = flat(err)
    assert len(set(errors.values())) == 1
    assert "line 3 repeats line 2 to every digit" in errors["aos"]
    for method in (PivotMethod.AOS, PivotMethod.TWO_STEP):
        with pytest.raises(CalibrationInputError, match="two different axes"):
            pivot_calibration(np.repeat(pivot_T[:1], 10, axis=0), method)


# --- 13 -----------------------------------------------------------------------------------------


def test_row_13_a_non_empty_out_is_refused_and_a_report_is_not_overwritten(tmp_path, capsys):
    """A second campaign into C is refused; `tandem report RUN` does not replace C/report.html."""
    short5 = write_path(tmp_path / "short5.csv", 5)
    short3 = write_path(tmp_path / "short3.csv", 3)
    C = tmp_path / "C"
    argv = ["experiment", "--path", short5, "--trials", "2", "--out", C, "--no-figures"]
    assert cli(capsys, *argv)[0] == 0
    report = C / "report.html"
    report.write_text("<html>the 2-trial campaign</html>\n")
    before = {p.name: p.stat().st_mtime_ns for p in C.iterdir()}
    code, out, err = cli(capsys, "experiment", "--path", short3, "--out", C)
    assert code == 2
    assert f"--out {C} is not empty; choose a new directory" in flat(err)
    assert "waypoints" not in out
    assert {p.name: p.stat().st_mtime_ns for p in C.iterdir()} == before
    code, _, err = cli(capsys, "report", C / "trial-01-short5-seed0")
    assert code == 2
    assert f"{report} exists already; give --out another file or --force" in flat(err)
    assert report.read_text() == "<html>the 2-trial campaign</html>\n"
    assert len(json.loads((C / "results.json").read_text())["trials"]) == 2


# --- 14 -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("header", "rows", "words"),
    [
        ("x_mm,y_mm,z_mm", ["-11.9,-3.19,37.9", "-12.3,-3.58,37.6", ",,"], "a waypoint needs"),
        ("t_s,vx_mm_s,vy_mm_s,vz_mm_s", ["0,2.0,0,0", "10,0,0,0", ",,,"], "a row needs t_s"),
        ("cable_mm,x_mm,y_mm,z_mm", ["0,0,0,35", "1,0.5,0,34.9", ",,,"], "needs its cable_mm"),
    ],
    ids=["path", "teleop script", "CDM samples"],
)
def test_a_row_of_empty_fields_in_a_path_or_script_is_named_so(
    tmp_path, capsys, header, rows, words
):
    """A spreadsheet's empty cells (``,,``) read as NaN: the refusal said ``got (nan, nan, nan)``.

    It now says the row holds no values and what to do.
    """
    from tandem.calibration.cdm_fit import read_samples_csv
    from tandem.teleop.inputs_script import InputScript

    f = write_rows(tmp_path / "rows.csv", header, rows)
    read = {"x": load_path_csv, "t": InputScript.load, "c": read_samples_csv}[header[0]]
    with pytest.raises(InvalidInputError) as exc:
        read(f)
    message = str(exc.value)
    assert "line 4: no values (empty fields or nan)" in message and words in message
    assert "delete the row" in message and "got" not in message


def test_row_14_messages_with_brackets_are_printed_verbatim(tmp_path, capsys):
    """Rich markup in a message ([nan, …], a file named [bold]x[/bold].csv) is printed as is."""
    nan = write_rows(
        tmp_path / "nan.csv", "x_mm,y_mm,z_mm", ["-11.9,-3.19,37.9", "nan,-3.5886,37.6061"]
    )
    code, _, err = cli(capsys, "experiment", "--path", nan)
    assert code == 2
    assert f"path file {nan} line 3: values must be finite; got (nan, -3.5886, 37.6061)" in flat(
        err
    )
    odd = tmp_path / "[bold]x[/bold].csv"
    code, _, err = cli(capsys, "experiment", "--path", odd)
    assert code == 2
    assert f"cannot read path file {odd}: no such file" in flat(err)


# --- 15 -----------------------------------------------------------------------------------------


def test_row_15_a_path_in_metres_gets_a_units_hint(tmp_path, capsys):
    """metres2.csv (0.01, 0.0, 0.03): refused with "are these metres? … millimetres"."""
    f = write_rows(tmp_path / "metres2.csv", "x_mm,y_mm,z_mm", ["0.01,0.0,0.03", "0.012,0.0,0.031"])
    code, _, err = cli(capsys, "experiment", "--path", f)
    assert code == 2
    assert (
        "within 1 mm of the hole centre: are these metres? Path files are in millimetres"
        in flat(err)
    )


# --- 16, 17 -------------------------------------------------------------------------------------


def _signal_mid_run(argv: list[str], ticks: Path, sig: signal.Signals) -> tuple[int, str, str]:
    """Run ``tandem argv``; send ``sig`` once ``ticks`` holds 500 rows (4 s of a 90 s path)."""
    proc = subprocess.Popen(
        [*TANDEM, *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **WIDE},
    )
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline and proc.poll() is None:
        if ticks.exists() and ticks.read_bytes().count(b"\n") > 500:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before the signal"
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=TIMEOUT_S)
    return proc.returncode, stdout, stderr


def _interrupt(tmp_path: Path, sig: signal.Signals, *extra: str) -> tuple[int, str, str, Path]:
    out = tmp_path / "sig"
    argv = ["experiment", "--path", "paper2", "--out", str(out), *extra]
    code, stdout, stderr = _signal_mid_run(argv, out / "trial-01-paper2-seed0" / "ticks.csv", sig)
    return code, stdout, stderr, out


def _check_interrupted(code: int, stdout: str, stderr: str, out: Path, name: str) -> None:
    assert code == 130
    # (The trial cut short is no finished one: it was counted as one.)
    assert (
        f"interrupted ({name}) after 0 finished trial(s) and 1 not finished (in the table as far "
        f"as it ran); partial run in {out}"
    ) in flat(stdout)
    assert "Traceback" not in stderr
    run = out / "trial-01-paper2-seed0"
    log = RunLog.read(run)
    assert log.meta["status"] == "interrupted"
    assert len(read_ticks_with_pandas(run)) == len(log) > 500
    results = json.loads((out / "results.json").read_text())
    assert results["interrupted"] is True
    assert results["trials"][0]["status"] == "interrupted"


def test_row_16_sigint_ends_the_experiment_with_partial_results(tmp_path):
    """Ctrl-C (SIGINT) mid-run: "interrupted; partial run in DIR", exit 130, results and report."""
    code, stdout, stderr, out = _interrupt(tmp_path, signal.SIGINT)
    _check_interrupted(code, stdout, stderr, out, "SIGINT")
    assert (out / "report.html").is_file()


def test_row_16_a_run_shorter_than_a_second_still_gets_its_report(tmp_path, capsys):
    """A trial with under a second of tracked samples (interrupted early, or a tiny path)."""
    from tandem.sim.paths import ShortPathWarning

    f = write_rows(tmp_path / "tiny.csv", "x_mm,y_mm,z_mm", PATH_TEXT.splitlines()[1:])
    with warnings.catch_warnings():
        warnings.simplefilter("always", ShortPathWarning)  # it is within the 1 mm tolerance
        code, _, err = cli(capsys, "experiment", "--path", f, "--out", tmp_path / "o")
    assert code == 0
    assert "warning: path tiny: every waypoint lies within the waypoint tolerance" in flat(err)
    assert (tmp_path / "o" / "report.html").is_file()


def test_row_17_sigterm_is_treated_like_sigint(tmp_path):
    """SIGTERM (kill -TERM) mid-run: status "interrupted" (not "running"), exit 130, results written."""
    code, stdout, stderr, out = _interrupt(tmp_path, signal.SIGTERM, "--no-figures")
    _check_interrupted(code, stdout, stderr, out, "SIGTERM")


# --- 18-22 --------------------------------------------------------------------------------------


def test_row_18_paper_with_path_or_trials_is_refused(tmp_path, capsys):
    """--paper --path my.csv --trials 7: an error naming both conflicting options."""
    code, out, err = cli(capsys, "experiment", "--paper", "--path", "my.csv", "--trials", "7")
    assert code == 2
    assert (
        "--paper runs the paper's own paths and trials; it cannot be combined with --path, --trials"
        in flat(err)
    )
    assert out == ""


def test_row_19_a_zero_length_path_is_refused(tmp_path, capsys):
    """alldup.csv (2 identical waypoints): refused, instead of t = nan."""
    f = write_rows(tmp_path / "alldup.csv", "x_mm,y_mm,z_mm", ["-11.9,-3.19,37.9"] * 2)
    code, out, err = cli(capsys, "experiment", "--path", f)
    assert code == 2
    assert f"path file {f} has zero length: all 2 waypoints are the same point" in flat(err)
    assert "metres?" not in flat(err)
    assert "nan" not in out


def test_row_19_a_waypoint_repeated_in_a_row_is_refused(tmp_path, capsys):
    """A repeated waypoint counted as reached twice ("7/7 waypoints" of 6 points: a review)."""
    rows = ["-11.9,-3.19,37.9", "-12.5,-3.19,37.9", "-12.5,-3.19,37.9", "-13.0,-3.0,37.5"]
    f = write_rows(tmp_path / "dup.csv", "x_mm,y_mm,z_mm", rows)
    code, out, err = cli(capsys, "experiment", "--path", f)
    assert code == 2 and out == ""
    assert f"path file {f} lines 3 and 4: the same waypoint twice in a row" in flat(err)


def test_a_path_written_in_metres_is_refused_with_the_units_hint(tmp_path, capsys):
    """Two distinct waypoints 0.6 µm apart (metres in mm columns): not "the same point"."""
    f = write_rows(
        tmp_path / "metres.csv",
        "x_mm,y_mm,z_mm",
        ["-0.0119,-0.00319,0.0379", "-0.0123,-0.0035,0.0376"],
    )
    code, out, err = cli(capsys, "experiment", "--path", f)
    assert code == 2
    msg = flat(err)
    assert f"path file {f} has zero length: its 2 waypoints span 0.588 µm in all" in msg
    assert "are these metres? Path files are in millimetres" in msg
    f = write_rows(tmp_path / "close.csv", "x_mm,y_mm,z_mm", ["1.0,2.0,30.0", "1.000001,2.0,30.0"])
    code, out, err = cli(capsys, "experiment", "--path", f)
    assert code == 2
    msg = flat(err)
    assert "its 2 waypoints span 0.001 µm in all" in msg  # not rounded to zero
    assert "are these metres?" not in msg  # 30 mm from the hole: millimetres
    assert out == ""


def test_row_20_huge_values_are_refused_compactly_without_warnings(tmp_path, capsys):
    """huge_val.csv (1e308): refused by line with compact numbers; no numpy warning leaks."""
    f = write_rows(
        tmp_path / "huge_val.csv", "x_mm,y_mm,z_mm", ["-11.9,-3.19,37.9", "1e308,0,37.9"]
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, _, err = cli(capsys, "experiment", "--path", f)
    assert code == 2
    assert f"path file {f} line 3: each coordinate must lie within 1000 mm" in flat(err)
    assert "got (1e+308, 0.0, 37.9) mm" in flat(err)
    assert not re.search(r"\d{20}", err)
    assert not caught and "RuntimeWarning" not in err


def test_row_20_far_but_finite_values_are_shown_compactly(tmp_path, capsys):
    """A waypoint 900 mm out: the unreachable-waypoint message, numbers short, no warnings."""
    f = write_rows(tmp_path / "far.csv", "x_mm,y_mm,z_mm", ["-11.9,-3.19,37.9", "900,0,37.9"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, _, err = cli(capsys, "experiment", "--path", f)
    assert code == 2
    assert "#2 (900.00, 0.00, 37.90) mm" in flat(err)
    assert not caught


def test_row_21_a_typo_in_a_built_in_path_gets_a_hint(capsys):
    """--path paper3: the built-in paths, and "did you mean 'paper2'?"."""
    code, _, err = cli(capsys, "experiment", "--path", "paper3")
    assert code == 2
    assert "built-in paths are paper1, paper2" in flat(err)
    assert flat(err).endswith("did you mean 'paper2'?")


def test_row_22_too_many_trials_are_refused_at_once(capsys):
    """--trials 100000000: refused in well under a second's work, naming the bound."""
    t0 = time.perf_counter()
    code, out, err = cli(capsys, "experiment", "--trials", "100000000")
    assert time.perf_counter() - t0 < 10
    assert code == 2
    assert "--trials must be in 1..1000; got 100000000" in flat(err)
    assert out == ""


# --- 23 -----------------------------------------------------------------------------------------


def test_row_23_warnings_go_to_stderr_before_the_result(tmp_path, pivot_T, capsys, monkeypatch):
    """pivot_nan.csv: the skipped-row warning is on stderr (not stdout), printed before the table."""
    T = pivot_T.copy()
    T[2] = np.nan
    f = tmp_path / "pivot_nan.csv"
    write_poses_csv(f, T)
    code, out, err = cli(capsys, "calibrate", "pivot", "--poses", f)
    assert code == 0
    assert "warning" not in out and "Pivot calibration" in out
    assert (
        f"warning: pose file {f}: 1 of 20 rows are NaN (tool not visible) and were skipped (line 4)"
        in flat(err)
    )
    both = io.StringIO()  # one stream for both, as a terminal shows them
    monkeypatch.setattr(sys, "stdout", both)
    monkeypatch.setattr(sys, "stderr", both)
    assert main(["calibrate", "pivot", "--poses", str(f)]) == 0
    text = both.getvalue()
    assert 0 <= text.index("warning:") < text.index("Pivot calibration")


def test_row_23_a_warning_is_not_lost_when_an_error_follows(tmp_path, capsys):
    """All-NaN poses: the warning, then the error, both on stderr; exit 2."""
    f = tmp_path / "pivot_allnan.csv"
    write_poses_csv(f, np.full((5, 4, 4), np.nan))
    code, out, err = cli(capsys, "calibrate", "pivot", "--poses", f)
    assert code == 2
    assert out == ""
    text = flat(err)
    assert "5 of 5 rows are NaN" in text
    assert text.index("warning:") < text.index(
        "error: pivot calibration needs at least 3 visible poses; got 0"
    )


# --- 24 -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "fragments"),
    [
        (
            [],
            [
                "Exit status: 0 success, 1 goal not met",
                "2 bad input (nothing moved), 130 interrupted",
            ],
        ),
        (
            ["experiment"],
            [
                "origin at the centre of the screw hole, z along the entry axis",
                "Exit status",
                "130 interrupted",
            ],
        ),
        (["view"], ["port to listen on (0-65535; default 8080)", "cup frame", "Exit status"]),
        (["report"], ["--force", "overwrite the HTML file", "Exit status"]),
        (["bench"], ["seed of the random states (default: 0)", "a flag: it takes no file"]),
        (["calibrate"], ["Exit status: 0 done; 2 bad input"]),
        (
            ["calibrate", "pivot"],
            ["p_RCM, the origin of the cup frame", "(default: aos)", "Exit status"],
        ),
        (["calibrate", "handeye"], ["(default: shah)", "F_Base", "Exit status"]),
        (["calibrate", "cdm"], ["free-bending samples", "cable_mm >= 0", "Exit status"]),
        (
            ["calibrate", "simulate"],
            ["seed of the simulated noise, an integer >= 0 (default: 0)", "Exit status"],
        ),
    ],
)
def test_row_24_the_help_is_complete(capsys, argv, fragments):
    """Every command has a description; defaults, the cup frame and exit codes are stated."""
    code, out, _ = cli(capsys, *argv, "--help")
    assert code == 0
    for fragment in fragments:
        assert fragment in flat(out), fragment


def test_row_24_tandem_without_a_command_exits_2(capsys):
    """`tandem` alone: usage on stderr and exit status 2."""
    code, out, err = cli(capsys)
    assert code == 2
    assert "a command is required" in err and out == ""


# --- 25 -----------------------------------------------------------------------------------------


def test_row_25_pose_errors_name_the_file_line(tmp_path, capsys):
    """pivot_unnorm.csv: "line 4" (the file line, header = line 1), as path errors say."""
    rows = ["1,0,0,0,0,0,0", "", "0.9,0,0,0,1,2,3"]  # a blank line 3, the bad pose on line 4
    f = write_rows(tmp_path / "pivot_unnorm.csv", "qw,qx,qy,qz,x_mm,y_mm,z_mm", rows)
    code, _, err = cli(capsys, "calibrate", "pivot", "--poses", f)
    assert code == 2
    assert (
        f"pose file {f} line 4: quaternion (0.9, 0, 0, 0) has norm 0.9; a rotation needs norm 1"
        in flat(err)
    )
    assert not re.search(r"\brow \d", err)
    g = write_rows(
        tmp_path / "pivot_inf.csv",
        "qw,qx,qy,qz,x_mm,y_mm,z_mm",
        ["1,0,0,0,0,0,0", "1,0,0,0,inf,0,0"],
    )
    with pytest.raises(CalibrationInputError, match=r"line 3: values must be finite numbers"):
        read_poses_csv(g)


# --- 26 -----------------------------------------------------------------------------------------


def test_row_26_the_sphere_fit_needs_four_poses(tmp_path, pivot_T, capsys):
    """pivot3.csv: sphere refuses 3 poses (4 unknowns); aos on the same file is right."""
    f = tmp_path / "pivot3.csv"
    write_poses_csv(f, pivot_T[:3])
    code, out, err = cli(capsys, "calibrate", "pivot", "--poses", f, "--method", "sphere")
    assert code == 2
    assert (
        "the sphere fit needs at least 4 visible poses (a sphere has four unknowns); got 3"
        in flat(err)
    )
    assert out == ""
    code, out, err = cli(capsys, "calibrate", "pivot", "--poses", f, "--method", "aos")
    assert code == 0 and "bad fit" not in err
    # Three poses determine the pivot, poorly: the warning says so (1σ of millimetres).
    assert "the pivot point is poorly determined" in flat(err)


def test_row_26_a_bad_fit_is_warned_about(tmp_path, pivot_T, capsys):
    """Poses whose tip moved by millimetres: the RMS is reported as a bad fit, on stderr.

    One whose tip moved by centimetres is no calibration: refused, nothing written.
    """
    T = pivot_T.copy()
    gross = T.copy()
    gross[:, :3, 3] += np.random.default_rng(3).normal(scale=0.01, size=(len(T), 3))
    g = tmp_path / "pivot_gross.csv"
    write_poses_csv(g, gross)
    code, out, err = cli(capsys, "calibrate", "pivot", "--poses", g, "--json", tmp_path / "g.json")
    assert code == 2 and "these poses give no calibration" in flat(err)
    assert not (tmp_path / "g.json").exists()
    T[:, :3, 3] += np.random.default_rng(3).normal(scale=0.0015, size=(len(T), 3))
    with pytest.warns(PoorFitWarning, match="bad fit"):
        pivot_calibration(T, PivotMethod.AOS)
    f = tmp_path / "pivot_moved.csv"
    write_poses_csv(f, T)
    code, out, err = cli(capsys, "calibrate", "pivot", "--poses", f)
    assert code == 0 and "Pivot calibration" in out
    assert re.search(
        r"warning: pivot calibration \(aos\): RMS residual [\d.]+ mm is above 1 mm, a bad fit",
        flat(err),
    )


def test_row_26_good_poses_give_no_warning(scene):
    """Simulated pivot poses (tracker noise only) fit well: no warning from aos, two-step, ransac."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for method in (PivotMethod.AOS, PivotMethod.TWO_STEP, PivotMethod.RANSAC):
            r = pivot_calibration(pivot_poses(scene, np.random.default_rng(0)), method)
            assert r.rms_m < 0.001


@pytest.mark.parametrize("shape", [(6,), (4, 4), (33,), (40, 3)])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_the_finite_check_finds_any_non_finite_element(shape, bad):
    # Small arrays are checked as plain floats, large ones by numpy: both must find every value.
    from tandem._validate import all_finite

    rng = np.random.default_rng(sum(shape))
    arr = rng.normal(size=shape) * 1e300  # large but finite values
    assert all_finite(arr)
    for flat in range(arr.size):
        broken = arr.copy()
        broken.flat[flat] = bad
        assert not all_finite(broken)
        assert not all_finite(broken.T)  # a non-contiguous view too


def test_a_configurations_igtl_host_or_rate_without_a_port_is_warned_about(tmp_path, capsys):
    """[igtl] host = "0.0.0.0" with no port streamed nothing, silently (--igtl-host is refused)."""
    cfg = tmp_path / "c.toml"
    path = REPO / "examples" / "short-path.csv"
    cfg.write_text(f'[run]\npath = "{path}"\n[igtl]\nhost = "0.0.0.0"\n')
    with warnings.catch_warnings():
        warnings.simplefilter("always", NoEffectWarning)  # shown, not raised
        _, _, err = cli(capsys, "run", "--config", cfg, "--set", "run.time_limit_s=0.5")
    assert "igtl.host = '0.0.0.0' has no effect without igtl.port" in flat(err)
    # The default host beside a port commented out (examples/sim.toml): no word.
    _, _, err = cli(
        capsys, "run", "--config", REPO / "examples" / "sim.toml", "--set", "run.time_limit_s=0.5"
    )
    assert "has no effect" not in flat(err)


@pytest.mark.parametrize("command", ["run", "experiment", "compare"])
def test_force_without_an_output_file_is_refused(tmp_path, capsys, command):
    """--force without --json changed nothing and was accepted (run --check refused it)."""
    argv = {
        "run": ["run", "--config", REPO / "examples" / "sim.toml"],
        "experiment": ["experiment", "--path", "paper2", "--no-figures"],
        "compare": ["compare", "--path", "paper2"],
    }[command]
    code, out, err = cli(capsys, *argv, "--force")
    assert code == 2 and "--force has no effect without --json" in flat(err)
    assert out == ""


@pytest.mark.parametrize("command", ["run", "teleop"])
def test_an_igtl_host_without_a_port_is_refused(tmp_path, capsys, command):
    """--igtl-host alone would stream nothing: refused before anything runs, naming the option."""
    argv = {
        "run": ["run", "--config", REPO / "examples" / "sim.toml"],
        "teleop": ["teleop", "--input", "script:" + str(REPO / "examples" / "teleop-scrape.csv")],
    }[command]
    out_dir = tmp_path / "o"
    code, out, err = cli(capsys, *argv, "--igtl-host", "0.0.0.0", "--out", out_dir)
    assert code == 2
    assert "--igtl-host 0.0.0.0 has no effect without a port" in flat(err)
    assert "give --igtl PORT (or igtl.port in the configuration)" in flat(err)
    assert not out_dir.exists()


# --- a new user's pass, 2026-12-24: outputs over inputs, conflicting options, options unused ---


def _calibration_data(tmp_path: Path) -> Path:
    data = tmp_path / "data"
    assert main(["calibrate", "simulate", "--out", str(data)]) == 0
    return data


@pytest.mark.parametrize("force", [False, True])
@pytest.mark.parametrize(
    ("what", "output", "read"),
    [
        ("cdm", "--out", "--samples"),
        ("cdm", "--json", "--samples"),
        ("pivot", "--json", "--poses"),
        ("handeye", "--json", "--robot"),
        ("handeye", "--json", "--tracker"),
    ],
)
def test_a_calibration_output_that_is_its_own_input_is_refused(
    tmp_path, capsys, what, output, read, force
):
    """Even with --force: the measured data would be replaced by the result."""
    data = _calibration_data(tmp_path)
    files = {
        "--samples": data / "cdm_samples.csv",
        "--poses": data / "pivot_poses.csv",
        "--robot": data / "flange_poses.csv",
        "--tracker": data / "jig_poses.csv",
    }
    inputs = {"cdm": ["--samples"], "pivot": ["--poses"], "handeye": ["--robot", "--tracker"]}
    argv = ["calibrate", what, *(a for flag in inputs[what] for a in (flag, files[flag]))]
    if what == "cdm" and output == "--json":
        argv += ["--out", tmp_path / "cdm.json"]
    before = files[read].read_bytes()
    argv += [output, files[read]] + (["--force"] if force else [])
    code, _, err = cli(capsys, *argv)
    assert code == 2
    assert f"{output} {files[read]} is an input of this command ({read}); it would be" in flat(err)
    assert files[read].read_bytes() == before


@pytest.mark.parametrize("command", ["experiment-path", "experiment-config", "run", "teleop"])
def test_a_json_summary_over_the_commands_own_input_is_refused(tmp_path, capsys, command):
    config = tmp_path / "c.toml"
    config.write_text((REPO / "examples" / "sim.toml").read_text())
    path = write_path(tmp_path / "p.csv", 3)
    script = tmp_path / "s.csv"
    script.write_text((REPO / "examples" / "teleop-scrape.csv").read_text())
    argv, victim, reader = {
        "experiment-path": (["experiment", "--path", path], path, "--path"),
        "experiment-config": (
            ["experiment", "--config", config, "--path", path],
            config,
            "--config",
        ),
        "run": (["run", "--config", config], config, "--config"),
        "teleop": (
            ["teleop", "--input", f"script:{script}", "--lesion", "synthetic"],
            script,
            "--input",
        ),
    }[command]
    before = victim.read_bytes()
    code, out, err = cli(capsys, *argv, "--json", victim)
    assert code == 2
    assert f"--json {victim} is an input of this command ({reader}); it would be" in flat(err)
    assert victim.read_bytes() == before


def test_handeye_refuses_one_file_for_both_devices(tmp_path, capsys):
    """The same file twice gave identity transforms and a 'perfect' RMS of 0."""
    data = _calibration_data(tmp_path)
    f = data / "flange_poses.csv"
    copy = tmp_path / "copy.csv"
    copy.write_bytes(f.read_bytes())
    for tracker in (f, copy):
        code, out, err = cli(capsys, "calibrate", "handeye", "--robot", f, "--tracker", tracker)
        assert code == 2
        assert "the robot's flange poses and the tracked jig's poses are the same" in flat(err)
        assert "T_flange_jig" not in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            [
                "experiment",
                "--path",
                "{p}",
                "--controller",
                "paper",
                "--set",
                "controller.mode=tandem",
            ],
            "--controller paper and --set controller.mode=tandem set controller.mode differently",
        ),
        (
            ["experiment", "--path", "{p}", "--set", "run.path=paper2"],
            "--path {p} and --set run.path=paper2 set run.path differently",
        ),
        (
            ["experiment", "--path", "{p}", "--seed", "3", "--set", "run.seed=5"],
            "--seed 3 and --set run.seed=5 set run.seed differently",
        ),
        (
            [
                "experiment",
                "--path",
                "{p}",
                "--set",
                "controller.kp=0.5",
                "--set",
                "controller={{kp=0.6}}",
            ],
            "--set controller.kp=0.5 and --set controller={{kp=0.6}} set controller.kp differently",
        ),
        (
            ["experiment", "--paper", "--set", "run.path=paper2"],
            "--paper runs the paper's own paths and trials; it cannot be combined with --set "
            "run.path",
        ),
        (
            [
                "teleop",
                "--input",
                "script:{s}",
                "--lesion",
                "synthetic:4",
                "--set",
                "teleop.lesion='synthetic:3'",
            ],
            "--lesion synthetic:4 and --set teleop.lesion='synthetic:3' set teleop.lesion",
        ),
        (
            [
                "teleop",
                "--input",
                "script:{s}",
                "--time-limit-s",
                "1",
                "--set",
                "teleop.time_limit_s=5",
            ],
            "--time-limit-s 1 and --set teleop.time_limit_s=5 set teleop.time_limit_s differently",
        ),
        (
            [
                "run",
                "--config",
                "{c}",
                "--jacobian",
                "adaptive",
                "--set",
                "controller.jacobian='static'",
            ],
            "--jacobian adaptive and --set controller.jacobian='static' set controller.jacobian",
        ),
        (
            ["experiment", "--path", "{p}", "--port", "9000"],
            "--port 9000 without a live view has no effect; add --view",
        ),
        (
            ["teleop", "--input", "script:{s}", "--host", "0.0.0.0", "--port", "9999"],
            "--host 0.0.0.0 and --port 9999 without a live view have no effect",
        ),
        (
            ["run", "--config", "{c}", "--check", "--out", "{d}", "--json", "{d}.json"],
            "--check connects, reads and prints a table: it writes no run and streams nothing, "
            "so --out, --json would have no effect; leave them out",
        ),
        (
            ["run", "--config", "{c}", "--check", "--igtl-host", "1.2.3.4"],
            "so --igtl-host would have no effect; leave it out",
        ),
        (
            ["compare", "--path", "{p}", "--set", "run.path=paper2"],
            "--path {p} and --set run.path=paper2 set run.path differently",
        ),
        (
            ["compare", "--path", "{p}", "--seed", "1", "--set", "run.seed=5"],
            "--seed 1 and --set run.seed=5 set run.seed differently",
        ),
        (
            [
                "sweep",
                "--config",
                "{w}",
                "--set",
                "controller.kp=0.5",
                "--set",
                "controller.kp=0.6",
            ],
            "--set controller.kp=0.5 and --set controller.kp=0.6 set controller.kp differently",
        ),
    ],
)
def test_options_that_conflict_or_do_nothing_are_refused(tmp_path, capsys, argv, message):
    """Before, one of the two silently won (not always the same one), or the option was dropped."""
    names = {
        "p": write_path(tmp_path / "p.csv", 3),
        "s": REPO / "examples" / "teleop-scrape.csv",
        "c": REPO / "examples" / "sim.toml",
        "d": tmp_path / "d",
        "w": REPO / "examples" / "sweep-small.toml",
    }
    code, out, err = cli(capsys, *(a.format(**names) for a in argv))
    assert code == 2
    assert message.format(**names) in flat(err)
    assert not (tmp_path / "d").exists() and "waypoints" not in out


def test_calibrated_is_refused_with_a_configuration_of_calibration_files(tmp_path, capsys):
    """--calibrated once replaced the configured files by a simulated calibration, silently."""
    config = tmp_path / "files.toml"
    config.write_text(
        "[calibration]\nsource = 'files'\nhandeye = 'he.json'\npivot = 'pv.json'\n"
        "entry_axis_ref = [0.0, 0.0, 1.0]\n"
    )
    path = write_path(tmp_path / "p.csv", 3)
    code, out, err = cli(capsys, "experiment", "--calibrated", "--config", config, "--path", path)
    assert code == 2
    assert f"--calibrated calibrates the simulated setup, but {config} sets" in flat(err)
    assert "calibration.source = 'files' (the calibration files would not be used)" in flat(err)
    assert "waypoints" not in out


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("calibration.entry_axis_ref=[0.0, 1.0]", "entry_axis_ref = [0.0, 1.0]: needs 3 values"),
        ("calibration.entry_axis_ref=[0, 0, 0]", "must be a direction, not the zero vector"),
        ("calibration.cup_x_axis_ref=[0, 0, 0, 1]", "cup_x_axis_ref = [0, 0, 0, 1]: needs 3"),
        ("run.rate_hz=0.001", "run.rate_hz = 0.001: Input should be greater than or equal to 10"),
        ("fixtures.cable_max_mm=0.005", "probably a length in metres given as mm"),
        ("sim.tracker.noise_rms_mm=0.00035", "probably a noise in metres given as mm"),
        ("sim.calibration.tracker_noise_mm=0.00035", "probably a noise in metres given as mm"),
        ("controller.tracker_noise_mm=0.00035", "probably a noise in metres given as mm"),
        ("controller.waypoint_tolerance_mm=0.001", "probably a tolerance in metres given as mm"),
        ("fixtures.axis_tolerance_deg=0.21", "probably an angle in radians given as degrees"),
        ("fixtures.wall_depth_mm=12", "fixtures.wall_depth_mm = 12: Input should be less than 10"),
    ],
)
def test_likely_unit_mistakes_and_malformed_vectors_are_refused(tmp_path, capsys, item, message):
    """No numpy warning first, no 'Field required' for a short list, no one-tick 1000 s period."""
    code, out, err = cli(
        capsys, "experiment", "--path", write_path(tmp_path / "p.csv"), "--set", item
    )
    assert code == 2
    assert message in flat(err)
    assert "warning" not in err and "waypoints" not in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["experiment", "--set", "igtl.port=18944"],
            "--set igtl.port=18944: it would have no effect",
        ),
        (["experiment", "--set", "teleop.margin_mm=1"], "--set teleop.margin_mm=1: it would have"),
        (
            ["compare", "--b", "teleop.margin_mm=1"],
            "--b teleop.margin_mm=1: it would have no effect",
        ),
    ],
)
def test_experiment_settings_without_effect_are_refused(tmp_path, capsys, argv, message):
    """igtl.* and teleop.* on an experiment were accepted and ignored (a sweep refused them)."""
    code, out, err = cli(capsys, *argv, "--path", write_path(tmp_path / "p.csv"))
    assert code == 2 and message in flat(err) and "waypoints" not in out


def test_a_noiseless_simulated_tracker_is_allowed():
    from tandem.config import load_config

    assert load_config(None, ["sim.tracker.noise_rms_mm=0"]).sim.tracker.noise_rms_mm == 0.0


def test_cdm_samples_with_the_cable_in_metres_get_a_hint(tmp_path, capsys):
    cable, tips = cdm_samples(np.random.default_rng(0))
    f = tmp_path / "metres.csv"
    write_samples_csv(f, cable * 1e-3, tips)  # the cable column 1000x too small
    code, _, err = cli(capsys, "calibrate", "cdm", "--samples", f, "--out", tmp_path / "c.json")
    assert code == 2
    assert "(are these metres? The cable column is in mm)" in flat(err)


def test_view_of_a_missing_folder_says_it_does_not_exist(tmp_path, capsys):
    code, _, err = cli(capsys, "view", tmp_path / "nowhere")
    assert code == 2
    assert f"{tmp_path / 'nowhere'} does not exist" in flat(err)


def test_a_path_named_like_markup_is_shown_as_named(tmp_path, capsys):
    f = write_path(tmp_path / "[red]p.csv", 3)
    code, out, _ = cli(capsys, "experiment", "--path", f, "--no-figures")
    assert code == 0
    assert "Path [red]p" in out and "[red]p trial 1" in out


def test_a_number_written_as_a_string_is_refused(tmp_path, capsys):
    """A quoted number (kp = "0.5") was read as the number 0.5; it is refused now."""
    config = tmp_path / "c.toml"
    config.write_text('[controller]\nkp = "0.5"\n')
    code, out, err = cli(
        capsys, "experiment", "--config", config, "--path", write_path(tmp_path / "p.csv")
    )
    assert code == 2
    assert "controller: kp = '0.5' must be a number, not text: write it without quotes" in flat(err)
    from tandem.config import load_config

    assert load_config(None, ["controller.kp=1"]).controller.kp == 1.0  # an integer is a number
    # What a shell user means is taken so, where TOML would not read it: .5, 1., True.
    cfg = load_config(None, ["controller.kp=.5", "controller.kd=1.", "teleop.deadman=True"])
    assert (cfg.controller.kp, cfg.controller.kd, cfg.teleop.deadman) == (0.5, 1.0, True)
    assert load_config(None, ["fixtures.rcm_planes=16.0"]).fixtures.rcm_planes == 16
    from tandem.config import ConfigError

    with pytest.raises(ConfigError, match="deadman = 'yes' must be true or false"):
        load_config(None, ["teleop.deadman='yes'"])


@pytest.mark.parametrize(
    ("given", "words"),
    [
        (
            "controller.kp=0,5",
            "kp = '0,5' must be a number, not text: write decimals with a point: 0.5",
        ),
        ("controller.kp=fast", "kp = 'fast' must be a number: that text is not one"),
    ],
)
def test_text_that_is_no_quoted_number_is_not_told_to_drop_its_quotes(given, words):
    """--set kp=0,5 (nothing quoted) was told "write it without quotes"."""
    from tandem.config import load_config
    from tandem.config.loading import ConfigError

    with pytest.raises(ConfigError) as info:
        load_config(None, [given])
    assert words in str(info.value) and "without quotes" not in str(info.value)


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["experiment", "--tip-speed-mm-s", "nan"], "configuration with --tip-speed-mm-s nan:"),
        (["compare", "--a", "foo.bar=1"], "configuration with --a foo.bar=1: unknown key foo"),
    ],
)
def test_a_refused_option_is_named_as_given_not_as_a_set_never_typed(tmp_path, capsys, argv, words):
    code, _, err = cli(capsys, *argv, "--path", write_path(tmp_path / "p.csv"))
    assert code == 2
    assert words in flat(err) and "--set" not in flat(err)


def test_a_table_valued_set_changes_only_the_keys_it_names():
    """--set controller={kp=0.5} once replaced the whole table: an option's mode was lost."""
    from tandem.config import load_config

    sim = REPO / "examples" / "sim.toml"
    cfg = load_config(sim, ["controller.mode='paper'", "controller={kp=0.5}"])
    assert cfg.controller.mode == "paper" and cfg.controller.kp == 0.5
    assert cfg.controller.kd == load_config(sim).controller.kd


def test_calibrated_is_judged_on_the_configuration_with_every_option(tmp_path, capsys):
    """The run options that make the configuration valid count when --calibrated is checked."""
    config = tmp_path / "plain.toml"
    config.write_text("[run]\nseed = 0\n")
    path = write_path(tmp_path / "p.csv", 3)
    argv = ["experiment", "--calibrated", "--config", config, "--path", path, "--no-figures"]
    argv += ["--set", "fixtures.cable_min_mm=6", "--cable-max-mm", "8"]
    code, out, err = cli(capsys, *argv)
    assert "cable_min_mm (6.0) must be below cable_max_mm (5.0)" not in flat(err)
    # The configuration with both options was taken: the path's own check refuses it (its cable
    # lies below 6 mm), a refusal that comes after the --calibrated check.
    assert code == 2 and "lie outside the reachable workspace" in flat(err)
    assert "cable 6-8 mm" in flat(err)


@pytest.mark.parametrize(
    "item", ["calibration.confidence=0.9", "sim.calibration.tracker_noise_mm=0.5"]
)
def test_calibrated_with_a_configuration_takes_the_calibration_keys_it_reads(
    tmp_path, capsys, item
):
    """--calibrated --config sim.toml --set calibration.confidence=0.9 was refused.

    The check of the configuration's own source (files would not be used) judged the key
    against that source, truth, which does not read it; --calibrated's simulated source does.
    """
    config = tmp_path / "plain.toml"
    config.write_text("[run]\nseed = 0\n")
    path = write_path(tmp_path / "p.csv", 3)
    taken = tmp_path / "taken.json"
    taken.write_text("{}")
    argv = ["experiment", "--calibrated", "--config", config, "--path", path, "--set", item]
    code, _, err = cli(capsys, *argv, "--json", taken)
    # The configuration was taken: the refusal is the next check's, of the existing --json.
    assert code == 2 and "would have no effect" not in flat(err)
    assert f"--json {taken} exists already" in flat(err)


@pytest.mark.parametrize("name", ["meta.json", "ticks.csv", "waypoints.csv"])
def test_report_does_not_overwrite_the_runs_it_reports(tmp_path, capsys, name):
    """Any file of a reported run is an input, and is not overwritten.

    Only the last file of each run was one: ticks.csv became the report with --force.
    """
    path = write_path(tmp_path / "p.csv", 3)
    assert (
        cli(capsys, "experiment", "--path", path, "--out", tmp_path / "e", "--no-figures")[0] == 0
    )
    (run,) = (tmp_path / "e").glob("trial-*")
    before = (run / name).read_bytes()
    code, _, err = cli(capsys, "report", tmp_path / "e", "--out", run / name, "--force")
    assert code == 2
    assert f"--out {run / name} is an input of this command (run {run}, {name})" in flat(err)
    assert (run / name).read_bytes() == before


def test_compare_json_may_not_be_a_file_one_arm_reads(tmp_path, capsys):
    """Arm B's CDM file: checked as arm A's files are."""
    cdm = tmp_path / "cdm.json"
    cdm.write_text(
        (REPO / "src" / "tandem" / "kinematics" / "data" / "cdm_standin.json").read_text()
    )
    path = write_path(tmp_path / "p.csv", 3)
    argv = ["compare", "--path", path, "--b", f"calibration.cdm={json.dumps(str(cdm))}"]
    code, _, err = cli(capsys, *argv, "--json", cdm)
    assert code == 2
    assert f"--json {cdm} is an input of this command (calibration.cdm (arm B))" in flat(err)


@pytest.mark.parametrize(
    "setting", ["fixtures.arm_speed_scale=0.5", "run.rate_hz=20"], ids=["fast arm", "slow loop"]
)
def test_a_step_too_large_for_the_rcm_is_refused_before_anything_moves(capsys, setting):
    """Allowed settings whose one-period step outgrows the RCM's room: refused, naming the keys.

    They made every tick infeasible, and the run stopped after 5 s blaming the RCM.
    """
    code, _, err = cli(capsys, "experiment", "--path", "paper1", "--set", setting)
    assert code == 2
    text = flat(err)
    assert "holding still already breaks the hard fixture 'rcm'" in text
    assert "lower fixtures.arm_speed_scale or raise run.rate_hz" in text
    assert "nothing moved" in text


def test_a_start_with_a_step_left_is_not_refused(monkeypatch, scene):
    """Holding still may break a bound's row while another step satisfies them all: it runs.

    check_holdable refuses only when the QP, too, finds no step (the first tick would be
    infeasible); here the rows are said to forbid holding still, but the QP solves.
    """
    from tandem.control import check_holdable
    from tandem.sim.experiment import build_trial

    trial = build_trial(paper_path("paper1", default_cdm())[:3], seed=0, scene=scene)
    controller = trial.runner.controller
    state = controller.kinematics.state(trial.world.true_q())
    rcm = controller.fixture("rcm")
    monkeypatch.setattr(type(controller), "unholdable", lambda self, st, dt: [(rcm, 1e-4)])
    check_holdable(controller, state, 125.0, 0.1)  # the QP solves: not refused
    monkeypatch.setattr(
        type(controller), "solve", lambda self, *a, **k: TickResult.hold(Status.INFEASIBLE, "x")
    )
    with pytest.raises(InvalidInputError, match=r"breaks the hard fixture 'rcm' \(by 0.1 mm\)"):
        check_holdable(controller, state, 125.0, 0.1)


def _short_path(folder: Path) -> Path:
    """40 waypoints along 0.5 mm (under the default 1 mm waypoint tolerance)."""
    rows = [
        f"{10.68 + 0.01 * k:.4f},{6.17 + 0.0095 * k:.4f},{37.9 - 0.0058 * k:.4f}" for k in range(40)
    ]
    return write_rows(folder / "short.csv", "x_mm,y_mm,z_mm", rows)


def test_a_path_within_the_waypoint_tolerance_is_warned_about(tmp_path, capsys):
    """0.5 mm of path under a 1 mm tolerance: every waypoint counts at once; the run says so."""
    from tandem.sim.paths import ShortPathWarning

    short = _short_path(tmp_path)
    for tolerance, warned in ((None, True), ("0.1", False)):
        extra = (
            [] if tolerance is None else ["--set", f"controller.waypoint_tolerance_mm={tolerance}"]
        )
        with warnings.catch_warnings():
            warnings.simplefilter("always", ShortPathWarning)  # shown by the CLI, on stderr
            code, _, err = cli(capsys, "experiment", "--path", short, "--no-figures", *extra)
        assert code == 0
        text = flat(err)
        assert (
            "warning: path short: every waypoint lies within the waypoint tolerance" in text
        ) == warned


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_run_and_sweep_warn_of_a_path_within_the_waypoint_tolerance(tmp_path, capsys, command):
    """The same warning as the experiment's, before anything runs (run --check moves nothing)."""
    from tandem.sim.paths import ShortPathWarning

    short = _short_path(tmp_path)
    if command == "run":
        args = ["run", "--config", REPO / "examples" / "sim.toml", "--path", short, "--check"]
    else:
        sweep = tmp_path / "s.toml"
        sweep.write_text(
            f'paths = ["{short}"]\nseeds = [0]\n[parameters]\n'
            '"controller.waypoint_tolerance_mm" = [1.0, 0.1]\n'
        )
        args = ["sweep", "--config", sweep, "--out", tmp_path / "out", "--backend", "serial"]
    with warnings.catch_warnings():
        warnings.simplefilter("always", ShortPathWarning)  # shown by the CLI, on stderr
        code, _, err = cli(capsys, *args)
    assert code == 0, err
    text = flat(err)
    warned = "warning: path short: every waypoint lies within the waypoint tolerance"
    assert text.count(warned) == 1  # the sweep's 0.1 mm trial is not warned about
    assert "controller.waypoint_tolerance_mm = 1)" in text


@pytest.mark.parametrize("value", ["70000", "0", "x"])
def test_an_igtl_port_out_of_range_names_its_own_range(capsys, value):
    """--igtl 70000 said "a port must be in 0-65535" while --igtl 0 was refused: 1-65535."""
    with pytest.raises(SystemExit) as e:
        main(["run", "--config", str(REPO / "examples" / "sim.toml"), "--igtl", value])
    assert e.value.code == 2
    assert "the OpenIGTLink port must be in 1-65535" in flat(capsys.readouterr().err)


def test_an_interrupted_compare_keeps_its_json(tmp_path):
    """Ctrl-C in a compare printed "interrupted" and wrote no --json (the experiment keeps its)."""
    out, js = tmp_path / "cmp", tmp_path / "cmp.json"
    argv = ["compare", "--path", "paper2", "--out", str(out), "--json", str(js)]
    ticks = out / "A" / "trial-01-paper2-seed0" / "ticks.csv"
    code, stdout, stderr = _signal_mid_run(argv, ticks, signal.SIGINT)
    assert code == 130, stderr
    assert "Traceback" not in stderr
    record = json.loads(js.read_text())
    assert record["interrupted"] is True
    assert [t["status"] for t in record["arms"]["A"]["trials"]] == ["interrupted"]
    assert record["arms"]["B"]["trials"] == [] and record["ratio_b_over_a"] == {}
    assert json.loads((out / "compare.json").read_text()) == record
    assert not (out / "compare.html").exists()  # a page compares both arms
    assert f"wrote {js}" in flat(stdout) and "interrupted" in stdout


@pytest.mark.parametrize(
    ("flag", "what"), [("--json", "a file name"), ("--out", "a new directory")]
)
def test_an_empty_output_name_is_refused_as_empty(tmp_path, capsys, flag, what):
    """--json '' said "is a directory", --out '' "is not empty": both meant the current one."""
    code, _, err = cli(capsys, "experiment", "--path", write_path(tmp_path / "p.csv"), flag, "")
    assert code == 2
    assert f"{flag} is empty (''); give {what}" in flat(err)


def test_an_output_file_under_a_file_says_so(tmp_path, capsys):
    """--json afile/x.json said "the folder afile does not exist", though afile is there."""
    (tmp_path / "afile").write_text("")
    target = tmp_path / "afile" / "x.json"
    code, _, err = cli(capsys, "experiment", "--path", "paper2", "--no-figures", "--json", target)
    assert code == 2 and f"{tmp_path / 'afile'} is a file, not a folder" in flat(err)


def test_a_path_file_named_as_a_built_in_path_is_told_apart(tmp_path, monkeypatch):
    """A path file named as a built-in path is told apart from it.

    A file "paper1" here was silently not read (the built-in ran); "paper1.csv" was shown by the
    built-in's name, its run directory too.
    """
    from tandem.sim.campaign import PathNameWarning, resolve_path
    from tandem.sim.scene import default_scene

    monkeypatch.chdir(tmp_path)
    cdm, scene = default_cdm(), default_scene()
    write_path(tmp_path / "paper1")
    with pytest.warns(PathNameWarning, match=r"paper1 is a built-in path, which runs.*\./paper1"):
        name, points = resolve_path("paper1", cdm, scene)
    assert name == "paper1" and len(points) > 3  # the built-in's
    assert resolve_path("./paper1", cdm, scene)[1].shape == (3, 3)  # the file's
    write_path(tmp_path / "paper1.csv")
    assert resolve_path("paper1.csv", cdm, scene)[0] == "paper1.csv"
    write_path(tmp_path / "mine.csv")
    assert resolve_path("mine.csv", cdm, scene)[0] == "mine"
