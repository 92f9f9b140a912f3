"""One HTML page comparing two settings on the same paths and seeds (``tandem compare``)."""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.analysis.table import TABLE_I_ROWS
from tandem.analysis.tracking import distance_to_polyline
from tandem.io.runlog import RunLog
from tandem.report.html import page
from tandem.viz.headless import pyplot

FloatArray = NDArray[np.float64]


def _true_error(log: RunLog) -> tuple[FloatArray, FloatArray]:
    """Time since the first waypoint [s] and the true error [mm] at every scored tick."""
    t = log.ticks["time_s"].astype(np.float64)
    started = log.ticks["goal_index"].astype(np.float64) >= 1
    tip = log.xyz("true_tip")
    keep = started & np.all(np.isfinite(tip), axis=1)
    if not keep.any():
        return np.zeros(0), np.zeros(0)
    return t[keep] - t[keep][0], distance_to_polyline(tip[keep], log.waypoints_mm)


def _smooth(e: FloatArray, k: int) -> FloatArray:
    k = max(1, min(k, e.size))
    return np.convolve(e, np.ones(k) / k, mode="same")


def _error_figure(
    runs: dict[str, list[RunLog]], colors: dict[str, str], out: Path, title: str
) -> str:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(9, 3.4))
    for label, logs in runs.items():
        for i, log in enumerate(logs):
            t, e = _true_error(log)
            if not t.size:
                continue
            k = max(1, round(1.0 / max(float(np.median(np.diff(t))) if t.size > 1 else 1.0, 1e-3)))
            ax.plot(t, e, lw=0.3, alpha=0.2, color=colors[label])
            ax.plot(
                t,
                _smooth(e, k),
                lw=1.2,
                color=colors[label],
                label=label if i == 0 else None,
            )
    ax.axhline(1.0, color="k", ls="--", lw=0.8)
    ax.set_xlabel("time since the first waypoint [s]")
    ax.set_ylabel("true error [mm] (1 s mean)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.savefig(out, bbox_inches="tight", dpi=110)
    plt.close(fig)
    return base64.b64encode(out.read_bytes()).decode("ascii")


def _table(summaries: dict[str, list[dict[str, Any]]], ratios: dict[str, float]) -> str:
    labels = list(summaries)
    head = (
        "".join(f"<th colspan='{len(summaries[lb])}'>{html.escape(lb)}</th>" for lb in labels)
        + "<th>ratio</th>"
    )
    sub = "".join(
        "".join(f"<th>trial {i + 1}</th>" for i in range(len(summaries[lb]))) for lb in labels
    )
    body = ""
    for name, key, fmt in TABLE_I_ROWS:
        cells = "".join(
            "".join(f"<td>{fmt.format(s[key])}</td>" for s in summaries[lb]) for lb in labels
        )
        r = ratios.get(key)
        body += (
            f"<tr><th>{html.escape(name)}</th>{cells}"
            f"<td>{'—' if r is None else f'{r:.2f}'}</td></tr>"
        )
    return f"<table><tr><th></th>{head}</tr><tr><th></th>{sub}</tr>{body}</table>"


def write_comparison(
    *,
    runs: dict[str, Sequence[Path]],
    summaries: dict[str, dict[str, list[dict[str, Any]]]],
    ratios: dict[str, dict[str, float]],
    out: Path,
) -> list[Path]:
    """Write the comparison page: per path, both Table I layouts and both true-error curves.

    Args:
        runs: per arm label, its run directories.
        summaries: per path, per arm label, the trials' summaries.
        ratios: per path, metric → arm B / arm A (of the trials' means).
        out: the HTML file.

    """
    logs = {label: [RunLog.read(d) for d in dirs] for label, dirs in runs.items()}
    palette = ("tab:blue", "tab:orange")
    colors = {label: palette[i % 2] for i, label in enumerate(logs)}
    out.parent.mkdir(parents=True, exist_ok=True)
    written = [out]
    parts = []
    for path, by_arm in summaries.items():
        per_path = {
            label: [lg for lg in arm_logs if lg.meta.get("path") == path]
            for label, arm_logs in logs.items()
        }
        png = out.with_name(f"{out.stem}-{path}-error-time.png")
        b64 = _error_figure(per_path, colors, png, f"path {path}")
        written.append(png)
        parts.append(
            f"<h2>Path {html.escape(path)}</h2>{_table(by_arm, ratios.get(path, {}))}"
            f"<img alt='true error over time, {html.escape(path)}' src='data:image/png;base64,{b64}'>"
        )
    body = f"""<h1>tandem compare: {" vs ".join(html.escape(lb) for lb in logs)}</h1>
<p>The same paths, seeds, truth model and noise; the ratio is the second setting's mean over
its trials divided by the first's.</p>
{"".join(parts)}"""
    out.write_text(page("tandem compare", body))
    return written
