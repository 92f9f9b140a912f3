"""Headless Chromium (the system's) driven by Playwright, for the viewer's real-browser tests.

Playwright's own browser download is not used (this machine reaches no CDN): it launches the
Chromium that ``make test`` installs (Debian's ``chromium``). A missing browser is a failure, not
a skip, unless ``TANDEM_SKIP_BROWSER=1`` says so explicitly.
"""

from __future__ import annotations

import os
import shutil
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",  # WebGL in software
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def chromium_path() -> str:
    """The system Chromium; fails (or skips when told to) if there is none."""
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        if os.environ.get("TANDEM_SKIP_BROWSER") == "1":
            pytest.skip("TANDEM_SKIP_BROWSER=1: the real-browser test is skipped on request")
        pytest.fail(
            "Chromium is not installed: `make test` installs Debian's chromium "
            "(scripts/ensure_chromium.sh); set TANDEM_SKIP_BROWSER=1 to skip this test knowingly"
        )
    return path


@contextmanager
def chromium() -> Iterator[Any]:
    """Headless system Chromium (a Playwright ``Browser``): open several pages in one launch."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path(), headless=True, args=FLAGS)
        try:
            yield browser
        finally:
            browser.close()


@contextmanager
def page(width: int = 1200, height: int = 800, browser: Any = None) -> Iterator[Any]:
    """A Playwright page in headless system Chromium (in ``browser`` if given, else its own)."""
    if browser is not None:
        new = browser.new_page(viewport={"width": width, "height": height})
        try:
            yield new
        finally:
            new.close()
        return
    with chromium() as own:
        yield own.new_page(viewport={"width": width, "height": height})


def wait_for(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``condition`` every 0.1 s; fail with ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"{what} within {timeout_s:.0f} s")
        time.sleep(0.1)


def settle(count: Callable[[], int], quiet_s: float = 1.0, timeout_s: float = 15.0) -> None:
    """Wait (at most ``timeout_s``) until ``count()`` has not changed for ``quiet_s``."""
    deadline = time.monotonic() + timeout_s
    seen, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        n = count()
        if n != seen:
            seen, since = n, time.monotonic()
        elif time.monotonic() - since > quiet_s:
            return
        time.sleep(0.1)


class Camera:
    """The browser's camera as its client reports it: projects world points to page pixels."""

    def __init__(self, camera: Any, canvas_box: dict[str, float]) -> None:
        import viser.transforms as vtf

        self.R = vtf.SO3(camera.wxyz).as_matrix()  # OpenCV axes: x right, y down, z forward
        self.c = np.asarray(camera.position, dtype=float)
        self.f = (camera.image_height / 2) / np.tan(camera.fov / 2)
        self.centre = np.array([camera.image_width / 2, camera.image_height / 2])
        self.offset = np.array([canvas_box["x"], canvas_box["y"]])

    def pixel(self, p: np.ndarray) -> np.ndarray:
        pc = self.R.T @ (p - self.c)
        return np.asarray(self.offset + self.centre + self.f * pc[:2] / pc[2])

    def along_axis(self, pixel: np.ndarray, p0: np.ndarray, axis: np.ndarray) -> float:
        """Where the pixel's ray passes closest to the line ``p0 + s·axis``: s [m]."""
        d = self.R @ np.append((pixel - self.offset - self.centre) / self.f, 1.0)
        d /= np.linalg.norm(d)
        w = p0 - self.c
        b = axis @ d
        return float((b * (d @ w) - (axis @ w)) / (1 - b * b))


def frame_and_wait(view: Any, eye: np.ndarray, look: np.ndarray, timeout_s: float = 30.0) -> Any:
    """Point the (single) browser client's camera from ``eye`` at ``look``; wait till it has.

    The page's websocket may connect late on a loaded machine (software WebGL): up to 120 s.
    """
    wait_for(lambda: len(view.server.get_clients()) == 1, 120.0, "no browser connected")
    (client,) = view.server.get_clients().values()
    view.frame(tuple(eye), tuple(look))
    wait_for(
        lambda: (
            np.allclose(client.camera.position, eye, atol=1e-5)
            and np.allclose(client.camera.look_at, look, atol=1e-5)
        ),
        timeout_s,
        "the browser did not report the camera pose set",
    )
    return client


def drag_axis(
    page: Any, a: np.ndarray, b: np.ndarray, moved: Callable[[], bool], pixels: float = 60.0
) -> tuple[np.ndarray, np.ndarray]:
    """Drag a transform control's arrow from pixel ``a`` (its origin) past ``b`` (its end).

    Presses at 70 % along the arrow and moves ``pixels`` further along it in 12 steps; retried a
    few pixels across the arrow until ``moved()`` says the handle moved. Returns the mouse's
    start and end pixels.
    """
    along = (b - a) / np.linalg.norm(b - a)
    across = np.array([-along[1], along[0]])
    start = end = a
    for nudge in (0.0, 3.0, -3.0, 6.0, -6.0):
        start = a + 0.7 * (b - a) + nudge * across
        end = start + pixels * along
        page.mouse.move(*start)
        page.wait_for_timeout(300)
        page.mouse.down()
        for i in range(1, 13):
            page.mouse.move(*(start + (end - start) * i / 12))
            page.wait_for_timeout(50)
        page.mouse.up()
        page.wait_for_timeout(1500)
        if moved():
            break
    return start, end
