"""A 3D view in the browser (viser) of the surgical scene, live or replayed from run directories.

The world frame is the cup frame (origin at the screw hole, z into the cup), in metres. The camera
opens framed on the cup and the CDM, millimetres across; a button frames the whole robot. The
server listens on 127.0.0.1 unless another host is asked for explicitly.

This module is the viewer's front door: :func:`replay` (one run, or a campaign folder with a run
selector) and the names of :mod:`~tandem.viz.scene_view` (the scene), :mod:`~tandem.viz.live`
(runs shown as they go) and :mod:`~tandem.viz.geometry`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem.analysis.coverage import CoverageMap
from tandem.errors import InvalidInputError, TandemError
from tandem.io.runlog import RunLog, run_directories, unique_names
from tandem.runtime import signals
from tandem.viz.geometry import SceneGeometry
from tandem.viz.live import LiveTrialObserver, LiveView
from tandem.viz.scene_view import DEFAULT_HOST, SceneView, check_bindable, literal

__all__ = [
    "DEFAULT_HOST",
    "LiveTrialObserver",
    "LiveView",
    "RecordedRun",
    "SceneGeometry",
    "SceneView",
    "check_bindable",
    "replay",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RecordedRun:
    """What a replay shows of one run directory, per tick (cup frame, SI)."""

    name: str
    geometry: SceneGeometry
    time_s: FloatArray
    q: FloatArray
    tip_cup_m: FloatArray
    force_n: FloatArray
    active: tuple[tuple[str, ...], ...]
    goal_index: NDArray[np.int64]
    status: tuple[str, ...]
    waypoints: int
    trace_time_s: FloatArray
    trace_cup_m: FloatArray
    trace_err_mm: FloatArray
    lesion: RecordedLesion | None = None
    has_path: bool = True  # False for teleoperation: no waypoints to count

    @classmethod
    def read(cls, run_dir: str | Path) -> RecordedRun:
        """Read a run directory (a damaged one is a clear :class:`InvalidInputError`)."""
        log = RunLog.read(run_dir)
        log.check_recorded("replay", joints=True)
        t = log.ticks["time_s"].astype(np.float64)
        tip = log.xyz("true_tip") / 1e3  # the simulator's truth; on hardware the estimate
        lost = ~np.all(np.isfinite(tip), axis=1)
        tip[lost] = log.xyz("tip")[lost] / 1e3
        force = np.column_stack([log.column(f"force_{a}_n") for a in "xyz"])
        active_col = log.ticks.get("active", np.full(len(t), "", dtype=object))
        teleop = log.meta.get("teleop") or {}
        if teleop:  # no path to track: every new marker frame is traced, with no error
            tt, marker = _marker_trace(log)
            err = np.zeros(len(tt))
        else:
            tt, marker, err = log.tracked_errors()
        lesion = None
        if teleop.get("lesion_file"):
            lesion = RecordedLesion.read(
                log.directory / str(teleop["lesion_file"]),
                scored_tip_cup_m(log),
                teleop.get("reach_mm"),
            )
        q = log.q()
        shown = np.all(np.isfinite(q), axis=1)  # a closing tick before any reading has none
        active = [tuple(n for n in str(a).split(";") if n) for a in active_col]
        status = [str(s) for s in log.ticks["status"]]
        return cls(
            name=log.directory.name,
            geometry=SceneGeometry.from_meta(log.meta, log.waypoints_mm / 1e3),
            time_s=t[shown],
            q=q[shown],
            tip_cup_m=tip[shown],
            force_n=force[shown],
            active=tuple(a for a, keep in zip(active, shown, strict=True) if keep),
            goal_index=log.ticks["goal_index"].astype(np.int64)[shown],
            status=tuple(s for s, keep in zip(status, shown, strict=True) if keep),
            waypoints=len(log.waypoints_mm),
            trace_time_s=tt,
            trace_cup_m=marker / 1e3,
            trace_err_mm=err,
            lesion=lesion,
            has_path=not teleop,
        )

    def show(self, view: SceneView, time_s: float) -> None:
        """Draw the tick at ``time_s``: robot, trace so far, active fixtures, force, status."""
        t = self.time_s
        k = int(np.clip(np.searchsorted(t, time_s), 0, len(t) - 1))
        j = int(np.searchsorted(self.trace_time_s, t[k], side="right"))
        view.show(
            self.q[k],
            self.tip_cup_m[k],
            self.trace_cup_m[:j:3],
            self.trace_err_mm[:j:3],
            f"**{literal(self.name)}**  \nt = {t[k]:.1f} s"
            + (f", waypoint {int(self.goal_index[k])} of {self.waypoints}" if self.has_path else "")
            + f"  \nstatus: {literal(self.status[k])}"
            + (f"  \nactive: {literal(', '.join(self.active[k]))}" if self.active[k] else ""),
        )
        view.highlight(self.active[k])
        view.show_force(self.tip_cup_m[k], self.force_n[k])
        if self.lesion is not None and view.lesion is not None:
            view.set_coverage(self.lesion.covered_at(k))


@dataclass(frozen=True)
class RecordedLesion:
    """The lesion of a teleoperation run and when the tip reached each part of its wall.

    Attributes:
        vertices_cup_m: (V, 3) [m], cup frame.
        faces: (F, 3) vertex indices.
        coverage: the run's coverage map (the same as its scorer's), or None when the run
            logged no reach.
        first_reached: (S,) for each of the map's wall samples, the first tick whose tip came
            within reach of it (the number of ticks when it never did).

    """

    vertices_cup_m: FloatArray
    faces: NDArray[np.int64]
    coverage: CoverageMap | None
    first_reached: NDArray[np.int64]

    @classmethod
    def read(cls, path: Path, tip_cup_m: FloatArray, reach_mm: Any) -> RecordedLesion:
        """Read the run's mesh (millimetres, cup frame) and replay its coverage by the tip."""
        import trimesh

        try:
            mesh = trimesh.load(str(path), process=False, force="mesh")
        except Exception as exc:  # any reader failure (trimesh's PLY: IndexError) is a bad file
            why = str(exc) or type(exc).__name__
            raise InvalidInputError(f"cannot read the run's lesion {path}: {why}") from None
        if not isinstance(mesh, trimesh.Trimesh) or not len(mesh.faces):
            raise InvalidInputError(f"the run's lesion {path} holds no triangle mesh")
        vertices = np.asarray(mesh.vertices, dtype=np.float64) / 1e3
        faces = np.asarray(mesh.faces, dtype=np.int64)
        if not float(mesh.area) > 0.0:
            raise InvalidInputError(f"the run's lesion {path} has no area (degenerate faces)")
        reach_given = isinstance(reach_mm, int | float) and not isinstance(reach_mm, bool)
        if not (reach_given and reach_mm > 0):
            return cls(vertices, faces, None, np.zeros(0, dtype=np.int64))
        coverage = CoverageMap(vertices, faces, float(reach_mm) / 1e3)
        return cls(vertices, faces, coverage, coverage.first_reached(tip_cup_m))

    def covered_at(self, k: int) -> FloatArray:
        """(V,) the covered share of the wall around each vertex after tick ``k``."""
        if self.coverage is None:
            return np.zeros(len(self.vertices_cup_m))
        return self.coverage.vertex_share(self.first_reached <= k)


