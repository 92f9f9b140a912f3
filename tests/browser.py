"""Headless Chromium (the system's) driven by Playwright, for the viewer's real-browser tests.

Playwright's own browser download is not used (this machine reaches no CDN): it launches the
Chromium that ``make test`` installs (Debian's ``chromium``). A missing browser is a failure, not
a skip, unless ``TANDEM_SKIP_BROWSER=1`` says so explicitly.
"""

from __future__ import annotations

import os
import shutil
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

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
def page(width: int = 1200, height: int = 800) -> Iterator[Any]:
    """A Playwright page in headless system Chromium."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path(), headless=True, args=FLAGS)
        try:
            yield browser.new_page(viewport={"width": width, "height": height})
        finally:
            browser.close()
