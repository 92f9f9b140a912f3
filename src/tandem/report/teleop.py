"""The report of a teleoperation run: its summary, the lesion's coverage, guidance and fixtures.

One self-contained HTML page (figures embedded, each also written as a PNG next to it) per set
of teleoperation run directories: the summary the run wrote into its ``meta.json``, the lesion
wall coloured by how much of it the tip reached (the same coverage map as the run's scorer),
the commanded and achieved tip speed with the guidance force over time, and the active
fixtures over time.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.io.runlog import RunLog
from tandem.report.html import activity_figure, figures_html, page, png
from tandem.viz.headless import pyplot

FloatArray = NDArray[np.float64]

#: The summary rows shown, in this order (the keys of ``tandem teleop --json``).
SUMMARY_KEYS = (
    "status",
    "stop_reason",
    "input",
    "duration_s",
    "constraint_violations",
    "regularised_ticks",
    "lesion_max_penetration_mm",
    "lesion_contact_ticks",
    "mean_velocity_tracking_error_mm_s",
    "max_guidance_force_n",
    "coverage_fraction",
    "tip_travel_mm",
    "tip_path_mm",
)


def _motion_figure(log: RunLog) -> Any:
    """Commanded and achieved tip speed, and the guidance force, over time."""
    import matplotlib.pyplot as plt

    t = log.ticks["time_s"].astype(np.float64)
    t = t - (t[0] if t.size else 0.0)
    cmd = np.column_stack([log.column(f"cmd_v{a}_mm_s") for a in "xyz"])
    force = np.column_stack([log.column(f"force_{a}_n") for a in "xyz"])
    tip = log.xyz("true_tip")  # the truth in simulation; on hardware the controller's estimate
    lost = ~np.all(np.isfinite(tip), axis=1)
    tip[lost] = log.xyz("tip")[lost]
    speed = np.full(t.size, np.nan)
    if t.size > 1:
        dt = np.diff(t)
        speed[1:] = np.linalg.norm(np.diff(tip, axis=0), axis=1) / np.where(dt > 0, dt, np.nan)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 4.6), sharex=True)
    a1.plot(t, np.linalg.norm(cmd, axis=1), lw=1.0, label="commanded")
    a1.plot(t, speed, lw=0.6, alpha=0.7, label="achieved (tip)")
    a1.set_ylabel("tip speed [mm/s]")
    a1.legend(fontsize=7)
    a2.plot(t, np.linalg.norm(force, axis=1), lw=1.0, color="tab:purple")
    a2.set_ylabel("guidance force [N]")
    a2.set_xlabel("time since the start of the run [s]")
    return fig


def _summary_table(log: RunLog) -> str:
    """The run's record; a run that never closed (killed) shows its meta.json's own keys."""
    meta = log.meta
    teleop = meta.get("teleop") or {}
    results = {
        "status": meta.get("status"),
        "stop_reason": meta.get("stop_reason") or None,
        "input": teleop.get("input"),
        **(meta.get("results") or {}),
    }
    rows = []
    for key in SUMMARY_KEYS:
        value = results.get(key)
        text = f"{value:.3f}" if isinstance(value, float) else "—" if value is None else str(value)
        rows.append(f"<tr><td>{html.escape(key)}</td><td>{html.escape(text)}</td></tr>")
    return f"<table><tr><th></th><th>{html.escape(log.name)}</th></tr>{''.join(rows)}</table>"


def write_teleop_report(logs: list[RunLog], out: Path) -> list[Path]:
    """Write the teleoperation report of ``logs`` to ``out``; returns the files written."""
    pyplot()  # (the Agg backend; names drawn as text)

    from tandem.viz.figures import figure_lesion_coverage
    from tandem.viz.viewer import RecordedLesion, scored_tip_cup_m

    # Every run's lesion is read before anything is written: one that cannot be read is refused
    # with no figure of the runs before it left behind.
    read: list[tuple[FloatArray, RecordedLesion | None]] = []
    for log in logs:
        teleop = log.meta.get("teleop") or {}
        tip = scored_tip_cup_m(log)
        lesion = None
        if teleop.get("lesion_file"):
            lesion = RecordedLesion.read(
                log.directory / str(teleop["lesion_file"]), tip, teleop.get("reach_mm")
            )
        read.append((tip, lesion))
    out.parent.mkdir(parents=True, exist_ok=True)
    stem = out.with_suffix("")
    sections: list[str] = []
    written: list[Path] = [out]
    for i, (log, (tip, lesion)) in enumerate(zip(logs, read, strict=True)):
        tag = "" if len(logs) == 1 else f"-{i + 1}"
        plots: dict[str, tuple[str, Path]] = {}
        if lesion is not None and lesion.coverage is not None:  # without a reach: unknown
            p = stem.with_name(f"{stem.name}{tag}-coverage.png")
            figure_lesion_coverage(
                p,
                vertices_cup_m=lesion.vertices_cup_m,
                faces=lesion.faces,
                covered=lesion.covered_at(len(tip) - 1),
                trace_cup_m=tip[np.all(np.isfinite(tip), axis=1)],
                fraction=lesion.coverage.fraction_of(lesion.first_reached < len(tip)),
            )
            plots["Lesion coverage"] = (base64.b64encode(p.read_bytes()).decode("ascii"), p)
        p = stem.with_name(f"{stem.name}{tag}-motion.png")
        plots["Tip speed and guidance force"] = (png(_motion_figure(log), p), p)
        p = stem.with_name(f"{stem.name}{tag}-fixtures.png")
        plots["Active fixtures over time"] = (png(activity_figure([log]), p), p)
        written.extend(path for _, path in plots.values())
        status = log.meta.get("status")
        warn = (
            ""
            if status == "completed"
            else f"<p class='warn'>This run did not complete ({html.escape(str(status))}"
            + (": its log ends where it was killed" if status == "running" else "")
            + ").</p>"
        )
        sections.append(
            f"<h2>Run {html.escape(log.name)}</h2>{warn}"
            f"{_summary_table(log)}{figures_html(plots, level=3)}"
        )
    body = (
        "<h1>tandem teleoperation report</h1>"
        + "".join(sections)
        + f"<p>Made by tandem from {len(logs)} run director"
        + ("y" if len(logs) == 1 else "ies")
        + ".</p>"
    )
    out.write_text(page("tandem teleoperation report", body))
    return written
