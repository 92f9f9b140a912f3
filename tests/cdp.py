"""A minimal Chrome DevTools Protocol client: open a page in headless Chromium, screenshot it."""

from __future__ import annotations

import base64
import json
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

from websockets.sync.client import connect

FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",  # WebGL in software
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--window-size=1200,800",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def screenshot(
    browser: str,
    url: str,
    out: Path,
    *,
    wait_s: float = 6.0,
    ready: Callable[[Path], bool] | None = None,
    timeout_s: float = 60.0,
) -> None:
    """Load ``url`` and write a PNG screenshot to ``out`` once the page has rendered.

    The first screenshot is taken after ``wait_s``; with ``ready``, more are taken every two
    seconds until ``ready(out)`` holds or ``timeout_s`` has passed (slow machines render late).
    """
    port = free_port()
    profile = tempfile.mkdtemp(prefix="tandem-chromium-")
    proc = subprocess.Popen(
        [
            browser,
            *FLAGS,
            f"--user-data-dir={profile}",
            f"--remote-debugging-port={port}",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json") as r:
                    tabs = json.load(r)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        page = next(t for t in tabs if t["type"] == "page")
        with connect(page["webSocketDebuggerUrl"], max_size=64_000_000) as ws:
            counter = 0

            def call(method: str, **params: object) -> dict:
                nonlocal counter
                counter += 1
                ws.send(json.dumps({"id": counter, "method": method, "params": params}))
                while True:
                    msg = json.loads(ws.recv(timeout=60))
                    if msg.get("id") == counter:
                        return msg

            call("Page.enable")
            call("Page.navigate", url=url)
            time.sleep(wait_s)
            give_up = time.monotonic() + timeout_s
            while True:
                shot = call("Page.captureScreenshot", format="png")
                out.write_bytes(base64.b64decode(shot["result"]["data"]))
                if ready is None or ready(out) or time.monotonic() > give_up:
                    break
                time.sleep(2.0)
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        shutil.rmtree(profile, ignore_errors=True)
