"""The browser view: served on 127.0.0.1, renders the recorded scene in headless Chromium."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from browser import free_port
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


def _problems(shot: Path) -> list[str]:
    """What the screenshot lacks: the CDM, the screw-hole ring, a drawn canvas."""
    import matplotlib.image as mpimg

    img = (mpimg.imread(shot)[:, :, :3] * 255).astype(int)
    scene_area = img[:, :850]  # left of the GUI panel
    r, g, b = scene_area[..., 0], scene_area[..., 1], scene_area[..., 2]
    cdm_orange = (r > 200) & (g > 120) & (g < 200) & (b < 120)
    hole_red = (r > 180) & (g < 110) & (b < 110)
    drawn = np.any(np.abs(scene_area - 255) > 12, axis=2)
    problems = []
    if cdm_orange.sum() <= 100:
        problems.append("the CDM is not visible")
    if hole_red.sum() <= 10:
        problems.append("the screw-hole ring is not visible")
    if drawn.mean() <= 0.03:
        problems.append("the canvas is (nearly) blank")
    return problems


def _listening_addresses(port: int) -> set[str]:
    """Addresses with a socket listening on ``port`` (from the kernel's socket table, psutil)."""
    import psutil

    return {
        c.laddr.ip
        for c in psutil.net_connections(kind="tcp")
        if c.status == psutil.CONN_LISTEN and c.laddr.port == port
    }


def _wait_listening(port: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    pytest.fail(f"nothing listened on port {port} within {timeout_s:.0f} s")


def _screenshot_until_rendered(page, url: str, shot: Path, timeout_s: float = 60.0) -> None:
    """Load ``url`` and screenshot it until the 3D scene has rendered (slow machines render late)."""
    page.goto(url)
    page.wait_for_selector("canvas", timeout=timeout_s * 1e3)
    deadline = time.monotonic() + timeout_s
    while True:
        page.wait_for_timeout(2000)
        page.screenshot(path=str(shot))
        if not _problems(shot) or time.monotonic() > deadline:
            return


def test_view_renders_the_recorded_scene_in_chromium(recorded_run):
    """`tandem view RUN --port N` serves on 127.0.0.1:N and Chromium renders the 3D scene."""
    from browser import page

    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "tandem.cli.main", "view", str(recorded_run), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        _wait_listening(port)
        # It listens on the loopback address only (the kernel's socket table tells; no traffic
        # to any other address is needed).
        assert _listening_addresses(port) == {"127.0.0.1"}
        ARTIFACTS.mkdir(exist_ok=True)
        shot = ARTIFACTS / "viewer.png"
        shot.unlink(missing_ok=True)
        with page() as p:
            _screenshot_until_rendered(p, f"http://127.0.0.1:{port}/", shot)
        problems = _problems(shot)
        assert not problems, f"{', '.join(problems)} (screenshot: {shot})"
    finally:
        server.terminate()
        server.wait(timeout=10)


def test_live_view_follows_the_trials(scene):
    """The live view takes each trial's path and traces exactly the tracked-error samples."""
    from tandem.sim.experiment import build_trial, start_configuration
    from tandem.viz.viewer import LiveView

    cdm = default_cdm()
    wp1 = paper_path("paper1", cdm)[:4]
    wp2 = paper_path("paper2", cdm)[:4]
    geo = SceneGeometry.for_scene(scene, cdm, wp1)
    live = LiveView(geo, start_configuration(scene, cdm, wp1[0]), port=free_port(), period_s=0.0)
    try:
        for seed, waypoints in enumerate((wp1, wp2)):
            observer = live.observer(f"trial {seed}", waypoints)
            trial = build_trial(waypoints, seed=seed, scene=scene, observers=[observer])
            trial.runner.run()
            samples = np.array(trial.scorer.tracked.markers_cup)
            assert len(live._trace) == len(samples) > 10  # a new trace per trial
            assert np.allclose(np.array(live._trace), samples)
            assert np.allclose(live._waypoints, waypoints)
    finally:
        live.view.stop()


def test_a_run_that_never_read_the_joints_is_refused_naming_it(tmp_path):
    """The arm fails at its first read: the log's one tick has no joints; a clear error, no server."""
    from tandem.cli.main import main
    from tandem.errors import InvalidInputError
    from tandem.viz.viewer import RecordedRun

    out = tmp_path / "out"
    argv = ["experiment", "--path", "paper2", "--set", "faults.arm_error_at_s=0", "--no-figures"]
    assert main([*argv, "--out", str(out)]) == 1
    (run,) = [d for d in out.iterdir() if d.is_dir()]
    with pytest.raises(InvalidInputError, match=f"{run}: no tick recorded the joints"):
        RecordedRun.read(run)


def test_names_in_the_status_panel_are_shown_as_written():
    """A run named from a path file '<img src=x onerror=alert(1)>.csv' was rendered as HTML."""
    import html

    import markdown_it  # (rich's dependency)

    from tandem.viz.scene_view import literal

    for name in ("<img src=x onerror=alert(1)>", "trial-01-*bold*-seed0", "a_b [x](y) #1 `c`"):
        rendered = markdown_it.MarkdownIt().renderInline(f"**{literal(name)}**")
        assert rendered == f"<strong>{html.escape(name, quote=False)}</strong>", rendered
