"""The viewer made for the surgeon's mode: link meshes, lesion, highlights, force, handle, campaigns."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from browser import free_port
from tandem.errors import InvalidInputError
from tandem.kinematics import default_cdm
from tandem.sim.campaign import TrialSpec, run_plan
from tandem.sim.experiment import ExperimentSettings, start_configuration
from tandem.sim.paths import paper_path
from tandem.viz.lesion_layer import ACTIVE_COLOR, BANDS, band_colors
from tandem.viz.viewer import RecordedRun, SceneGeometry, SceneView

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
LESION_CENTRE_M = np.array([-0.008, -0.002, 0.034])


def blob(subdivisions: int = 3, radius_m: float = 0.009) -> tuple[np.ndarray, np.ndarray]:
    """An irregular closed blob around LESION_CENTRE_M (the tip's start lies inside it)."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = np.asarray(m.vertices)
    bumps = 1.0 + 0.15 * np.sin(3 * v[:, 0]) * np.cos(2 * v[:, 1]) + 0.1 * v[:, 2]
    return v * bumps[:, None] * radius_m + LESION_CENTRE_M, np.asarray(m.faces)


@pytest.fixture(scope="module")
def setup(scene):
    cdm = default_cdm()
    wp = paper_path("paper2", cdm)[:6]
    geo = SceneGeometry.for_scene(scene, cdm, wp)
    return geo, start_configuration(scene, cdm, wp[0])


@pytest.fixture
def view(setup):
    geo, q0 = setup
    v = SceneView(geo, q0, port=free_port())
    yield v
    v.stop()


@pytest.fixture(scope="module")
def campaign(tmp_path_factory, scene):
    """A campaign folder (the --out of `tandem experiment`) of two short runs."""
    root = tmp_path_factory.mktemp("campaign")
    cdm = default_cdm()
    run_plan(
        [
            TrialSpec("short", paper_path("paper2", cdm)[:4], 1),
            TrialSpec("other", paper_path("paper1", cdm)[:4], 2),
        ],
        scene=scene,
        settings=ExperimentSettings(),
        cdm=cdm,
        log_root=root,
    )
    return root


# --- geometry, without a browser ----------------------------------------------------------------


def test_link_meshes_follow_the_dh_frames(view, setup):
    """Each link mesh is posed at its DH frame (cup frame) and spans its two joint origins."""
    import viser.transforms as vtf

    geo, q0 = setup
    q = q0 + np.array([0.3, -0.2, 0.25, 0.4, -0.3, 0.5, 0.0])
    view.show(q, np.full(3, np.nan), np.zeros((0, 3)), np.zeros(0), "t")
    F = geo.kinematics.arm.frames(q[:6])
    origins = geo.to_cup(F[:, :3, 3])
    for k, frame in enumerate(view.frame_handles):
        T = geo.T_cup_base @ F[k]
        assert np.allclose(frame.position, origins[k], atol=1e-9)
        assert np.allclose(vtf.SO3(frame.wxyz).as_matrix(), T[:3, :3], atol=1e-9)
    for link, h in zip(view.links, view.link_handles, strict=True):
        # Each mesh is a child of its frame's node, at the identity pose.
        assert h.name.startswith(f"/robot/frame{link.frame}/")
        assert np.allclose(h.position, 0.0) and np.allclose(h.wxyz, [1, 0, 0, 0])
        frame = view.frame_handles[link.frame]
        world = link.vertices @ vtf.SO3(frame.wxyz).as_matrix().T + frame.position
        if link.name.startswith("link"):
            # A tube from O_{k-1} to O_k: its vertices reach both ends and stay near the segment.
            a, b = origins[link.frame - 1], origins[link.frame]
            axis = (b - a) / np.linalg.norm(b - a)
            s = (world - a) @ axis
            assert s.min() == pytest.approx(0.0, abs=1e-9)
            assert s.max() == pytest.approx(np.linalg.norm(b - a), abs=1e-9)
            radial = np.linalg.norm((world - a) - np.outer(s, axis), axis=1)
            assert 0.04 <= radial.max() <= 0.06
        if link.name.startswith("joint"):
            # A housing around the axis z_k of joint k+1, at the joint origin O_k.
            z = (geo.T_cup_base @ F[link.frame])[:3, 2]
            rel = world - origins[link.frame]
            radial = np.linalg.norm(rel - np.outer(rel @ z, z), axis=1)
            assert 0.045 - 1e-9 <= radial.max() <= 0.06 + 1e-9, link.name
            assert (rel @ z).min() <= 1e-9 <= (rel @ z).max(), link.name
        if link.name == "shaft":  # from the flange to the CDM base
            st = geo.kinematics.state(q)
            ends = geo.to_cup(np.array([st.T_base_flange[:3, 3], st.T_base_cdmbase[:3, 3]]))
            axis = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
            s = (world - ends[0]) @ axis
            assert s.min() == pytest.approx(0.0, abs=1e-9)
            assert s.max() == pytest.approx(np.linalg.norm(ends[1] - ends[0]), abs=1e-9)
    names = [m.name for m in view.links]
    assert names[:6] == [f"joint{i}" for i in range(1, 7)]
    assert set(names) == {
        *(f"joint{i}" for i in range(1, 7)),
        *(f"link{i}" for i in range(1, 7)),
    } | {"shaft"}


@pytest.mark.parametrize(
    "R",
    [
        np.eye(3),
        np.diag([1.0, -1.0, -1.0]),  # half turns: every branch of Shepperd's method
        np.diag([-1.0, 1.0, -1.0]),
        np.diag([-1.0, -1.0, 1.0]),
        *Rotation.random(6, random_state=0).as_matrix(),
    ],
)
def test_quaternion_of_a_rotation_matches_viser(R):
    """The poses sent to the browser: (w, x, y, z) of R, unit, as viser.transforms reads it."""
    import viser.transforms as vtf

    from tandem.viz.geometry import wxyz_from_matrix

    q = np.array(wxyz_from_matrix(R))
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert np.allclose(vtf.SO3(q).as_matrix(), R, atol=1e-12)


def test_highlight_recolours_only_the_active_fixtures_and_restores_them(view):
    """Active fixtures turn ACTIVE_COLOR and more opaque; names without a mesh are ignored."""
    before = {k: (tuple(h.color), h.opacity) for k, h in view.fixture_meshes.items()}
    view.highlight(("rcm", "wall", "joint_velocity_limits"))
    assert tuple(view.fixture_meshes["rcm"].color) == ACTIVE_COLOR
    assert tuple(view.fixture_meshes["wall"].color) == ACTIVE_COLOR
    assert view.fixture_meshes["rcm"].opacity > before["rcm"][1]
    assert (
        tuple(view.fixture_meshes["axis_cone"].color),
        view.fixture_meshes["axis_cone"].opacity,
    ) == before["axis_cone"]
    view.highlight(())
    assert {k: (tuple(h.color), h.opacity) for k, h in view.fixture_meshes.items()} == before


def test_force_arrow_is_scaled_and_hidden_when_zero_or_nan(view):
    """The arrow runs from the origin along F·scale; zero or NaN forces hide it."""
    o = np.array([0.001, 0.002, 0.03])
    view.show_force(o, [0.0, 2.0, 0.0], scale_m_per_n=0.005)
    arrow = view.force_arrow
    assert arrow.visible
    assert np.allclose(arrow.points[0], [o, o + [0.0, 0.010, 0.0]], atol=1e-7)
    assert 0 < arrow.head_length <= 0.4 * 0.010
    view.show_force(o, np.zeros(3))
    assert not arrow.visible
    view.show_force(o, [1.0, 0.0, 0.0])
    view.show_force(o, [np.nan, 0.0, 0.0])
    assert not arrow.visible


def test_lesion_coverage_puts_every_face_in_the_band_of_its_vertices(view):
    """Uncovered faces grey, covered ones green, the frontier between; wrong input refused."""
    v, f = blob()
    lesion = view.set_lesion(v, f)
    covered = v[:, 0] < LESION_CENTRE_M[0]
    view.set_coverage(covered)
    handles = lesion._handles
    drawn = [np.asarray(h.faces) if h.visible else np.zeros((0, 3)) for h in handles]
    assert sum(len(d) for d in drawn) == len(f)  # a partition of the wall
    expect = np.rint(covered[f].mean(axis=1) * (BANDS - 1)).astype(int)
    for i, d in enumerate(drawn):
        assert len(d) == int(np.sum(expect == i))
        assert tuple(handles[i].color) == band_colors()[i]
    assert 0.3 < lesion.covered_fraction() < 0.7
    view.set_coverage(np.ones(len(v)))
    assert lesion.covered_fraction() == 1.0 and not handles[0].visible
    view.highlight(("lesion",))
    assert tuple(handles[0].color) == ACTIVE_COLOR
    with pytest.raises(InvalidInputError, match="one value per lesion vertex"):
        view.set_coverage(np.ones(3))
    with pytest.raises(InvalidInputError, match="did you pass millimetres"):
        view.set_lesion(v * 1e3, f)
    eye, look = view.lesion_view()  # the "Frame the lesion" button's camera
    assert np.allclose(look, (v.min(axis=0) + v.max(axis=0)) / 2)
    assert 0.02 < np.linalg.norm(np.subtract(eye, look)) < 0.05


def test_recorded_force_and_active_columns_are_replayed(view, campaign, tmp_path):
    """Replay draws the logged guidance force at the tip and highlights the logged fixtures."""
    import pandas as pd

    run = tmp_path / "teleop-run"
    shutil.copytree(sorted(campaign.iterdir())[0], run)
    ticks = pd.read_csv(run / "ticks.csv", keep_default_na=False)
    half = len(ticks) // 2
    ticks["force_x_n"], ticks["force_y_n"], ticks["force_z_n"] = 0.0, 0.0, 0.0
    ticks.loc[half:, "force_z_n"] = -1.5
    ticks["active"] = ""
    ticks.loc[half:, "active"] = "axis_cone;joint_velocity_limits"
    ticks.to_csv(run / "ticks.csv", index=False)
    rec = RecordedRun.read(run)
    rec.show(view, float(rec.time_s[0]))
    assert not view.force_arrow.visible
    assert tuple(view.fixture_meshes["axis_cone"].color) != ACTIVE_COLOR
    rec.show(view, float(rec.time_s[-1]))
    tip = rec.tip_cup_m[-1]
    assert np.allclose(view.force_arrow.points[0], [tip, tip + [0, 0, -1.5 * 0.005]], atol=1e-6)
    assert tuple(view.fixture_meshes["axis_cone"].color) == ACTIVE_COLOR


def test_a_teleop_run_replays_its_lesion_coloured_as_the_tip_reaches_it(view, campaign, tmp_path):
    """The run's lesion.ply (mm) is drawn; a vertex turns covered at the first tick within reach."""
    import json

    import trimesh

    run = tmp_path / "teleop-run"
    shutil.copytree(sorted(campaign.iterdir())[0], run)
    v, f = blob()
    trimesh.Trimesh(v * 1e3, f, process=False).export(str(run / "lesion.ply"))
    meta = json.loads((run / "meta.json").read_text())
    meta["teleop"] = {"lesion_file": "lesion.ply", "reach_mm": 4.0}
    (run / "meta.json").write_text(json.dumps(meta))
    rec = RecordedRun.read(run)
    assert rec.lesion is not None and np.allclose(rec.lesion.vertices_cup_m, v, atol=1e-8)
    cov = rec.lesion.coverage
    assert cov is not None
    n, first = len(rec.time_s), rec.lesion.first_reached
    assert 0 < np.sum(first < n) < len(first)  # the tip reached part of the wall
    d = np.linalg.norm(cov.samples_m[:, None, :] - rec.tip_cup_m[None, :, :], axis=2)  # brute
    within = d <= 0.004
    expect = np.where(within.any(axis=1), within.argmax(axis=1), n)
    assert np.array_equal(first, expect)
    assert rec.lesion.covered_at(-1).max() == 0.0 and rec.lesion.covered_at(n - 1).max() > 0.0
    view.set_lesion(rec.lesion.vertices_cup_m, rec.lesion.faces)
    rec.show(view, float(rec.time_s[0]))
    start = view.lesion.covered_fraction()
    rec.show(view, float(rec.time_s[-1]))
    assert view.lesion.covered_fraction() > start
    # No path to track: the trace holds every new marker frame (from the first tick), no error.
    assert not rec.has_path and rec.trace_time_s[0] < rec.time_s[0] + 0.1
    assert len(rec.trace_time_s) > 0.5 * len(rec.time_s) / 2 and not rec.trace_err_mm.any()
    from tandem.report import write_report

    path_run = sorted(campaign.iterdir())[1]
    with pytest.raises(InvalidInputError, match="together with path-following runs"):
        write_report([run, path_run], tmp_path / "mixed.html")
    assert not (tmp_path / "mixed.html").exists()
    (run / "lesion.ply").write_text("not a mesh")
    with pytest.raises(InvalidInputError, match="cannot read the run's lesion"):
        RecordedRun.read(run)


def test_a_damaged_run_chosen_in_the_selector_is_reported_and_the_current_one_kept(
    view, campaign, tmp_path
):
    """Choosing a run that cannot be read says so in the status text; the replay goes on."""
    from tandem.viz.viewer import _switch

    runs = {p.name: p for p in sorted(campaign.iterdir())}
    current = RecordedRun.read(next(iter(runs.values())))
    broken = tmp_path / "trial-03-broken-seed3"
    shutil.copytree(next(iter(runs.values())), broken)
    (broken / "ticks.csv").write_text("")
    runs[broken.name] = broken
    assert _switch(view, runs, broken.name, current) is current
    assert "cannot replay trial-03-broken-seed3" in view._status.content
    other = _switch(view, runs, sorted(runs)[1], current)
    assert other.name == sorted(runs)[1]
    assert np.allclose(view._goal.points, other.geometry.waypoints_cup_m, atol=1e-7)  # its path


def test_live_observer_shows_highlights_force_and_coverage_at_most_twice_a_second(scene, setup):
    """A live trial draws its active fixtures and force; coverage is refreshed ≤ 2×/s."""
    from tandem.sim.experiment import build_trial
    from tandem.viz.viewer import LiveView

    geo, q0 = setup
    live = LiveView(geo, q0, port=free_port(), period_s=0.0)
    v, f = blob(subdivisions=2)
    live.view.set_lesion(v, f)
    calls: list[float] = []
    highlighted: list[tuple[str, ...]] = []
    live.view.highlight = highlighted.append  # type: ignore[method-assign]

    def coverage() -> np.ndarray:
        calls.append(time.monotonic())
        return np.linspace(0.0, 1.0, len(v))

    try:
        observer = live.observer(
            "teleop",
            geo.waypoints_cup_m,
            force_n=lambda: np.array([0.0, 0.0, 1.0]),
            coverage=coverage,
        )
        trial = build_trial(geo.waypoints_cup_m[:4], seed=0, scene=scene, observers=[observer])
        wall0 = time.monotonic()
        trial.runner.run()
        wall = time.monotonic() - wall0
        assert 1 <= len(calls) <= wall / 0.5 + 1
        assert np.all(np.diff(calls) > 0.45)  # the period, less the jitter of a busy machine
        assert live.view.force_arrow.visible
        assert len(highlighted) > 10 and all(isinstance(a, tuple) for a in highlighted)
        assert live.view.lesion is not None and 0 < live.view.lesion.covered_fraction() < 1
    finally:
        live.view.stop()


def test_figure_lesion_coverage_writes_a_png():
    """The report figure: the lesion coloured by coverage with the tip trace."""
    from tandem.viz.figures import figure_lesion_coverage

    v, f = blob()
    ARTIFACTS.mkdir(exist_ok=True)
    out = figure_lesion_coverage(
        ARTIFACTS / "lesion-coverage.png",
        vertices_cup_m=v,
        faces=f,
        covered=v[:, 0] < LESION_CENTRE_M[0],
        trace_cup_m=LESION_CENTRE_M
        + 0.004
        * np.column_stack(
            [np.cos(np.linspace(0, 6, 50)), np.sin(np.linspace(0, 6, 50)), np.zeros(50)]
        ),
    )
    assert out.stat().st_size > 10_000


# --- in headless Chromium -----------------------------------------------------------------------


def _rgb(shot: Path) -> np.ndarray:
    import matplotlib.image as mpimg

    return (mpimg.imread(shot)[:, :, :3] * 255).astype(int)


def _counts(img: np.ndarray) -> dict[str, int]:
    """Pixels of the colours drawn here (lit and blended with the white background)."""
    scene = img[:, :850]  # left of the GUI panel (its buttons are blue)
    r, g, b = scene[..., 0], scene[..., 1], scene[..., 2]
    return {
        # The covered lesion wall: green well above red and blue (the cone is a pale green).
        "covered": int(np.sum((g - r > 60) & (g - b > 50))),
        # ACTIVE_COLOR (magenta) of a highlighted fixture.
        "highlight": int(np.sum((r > 180) & (b > 150) & (r - g > 70) & (b - g > 50))),
        # FORCE_COLOR (cyan) of the guidance arrow.
        "force": int(np.sum((r < 120) & (g > 150) & (b > 150) & (np.abs(g - b) < 40))),
    }


def _shoot_until(page, shot: Path, ok, timeout_s: float = 60.0) -> dict[str, int]:
    """Screenshot until ``ok(counts)`` holds (a slow machine renders late) or time runs out."""
    deadline = time.monotonic() + timeout_s
    while True:
        page.wait_for_timeout(1000)
        page.screenshot(path=str(shot))
        counts = _counts(_rgb(shot))
        if ok(counts) or time.monotonic() > deadline:
            return counts


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium for this module's pages (a launch costs seconds on a slow machine)."""
    from browser import chromium

    with chromium() as b:
        yield b


def test_lesion_highlights_force_and_tip_handle_in_chromium(setup, browser):
    """Chromium draws the covered lesion, the highlights and the force arrow.

    Dragging the tip handle's x arrow reports a position moved along x by what the mouse moved.
    """
    from browser import Camera, drag_axis, frame_and_wait, page, settle

    geo, q0 = setup
    view = SceneView(geo, q0, port=free_port())
    tip = geo.to_cup(geo.kinematics.state(q0).p_tip)
    v, f = blob(subdivisions=4)  # 5,120 faces
    ARTIFACTS.mkdir(exist_ok=True)
    shots = {n: ARTIFACTS / f"teleop-{n}.png" for n in ("lesion", "highlight", "handle", "drag")}
    for shot in shots.values():
        shot.unlink(missing_ok=True)
    moves: list[np.ndarray] = []
    lock = threading.Lock()

    def on_move(p: np.ndarray) -> None:
        with lock:
            moves.append(p)

    try:
        view.show(q0, tip, np.zeros((0, 3)), np.zeros(0), "**teleop**")
        view.set_lesion(v, f)
        view.set_coverage(v[:, 0] < LESION_CENTRE_M[0])
        with page(browser=browser) as p:
            p.set_default_timeout(90_000)  # clicks, screenshots: a loaded machine renders late
            p.goto(view.url)
            p.wait_for_selector("canvas", timeout=60_000)
            first = _shoot_until(p, shots["lesion"], lambda c: c["covered"] > 300)
            assert first["covered"] > 300, f"the covered lesion wall is not drawn: {first}"
            assert first["highlight"] < 50 and first["force"] < 20, first

            # The arrow points out of the lesion, away from the cone (both are translucent:
            # behind them its colour would be blended).
            view.highlight(("rcm", "axis_cone", "wall"))
            view.show_force(tip, [-3.0, 0.0, 0.0])  # 15 mm at 5 mm/N
            lit = _shoot_until(
                p, shots["highlight"], lambda c: c["highlight"] > 3000 and c["force"] > 40
            )
            assert lit["highlight"] > 3000, f"the active fixtures are not highlighted: {lit}"
            assert lit["force"] > 40, f"the force arrow is not drawn: {lit}"

            # The handle, seen from close up so its arrows are long on screen.
            view.highlight(())
            view.show_force(tip, np.zeros(3))
            view.add_tip_handle(tip, on_move)
            eye, look = tip + np.array([0.030, -0.035, 0.040]), tip
            client = frame_and_wait(view, eye, look)
            p.wait_for_timeout(2000)
            p.screenshot(path=str(shots["handle"]))
            cam = Camera(client.camera, p.locator("canvas").first.bounding_box())
            x = np.array([1.0, 0.0, 0.0])
            a, b = cam.pixel(tip), cam.pixel(tip + 0.010 * x)  # the x arrow, 10 mm
            assert np.linalg.norm(b - a) > 40, "the handle is too small on screen to drag"
            start, end = drag_axis(p, a, b, lambda: bool(moves))
            settle(lambda: len(moves))  # the release's update may trail on a slow machine
            p.screenshot(path=str(shots["drag"]))
        with lock:
            assert moves, "dragging the handle's x arrow called on_move zero times"
            moved = moves[-1] - tip
        expected = cam.along_axis(end, tip, x) - cam.along_axis(start, tip, x)
        assert expected > 0.004
        assert moved[0] == pytest.approx(expected, rel=0.1), (moved, expected)
        assert np.allclose(moved[1:], 0.0, atol=1e-9)  # an axis drag moves along that axis only
        assert np.allclose(view.tip_handle.position, moves[-1])
        view.move_tip_handle(tip)
        assert np.allclose(view.tip_handle.position, tip)
    finally:
        view.stop()


def test_view_of_a_campaign_folder_lists_and_replays_each_run(campaign, browser):
    """`tandem view FOLDER` offers its runs in a dropdown; choosing one replays it."""
    from browser import page, wait_for

    names = sorted(p.name for p in campaign.iterdir())
    assert len(names) == 2
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "tandem.cli.main", "view", str(campaign), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        with page(browser=browser) as p:
            p.set_default_timeout(90_000)
            wait_for(lambda: _answers(port), 30, f"nothing listened on port {port}")
            p.goto(f"http://127.0.0.1:{port}/")
            status = p.locator("strong", has_text=names[0])  # the status text names the run
            status.wait_for()
            boxes = p.locator("input[role=combobox]")
            (selector,) = [
                boxes.nth(i) for i in range(boxes.count()) if boxes.nth(i).input_value() == names[0]
            ]
            selector.click()
            for name in names:
                p.get_by_role("option", name=name).wait_for()
            p.get_by_role("option", name=names[1]).click()
            p.locator("strong", has_text=names[1]).wait_for()
            assert p.locator("strong", has_text=names[0]).count() == 0
            ARTIFACTS.mkdir(exist_ok=True)
            p.screenshot(path=str(ARTIFACTS / "viewer-campaign.png"))
    finally:
        server.terminate()
        server.wait(timeout=10)


def _answers(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_a_killed_teleop_run_is_reported_as_not_completed(campaign, tmp_path):
    """A teleop run killed mid-way (meta.json 'running', no results) showed '—' for its status."""
    import json

    from tandem.report import write_report

    run = tmp_path / "killed-teleop"
    shutil.copytree(sorted(campaign.iterdir())[0], run)
    meta = json.loads((run / "meta.json").read_text())
    meta.update(status="running", results=None, stop_reason="")
    meta["teleop"] = {"input": "script", "reach_mm": 4.0}
    (run / "meta.json").write_text(json.dumps(meta))
    out = tmp_path / "r.html"
    write_report([run], out)
    page = out.read_text()
    assert "This run did not complete (running: its log ends where it was killed)" in page
    assert "<td>status</td><td>running</td>" in page and "<td>input</td><td>script</td>" in page


def test_a_teleop_report_whose_second_lesion_cannot_be_read_writes_nothing(campaign, tmp_path):
    """The first run's figures were written before the second run's lesion was refused."""
    import json

    from tandem.report import write_report

    runs = []
    for i, source in enumerate(sorted(campaign.iterdir())[:2]):
        run = tmp_path / f"teleop-{i}"
        shutil.copytree(source, run)
        meta = json.loads((run / "meta.json").read_text())
        meta["teleop"] = {"input": "script", "reach_mm": 4.0}
        if i == 1:
            meta["teleop"]["lesion_file"] = "lesion.ply"
            (run / "lesion.ply").write_text("ply garbage")
        (run / "meta.json").write_text(json.dumps(meta))
        runs.append(run)
    out = tmp_path / "report" / "r.html"
    with pytest.raises(InvalidInputError, match="cannot read the run's lesion"):
        write_report(runs, out)
    assert not out.parent.exists() or not any(out.parent.iterdir())
