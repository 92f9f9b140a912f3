"""The viser scene of one setup: cup, fixtures, path, the robot as link meshes, lesion, force, handle.

The world frame is the cup frame (origin at the screw hole, z into the cup), in metres. The server
listens on 127.0.0.1 unless another host is asked for explicitly. Everything drawn per frame is
moved or re-coloured through its handle (``position``, ``wxyz``, ``color``…); no mesh is rebuilt.
"""

from __future__ import annotations

import errno
import html
import re
import socket
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem._validate import as_vector
from tandem.errors import InvalidInputError
from tandem.viz import meshes
from tandem.viz.arm_links import arm_link_meshes
from tandem.viz.geometry import SceneGeometry, wxyz_from_matrix
from tandem.viz.lesion_layer import ACTIVE_COLOR, LesionLayer

if TYPE_CHECKING:
    import viser

FloatArray = NDArray[np.float64]
DEFAULT_HOST = "127.0.0.1"
#: Names of the fixtures drawn in the scene, as the controller reports them active.
HIGHLIGHTED_FIXTURES = ("rcm", "axis_cone", "wall", "lesion")
FORCE_COLOR = (0, 200, 225)
CDM_COLOR = (230, 160, 30)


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


_VIRIDIS: list[NDArray[np.uint8]] = []


def _error_colors(err_mm: FloatArray) -> NDArray[np.uint8]:
    """Colours of tracked errors, viridis over 0-1 mm (a lookup table: this runs every frame)."""
    if not _VIRIDIS:
        import matplotlib

        rgba = matplotlib.colormaps["viridis"](np.linspace(0.0, 1.0, 256))
        _VIRIDIS.append((rgba[:, :3] * 255).astype(np.uint8))
    index = np.rint(np.clip(np.nan_to_num(err_mm), 0.0, 1.0) * 255).astype(np.int64)
    return _VIRIDIS[0][index]


def _arm_key(geometry: SceneGeometry) -> tuple[float, ...]:
    """What the link meshes are built from: the DH table and the flange → CDM-base transform."""
    kin = geometry.kinematics
    dh = kin.arm.dh
    return tuple(np.concatenate([dh.a, dh.d, dh.alpha, kin.T_flange_cdmbase.ravel()]).tolist())


def literal(text: object) -> str:
    """``text`` shown as it is in the status panel's markdown: HTML and markdown escaped.

    A run named ``<img src=x onerror=...>`` (a path file's name) was rendered as HTML.
    """
    escaped = html.escape(" ".join(str(text).split("\n")), quote=False)  # (one line: no headings)
    return _MARKDOWN_SPECIAL.sub(r"\\\1", escaped)


#: Characters markdown reads as markup inside a line (``*`` emphasis, ``[`` links, ``|`` tables).
_MARKDOWN_SPECIAL = re.compile(r"([\\`*_\[\]~|])")


