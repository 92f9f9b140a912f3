"""`tandem run --igtl PORT` seen by an independent OpenIGTLink client (tests/igtl_client.py)."""

from __future__ import annotations

import itertools
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from igtl_client import Message, RawIGTLClient, points_from_content, transform_from_content
from tandem.kinematics import default_cdm
from tandem.sim.paths import paper_path, save_path_csv

ROOT = Path(__file__).resolve().parents[1]
SIM_TOML = ROOT / "examples" / "sim.toml"
N_WAYPOINTS = 16  # about 2 s of wall time: long enough for the client to connect early on
FLOAT32_MM = 1e-3  # float32 resolution at the robot's reach (~0.5 m) is ~3e-5 mm


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listening_addresses(port: int) -> set[str] | None:
    """IPv4 addresses listening on ``port``, from the kernel's table (None where there is none)."""
    table = Path("/proc/net/tcp")
    if not table.exists():
        return None
    found = set()
    for line in table.read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, port_hex = local.split(":")
        if state == "0A" and int(port_hex, 16) == port:  # 0A = LISTEN
            found.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return found


def connect(proc: subprocess.Popen, port: int, timeout_s: float = 60) -> RawIGTLClient:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            return RawIGTLClient("127.0.0.1", port, timeout_s=5.0)
        except OSError:
            if proc.poll() is not None:
                pytest.fail(f"tandem run ended before it streamed: {proc.communicate()}")
            time.sleep(0.01)
    pytest.fail("tandem run --igtl did not listen in time")


@pytest.fixture(scope="module")
def streamed(tmp_path_factory):
    """Run a short path with --igtl; return (messages received, run dir, listening addresses)."""
    tmp = tmp_path_factory.mktemp("igtl")
    path = tmp / "short.csv"
    save_path_csv(path, paper_path("paper2", default_cdm())[:N_WAYPOINTS])
    port = free_port()
    argv = [sys.executable, "-m", "tandem.cli.main", "run", "--config", str(SIM_TOML)]
    argv += ["--set", f"run.path={json.dumps(str(path))}", "--igtl", str(port)]
    argv += ["--out", str(tmp / "out")]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    messages: list[Message] = []
    try:
        client = connect(proc, port)
        listening = listening_addresses(port)
        with client:
            try:
                while True:
                    messages.append(client.read_message(timeout_s=30))
            except ConnectionError:  # the run ended and the server closed
                pass
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    return messages, tmp / "out" / "run-short", listening


def named(messages: list[Message], name: str) -> list[Message]:
    return [m for m in messages if m.header.device_name == name]


def test_the_client_receives_the_named_transforms_and_the_path(streamed):
    """Flange, CDMBase and Tip arrive as TRANSFORM, and Path as one POINT message."""
    messages, _, _ = streamed
    for name in ("Flange", "CDMBase", "Tip"):
        got = named(messages, name)
        # The simulated run is not paced to the wall clock and the sender keeps only the newest
        # pose, so how many arrive depends on the two processes' speeds (9 to 204 seen on the
        # 2-core VM, after different earlier tests; 6 once in the full suite).
        assert len(got) >= 3, name
        assert {m.header.type_name for m in got} == {"TRANSFORM"}
    paths = named(messages, "Path")
    assert len(paths) == 1 and paths[0].header.type_name == "POINT"
    assert messages[0].header.device_name == "Path"  # sent first to a client that connects


def test_the_path_points_are_the_waypoints_in_the_base_frame_in_mm(streamed):
    """The POINT message holds wp0.. in order: the run's waypoints, base frame, millimetres."""
    messages, run_dir, _ = streamed
    meta = json.loads((run_dir / "meta.json").read_text())
    T = np.array(meta["controller_calibration"]["T_base_cup"])
    cup_mm = pd.read_csv(run_dir / "waypoints.csv").to_numpy()
    base_mm = cup_mm @ T[:3, :3].T + T[:3, 3] * 1e3
    points = points_from_content(named(messages, "Path")[0].content)
    assert [p.name for p in points] == [f"wp{i}" for i in range(N_WAYPOINTS)]
    np.testing.assert_allclose([p.xyz_mm for p in points], base_mm, atol=FLOAT32_MM)