def scored_tip_cup_m(log: RunLog) -> FloatArray:
    """(N, 3) the tip the run's teleoperation scorer covered the wall with, cup frame [m].

    The simulator's true tip where the run logged it; on hardware the tracker's marker (held
    between frames, NaN while out of sight), as :class:`~tandem.teleop.scoring.TeleopScorer`.
    """
    tip = log.xyz("true_tip") / 1e3
    if np.all(np.isnan(tip)):
        tip = log.xyz("marker") / 1e3
    return tip


def _marker_trace(log: RunLog) -> tuple[FloatArray, FloatArray]:
    """Every new, visible marker frame: time [s], marker [mm] (cup frame as calibrated)."""
    from tandem.analysis.tracking import tracked_sample_mask

    t = log.ticks["time_s"].astype(np.float64)
    m = log.xyz("marker")
    if not len(t):
        return np.zeros(0), np.zeros((0, 3))
    frames = log.ticks["frame"].astype(np.int64) if "frame" in log.ticks else np.arange(len(t))
    keep = tracked_sample_mask(frames, np.all(np.isfinite(m), axis=1), np.ones(len(t), bool))
    return t[keep], m[keep]


def replay(
    run_dir: str | Path,
    *,
    host: str = DEFAULT_HOST,
    port: int = 8080,
    stop: threading.Event | None = None,
    on_ready: Callable[[str], None] | None = None,
    lesion: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
) -> None:
    """Serve recorded runs with play/pause and a time slider until ``stop`` is set (or Ctrl-C).

    Args:
        run_dir: a run directory, or a folder of them (the ``--out`` of ``tandem experiment``):
            a dropdown then lists the runs, and choosing one replays it from t = 0.
        host: address to listen on.
        port: port to listen on (0: any free one).
        stop: set it to end the replay.
        on_ready: receives the URL once the server listens.
        lesion: ``(vertices (V, 3) [m, cup frame], faces (F, 3))`` of a lesion to draw for
            every run. Without it, a teleoperation run's own lesion (``lesion.ply`` in its
            directory) is drawn, its wall coloured as the tip reaches it.

    """
    found = list(run_directories([run_dir]))
    runs = dict(zip(unique_names(found), found, strict=True))  # same names, other folders
    first_name = next(iter(runs))
    first = RecordedRun.read(runs[first_name])  # damage is refused before a server starts
    view = SceneView(first.geometry, first.q[0], host=host, port=port)
    if lesion is not None:
        view.set_lesion(*lesion)
    elif first.lesion is not None:
        view.set_lesion(first.lesion.vertices_cup_m, first.lesion.faces)
    if on_ready is not None:
        on_ready(view.url)
    gui = view.server.gui
    chosen = [first_name]
    if len(runs) > 1:
        selector = gui.add_dropdown("Run", tuple(runs), initial_value=first_name)

        @selector.on_update
        def _(_: Any) -> None:
            chosen[0] = selector.value

    playing = gui.add_checkbox("Play", initial_value=True)
    speed = gui.add_slider("Speed (x real time)", min=1, max=50, step=1, initial_value=10)
    slider = gui.add_slider(
        "Time [s]", min=0.0, max=max(float(first.time_s[-1]), 0.1), step=0.1, initial_value=0.0
    )
    run, tried = first, first_name
    stop = stop or threading.Event()
    last = time.monotonic()
    shown = -1.0
    while not stop.is_set() and signals.requested() is None:
        if chosen[0] != tried:
            tried = chosen[0]
            run, shown = _switch(view, runs, tried, run, keep_lesion=lesion is not None), -1.0
            slider.value = 0.0  # type: ignore[misc]
            slider.max = max(float(run.time_s[-1]), 0.1)
        now = time.monotonic()
        end = float(run.time_s[-1])
        if playing.value:
            nxt = slider.value + (now - last) * speed.value
            slider.value = float(nxt if nxt <= end else 0.0)  # type: ignore[misc]
        last = now
        if slider.value != shown:
            shown = slider.value
            run.show(view, shown)
        stop.wait(0.05)
    view.stop()


def _switch(
    view: SceneView,
    runs: dict[str, Path],
    name: str,
    current: RecordedRun,
    *,
    keep_lesion: bool = False,
) -> RecordedRun:
    """Load the run chosen in the selector (a damaged one: say so, keep the current one)."""
    try:
        run = RecordedRun.read(runs[name])
    except TandemError as exc:
        view.set_status(f"**cannot replay {literal(name)}**: {literal(exc)}")
        return current
    view.set_geometry(run.geometry)
    view.set_path(run.geometry.waypoints_cup_m)
    if not keep_lesion:
        if run.lesion is not None:
            view.set_lesion(run.lesion.vertices_cup_m, run.lesion.faces)
        else:
            view.clear_lesion()
    return run
