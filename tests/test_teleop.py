"""The surgeon's mode: scripted teleoperation on the simulator, guidance, coverage, the CLI."""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import trimesh

from conftest import ISLAND_CENTRE_M, ISLAND_RADIUS_M, with_island
from tandem.analysis.coverage import CoverageMap
from tandem.cli.main import main
from tandem.config.loading import load_config
from tandem.errors import InvalidInputError
from tandem.fixtures.lesion import LesionMesh
from tandem.runtime.events import RunContext, RunOutcome, TickEvent
from tandem.sim.lesion import synthetic_lesion
from tandem.teleop.goal import TeleopSource
from tandem.teleop.guidance import DAMPER_FILTER_S, FREE_TICKS, Guidance, GuidanceSettings
from tandem.teleop.inputs import OperatorInput, open_input
from tandem.teleop.session import (
    ClampedScriptWarning,
    ShortScriptRowWarning,
    TeleopSession,
    load_lesion,
)

REQUIRED_KEYS = (
    "status",
    "stop_reason",
    "duration_s",
    "constraint_violations",
    "lesion_max_penetration_mm",
    "lesion_contact_ticks",
    "mean_velocity_tracking_error_mm_s",
    "max_guidance_force_n",
    "coverage_fraction",
)


@dataclass
class Recorder:
    """Every tick: the true tip (cup frame), the guidance force, the active fixtures."""

    session: TeleopSession
    tips: list[np.ndarray] = field(default_factory=list)
    forces: list[np.ndarray] = field(default_factory=list)
    active: list[tuple[str, ...]] = field(default_factory=list)
    commands: list[np.ndarray] = field(default_factory=list)

    def on_start(self, context: RunContext) -> None:
        del context

    def on_tick(self, tick: TickEvent) -> None:
        self.tips.append(np.array(self.session.scorer.last_tip_cup))
        self.forces.append(np.array(self.session.guidance.force_n))
        self.active.append(tick.step.result.active)
        self.commands.append(np.array(self.session.source.command_cup_mps))

    def on_end(self, outcome: RunOutcome) -> None:
        del outcome


