"""A 3D view in the browser (viser) of the surgical scene, live or replayed from a run directory.

The world frame is the cup frame (origin at the screw hole, z into the cup), in metres. The camera
opens framed on the cup and the CDM, millimetres across; a button frames the whole robot. The
server listens on 127.0.0.1 unless another host is asked for explicitly.
"""

from __future__ import annotations

import errno
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.analysis.tracking import distance_to_polyline, is_tracked_sample
from tandem.errors import InvalidInputError
from tandem.io.runlog import RunLog
from tandem.kinematics import CDMModel, CDMParameters, CoupledKinematics, arm_model
from tandem.kinematics.transforms import invert
from tandem.runtime import signals
from tandem.runtime.events import RunContext, RunOutcome, TickEvent
from tandem.viz import meshes

FloatArray = NDArray[np.float64]
DEFAULT_HOST = "127.0.0.1"


@dataclass(frozen=True)
class SceneGeometry:
    """What the view needs to draw: kinematics, frames and the anatomy (SI)."""

    kinematics: CoupledKinematics
    T_cup_base: FloatArray
    anatomy: dict[str, Any]
    waypoints_cup_m: FloatArray

    @classmethod
    def from_meta(cls, meta: dict[str, Any], waypoints_cup_m: FloatArray) -> SceneGeometry:
        """Geometry of a recorded run (the scene of ``meta.json``, the controller's CDM model)."""
        scene = meta["scene"]
        cdm = CDMModel(CDMParameters.from_dict(meta["controller_calibration"]["cdm"]))
        kin = CoupledKinematics(arm_model(scene["arm"]), cdm, np.array(scene["T_flange_cdmbase"]))
        return cls(kin, invert(np.array(scene["T_base_cup"])), scene["anatomy"], waypoints_cup_m)

    @classmethod
    def for_scene(cls, scene: Any, cdm: CDMModel, waypoints_cup_m: FloatArray) -> SceneGeometry:
        """Geometry of a simulated scene with the controller's CDM model."""
        from dataclasses import asdict

        return cls(
            scene.kinematics(cdm),
            invert(np.asarray(scene.T_base_cup)),
            asdict(scene.anatomy),
            waypoints_cup_m,
        )

    def to_cup(self, p_base: FloatArray) -> FloatArray:
        """Points (…, 3) from the base to the cup frame."""
        T = self.T_cup_base
        return np.asarray(p_base @ T[:3, :3].T + T[:3, 3], dtype=np.float64)

    def robot_points(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Arm polyline (joint origins → flange) and the shaft + CDM shape, cup frame."""
        q = np.array(q, dtype=np.float64)
        p = self.kinematics.cdm.params
        q[6] = float(np.clip(q[6], p.cable_min_m, p.cable_max_m))  # drawing only
        st = self.kinematics.state(q)
        arm = np.vstack([st.O, st.T_base_flange[:3, 3]])
        shape = self.kinematics.cdm.shape(q[6], n=24)
        # The CDM drawn from the flange: the rigid shaft, then the bending section.
        cdm = np.vstack([st.T_base_flange[:3, 3], shape @ st.T_base_cdmbase[:3, :3].T + st.p_base])
        return self.to_cup(arm), self.to_cup(cdm)


def check_bindable(host: str, port: int) -> None:
    """Refuse, before a server starts, an address that cannot be listened on (a clear error)."""
    if not 0 <= port <= 65535:
        raise InvalidInputError(f"port must be in 0-65535; got {port}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise InvalidInputError(f"cannot listen on host {host!r}: {exc}") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise InvalidInputError(
                    f"port {port} on {host} is in use; choose another --port"
                ) from None
            raise InvalidInputError(f"cannot listen on {host}:{port}: {exc.strerror}") from None


def _error_colors(err_mm: FloatArray) -> NDArray[np.uint8]:
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    rgba = cmap(np.clip(err_mm / 1.0, 0.0, 1.0))
    return np.asarray((rgba[:, :3] * 255).astype(np.uint8))


class SceneView:
    """The viser scene of one setup; :meth:`show` moves the robot and the trace."""

    #: Behind the cup, looking at the CDM and the path (the cup frame's z points into the cup).
    CUP_VIEW = ((0.065, -0.075, 0.085), (0.0, 0.0, 0.030))

    def __init__(
        self,
        geometry: SceneGeometry,
        q0: FloatArray,
        *,
        host: str = DEFAULT_HOST,
        port: int = 8080,
    ) -> None:
        import viser

        check_bindable(host, port)
        self.geometry = geometry
        self.server = viser.ViserServer(host=host, port=port, label="tandem", verbose=False)
        bound = self.server.get_port()
        if port != 0 and bound != port:  # viser moves to the next free port without a word
            self.server.stop()
            raise InvalidInputError(f"port {port} on {host} is in use; choose another --port")
        self.url = f"http://{host}:{bound}"
        s = self.server.scene
        s.set_up_direction("-z")
        cam = self.server.initial_camera
        cam.position, cam.look_at = self.CUP_VIEW
        a = geometry.anatomy
        v, f = meshes.cup_shell(a["cup_radius_m"], a["hole_diameter_m"] / 2)
        s.add_mesh_simple("/cup/shell", v, f, color=(200, 200, 210), opacity=0.35, side="double")
        t = np.linspace(0, 2 * np.pi, 64)
        ring = np.column_stack([np.cos(t), np.sin(t), np.zeros_like(t)]) * a["hole_diameter_m"] / 2
        s.add_spline_catmull_rom(
            "/cup/hole", ring, color=(220, 40, 40), thickness=0.0008, closed=True
        )
        s.add_icosphere(
            "/fixtures/base_sphere", a["base_sphere_m"], (60, 120, 220), wireframe=True, opacity=0.4
        )
        v, f = meshes.cylinder(0.002, -0.015, 0.015)
        s.add_mesh_simple("/fixtures/rcm", v, f, color=(60, 120, 220), opacity=0.35, side="double")
        v, f = meshes.cone(a["theta_tol_rad"], 0.045)
        s.add_mesh_simple("/fixtures/cone", v, f, color=(40, 170, 80), opacity=0.15, side="double")
        v, f = meshes.plane(
            np.array([0.0, 0.0, a["wall_depth_m"]]), np.array([0.0, 0.0, 1.0]), 0.025
        )
        s.add_mesh_simple("/fixtures/wall", v, f, color=(240, 150, 40), opacity=0.25, side="double")
        wp = geometry.waypoints_cup_m
        self._goal = s.add_spline_catmull_rom(
            "/path/goal", wp, color=(20, 20, 20), thickness=0.0004
        )
        self._waypoints = s.add_point_cloud("/path/waypoints", wp, (20, 20, 20), point_size=0.0006)
        self._trace = s.add_point_cloud(
            "/trace", np.zeros((1, 3)), (0, 0, 0), point_size=0.0009, visible=False
        )
        arm, cdm = geometry.robot_points(q0)
        self._arm = s.add_spline_catmull_rom(
            "/robot/arm",
            arm,
            color=(120, 130, 150),
            thickness=0.035,
            curve_type="chordal",
            tension=0.0,
        )
        self._cdm = s.add_spline_catmull_rom(
            "/robot/cdm", cdm, color=(230, 160, 30), thickness=0.006
        )
        self._tip = s.add_icosphere("/robot/tip", 0.0012, (250, 60, 60))
        self._status = self.server.gui.add_markdown("**tandem** — waiting for data")
        cup_btn = self.server.gui.add_button("Frame the cup")
        robot_btn = self.server.gui.add_button("Frame the whole robot")

        @cup_btn.on_click
        def _(_: Any) -> None:
            self.frame(*self.CUP_VIEW)

        @robot_btn.on_click
        def _(_: Any) -> None:
            base = geometry.to_cup(np.zeros(3))
            look = 0.5 * base
            self.frame(tuple(look + np.array([1.2, -1.2, -0.8])), tuple(look))

    def frame(self, position: tuple[float, ...], look_at: tuple[float, ...]) -> None:
        """Point every connected client's camera."""
        for client in self.server.get_clients().values():
            client.camera.position = np.asarray(position, dtype=np.float64)
            client.camera.look_at = np.asarray(look_at, dtype=np.float64)

    def show(
        self,
        q: FloatArray,
        tip_cup: FloatArray,
        trace_cup: FloatArray,
        trace_err_mm: FloatArray,
        text: str,
    ) -> None:
        """Move the robot to ``q``, the tip marker, and show the trace so far."""
        arm, cdm = self.geometry.robot_points(q)
        self._arm.points = arm.astype(np.float32)
        self._cdm.points = cdm.astype(np.float32)
        if np.all(np.isfinite(tip_cup)):
            self._tip.position = tuple(tip_cup)
        if trace_cup.shape[0]:
            self._trace.points = trace_cup.astype(np.float32)
            self._trace.colors = _error_colors(trace_err_mm)
            self._trace.visible = True
        self._status.content = text

    def set_path(self, waypoints_cup_m: FloatArray) -> None:
        """Show another goal path (and clear the trace)."""
        pts = np.asarray(waypoints_cup_m, dtype=np.float32)
        self._goal.points = pts
        self._waypoints.points = pts
        self._trace.visible = False

    def stop(self) -> None:
        """Close the server."""
        self.server.stop()


def replay(
    run_dir: str | Path,
    *,
    host: str = DEFAULT_HOST,
    port: int = 8080,
    stop: threading.Event | None = None,
    on_ready: Callable[[str], None] | None = None,
) -> None:
    """Serve a recorded run with play/pause and a time slider until ``stop`` is set (or Ctrl-C).

    ``on_ready`` receives the URL once the server listens.
    """
    log = RunLog.read(run_dir)
    geometry = SceneGeometry.from_meta(log.meta, log.waypoints_mm / 1e3)
    t = log.ticks["time_s"].astype(np.float64)
    q = log.q()
    if not len(t):
        raise InvalidInputError(f"{run_dir} has no ticks to replay")
    view = SceneView(geometry, q[0], host=host, port=port)
    if on_ready is not None:
        on_ready(view.url)
    tip = log.xyz("true_tip") / 1e3
    tt, marker, err = log.tracked_errors()
    gui = view.server.gui
    playing = gui.add_checkbox("Play", initial_value=True)
    speed = gui.add_slider("Speed (x real time)", min=1, max=50, step=1, initial_value=10)
    slider = gui.add_slider("Time [s]", min=0.0, max=float(t[-1]), step=0.1, initial_value=0.0)
    statuses = log.ticks["status"]
    stop = stop or threading.Event()
    last = time.monotonic()
    shown = -1.0
    while not stop.is_set() and signals.requested() is None:
        now = time.monotonic()
        if playing.value:
            nxt = slider.value + (now - last) * speed.value
            slider.value = float(nxt if nxt <= t[-1] else 0.0)  # type: ignore[misc]
        last = now
        if slider.value != shown:
            k = int(np.clip(np.searchsorted(t, slider.value), 0, len(t) - 1))
            j = int(np.searchsorted(tt, t[k], side="right"))
            view.show(
                q[k],
                tip[k],
                marker[:j:3] / 1e3,
                err[:j:3],
                f"**{log.directory.name}**  \nt = {t[k]:.1f} s, waypoint {int(log.ticks['goal_index'][k])}"
                f" of {len(log.waypoints_mm)}  \nstatus: {statuses[k]}",
            )
            shown = slider.value
        stop.wait(0.05)
    view.stop()


class LiveView:
    """Shows runs as they go: :meth:`observer` gives each trial's runner observer."""

    def __init__(
        self,
        geometry: SceneGeometry,
        q0: FloatArray,
        *,
        host: str = DEFAULT_HOST,
        port: int = 8080,
        period_s: float = 0.05,
    ) -> None:
        self.view = SceneView(geometry, q0, host=host, port=port)
        self._period = period_s
        self._next = 0.0
        self._trace: list[FloatArray] = []
        self._err: list[float] = []
        self._last_frame = -1
        self._waypoints = geometry.waypoints_cup_m

    def start_trial(self, waypoints_cup_m: FloatArray) -> None:
        """A new trial begins: show its path, start a new trace."""
        self._waypoints = np.asarray(waypoints_cup_m, dtype=np.float64)
        self._trace, self._err = [], []
        self._last_frame = -1
        self.view.set_path(self._waypoints)

    def observer(
        self,
        label: str,
        waypoints_cup_m: FloatArray,
        *,
        true_tip_cup: Callable[[], FloatArray] | None = None,
    ) -> LiveTrialObserver:
        """A runner observer that shows one trial (its path, the robot, the tracked trace)."""
        return LiveTrialObserver(self, label, waypoints_cup_m, true_tip_cup)

    def show_tick(
        self,
        label: str,
        *,
        time_s: float,
        q: FloatArray,
        marker_cup: FloatArray,
        frame: int,
        tip_cup: FloatArray,
        goal_index: int,
        status: str,
    ) -> None:
        """Record one tick; redraw at most every ``period_s`` of wall time."""
        visible = bool(np.all(np.isfinite(marker_cup)))
        if is_tracked_sample(frame, self._last_frame, visible, goal_index >= 1):
            self._trace.append(marker_cup)
            d = distance_to_polyline(marker_cup[None, :], self._waypoints)[0]
            self._err.append(float(d) * 1e3)
        self._last_frame = frame
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self._period
        trace = np.array(self._trace[::3]).reshape(-1, 3)
        self.view.show(
            q,
            tip_cup,
            trace,
            np.array(self._err[::3]),
            f"**{label}** (live)  \nt = {time_s:.1f} s, waypoint {goal_index} of "
            f"{len(self._waypoints)}  \nstatus: {status}",
        )


class LiveTrialObserver:
    """Runner observer feeding one trial to a :class:`LiveView`."""

    def __init__(
        self,
        live: LiveView,
        label: str,
        waypoints_cup_m: FloatArray,
        true_tip_cup: Callable[[], FloatArray] | None,
    ) -> None:
        self.live = live
        self.label = label
        self.waypoints = np.asarray(waypoints_cup_m, dtype=np.float64)
        self._true_tip = true_tip_cup
        self._T = np.eye(4)

    def on_start(self, context: RunContext) -> None:
        """Show this trial's path."""
        self._T = invert(context.T_base_cup)
        self.live.start_trial(self.waypoints)

    def on_tick(self, tick: TickEvent) -> None:
        """Show the tick (the true tip in simulation, else the controller's estimate)."""
        R, t = self._T[:3, :3], self._T[:3, 3]
        marker = R @ tick.marker_base + t
        if self._true_tip is not None:
            tip = self._true_tip()
        elif tick.step.tip_estimate is not None:
            tip = R @ tick.step.tip_estimate + t
        else:
            tip = np.full(3, np.nan)
        self.live.show_tick(
            self.label,
            time_s=tick.time_s,
            q=tick.q,
            marker_cup=marker,
            frame=tick.frame.frame if tick.frame is not None else 0,
            tip_cup=tip,
            goal_index=int(getattr(tick.step.goal, "index", 0)),
            status=tick.step.status.value,
        )

    def on_end(self, outcome: RunOutcome) -> None:
        """Nothing to close (the view stays open)."""
        del outcome
