"""The surgeon's live view: the robot, the lesion and its coverage, the guidance force, the handle."""

from __future__ import annotations

from typing import Any

from tandem.runtime.events import Observer
from tandem.teleop.inputs import BrowserTargetInput
from tandem.teleop.session import TeleopSession
from tandem.viz.geometry import SceneGeometry
from tandem.viz.live import LiveView


def open_live_view(
    session: TeleopSession, *, host: str = "127.0.0.1", port: int = 8080
) -> tuple[LiveView, Observer]:
    """Start the live view of ``session`` and the runner observer that feeds it.

    The lesion is drawn translucent and coloured as the tip covers it; the guidance force is an
    arrow at the tip; with the browser input, a draggable handle at the tip sets its target.
    """
    geometry = SceneGeometry.from_meta(session.meta, session.waypoints_cup)
    live = LiveView(geometry, session.q0, host=host, port=port)
    if session.lesion is not None:
        live.view.set_lesion(session.lesion.vertices_m, session.lesion.faces)
    if isinstance(session.device, BrowserTargetInput):
        live.view.add_tip_handle(session.waypoints_cup[0], session.device.set_target)
    scorer = session.scorer
    feeds: dict[str, Any] = {"force_n": lambda: session.guidance.force_n}
    if session.trial is not None:
        feeds["true_tip_cup"] = lambda: scorer.last_tip_cup
    coverage = scorer.coverage
    if coverage is not None:
        feeds["coverage"] = lambda: coverage.covered
    return live, live.observer("teleop", session.waypoints_cup, **feeds)
