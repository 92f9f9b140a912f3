"""The surgeon's mode in a real browser: dragging the tip handle in the live view moves the CDM."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from tandem.config.loading import load_config
from tandem.teleop.inputs import BrowserTargetInput, OperatorInput
from tandem.teleop.live import open_live_view
from tandem.teleop.session import TeleopSession


class _EndableBrowserInput(BrowserTargetInput):
    """The browser input, with a way for the test to end the run as a script would."""

    def __init__(self) -> None:
        super().__init__()
        self.ended = threading.Event()

    def read(self, time_s: float) -> OperatorInput:
        if self.ended.is_set():
            return OperatorInput.still(time_s, enabled=False, done=True)
        return super().read(time_s)


def test_dragging_the_tip_handle_moves_the_cdm_in_chromium() -> None:
    from browser import Camera, chromium, drag_axis, frame_and_wait, free_port, page, wait_for

    # No lesion: a drag of some millimetres may leave it, and the wall would stop the tip short
    # (tests/test_teleop.py pushes into the lesion wall on purpose).
    cfg = load_config(None, ["teleop.time_limit_s=300"])
    device = _EndableBrowserInput()
    session = TeleopSession.open_teleop(cfg, device, real_time=True)
    live, observer = open_live_view(session, port=free_port())
    result: dict[str, Any] = {}
    run = threading.Thread(target=lambda: result.update(session.run(observers=[observer])))
    start_tip = np.array(session.waypoints_cup[0])
    scorer = session.scorer
    try:
        run.start()
        with chromium() as browser, page(browser=browser) as p:
            p.set_default_timeout(90_000)  # a loaded machine renders late
            p.goto(live.view.url)
            p.wait_for_selector("canvas", timeout=60_000)
            client = frame_and_wait(live.view, start_tip + [0.030, -0.035, 0.040], start_tip)
            p.wait_for_timeout(2000)
            cam = Camera(client.camera, p.locator("canvas").first.bounding_box())
            a, b = cam.pixel(start_tip), cam.pixel(start_tip + [0.010, 0.0, 0.0])
            assert np.linalg.norm(b - a) > 40, "the handle is too small on screen to drag"
            drag_axis(p, a, b, lambda: device.target_m is not None)
            wait_for(lambda: device.target_m is not None, 10, "the drag set no target")
            p.wait_for_timeout(1000)  # the release's update may trail
            target = np.array(device.target_m)
            assert target[0] - start_tip[0] > 0.003  # the handle went some millimetres along +x

            def near() -> bool:
                tip = scorer.last_tip_cup
                return tip is not None and float(np.linalg.norm(tip - target)) < 0.5e-3

            wait_for(near, 90, "the CDM's (true) tip did not follow the handle to 0.5 mm")
    finally:
        device.ended.set()
        run.join(60)
        live.view.stop()
        session.close()
    assert not run.is_alive()
    assert result["status"] == "completed"
    assert result["constraint_violations"] == 0
    assert np.linalg.norm(np.array(result["final_tip_cup_mm"]) * 1e-3 - target) < 0.5e-3