def write_script(path: Path, rows: list[tuple[float, float, float, float]]) -> Path:
    lines = ["t_s,vx_mm_s,vy_mm_s,vz_mm_s"] + [",".join(f"{v:g}" for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def run_script(
    tmp_path: Path,
    rows: list[tuple[float, float, float, float]],
    *,
    lesion: LesionMesh | None = None,
    overrides: tuple[str, ...] = (),
) -> tuple[dict[str, object], Recorder]:
    cfg = load_config(None, list(overrides))
    device = open_input(f"script:{write_script(tmp_path / 'input.csv', rows)}")
    session = TeleopSession.open_teleop(cfg, device, lesion=lesion)
    rec = Recorder(session)
    try:
        summary = session.run(observers=[rec])
    finally:
        session.close()
    return summary, rec


#: For made-up cavities whose wall lies near the CDM's base, or behind it: the start says so
#: (UnkeptBodyWarning, tested on its own below), which is not what these tests are about.
UNKEPT_BODY_SAID = pytest.mark.filterwarnings("ignore::tandem.fixtures.lesion.UnkeptBodyWarning")


@pytest.fixture(scope="module")
def lesion() -> LesionMesh:
    return synthetic_lesion(5, subdivisions=3)


def test_free_space_velocity_tracking_and_no_force(tmp_path: Path) -> None:
    summary, rec = run_script(tmp_path, [(0, 0.5, 0, -1.0), (3, 0, 0, 0)])
    assert summary["status"] == "completed"
    assert summary["constraint_violations"] == 0
    assert not any(rec.active[10:]), "free space: no fixture should be active"
    err = summary["mean_velocity_tracking_error_mm_s"]
    assert isinstance(err, float) and err < 0.25, err  # of a 1.1 mm/s command
    assert summary["max_guidance_force_n"] == 0.0
    travel = rec.tips[-1] - rec.tips[0]
    assert np.allclose(travel * 1e3, [1.5, 0.0, -3.0], atol=0.4), travel * 1e3


def test_push_into_the_lesion_wall_stays_inside_and_force_points_back(
    tmp_path: Path, lesion: LesionMesh
) -> None:
    summary, rec = run_script(tmp_path, [(0, 2.0, 0, 0), (12, 0, 0, 0)], lesion=lesion)
    assert summary["constraint_violations"] == 0, summary["violation_kinds"]
    assert summary["lesion_contact_ticks"] > 100
    assert summary["lesion_max_penetration_mm"] == 0.0  # the true CDM never left the lesion
    tips = np.array(rec.tips)
    _, _, signed = lesion.closest(tips)
    assert signed.max() < -0.5e-3 + 1e-5  # the tip kept the curette's margin
    # The force points back into the lesion (against the outward normal at the tip's wall point).
    forces = np.array(rec.forces)
    pushing = np.linalg.norm(forces, axis=1) > 0.2
    assert pushing.sum() > 100
    _, normals, _ = lesion.closest(tips[pushing])
    assert np.all(np.einsum("ij,ij->i", forces[pushing], normals) < 0.0)
    assert summary["max_guidance_force_n"] <= 3.0 + 1e-12


def test_sliding_along_the_wall(tmp_path: Path, lesion: LesionMesh) -> None:
    rows = [(0, 2.0, 0, 0), (8, 0.5, 2.0, 0), (14, 0, 0, 0)]
    with pytest.warns(ClampedScriptWarning, match="2.06 mm/s at t_s = 8"):  # runs at 2 mm/s
        summary, rec = run_script(tmp_path, rows, lesion=lesion)
    assert summary["constraint_violations"] == 0
    tips = np.array(rec.tips)
    contact = np.array(["lesion" in a for a in rec.active])
    # While in contact during the second row, the tip still moves (along the wall) in +y.
    late = contact & (np.arange(len(tips)) > 8 * 125 + 50)
    assert late.sum() > 100
    assert tips[late][-1, 1] - tips[late][0, 1] > 2e-3
    assert summary["coverage_fraction"] > 0.0


def test_pushing_out_through_the_cone_and_the_wall_is_stopped(tmp_path: Path) -> None:
    # Little cable and a narrow cone: a long sideways push must tilt the shaft into the cone;
    # pulling the tip back out then brings the CDM base against the virtual wall.
    summary, rec = run_script(
        tmp_path,
        [(0, 0, 2.0, 0), (9, 0, 0, -2.0), (15, 0, 0, 0)],
        overrides=("fixtures.axis_tolerance_deg=4", "fixtures.cable_max_mm=2"),
    )
    assert summary["constraint_violations"] == 0, summary["violation_kinds"]
    active = summary["fixture_active_ticks"]
    assert isinstance(active, dict)
    assert active["axis_cone"] > 50, active
    assert active["wall"] > 50, active
    assert summary["max_guidance_force_n"] > 0.5
    # The force never helps a blocked command on, and opposes it while the push goes on (it is
    # orthogonal while an earlier push's penetration relaxes after the command turns).
    forces, commands = np.array(rec.forces), np.array(rec.commands)
    pushing = np.linalg.norm(forces, axis=1) > 0.2
    assert pushing.sum() > 100
    along = np.einsum("ij,ij->i", forces[pushing], commands[pushing])
    assert np.all(along <= 1e-12)
    assert np.mean(along < 0.0) > 0.9


def test_a_lesion_that_does_not_hold_the_start_is_refused_before_motion(tmp_path: Path) -> None:
    moved = synthetic_lesion(1, subdivisions=3)
    shifted = LesionMesh(moved.vertices_m + np.array([0.0, 0.0, 0.03]), moved.faces)
    with pytest.raises(InvalidInputError, match="lesion"):
        run_script(tmp_path, [(0, 1.0, 0, 0), (1, 0, 0, 0)], lesion=shifted)


def test_teleop_cli_with_a_script_and_a_lesion_file(tmp_path: Path) -> None:
    mesh = synthetic_lesion(9, subdivisions=3)
    stl = tmp_path / "lesion.stl"
    mesh.save(stl)
    script = write_script(tmp_path / "in.csv", [(0, 1.0, -1.0, 0.5), (3, 0, 0, 0)])
    out, js = tmp_path / "out", tmp_path / "s.json"
    code = main(
        ["teleop", "--input", f"script:{script}", "--lesion", str(stl)]
        + ["--out", str(out), "--json", str(js)]
    )
    assert code == 0
    summary = json.loads(js.read_text())
    for key in REQUIRED_KEYS:
        assert key in summary, key
    assert summary["status"] == "completed" and summary["constraint_violations"] == 0
    run_dir = out / "run-teleop"
    assert (run_dir / "lesion.ply").is_file()
    header = (run_dir / "ticks.csv").read_text().splitlines()[0]
    assert "force_x_n" in header and "cmd_vx_mm_s" in header
    # The report replays the run's coverage from its log: the same share as the live scorer.
    from tandem.io.runlog import RunLog
    from tandem.viz.viewer import RecordedLesion, scored_tip_cup_m

    page = (out / "report.html").read_text()
    assert "Lesion coverage" in page and "Active fixtures over time" in page
    assert (out / "report-coverage.png").is_file()
    log = RunLog.read(run_dir)
    tip = scored_tip_cup_m(log)
    replayed = RecordedLesion.read(run_dir / "lesion.ply", tip, log.meta["teleop"]["reach_mm"])
    assert replayed.coverage is not None
    share = replayed.coverage.fraction_of(replayed.first_reached < len(tip))
    assert summary["coverage_fraction"] > 0.0
    assert abs(share - summary["coverage_fraction"]) < 1e-3


def test_teleop_cli_refuses_a_bad_lesion_and_writes_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "open.stl"
    mesh = synthetic_lesion(0, subdivisions=2)
    import trimesh  # LesionMesh refuses open meshes: write one directly

    trimesh.Trimesh(mesh.vertices_m * 1e3, mesh.faces[:-3], process=False).export(str(bad))
    script = write_script(tmp_path / "in.csv", [(0, 1.0, 0, 0), (1, 0, 0, 0)])
    out = tmp_path / "out"
    code = main(["teleop", "--input", f"script:{script}", "--lesion", str(bad), "--out", str(out)])
    assert code == 2
    assert not out.exists()


# -- the pieces ---------------------------------------------------------------------------------
class _Still:
    name = "still"
    has_force = False

    def __init__(self, v: np.ndarray, enabled: bool = True) -> None:
        self.v, self.enabled = v, enabled

    def read(self, time_s: float) -> OperatorInput:
        if not self.enabled:
            return OperatorInput.still(time_s, enabled=False)
        return OperatorInput(time_s, self.v)

    def render_force(self, force_n: np.ndarray) -> None:
        del force_n

    def close(self) -> None:
        pass


def test_teleop_source_clamps_and_turns_the_command_into_the_base_frame() -> None:
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.1, 0.2, 0.3]
    src = TeleopSource(_Still(np.array([0.003, 0.004, 0.0])), T_base_cup=T, max_speed_mps=0.002)
    goal = src.goal_for_tick(0.0, src.initial)
    assert np.allclose(src.command_cup_mps, [0.0012, 0.0016, 0.0])
    assert np.allclose(goal.velocity_mps, R @ [0.0012, 0.0016, 0.0])  # type: ignore[attr-defined]
    off = TeleopSource(_Still(np.zeros(3), enabled=False), T_base_cup=T)
    g = off.goal_for_tick(0.0, off.initial)
    assert not g.enabled  # type: ignore[attr-defined]


def test_guidance_law_spring_damper_cap_and_relaxation() -> None:
    s = GuidanceSettings(stiffness_n_per_m=1000.0, damping_n_s_per_m=500.0, force_limit_n=3.0)
    g = Guidance(s)
    dt = 0.008
    blocked = np.array([0.002 * dt, 0.0, 0.0])  # 2 mm/s requested along +x, none achieved
    f = g.update(blocked, np.zeros(3), dt, fixture_active=True)
    share = dt / (DAMPER_FILTER_S + dt)  # the damper's blocked velocity, low-passed
    assert np.allclose(f, [-(1000.0 * 0.002 * dt + 500.0 * 0.002 * share), 0.0, 0.0])
    for _ in range(2000):
        f = g.update(blocked, np.zeros(3), dt, fixture_active=True)
    assert np.isclose(np.linalg.norm(f), 3.0) and f[0] < 0  # capped, still pushing back
    # Free motion: no force at all, however the command differs from the motion.
    free = Guidance(s)
    assert np.all(free.update(blocked, np.zeros(3), dt, fixture_active=False) == 0.0)
    # Once the push stops, the virtual penetration relaxes with time constant relax_s.
    x0 = float(np.linalg.norm(g.penetration_m))
    for _ in range(round(s.relax_s / dt)):
        g.update(np.zeros(3), np.zeros(3), dt, fixture_active=True)
    assert np.isclose(np.linalg.norm(g.penetration_m), x0 * np.exp(-1.0), rtol=0.05)


def test_guidance_does_not_wind_up_and_lets_go_in_free_motion() -> None:
    s = GuidanceSettings(stiffness_n_per_m=1000.0, damping_n_s_per_m=500.0, force_limit_n=3.0)
    dt = 0.008
    blocked = np.array([0.002 * dt, 0.0, 0.0])
    g = Guidance(s)
    for _ in range(1500):  # 12 s against a wall: 24 mm of blocked command
        g.update(blocked, np.zeros(3), dt, fixture_active=True)
    # The penetration is what the capped spring renders, not the 24 mm pushed.
    assert np.linalg.norm(g.penetration_m) <= s.force_limit_n / s.stiffness_n_per_m + 1e-15
    # The push stops at the wall: the force falls below 1 N within tau ln 3 (one tick more).
    ticks = 0
    while np.linalg.norm(g.update(np.zeros(3), np.zeros(3), dt, fixture_active=True)) >= 1.0:
        ticks += 1
    assert ticks * dt <= s.relax_s * np.log(3.0) + dt
    # The fixture lets go while the spring is at its cap: no force once FREE_TICKS ticks in a row
    # are free; before, it relaxes (an active set that flickers while sliding along a wall must
    # not switch the force on and off every tick).
    g2 = Guidance(s)
    for _ in range(1500):
        g2.update(blocked, np.zeros(3), dt, fixture_active=True)
    assert np.isclose(np.linalg.norm(g2.force_n), 3.0)
    for _ in range(FREE_TICKS - 1):
        f = g2.update(blocked, blocked, dt, fixture_active=False)
        assert 2.0 < np.linalg.norm(f) <= 3.0 + 1e-12
    g2.update(blocked, np.zeros(3), dt, fixture_active=True)  # a flicker: active again
    for _ in range(FREE_TICKS - 1):
        assert np.linalg.norm(g2.update(blocked, blocked, dt, fixture_active=False)) > 1.5
    assert np.all(g2.update(blocked, blocked, dt, fixture_active=False) == 0.0)
    assert np.all(g2.penetration_m == 0.0)


def square_mesh(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A 20 mm square in z = 0 cut into 2 n² triangles (vertices [m])."""
    g = np.linspace(0.0, 20e-3, n + 1)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    V = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[1:, :-1].ravel(),
        idx[:-1, 1:].ravel(),
        idx[1:, 1:].ravel(),
    )
    F = np.vstack([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    return V, F


@pytest.mark.parametrize("n", [1, 3, 40])
def test_coverage_is_an_area_fraction_whatever_the_mesh(n: int) -> None:
    # A disc of radius 2 mm touched in the middle of a 20 mm square: pi r^2 / 400 mm^2 of it,
    # whether the square is two triangles or 3,200.
    V, F = square_mesh(n)
    cov = CoverageMap(V, F, reach_m=2e-3)
    assert cov.fraction == 0.0
    cov.update(np.array([10e-3, 10e-3, 0.5e-3]))
    disc = np.pi * (2.0**2 - 0.5**2) / 400.0
    assert abs(cov.fraction - disc) < 0.25 * disc
    cov.update(np.array([np.nan, 0.0, 0.0]))  # an invisible tip covers nothing
    assert abs(cov.fraction - disc) < 0.25 * disc
    shown = cov.covered
    assert shown.shape == (len(V),) and 0.0 < shown.max() <= 1.0
    if n > 1:  # the corner's faces are far from the disc
        corner = np.argmin(np.linalg.norm(V, axis=1))
        assert shown[corner] == 0.0


def test_a_reach_inside_the_curette_is_refused() -> None:
    with pytest.raises(InvalidInputError, match="reach_mm"):
        load_config(None, ["teleop.reach_mm=0.4", "teleop.margin_mm=0.5"])


def test_a_reach_inside_the_calibrated_standoff_is_refused_before_motion(
    tmp_path: Path, lesion: LesionMesh
) -> None:
    # 2.2 mm passes the curette's 0.5 mm and the CDM error's 1.5 mm, but the calibrated
    # controller keeps the tip another ~1 mm (the calibration's margin) from the wall: nothing
    # would ever count as covered.
    with pytest.raises(InvalidInputError, match="standoff"):
        run_script(
            tmp_path,
            [(0, 1.0, 0, 0), (1, 0, 0, 0)],
            lesion=lesion,
            overrides=("teleop.reach_mm=2.2", 'calibration.source="simulated"'),
        )


def test_a_reach_inside_the_cdm_error_is_refused() -> None:
    with pytest.raises(InvalidInputError, match="cdm_error_mm"):
        load_config(None, ["teleop.reach_mm=1.9", "teleop.margin_mm=0.5"])


def test_a_wall_without_area_has_no_coverage_map() -> None:
    V = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float) * 1e-3  # collinear
    with pytest.raises(InvalidInputError, match="area"):
        CoverageMap(V, np.array([[0, 1, 2]]), reach_m=1e-3)


def test_a_start_outside_the_lesion_names_the_points_outside(tmp_path: Path) -> None:
    moved = synthetic_lesion(1, subdivisions=3)
    shifted = LesionMesh(moved.vertices_m + np.array([0.0, 0.0, 0.03]), moved.faces)
    with pytest.raises(InvalidInputError, match=r"mm outside the surface") as err:
        run_script(tmp_path, [(0, 1.0, 0, 0), (1, 0, 0, 0)], lesion=shifted)
    assert "CDM at 50% of its length" in str(err.value)
    # Where each point is, so that the user knows which way the mesh is off.
    number = r"-?\d+\.\d\d"
    where = rf"\(at \({number}, {number}, {number}\) mm in the cup frame\)"
    assert re.search(r"CDM at 50% of its length " + where, str(err.value))


#: A random operator's script (cup frame, mm/s) that presses the RCM, the cone and the lesion.
PRESSING = [
    (0.00, 0.914, -0.338, -0.923),
    (2.32, -0.175, 0.042, -1.799),
    (5.61, 0.929, -0.135, 0.721),
    (9.24, -0.358, -0.620, 0.718),
    (11.46, 0.123, -0.164, 0.729),
    (14.59, -0.891, 0.586, -1.289),
    (19.11, 0.0, 0.0, 0.0),
]


def test_pressing_the_rcm_and_the_cone_together_crosses_neither_on_the_true_setup(
    tmp_path: Path,
) -> None:
    """A random operator's script that held the shaft on the RCM and the cone at once.

    Before the arm's servo lag was planned for, it exceeded the true cone by 0.034° (and 3 of 10
    such scripts crossed it); the lesion was judged on the model's CDM, not the true one. Inside
    ``synthetic:7`` the lesion now holds the CDM's body (from its base) before the shaft reaches
    the RCM: the same script presses the RCM and the cone without a lesion, and the lesion there.
    """
    summary, _ = run_script(tmp_path, PRESSING)
    assert summary["status"] == "completed"
    assert summary["constraint_violations"] == 0, summary["violation_kinds"]
    margins = summary["fixture_min_true_margin"]
    assert isinstance(margins, dict)
    assert margins["rcm_mm"] < 0.2 and margins["axis_cone_deg"] < 0.05  # both were pressed
    summary, _ = run_script(tmp_path, PRESSING, lesion=synthetic_lesion(7))
    assert summary["status"] == "completed"
    assert summary["constraint_violations"] == 0, summary["violation_kinds"]
    margins = summary["fixture_min_true_margin"]
    assert isinstance(margins, dict) and margins["axis_cone_deg"] < 0.05
    assert summary["lesion_contact_ticks"] > 100
    assert summary["lesion_max_penetration_mm"] == 0.0


@UNKEPT_BODY_SAID
def test_the_lesion_is_judged_on_the_true_cdm_not_the_model(tmp_path: Path) -> None:
    """The judge counts the true CDM's points, which cross where the model's stay inside.

    Without the CDM model's error in the margin, scraping a made-up cavity takes the true points
    past the margin (the model's own points, at the true joints, would not show it); with the
    default error they stay inside.
    """
    # An ellipsoidal cavity (24 x 20 x 36 mm) about the start tip, a little deeper than it.
    blob = trimesh.creation.icosphere(subdivisions=3)
    blob.apply_scale([12.0, 10.0, 18.0])
    blob.apply_translation([6.749, 0.0, 34.124])  # the home pose's tip at 1 mm of cable, - 6 mm z
    cavity = LesionMesh(np.asarray(blob.vertices) * 1e-3, np.asarray(blob.faces))
    rows = [(0, 0, 1.5, 0), (6, -1.5, 0, 0.5), (12, 0, 0, -1.5), (18, 0, 0, 0)]
    kinds = {}
    for error in (0.0, 1.5):
        summary, _ = run_script(
            tmp_path,
            rows,
            lesion=cavity,
            overrides=(f"teleop.cdm_error_mm={error}", "teleop.reach_mm=3.5"),
        )
        assert isinstance(summary["violation_kinds"], dict)
        kinds[error] = summary["violation_kinds"]["lesion"]
    assert kinds[0.0] > 50 and kinds[1.5] == 0, kinds


def test_a_teleop_run_records_no_tracking_mode_in_effect(tmp_path: Path) -> None:
    """meta.json's in_effect: the servo lag the controller is told, and no path tracking mode."""
    cfg = load_config(None, [])
    device = open_input(
        f"script:{write_script(tmp_path / 'input.csv', [(0, 0.5, 0, 0), (1, 0, 0, 0)])}"
    )
    session = TeleopSession.open_teleop(cfg, device)
    try:
        in_effect = session.meta["in_effect"]
        assert in_effect["tracking"] is None
        assert in_effect["controller"]["servo_lag"] > 0.0
    finally:
        session.close()


def test_the_adaptive_jacobian_is_not_held_by_a_solver_that_misreads_a_feasible_step(
    tmp_path: Path,
) -> None:
    """Pressing +x, +y, +z, then back in a large ellipsoidal cavity with the adaptive Jacobian.

    Its nearly singular Hessian (eigenvalues down to 3e-10) made DAQP report feasible rows
    "primal infeasible" 6 s in, and the run held until the supervisor stopped it. The answer is
    now rechecked on a regularised Hessian: the run completes inside every fixture. (Without
    the lesion's step limits, as then: with them this script never meets that Hessian. Since
    the objective is asked of the motion the lagging arm realises, the run no longer meets it
    either; the retry itself is tested in test_controller_properties.)
    """
    blob = trimesh.creation.icosphere(subdivisions=4)
    blob.apply_scale([19.0, 19.0, 25.0])
    blob.apply_translation([0.0, 0.0, 22.0])
    cavity = LesionMesh(np.asarray(blob.vertices) * 1e-3, np.asarray(blob.faces))
    rows = [(0, 2, 0, 0), (6, 0, 2, 0), (10, 0, 0, 2), (14, -2, 0, -2), (20, 0, 0, 0)]
    with pytest.warns(ClampedScriptWarning, match="2.83 mm/s at t_s = 14"):  # runs at 2 mm/s
        summary, _ = run_script(
            tmp_path,
            rows,
            lesion=cavity,
            overrides=("controller.jacobian='adaptive'", "teleop.point_speed_factor=0"),
        )
    assert summary["status"] == "completed", summary["stop_reason"]
    assert summary["constraint_violations"] == 0
    assert summary["statuses"].get("infeasible", 0) == 0, summary["statuses"]
    assert summary["statuses"].get("solver_failure", 0) == 0, summary["statuses"]


def test_a_lesion_file_of_two_pieces_is_warned_about(tmp_path: Path) -> None:
    """Two closed surfaces in one file: loaded, with a warning naming the count; one: silent."""
    from tandem.fixtures.mesh import LesionPiecesWarning

    one = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    one.apply_translation([0.0, 0.0, 30.0])
    other = one.copy()
    other.apply_translation([15.0, 0.0, 0.0])
    single, double = tmp_path / "one.stl", tmp_path / "two.stl"
    one.export(str(single))
    trimesh.util.concatenate([one, other]).export(str(double))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        LesionMesh.load(single)
    with pytest.warns(LesionPiecesWarning, match="has 2 separate pieces"):
        LesionMesh.load(double)


def test_path_following_settings_in_teleoperation_are_warned_about(tmp_path: Path) -> None:
    """controller.tip_speed_mm_s has no effect here: the run goes on and says so."""
    from tandem.teleop.session import IgnoredSettingWarning

    with pytest.warns(IgnoredSettingWarning, match=r"controller.tip_speed_mm_s = 1.5 has no"):
        summary, _ = run_script(
            tmp_path, [(0, 0.5, 0, 0), (1, 0, 0, 0)], overrides=("controller.tip_speed_mm_s=1.5",)
        )
    assert summary["status"] == "completed"


def test_a_script_faster_than_the_cap_is_warned_about_and_run_clamped(tmp_path: Path) -> None:
    """50 mm/s asked of a 2 mm/s cap: a warning names the row; the tip moves at 2 mm/s at most."""
    with pytest.warns(ClampedScriptWarning, match=r"1 row\(s\) ask more than .* = 2 mm/s "):
        summary, rec = run_script(tmp_path, [(0, 0, 0, -50.0), (1, 0, 0, 0)])
    assert summary["status"] == "completed"
    speeds = [float(np.linalg.norm(c)) for c in rec.commands]
    assert max(speeds) == pytest.approx(2e-3, rel=1e-9)


@pytest.mark.parametrize(
    "item",
    ["run.path='paper1'", "controller.tip_speed_mm_s=1", "run.time_limit_s=3"],
)
def test_teleop_refuses_a_path_following_key_set_on_the_command_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], item: str
) -> None:
    """--set of a key teleoperation does not read is refused (exit 2), as run and experiment do.

    It was only warned about, and the run went on. sim.toml's own run.path (for tandem run) is
    not a word.
    """
    from tandem.cli.main import main

    script = write_script(tmp_path / "s.csv", [(0, 0, 0, 0.5), (0.2, 0, 0, 0)])
    sim = Path(__file__).resolve().parents[1] / "examples" / "sim.toml"
    argv = ["teleop", "--input", f"script:{script}", "--config", str(sim)]
    assert main([*argv, "--set", item]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"--set {item}: it would have no effect" in err
    assert not (Path.cwd() / "runs" / "teleop-never").exists()
    if item.startswith("run.path"):
        assert main(argv) == 0
        assert "run.path" not in capsys.readouterr().err


def _rough_sphere(seed: int) -> LesionMesh:
    """A sphere of radius 20 mm about (0, 0, 25) mm, ±0.3 mm of noise on each vertex (cup frame).

    The roughness of a CT segmentation.
    """
    s = trimesh.creation.icosphere(subdivisions=5)
    u = np.asarray(s.vertices)
    r = 20.0 + np.random.default_rng(seed).uniform(-0.3, 0.3, len(u))
    return LesionMesh((np.array([0.0, 0.0, 25.0]) + u * r[:, None]) * 1e-3, np.asarray(s.faces))


@UNKEPT_BODY_SAID
@pytest.mark.parametrize("seed", [0, 3])
def test_the_step_limits_let_the_tip_move_against_a_rough_wall(tmp_path: Path, seed: int) -> None:
    """Pushing +x at 2 mm/s inside a rough lesion: the tip moves towards the wall, inside it.

    Without the lesion's step limits (``teleop.point_speed_factor = 0``) the wall rows are sized
    for the 5 mm a tick the joint speed limits allow, and take in faces that face every way: the
    run is still safe, but the tip's path wanders (before the wall rows, with one row and a
    bound on the wall's curvature, the start was refused). With them it goes straight.
    """
    cavity = _rough_sphere(seed)
    rows = [(0, 2, 0, 0), (1.5, 0, 0, 0)]
    summary, _ = run_script(tmp_path, rows, lesion=cavity)
    assert summary["constraint_violations"] == 0
    assert summary["lesion_max_penetration_mm"] == 0.0
    travel, path = summary["tip_travel_mm"], summary["tip_path_mm"]
    assert isinstance(travel, float) and travel > 1.0, summary  # most of the 3 mm commanded
    assert isinstance(path, float) and travel <= path < 1.1 * travel  # straight
    loose, _ = run_script(tmp_path, rows, lesion=cavity, overrides=("teleop.point_speed_factor=0",))
    assert loose["status"] == "completed" and loose["constraint_violations"] == 0
    assert loose["lesion_max_penetration_mm"] == 0.0


@pytest.mark.parametrize("dent", [0.0, 0.3], ids=["ball", "dented"])
def test_the_tip_pushed_into_an_island_slides_around_it_to_the_script_s_end(
    tmp_path: Path, dent: float
) -> None:
    """Into an island 3.5 mm off the start, then along it: the run goes on to the end.

    The tip is held at its standoff from the island (the curette's margin plus the CDM's error).
    With one row a point (the nearest face's plane and a bound on how far the wall curves into
    it) the island's neighbouring faces asked the tip back by more than a tick allows as soon as
    it came within reach: no safe step, stopped after 5 s.
    """
    rows = [(0, -1.0, 0, 0), (6, -0.3, 1.0, 0), (12, -0.3, 0, 1.0), (18, 0, 0, 0)]
    lesion = with_island(synthetic_lesion(0), dent=dent)
    summary, rec = run_script(tmp_path, rows, lesion=lesion)
    assert summary["status"] == "completed", summary["stop_reason"]
    assert summary["constraint_violations"] == 0
    assert summary["lesion_max_penetration_mm"] == 0.0
    gaps = np.linalg.norm(np.array(rec.tips) - ISLAND_CENTRE_M, axis=1) - ISLAND_RADIUS_M
    assert 0.5e-3 < gaps.min() < 2.5e-3  # the margin kept; against the island (2 mm standoff)
    assert summary["lesion_contact_ticks"] > 300


@UNKEPT_BODY_SAID
@pytest.mark.parametrize("seed", [0, 3])
def test_the_tip_scrapes_a_rough_wall_to_the_script_s_end(tmp_path: Path, seed: int) -> None:
    """Into a wall with ±0.3 mm of noise on each vertex, then along it for 12 s: it goes on.

    Each face within reach has its own row, grouped by direction: the tip rests against the
    rough wall and slides. With one row a point the neighbouring faces' tilted planes asked it
    back by more than a tick allows at the first contact: no safe step, stopped after 5 s.
    """
    rows = [(0, 2.0, 0, 0), (4, 0.5, 1.9, 0), (10, 0.5, 0, 1.9), (16, 0, 0, 0)]
    summary, _ = run_script(tmp_path, rows, lesion=_rough_sphere(seed))
    assert summary["status"] == "completed", summary["stop_reason"]
    assert summary["constraint_violations"] == 0
    assert summary["lesion_max_penetration_mm"] == 0.0
    assert summary["lesion_contact_ticks"] > 1000  # of 2,000: against the wall most of the way
    travel = summary["tip_path_mm"]
    assert isinstance(travel, float) and travel > 15.0  # of the 25 mm commanded


@pytest.mark.parametrize(
    ("rotation", "expected"),
    [
        (  # a rotation rounded to 5 decimals: off by 8e-6
            [
                [0.78644, 0.48461, 0.38297],
                [-0.5566, 0.82483, 0.09924],
                [-0.26779, -0.29121, 0.91841],
            ],
            r"\|RᵀR - I\| = 8\.\d+e-06, det = 0\.99999\d; give it to more decimals",
        ),
        (  # a mirror, as an LPS file's flip would be
            [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            r"det = -1 \(a mirror: a left-handed frame\); for Slicer's LPS files set "
            r"teleop\.lesion_lps = true",
        ),
    ],
    ids=["rounded", "mirror"],
)
def test_a_bad_lesion_transform_names_its_key_and_how_far_off_it_is(tmp_path, rotation, expected):
    """teleop.lesion_transform_mm refused with its own name, the deviation and the determinant."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    sphere.apply_translation([0.0, 0.0, 30.0])
    path = tmp_path / "lesion.stl"
    sphere.export(str(path))
    T = [[*row, t] for row, t in zip(rotation, [120.0, -40.0, 300.0], strict=True)]
    cfg = load_config(None, [f"teleop.lesion_transform_mm={[*T, [0, 0, 0, 1]]}"])
    with pytest.raises(InvalidInputError, match=r"^teleop\.lesion_transform_mm: .*" + expected):
        load_lesion(str(path), cfg)


@UNKEPT_BODY_SAID
def test_the_tip_does_not_lurch_when_the_lesion_wall_engages(tmp_path: Path) -> None:
    """0.5 mm/s towards an ellipsoid's wall: the true tip moved 6 mm/s for 51 ticks.

    With the arm's servo lag the rows constrain the motion the arm realises, and the objective
    asked for the command: the QP moved the arm and the cable against each other along a
    direction the objective could not see and the rows could, which the lagging arm turned into
    a lurch of the tip (5.9 mm of travel for at most 4 commanded). The objective is now asked of
    the realised motion too.
    """
    blob = trimesh.creation.icosphere(subdivisions=4)
    blob.apply_scale([10.0, 10.0, 14.0])
    blob.apply_translation([4.0, 0.0, 32.0])
    cavity = LesionMesh(np.asarray(blob.vertices) * 1e-3, np.asarray(blob.faces))
    summary, rec = run_script(tmp_path, [(0, 0.5, 0, 0), (8, 0, 0, 0)], lesion=cavity)
    assert summary["constraint_violations"] == 0
    assert summary["lesion_contact_ticks"] > 100  # the wall was met
    tips = np.array(rec.tips)
    speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / 0.008
    assert speed.max() < 1.5 * 0.5e-3, speed.max()  # the command's 0.5 mm/s, and noise
    assert summary["tip_travel_mm"] < 4.0 + 0.2


def test_the_tick_that_stops_the_run_sends_no_force(tmp_path: Path, lesion: LesionMesh) -> None:
    """A time limit's stop tick held the command and rendered 0.5 N: the run's only force."""
    summary, rec = run_script(
        tmp_path,
        [(0, 0.5, 0, 0), (8, 0, 0, 0)],
        lesion=lesion,
        overrides=("teleop.time_limit_s=1",),
    )
    assert summary["status"] == "stopped" and "time limit" in str(summary["stop_reason"])
    assert summary["max_guidance_force_n"] == 0.0
    assert np.all(np.array(rec.forces) == 0.0)


def test_while_the_tracker_is_lost_the_hand_feels_the_robot_hold(tmp_path: Path) -> None:
    """The force fell to 0 two ticks into a tracker-lost hold, the command still 2 mm/s (a review).

    Nothing follows the hand while the robot holds: the guidance pushes back on the command.
    """
    sets = ("faults.tracker_dropout_at_s=1.0", "faults.tracker_dropout_s=0.5")
    summary, rec = run_script(tmp_path, [(0, 1.0, 0, 0), (2, 0, 0, 0)], overrides=sets)
    assert summary["status"] == "completed"
    forces = np.array(rec.forces)
    times = (np.arange(len(forces)) + 1) / 125.0
    inside = (times > 1.25) & (times < 1.45)  # well within the dropout (and its latency)
    assert inside.any()
    assert np.all(forces[inside, 0] < -0.1), forces[inside]  # against the +x command


def test_run_time_limit_is_said_to_have_no_effect_in_teleoperation(tmp_path: Path) -> None:
    """run.time_limit_s ran silently to the script's end: teleop.time_limit_s is its key."""
    from tandem.teleop.session import IgnoredSettingWarning

    with pytest.warns(IgnoredSettingWarning, match="teleop.time_limit_s"):
        summary, _ = run_script(
            tmp_path, [(0, 0.5, 0, 0), (1, 0, 0, 0)], overrides=("run.time_limit_s=0.5",)
        )
    assert summary["status"] == "completed"


@pytest.mark.parametrize(
    ("start", "words"),
    [
        (
            "[0, 30, 40]",
            r"teleop\.start_mm = \[0\.0, 30\.0, 40\.0\]: the point lies 7\.\d+ mm outside",
        ),
        ("[0.001, 0, 0.04]", r"the point lies .* mm outside .*are these metres\?"),
    ],
)
def test_an_unreachable_start_is_refused_naming_the_point(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], start: str, words: str
) -> None:
    """The message spoke of "1 of 1 waypoints" and of path files."""
    from tandem.cli.main import main

    script = write_script(tmp_path / "s.csv", [(0, 0, 0, 0.5), (0.2, 0, 0, 0)])
    argv = ["teleop", "--input", f"script:{script}", "--set", f"teleop.start_mm={start}"]
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert re.search(words, err), err
    assert "waypoint" not in err and "Path files" not in err


def test_a_cable_longer_than_the_default_model_error_covers_is_warned_about():
    """18 mm of cable with cdm_error_mm left at 1.5 mm (measured over 0-5 mm): true violations."""
    from tandem.teleop.session import UncoveredModelErrorWarning, _warn_uncovered_model_error

    sim_toml = Path(__file__).resolve().parents[1] / "examples" / "sim.toml"
    for config in (None, sim_toml):  # from a file too (it once counted every key as set)
        long = load_config(config, ["fixtures.cable_max_mm=18"])
        with pytest.warns(UncoveredModelErrorWarning, match="cable_max_mm = 18 mm.*0-5 mm"):
            _warn_uncovered_model_error(long)
    for sets in (["fixtures.cable_max_mm=18", "teleop.cdm_error_mm=1.5"], []):
        with warnings.catch_warnings():
            warnings.simplefilter("error", UncoveredModelErrorWarning)
            _warn_uncovered_model_error(load_config(None, sets))  # chosen, or covered: quiet


def test_a_browser_target_in_free_space_gets_no_guidance_force() -> None:
    """A target 4 mm off, reached in free motion: the speed cap is no fixture pushing back.

    (The handle's request, k_p times the distance, was compared unclamped with the capped motion:
    3 N on the ticks where a velocity limit was active, with nothing in the way.)
    """
    from tandem.teleop.inputs import BrowserTargetInput

    cfg = load_config(None, ["teleop.time_limit_s=3"])
    device = BrowserTargetInput()
    session = TeleopSession.open_teleop(cfg, device, lesion=synthetic_lesion(0, subdivisions=3))
    rec = Recorder(session)
    start = np.array(session.waypoints_cup[0])
    target = start + [-0.003, 0.0, -0.003]
    device.set_target(target)
    try:
        summary = session.run(observers=[rec])
    finally:
        session.close()
    assert np.linalg.norm(np.array(summary["final_tip_cup_mm"]) * 1e-3 - target) < 0.5e-3
    assert summary["constraint_violations"] == 0
    assert summary["max_guidance_force_n"] == 0.0


def test_a_script_row_shorter_than_a_tick_is_warned_about(tmp_path: Path) -> None:
    """A 4 ms row at 125 Hz may fall between two reads: a warning names it, not silence."""
    rows = [(0, 0, 0, 1.0), (0.2, 0, 0, -1.0), (0.204, 0, 0, 1.0), (0.4, 0, 0, 0)]
    with pytest.warns(
        ShortScriptRowWarning,
        match=r"1 row\(s\) last less than the control "
        r"period, 8 ms .*the shortest 4 ms at t_s = 0.2\)",
    ):
        summary, _ = run_script(tmp_path, rows)
    assert summary["status"] == "completed"
    with warnings.catch_warnings():
        warnings.simplefilter("error", ShortScriptRowWarning)
        run_script(tmp_path, [(0, 0, 0, 1.0), (0.2, 0, 0, 0)])  # 25 ticks: no word


@pytest.mark.parametrize(
    ("lesion", "item", "where"),
    [
        (
            ["--lesion", "synthetic"],
            "teleop.lesion_transform_mm=[[1,0,0,-100],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
            "with the synthetic lesion",
        ),
        ([], "teleop.lesion_units='m'", "without a lesion (--lesion)"),
        (["--lesion", "synthetic:3"], "teleop.lesion_lps=true", "with the synthetic lesion"),
    ],
)
def test_a_mesh_files_settings_without_a_mesh_file_are_refused(
    tmp_path: Path, capsys, lesion, item, where
) -> None:
    """A mesh file's settings with the synthetic lesion, or none, are refused.

    They were ignored, and meta.json recorded the transform as if it had been applied.
    """
    script = tmp_path / "s.csv"
    script.write_text("t_s,vx_mm_s,vy_mm_s,vz_mm_s\n0,1,0,0\n1,0,0,0\n")
    out = tmp_path / "o"
    argv = ["teleop", "--input", f"script:{script}", *lesion, "--set", item, "--out", str(out)]
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"{item.split('=')[0]} has no effect {where}" in err
    assert not out.exists()


def _ball_with_plate(plate_mm: tuple[float, float, float], at_mm: tuple[float, float, float]):
    """A 22 mm ball cavity about (0, 0, 25) mm with a thin box of bone (an island) inside it."""
    ball = trimesh.creation.icosphere(subdivisions=3, radius=22.0)
    ball.apply_translation([0.0, 0.0, 25.0])
    plate = trimesh.creation.box(plate_mm)
    plate.apply_translation(at_mm)
    V = np.vstack([ball.vertices, plate.vertices]) * 1e-3
    F = np.vstack([ball.faces, np.asarray(plate.faces) + len(ball.vertices)])
    return LesionMesh(V, F)


def test_a_thin_plate_of_bone_between_two_sample_points_is_kept_off_by_the_body(
    tmp_path: Path,
) -> None:
    """A 0.6 mm plate between the 50 % and 75 % points, swept by the CDM's middle.

    Only the sample points had rows, and the centre line between them was checked with no
    clearance: the true CDM cut 0.09 mm into the plate on 78 ticks before the check stopped the
    run (an independent review). The body's point nearest the wall now has rows of its own and
    keeps the margin, so the CDM rests against the plate and the run goes to its end.
    """
    plate = _ball_with_plate((14.0, 0.6, 3.0), (2.0, 5.0, 27.5))
    summary, rec = run_script(tmp_path, [(0, 0, 2.0, 0), (12, 0, 0, 0)], lesion=plate)
    assert summary["status"] == "completed", summary["stop_reason"]
    assert summary["constraint_violations"] == 0, summary["violation_kinds"]
    assert summary["lesion_max_penetration_mm"] == 0.0
    assert sum("lesion" in a for a in rec.active) > 100  # it did rest against the plate


def test_a_plate_of_bone_near_the_body_is_refused_before_motion(tmp_path: Path) -> None:
    """A plate 0.9 mm from the CDM's centre line at 29 %, where the body must keep 2 mm.

    With the first sample point at 20 % (the default's, 50 %, leaves the CDM before it unjudged).
    """
    plate = _ball_with_plate((7.0, 0.6, 5.0), (0.5, 1.2, 17.5))
    message = r"centre line at 2\d% of its length is only 0\.\d+ mm inside the surface"
    with pytest.raises(InvalidInputError, match=message):
        run_script(
            tmp_path,
            [(0, 0, 2.0, 0), (1, 0, 0, 0)],
            lesion=plate,
            overrides=("teleop.sample_fractions=[0.2, 0.5, 0.75, 1.0]",),
        )


def test_a_cdm_in_bone_before_its_first_sample_point_is_warned_about(tmp_path: Path) -> None:
    """A ball cavity that begins 12 mm deeper than the CDM's base (an independent review).

    The stretch before the first sample point is neither kept nor judged: it ran with 0
    violations and nothing said. Now the start says where it lies; a synthetic lesion, which
    holds the whole CDM, says nothing.
    """
    from tandem.fixtures.lesion import UnkeptBodyWarning

    ball = trimesh.creation.icosphere(subdivisions=3, radius=14.0)
    deep = LesionMesh(
        np.asarray(ball.vertices) * 1e-3 + [0.002, 0.0, 0.032], np.asarray(ball.faces)
    )
    message = r"centre line at 0% of its length is 1\d\.\d+ mm outside the lesion; the CDM before"
    cfg = load_config(None, [])
    device = open_input(
        f"script:{write_script(tmp_path / 'in.csv', [(0, 0, 2.0, 0), (1, 0, 0, 0)])}"
    )
    session = TeleopSession.open_teleop(cfg, device, lesion=deep)
    try:
        with pytest.warns(UnkeptBodyWarning, match=message):
            session.run(out_dir=tmp_path / "out")
    finally:
        session.close()
    meta = json.loads((tmp_path / "out" / "run-teleop" / "meta.json").read_text())
    assert len(meta["start_warnings"]) == 1 and re.search(message, meta["start_warnings"][0])
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnkeptBodyWarning)
        run_script(tmp_path, [(0, 0, 2.0, 0), (1, 0, 0, 0)], lesion=synthetic_lesion(3))


