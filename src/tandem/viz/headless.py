"""matplotlib for files: the Agg backend, and text drawn as it is written.

Run and path names reach legends and labels: with matplotlib's mathtext a name such as
``cost $x$`` was parsed as a formula, and the report failed after the runs had run.
"""

from __future__ import annotations

from typing import Any


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend, with ``$`` plain text (no mathtext).

    Both are process-wide settings of matplotlib: a program that draws its own figures after
    tandem's reports gets them too (``matplotlib.rcParams["text.parse_math"] = True`` undoes it).
    """
    import matplotlib

    matplotlib.use("Agg")
    matplotlib.rcParams["text.parse_math"] = False
    import matplotlib.pyplot as plt

    return plt
