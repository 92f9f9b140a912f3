"""The live view: runs shown as they go (robot, trace, active fixtures, guidance force, coverage)."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem.analysis.tracking import distance_to_polyline, is_tracked_sample
from tandem.kinematics.transforms import invert
from tandem.runtime.events import RunContext, RunOutcome, TickEvent
from tandem.viz.geometry import SceneGeometry
from tandem.viz.scene_view import DEFAULT_HOST, SceneView, literal

FloatArray = NDArray[np.float64]


class LiveView:
    """Shows runs as they go: :meth:`observer` gives each trial's runner observer.

    Args:
        geometry: the scene.
        q0: (7,) the configuration drawn before the first tick.
        host: address to listen on.
        port: port to listen on (0: any free one).
        period_s: redraw at most this often [s of wall time].
        coverage_period_s: refresh the lesion coverage at most this often [s].

    """

    def __init__(
        self,
        geometry: SceneGeometry,
        q0: FloatArray,
        *,
        host: str = DEFAULT_HOST,
        port: int = 8080,
        period_s: float = 0.05,
        coverage_period_s: float = 0.5,
    ) -> None:
        self.view = SceneView(geometry, q0, host=host, port=port)
        self._period = period_s
        self._coverage_period = coverage_period_s
        self._next = 0.0
        self._next_coverage = 0.0
        self._trace: list[FloatArray] = []
        self._err: list[float] = []
        self._last_frame = -1
        self._waypoints = geometry.waypoints_cup_m
        self.coverage_refreshes = 0

    def start_trial(self, waypoints_cup_m: FloatArray) -> None:
        """A new trial begins: show its path, start a new trace."""
        self._waypoints = np.asarray(waypoints_cup_m, dtype=np.float64)
        self._trace, self._err = [], []
        self._last_frame = -1
        self._next_coverage = 0.0
        self.view.set_path(self._waypoints)

    def observer(
        self,
        label: str,
        waypoints_cup_m: FloatArray,
        *,
        true_tip_cup: Callable[[], FloatArray] | None = None,
        force_n: Callable[[], FloatArray | None] | None = None,
        coverage: Callable[[], npt.ArrayLike] | None = None,
    ) -> LiveTrialObserver:
        """A runner observer that shows one trial (see :class:`LiveTrialObserver`)."""
        return LiveTrialObserver(
            self, label, waypoints_cup_m, true_tip_cup, force_n=force_n, coverage=coverage
        )

    def show_tick(
        self,
        label: str,
        *,
        time_s: float,
        q: FloatArray,
        marker_cup: FloatArray,
        frame: int,
        tip_cup: FloatArray,
        goal_index: int | None,
        status: str,
        active: tuple[str, ...] = (),
        force_n: FloatArray | None = None,
        coverage: Callable[[], npt.ArrayLike] | None = None,
    ) -> None:
        """Record one tick; redraw at most every ``period_s`` of wall time.

        ``active`` names the fixtures to highlight; ``force_n`` (3,) [N, cup frame] is drawn as
        an arrow at the tip; ``coverage`` is called (at most every ``coverage_period_s``) for the
        lesion's per-vertex coverage when a lesion is shown. ``goal_index`` None: a goal
        without a path (teleoperation): every new marker frame is traced, with no error.
        """
        visible = bool(np.all(np.isfinite(marker_cup)))
        started = goal_index is None or goal_index >= 1
        if is_tracked_sample(frame, self._last_frame, visible, started):
            self._trace.append(marker_cup)
            d = (
                0.0
                if goal_index is None
                else float(distance_to_polyline(marker_cup[None, :], self._waypoints)[0])
            )
            self._err.append(d * 1e3)
        self._last_frame = frame
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self._period
        trace = np.array(self._trace[::3]).reshape(-1, 3)
        view = self.view
        view.show(
            q,
            tip_cup,
            trace,
            np.array(self._err[::3]),
            f"**{literal(label)}** (live)  \nt = {time_s:.1f} s"
            + ("" if goal_index is None else f", waypoint {goal_index} of {len(self._waypoints)}")
            + f"  \nstatus: {literal(status)}",
        )
        view.highlight(active)
        view.show_force(tip_cup, np.zeros(3) if force_n is None else force_n)
        if coverage is not None and view.lesion is not None and now >= self._next_coverage:
            self._next_coverage = now + self._coverage_period
            view.set_coverage(coverage())
            self.coverage_refreshes += 1


class LiveTrialObserver:
    """Runner observer feeding one trial to a :class:`LiveView`.

    Args:
        live: the view.
        label: the trial's name in the status text.
        waypoints_cup_m: (N, 3) its path, cup frame [m].
        true_tip_cup: in simulation, the true tip (3,) [m, cup frame] for the tick just run;
            None: the controller's estimate is drawn.
        force_n: gives the current guidance force (3,) [N, cup frame], or None when there is
            none; drawn as an arrow at the tip.
        coverage: gives the lesion's per-vertex coverage ((V,) bool or [0, 1]); called at most
            every ``coverage_period_s`` of the view, and only while it shows a lesion.

    """

    def __init__(
        self,
        live: LiveView,
        label: str,
        waypoints_cup_m: FloatArray,
        true_tip_cup: Callable[[], FloatArray] | None,
        *,
        force_n: Callable[[], FloatArray | None] | None = None,
        coverage: Callable[[], npt.ArrayLike] | None = None,
    ) -> None:
        self.live = live
        self.label = label
        self.waypoints = np.asarray(waypoints_cup_m, dtype=np.float64)
        self._true_tip = true_tip_cup
        self._force = force_n
        self._coverage = coverage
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
            goal_index=_goal_index(tick),
            status=tick.step.status.value,
            active=tick.step.result.active,
            force_n=self._force() if self._force is not None else None,
            coverage=self._coverage,
        )

    def on_end(self, outcome: RunOutcome) -> None:
        """Nothing to close (the view stays open)."""
        del outcome


def _goal_index(tick: TickEvent) -> int | None:
    """The path goal's waypoint index; None for a goal without a path (teleoperation)."""
    index = getattr(tick.step.goal, "index", None)
    return None if index is None else int(index)
