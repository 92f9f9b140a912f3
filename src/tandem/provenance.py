"""Where a result was made: the machine, the libraries and the tandem release and commit.

Benchmarks, sweeps, experiments and comparisons record :func:`machine_info` next to their figures,
so that a result file says what produced it.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from tandem import __version__

__all__ = ["available_cores", "library_version", "machine_info", "tandem_commit"]


def available_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def library_version(package: str) -> str:
    """An installed distribution's version ("not installed" when it is not)."""
    try:
        return version(package)
    except PackageNotFoundError:
        return "not installed"


def tandem_commit() -> str:
    """The short commit of the tandem checkout this code runs from ("" when not a checkout).

    Asked of git in tandem's own folder, not the current one, and only believed when that folder
    is the checkout's ``src/tandem`` (an installed copy in some other repository is not).
    """
    package = Path(__file__).resolve().parent

    def git(*args: str) -> str:
        try:
            done = subprocess.run(
                ["git", *args], cwd=package, capture_output=True, text=True, check=False
            )
        except OSError:
            return ""
        return done.stdout.strip() if done.returncode == 0 else ""

    top = git("rev-parse", "--show-toplevel")
    if not top or Path(top).resolve() / "src" / "tandem" != package:
        return ""
    return git("rev-parse", "--short", "HEAD")


def machine_info() -> dict[str, Any]:
    """The machine, its load now, the libraries that set the figures, and tandem's release."""
    import numpy as np

    return {
        "host": platform.node(),
        "platform": platform.platform(),
        "cpu": platform.processor() or platform.machine(),
        "cores": available_cores(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "numba": library_version("numba"),
        "daqp": library_version("daqp"),
        "tandem": __version__,
        "commit": tandem_commit(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan"),
    }