def test_the_damper_does_not_jump_with_an_active_set_that_flickers() -> None:
    """Sliding along a rough wall, the active set alternates tick by tick (an independent review).

    The damper on the one-tick blocked velocity made the force jump by over 1 N each tick
    (0.38, 1.44, 0.03, 1.59 N); low-passed, it changes by a fraction of that.
    """
    s = GuidanceSettings(stiffness_n_per_m=0.0, damping_n_s_per_m=500.0, force_limit_n=3.0)
    g, dt = Guidance(s), 0.008
    blocked = np.array([0.003 * dt, 0.0, 0.0])  # 3 mm/s blocked on the ticks in contact
    forces = [
        float(np.linalg.norm(g.update(blocked, np.zeros(3), dt, fixture_active=k % 2 == 0)))
        for k in range(40)
    ]
    steps = np.abs(np.diff(forces[10:]))
    assert max(forces) > 0.3 and steps.max() < 0.35  # unfiltered: 1.5 N every tick


@pytest.mark.parametrize("kind", ["script", "keyboard", "browser"])
def test_a_dead_man_no_input_of_this_kind_reads_is_refused(kind: str) -> None:
    """teleop.deadman = true with a script, the keyboard or the browser did nothing (a review)."""
    from tandem.teleop.session import input_settings

    cfg = load_config(None, ["teleop.deadman=true"])
    with pytest.raises(
        InvalidInputError, match=rf"teleop\.deadman = true has no effect with --input {kind}"
    ):
        input_settings(f"{kind}:x.csv" if kind == "script" else kind, cfg)
    assert input_settings("spacemouse", cfg)["require_button"] is True