def test_the_tips_received_are_the_logged_tip_estimates(streamed):
    """Every Tip translation, taken into the cup frame, is a logged tip estimate, in log order."""
    messages, run_dir, _ = streamed
    meta = json.loads((run_dir / "meta.json").read_text())
    T = np.array(meta["controller_calibration"]["T_base_cup"])  # metres
    tips_base_mm = np.array(
        [transform_from_content(m.content)[:3, 3] for m in named(messages, "Tip")]
    )
    tips_cup_mm = (tips_base_mm - T[:3, 3] * 1e3) @ T[:3, :3]
    logged = pd.read_csv(run_dir / "ticks.csv")[["tip_x_mm", "tip_y_mm", "tip_z_mm"]].to_numpy()
    assert np.isnan(logged).any(axis=1).sum() > 0  # the log has ticks without an estimate
    # Greedy match: the received sequence must be a subsequence of the logged one.
    row = 0
    for i, tip in enumerate(tips_cup_mm):
        while row < len(logged) and not np.linalg.norm(logged[row] - tip) < FLOAT32_MM:
            row += 1
        assert row < len(logged), f"Tip #{i} {tip} is not a logged estimate (in order)"
        row += 1
    spread = np.ptp(tips_cup_mm, axis=0).max()
    assert spread > 1.0  # the tip moved along the path: the match is not trivial


def test_cdmbase_is_the_flange_times_the_calibrated_mount(streamed):
    """Each CDMBase right after its Flange equals Flange @ T_flange_cdmbase (translation in mm)."""
    messages, run_dir, _ = streamed
    meta = json.loads((run_dir / "meta.json").read_text())
    T_fc = np.array(meta["controller_calibration"]["T_flange_cdmbase"])
    T_fc[:3, 3] *= 1e3
    pairs = [
        (transform_from_content(a.content), transform_from_content(b.content))
        for a, b in itertools.pairwise(messages)
        if a.header.device_name == "Flange" and b.header.device_name == "CDMBase"
    ]
    assert len(pairs) >= 2  # as above: under load only a few arrive, each is checked
    for flange, base in pairs:
        np.testing.assert_allclose(flange[:3, :3].T @ flange[:3, :3], np.eye(3), atol=1e-6)
        expected = flange @ T_fc
        np.testing.assert_allclose(base[:3, :3], expected[:3, :3], atol=1e-6)
        np.testing.assert_allclose(base[:3, 3], expected[:3, 3], atol=FLOAT32_MM)


def test_the_server_binds_the_loopback_address_only_by_default(streamed):
    """Without --igtl-host the kernel's socket table shows it listening on 127.0.0.1 only."""
    _, _, listening = streamed
    if listening is None:
        pytest.skip("no /proc/net/tcp on this system: cannot read the listening addresses")
    assert listening == {"127.0.0.1"}


def test_the_tick_that_stops_the_run_streams_nothing():
    """A wild marker that stops the run (20 m off) is not streamed.

    The streamer refuses such a pose, and the run ended as an internal error (exit 2) instead
    of the supervisor's stop.
    """
    from types import SimpleNamespace

    from tandem.runtime.events import Supervision, Verdict
    from tandem.runtime.observers import IGTLObserver

    sent: list[np.ndarray] = []
    streamer = SimpleNamespace(send_poses=lambda t, flange, base, tip: sent.append(tip))
    observer = IGTLObserver(streamer)
    state = SimpleNamespace(T_base_tip=np.eye(4), T_base_flange=np.eye(4), T_base_cdmbase=np.eye(4))
    far = np.array([20.0, 0.0, 0.0])
    for action in (Supervision.RUN, Supervision.HOLD, Supervision.STOP):
        tick = SimpleNamespace(
            state=state,
            step=SimpleNamespace(tip_estimate=far),
            verdict=Verdict(action, ""),
            time_s=1.0,
        )
        observer.on_tick(tick)
    assert len(sent) == 2  # the running and the held tick, not the stopping one
