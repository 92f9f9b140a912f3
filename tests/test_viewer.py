"""The browser view: served on 127.0.0.1, renders the recorded scene in headless Chromium."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cdp import free_port, screenshot
from tandem.kinematics import default_cdm
from tandem.sim.campaign import TrialSpec, run_plan
from tandem.sim.experiment import ExperimentSettings
from tandem.sim.paths import paper_path
from tandem.viz.viewer import SceneGeometry

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory, scene):
    root = tmp_path_factory.mktemp("runs")
    wp = paper_path("paper2", default_cdm())[:6]
    run_plan(
        [TrialSpec("short", wp, 1)],
        scene=scene,
        settings=ExperimentSettings(),
        cdm=default_cdm(),
        log_root=root,
    )
    (run,) = list(root.iterdir())
    return run


def test_scene_geometry_puts_the_cdm_at_the_recorded_tip(recorded_run):
    """The drawn CDM ends at the model tip of the recorded configuration (cup frame)."""
    from tandem.io.runlog import RunLog

    log = RunLog.read(recorded_run)
    geo = SceneGeometry.from_meta(log.meta, log.waypoints_mm / 1e3)
    q = log.q()[-1]
    arm, cdm = geo.robot_points(q)
    tip = geo.to_cup(geo.kinematics.state(q).p_tip)
    assert np.linalg.norm(cdm[-1] - tip) < 1e-9
    assert arm.shape == (7, 3)
    assert np.linalg.norm(arm[0] - geo.to_cup(np.zeros(3))) < 1e-12  # the robot base


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_view_renders_the_recorded_scene_in_chromium(recorded_run):
    """`tandem view RUN --port N` serves on 127.0.0.1:N and Chromium renders the 3D scene."""
    browser = _chromium()
    if browser is None:
        pytest.skip(
            "Chromium is not installed and could not be installed (make test tries apt-get)"
        )
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "tandem.cli.main", "view", str(recorded_run), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        else:
            pytest.fail("tandem view did not start listening within 30 s")
        # Only this machine's loopback address serves it by default.
        with socket.socket() as s:
            s.connect(("127.0.0.1", port))
        ARTIFACTS.mkdir(exist_ok=True)
        shot = ARTIFACTS / "viewer.png"
        shot.unlink(missing_ok=True)
        screenshot(browser, f"http://127.0.0.1:{port}/", shot)
        assert shot.is_file()
        import matplotlib.image as mpimg

        img = (mpimg.imread(shot)[:, :, :3] * 255).astype(int)
        scene_area = img[:, :850]  # left of the GUI panel
        r, g, b = scene_area[..., 0], scene_area[..., 1], scene_area[..., 2]
        cdm_orange = (r > 200) & (g > 120) & (g < 200) & (b < 120)
        hole_red = (r > 180) & (g < 110) & (b < 110)
        drawn = np.any(np.abs(scene_area - 255) > 12, axis=2)
        assert cdm_orange.sum() > 100, "the CDM is not visible"
        assert hole_red.sum() > 10, "the screw-hole ring is not visible"
        assert drawn.mean() > 0.03, "the canvas is (nearly) blank"
    finally:
        server.terminate()
        server.wait(timeout=10)


def test_live_view_follows_the_trials(scene):
    """The live view takes each trial's path and traces the tracked marker as ticks come in."""
    from tandem.control import Status
    from tandem.sim.experiment import TickRecord, start_configuration
    from tandem.viz.viewer import LiveView

    cdm = default_cdm()
    wp1 = paper_path("paper1", cdm)[:5]
    wp2 = paper_path("paper2", cdm)[:5]
    geo = SceneGeometry(
        scene.kinematics(cdm), np.linalg.inv(scene.T_base_cup), {**scene.anatomy.__dict__}, wp1
    )
    q0 = start_configuration(scene, cdm, wp1[0])
    live = LiveView(geo, q0, port=free_port(), period_s=0.0)
    try:
        for waypoints in (wp1, wp2):
            live.start_trial(waypoints)
            for k in range(4):
                live.on_tick(
                    "trial",
                    TickRecord(
                        time_s=0.008 * k,
                        q=q0,
                        dq=np.zeros(7),
                        marker_cup=waypoints[1] + 1e-4 * k,
                        true_tip_cup=waypoints[1],
                        goal_index=1,
                        status=Status.SOLVED,
                        active=(),
                        solve_time_s=1e-5,
                        iterations=1,
                    ),
                )
            assert len(live._trace) == 4  # a new trace per trial
            assert live._err[0] == pytest.approx(0.0, abs=1e-6)  # on a waypoint: no error
    finally:
        live.view.stop()