def test_the_starts_warnings_are_kept_in_meta_json(tmp_path: Path) -> None:
    """A clamped script row was warned of on stderr only; meta.json kept the start pose's alone."""
    from tandem.cli.main import main
    from tandem.teleop.session import ClampedScriptWarning

    script = write_script(tmp_path / "fast.csv", [(0, 5, 0, 0), (0.5, 0, 0, 0)])
    out = tmp_path / "out"
    argv = ["teleop", "--input", f"script:{script}", "--out", str(out), "--no-figures"]
    with warnings.catch_warnings():
        warnings.simplefilter("always", ClampedScriptWarning)  # (the suite makes warnings errors)
        assert main(argv) == 0
    (meta,) = out.glob("*/meta.json")
    kept = json.loads(meta.read_text())["start_warnings"]
    assert any("ask more than teleop.max_speed_mm_s = 2 mm/s" in w for w in kept), kept


def test_the_unkept_stretch_leaving_the_lesion_is_reported(tmp_path: Path) -> None:
    """The CDM before its first sample point, inside the lesion at the start, leaving it is said.

    An ellipsoid with a narrow neck (a review): that stretch left it by 3 mm through its side,
    and 0 violations and a penetration of 0.000 mm said nothing of it.
    """
    import trimesh

    from tandem.fixtures.lesion import UnkeptBodyWarning

    e = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    e.apply_scale([8, 8, 25])
    e.apply_translation([4, 0, 30])
    mesh = tmp_path / "ellip.stl"
    e.export(mesh)
    rows = [(0, -2, 0, 0), (6, 0, 2, 0), (12, 0, 0, -2), (18, 1.4, 0, 1.4), (20, 0, 0, 0)]
    cfg = load_config(None, [f"teleop.lesion={json.dumps(str(mesh))}"])
    device = open_input(f"script:{write_script(tmp_path / 'input.csv', rows)}")
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", UnkeptBodyWarning)
        session = TeleopSession.open_teleop(cfg, device)
        try:
            summary = session.run()
        finally:
            session.close()
    left = summary["lesion_unkept_body_left_mm"]
    assert isinstance(left, float) and left > 1.0
    assert any("inside it at the start, left it by" in str(w.message) for w in said)


def test_a_push_in_a_new_direction_lets_the_old_one_relax() -> None:
    """A push in a new direction lets the old one's spring relax.

    After a push down, a blocked push sideways kept 3 N pointing up for seconds (a review): the
    capped spring's old direction never relaxed while the new command pushed.
    """
    s = GuidanceSettings(stiffness_n_per_m=1000.0, damping_n_s_per_m=500.0, force_limit_n=3.0)
    dt = 0.008
    g = Guidance(s)
    for _ in range(1000):  # down into a wall, at the cap
        g.update(np.array([0.0, 0.0, -0.002 * dt]), np.zeros(3), dt, fixture_active=True)
    assert g.force_n[2] > 2.9
    for _ in range(round(5 * s.relax_s / dt)):  # then sideways, blocked too
        f = g.update(np.array([0.002 * dt, 0.0, 0.0]), np.zeros(3), dt, fixture_active=True)
    assert abs(f[2]) < 0.1 and f[0] < -2.5, f  # against the blocked motion, not the old push