class SceneView:
    """The viser scene of one setup; :meth:`show` moves the robot and the trace.

    Attributes:
        links: the robot's link meshes (:func:`tandem.viz.arm_links.arm_link_meshes`), in the
            order of ``link_handles``.
        frame_handles: a viser frame node per DH frame (0 base … 6 flange); :meth:`show` sets
            their ``position``/``wxyz`` to ``T_cup_base @ ArmModel.frames(q)[k]``.
        link_handles: the meshes, children of the frame node they are rigid in (identity pose).
        fixture_meshes: the mesh of each highlighted fixture by name (``rcm``, ``axis_cone``,
            ``wall``).
        force_arrow: the guidance-force arrow (:meth:`show_force`).
        tip_handle: the transform control of :meth:`add_tip_handle` (None before).
        lesion: the lesion layer once :meth:`set_lesion` was called.

    """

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
        shown = f"[{host}]" if ":" in host else host  # (an IPv6 address, as a URL writes it)
        self.url = f"http://{shown}:{bound}"
        s = self.server.scene
        s.set_up_direction("-z")
        # No environment map and no shadows: both cost a software renderer (a laptop without GPU
        # acceleration, headless Chromium) tens of seconds before the first frame; an ambient
        # light makes up for the missing environment lighting.
        s.configure_environment_map(None)
        s.configure_default_lights(cast_shadow=False)
        s.add_light_ambient("/lights/ambient", intensity=1.2)
        cam = self.server.initial_camera
        cam.position, cam.look_at = self.CUP_VIEW
        self._add_anatomy(geometry.anatomy)
        wp = geometry.waypoints_cup_m
        self._goal = s.add_spline_catmull_rom(
            "/path/goal", _spline_points(wp), color=(20, 20, 20), thickness=0.0004
        )
        self._waypoints = s.add_point_cloud("/path/waypoints", wp, (20, 20, 20), point_size=0.0006)
        self._trace = s.add_point_cloud(
            "/trace", np.zeros((1, 3)), (0, 0, 0), point_size=0.0009, visible=False
        )
        self._add_links()
        _, cdm = geometry.robot_points(q0)
        self._cdm = s.add_spline_catmull_rom(
            "/robot/cdm", cdm[1:], color=CDM_COLOR, thickness=0.006
        )
        self._tip = s.add_icosphere("/robot/tip", 0.0012, (250, 60, 60))
        self.force_arrow = s.add_arrows(
            "/guidance/force",
            np.zeros((1, 2, 3)),
            FORCE_COLOR,
            shaft_radius=0.0007,
            head_radius=0.0018,
            head_length=0.003,
            visible=False,
        )
        self.lesion: LesionLayer | None = None
        self.tip_handle: viser.TransformControlsHandle | None = None
        self._lesion_button: viser.GuiButtonHandle | None = None
        self._active: frozenset[str] = frozenset()
        self._pose_links(q0)
        self._status = self.server.gui.add_markdown("**tandem** — waiting for data")
        self._add_camera_buttons()

    def _add_links(self) -> None:
        kin, s = self.geometry.kinematics, self.server.scene
        self.links = arm_link_meshes(kin.arm, kin.T_flange_cdmbase)
        self.frame_handles = [s.add_frame(f"/robot/frame{k}", show_axes=False) for k in range(7)]
        self._frame_poses: list[tuple[float, ...]] = [()] * 7
        self.link_handles = [
            s.add_mesh_simple(f"/robot/frame{m.frame}/{m.name}", m.vertices, m.faces, color=m.color)
            for m in self.links
        ]

    def set_geometry(self, geometry: SceneGeometry) -> None:
        """Draw another setup (e.g. the next run of a campaign): robot, anatomy; path unchanged."""
        old, self.geometry = self.geometry, geometry
        if _arm_key(geometry) != _arm_key(old):
            for h in self.frame_handles:
                h.remove()  # and the meshes below them
            self._add_links()
        if geometry.anatomy != old.anatomy:
            self._add_anatomy(geometry.anatomy)
            self._active = frozenset()

    def set_status(self, text: str) -> None:
        """Replace the status text (markdown) of the GUI panel; names in it go through :func:`literal`."""
        self._status.content = text

    def _add_anatomy(self, a: dict[str, Any]) -> None:
        s = self.server.scene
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
        # name: (colour, opacity) when inactive; active ones turn ACTIVE_COLOR.
        self.fixture_meshes: dict[str, viser.MeshHandle] = {}
        self._fixture_style: dict[str, tuple[tuple[int, int, int], float]] = {}
        v, f = meshes.cylinder(0.002, -0.015, 0.015)
        self._add_fixture("rcm", "/fixtures/rcm", v, f, (60, 120, 220), 0.35)
        v, f = meshes.cone(a["theta_tol_rad"], 0.045)
        self._add_fixture("axis_cone", "/fixtures/cone", v, f, (40, 170, 80), 0.15)
        v, f = meshes.plane(
            np.array([0.0, 0.0, a["wall_depth_m"]]), np.array([0.0, 0.0, 1.0]), 0.025
        )
        self._add_fixture("wall", "/fixtures/wall", v, f, (240, 150, 40), 0.25)

    def _add_fixture(
        self,
        key: str,
        name: str,
        v: FloatArray,
        f: NDArray[np.int32],
        color: tuple[int, int, int],
        opacity: float,
    ) -> None:
        h = self.server.scene.add_mesh_simple(
            name, v, f, color=color, opacity=opacity, side="double", cast_shadow=False
        )
        self.fixture_meshes[key] = h
        self._fixture_style[key] = (color, opacity)

    def _add_camera_buttons(self) -> None:
        cup_btn = self.server.gui.add_button("Frame the cup")
        robot_btn = self.server.gui.add_button("Frame the whole robot")

        @cup_btn.on_click
        def _(_: Any) -> None:
            self.frame(*self.CUP_VIEW)

        @robot_btn.on_click
        def _(_: Any) -> None:
            base = self.geometry.to_cup(np.zeros(3))
            look = 0.5 * base
            self.frame(tuple(look + np.array([1.2, -1.2, -0.8])), tuple(look))

    def frame(self, position: tuple[float, ...], look_at: tuple[float, ...]) -> None:
        """Point every connected client's camera."""
        for client in self.server.get_clients().values():
            client.camera.position = np.asarray(position, dtype=np.float64)
            client.camera.look_at = np.asarray(look_at, dtype=np.float64)

    def _pose_links(self, q: FloatArray) -> None:
        # Each pose sent costs ~0.25 ms of viser's time: frames that did not move (the base,
        # a paused replay) are skipped.
        g = self.geometry
        poses = g.T_cup_base @ g.kinematics.arm.frames(q[:6])
        for k, (h, T) in enumerate(zip(self.frame_handles, poses, strict=True)):
            key = tuple(T[:3].ravel().tolist())
            if key != self._frame_poses[k]:
                self._frame_poses[k] = key
                h.position = T[:3, 3]
                h.wxyz = wxyz_from_matrix(T[:3, :3])

    def show(
        self,
        q: FloatArray,
        tip_cup: FloatArray,
        trace_cup: FloatArray,
        trace_err_mm: FloatArray,
        text: str,
    ) -> None:
        """Move the robot (link meshes, CDM) to ``q``, the tip marker, and show the trace so far.

        The updates reach the browser together (one viser atomic block).
        """
        with self.server.atomic():
            self._pose_links(q)
            _, cdm = self.geometry.robot_points(q)
            self._cdm.points = cdm[1:].astype(np.float32)
            if np.all(np.isfinite(tip_cup)):
                self._tip.position = tuple(tip_cup)
            if trace_cup.shape[0]:
                self._trace.points = trace_cup.astype(np.float32)
                self._trace.colors = _error_colors(trace_err_mm)
                self._trace.visible = True
            self._status.content = text

    def set_path(self, waypoints_cup_m: FloatArray) -> None:
        """Show another goal path (and clear the trace)."""
        self._goal.points = _spline_points(waypoints_cup_m).astype(np.float32)
        self._waypoints.points = np.asarray(waypoints_cup_m, dtype=np.float32)
        self._trace.visible = False

    def set_lesion(self, vertices_cup_m: npt.ArrayLike, faces: npt.ArrayLike) -> LesionLayer:
        """Draw the lesion (a translucent wall), replacing any earlier one.

        Args:
            vertices_cup_m: (V, 3) vertices, cup frame [m].
            faces: (F, 3) vertex indices.

        """
        if self.lesion is not None:
            self.lesion.remove()
        self.lesion = LesionLayer(self.server.scene, vertices_cup_m, faces)
        self.lesion.set_active("lesion" in self._active)
        if self._lesion_button is None:
            self._lesion_button = self.server.gui.add_button("Frame the lesion")

            @self._lesion_button.on_click
            def _(_: Any) -> None:
                if self.lesion is not None:
                    self.frame(*self.lesion_view())

        return self.lesion

    def clear_lesion(self) -> None:
        """Take the lesion out of the scene (if one is drawn)."""
        if self.lesion is not None:
            self.lesion.remove()
            self.lesion = None

    def lesion_view(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """A camera (position, look-at) framing the lesion from the cup view's side."""
        if self.lesion is None:
            raise InvalidInputError("lesion_view needs a lesion: call set_lesion first")
        v = self.lesion.vertices
        centre = (v.min(axis=0) + v.max(axis=0)) / 2
        radius = float(np.linalg.norm(v - centre, axis=1).max())
        eye, look = (np.array(p) for p in self.CUP_VIEW)
        direction = (eye - look) / np.linalg.norm(eye - look)
        return tuple(centre + direction * 3.5 * radius), tuple(centre)

    def set_coverage(self, covered: npt.ArrayLike) -> None:
        """Colour the lesion wall by coverage: (V,) bool or float in [0, 1], grey → green."""
        if self.lesion is None:
            raise InvalidInputError("set_coverage needs a lesion: call set_lesion first")
        self.lesion.set_coverage(covered)

    def highlight(self, active: tuple[str, ...]) -> None:
        """Draw the fixtures named in ``active`` in :data:`ACTIVE_COLOR`, the others as usual.

        Names are the controller's (``rcm``, ``axis_cone``, ``wall``, ``lesion``); other names
        (joint limits…) have no mesh and are ignored. Only changes are sent to the browser.
        """
        now = frozenset(active) & frozenset(HIGHLIGHTED_FIXTURES)
        if now == self._active:
            return
        for key, (color, opacity) in self._fixture_style.items():
            h, on = self.fixture_meshes[key], key in now
            if on != (key in self._active):
                h.color = ACTIVE_COLOR if on else color
                h.opacity = min(1.0, opacity + 0.35) if on else opacity
        if self.lesion is not None:
            self.lesion.set_active("lesion" in now)
        self._active = now

    def show_force(
        self, origin_cup_m: npt.ArrayLike, force_n: npt.ArrayLike, scale_m_per_n: float = 0.005
    ) -> None:
        """Draw the guidance force as an arrow from ``origin_cup_m`` (3,) [m].

        The arrow is ``force_n`` (3,) [N], cup frame, times ``scale_m_per_n`` long; it is hidden
        when the force is zero or not finite.
        """
        o = np.asarray(origin_cup_m, dtype=np.float64).reshape(3)
        f = np.asarray(force_n, dtype=np.float64).reshape(3)
        length = float(np.linalg.norm(f)) * scale_m_per_n
        if not (np.all(np.isfinite(o)) and np.isfinite(length)) or length < 1e-6:
            self.force_arrow.visible = False
            return
        arrow = self.force_arrow
        arrow.head_length = round(min(0.003, 0.4 * length), 5)
        arrow.points = np.array([[o, o + f * scale_m_per_n]], dtype=np.float32)
        arrow.visible = True

    def add_tip_handle(
        self,
        initial_cup_m: npt.ArrayLike,
        on_move: Callable[[FloatArray], None],
        *,
        scale_m: float = 0.010,
    ) -> viser.TransformControlsHandle:
        """Add a draggable handle (a viser transform control, translation only) at the tip.

        While the user drags it, ``on_move`` receives its position (3,) in the cup frame [m],
        each drag update and at release. ``on_move`` runs on viser's event-loop thread (not the
        caller's), in drag order: keep it short (store the value, signal a waiting thread) and
        lock what it shares with the control thread. A program move (:meth:`move_tip_handle`)
        does not call it.

        Args:
            initial_cup_m: (3,) where the handle starts, cup frame [m].
            on_move: called with each new position.
            scale_m: length of the handle's arrows [m] (10 mm fits the cup).

        Returns:
            The viser ``TransformControlsHandle``.

        """
        p = as_vector("tip handle position [m]", initial_cup_m, 3)
        if self.tip_handle is not None:
            self.tip_handle.remove()
        handle = self.server.scene.add_transform_controls(
            "/teleop/tip_handle",
            scale=scale_m,
            line_width=3.0,
            disable_rotations=True,
            depth_test=False,
            position=tuple(p),
        )

        @handle.on_update
        async def _(event: viser.TransformControlsEvent) -> None:
            if event.phase != "start":
                on_move(np.array(event.target.position, dtype=np.float64))

        self.tip_handle = handle
        return handle

    def move_tip_handle(self, position_cup_m: npt.ArrayLike) -> None:
        """Move the tip handle (e.g. back to the tip the fixtures allowed), cup frame [m]."""
        if self.tip_handle is None:
            raise InvalidInputError("move_tip_handle needs a handle: call add_tip_handle first")
        self.tip_handle.position = tuple(as_vector("tip handle position [m]", position_cup_m, 3))

    def stop(self) -> None:
        """Close the server."""
        self.server.stop()


def _spline_points(points: npt.ArrayLike) -> FloatArray:
    """(N, 3) points for a viser spline: a single point is doubled (no point: the origin twice).

    The browser's spline of one point fails, and with it the client's whole connection (a
    teleoperation's "path" is only its start).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros((2, 3))
    return np.vstack([pts, pts]) if len(pts) == 1 else pts
