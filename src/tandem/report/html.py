"""``tandem report``: one self-contained HTML file (figures embedded) for recorded runs.

It holds the paper's Table I layout, the one-sided t-test, the error over time, an error
histogram, the Fig. 7 and Fig. 9 style plots and the distribution of solve times; every figure
is also written as a PNG next to the HTML file.
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.analysis.table import TABLE_I_ROWS, upper_bound_test
from tandem.anatomy import Anatomy
from tandem.config.loading import flatten_keys
from tandem.errors import InvalidInputError
from tandem.io.runlog import RunLog, unique_names
from tandem.kinematics import CDMModel, CDMParameters
from tandem.report.alongside import Alongside
from tandem.viz.headless import pyplot

FloatArray = NDArray[np.float64]


def png(fig: Any, path: Path) -> str:
    """Save ``fig`` as a PNG at ``path``, close it; returns the file as base64."""
    import matplotlib.pyplot as plt

    fig.savefig(path, bbox_inches="tight", dpi=110)
    plt.close(fig)
    return base64.b64encode(path.read_bytes()).decode("ascii")


Tracked = tuple[FloatArray, FloatArray, FloatArray]


def _plots(logs: list[RunLog], tracked: list[Tracked], stem: Path) -> dict[str, tuple[str, Path]]:
    pyplot()  # (the Agg backend; names drawn as text)

    from tandem.viz.figures import figure7_workspace, figure9_paths

    data = [(log, *tr) for log, tr in zip(logs, tracked, strict=True)]

    # The two 3-D figures (half the drawing time) are drawn alongside the four plots.
    meta = logs[0].meta
    anatomy = Anatomy(
        **{
            **meta["scene"]["anatomy"],
            "cable_range_m": tuple(meta["scene"]["anatomy"]["cable_range_m"]),
        }
    )
    cdm = CDMModel(CDMParameters.from_dict(meta["controller_calibration"]["cdm"]))
    goals = _goal_paths(logs)
    traces = [(log.name, m / 1e3, e / 1e3) for log, _, m, e in data]
    p7 = stem.with_name(stem.name + "-fig7-workspace.png")
    p9 = stem.with_name(stem.name + "-fig9-paths.png")

    def workspace_figures() -> None:
        figure7_workspace(p7, cdm=cdm, anatomy=anatomy, goal_paths_cup=list(goals.values()))
        figure9_paths(p9, goal_paths_cup=list(goals.items()), traces_cup=traces, anatomy=anatomy)

    with Alongside(workspace_figures) as drawing:
        out = _trace_plots(logs, data, stem)
        drawing.wait()
    for title, p in ((FIG7, p7), (FIG9, p9)):
        out[title] = (base64.b64encode(p.read_bytes()).decode("ascii"), p)
    return out


def _trace_plots(
    logs: list[RunLog], data: list[tuple[RunLog, FloatArray, FloatArray, FloatArray]], stem: Path
) -> dict[str, tuple[str, Path]]:
    """The four 2-D plots: error over time, its histogram, the solve times, the fixtures."""
    import matplotlib.pyplot as plt

    out: dict[str, tuple[str, Path]] = {}
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for log, t, _, e in data:
        if t.size:
            (line,) = ax.plot(t - t[0], e, lw=0.4, alpha=0.25)
            period = float(np.median(np.diff(t))) if t.size > 1 else 1.0
            k = min(max(1, round(1.0 / max(period, 1e-3))), e.size)  # samples in one second
            smooth = np.convolve(e, np.ones(k) / k, mode="same")
            ax.plot(
                t - t[0],
                smooth,
                lw=1.2,
                color=line.get_color(),
                label=f"{log.name} (1 s mean)",
            )
    ax.axhline(1.0, color="k", ls="--", lw=0.8)
    ax.set_xlabel("time since the first waypoint [s]")
    ax.set_ylabel("tracked error [mm]")
    if any(t.size for _, t, _, _ in data):
        ax.legend(fontsize=7)
    else:
        ax.set_title("no tracked error: no run reached its first waypoint")
    p = stem.with_name(stem.name + "-error-time.png")
    out["Error over time"] = (png(fig, p), p)

    fig, ax = plt.subplots(figsize=(6, 3.2))
    pooled = np.concatenate([e for *_, e in data]) if data else np.zeros(0)
    ax.hist(pooled, bins=60, color="tab:blue")
    ax.set_xlabel("tracked error [mm]")
    ax.set_ylabel("samples")
    p = stem.with_name(stem.name + "-error-histogram.png")
    out["Error histogram"] = (png(fig, p), p)

    fig, ax = plt.subplots(figsize=(6, 3.2))
    solve = np.concatenate([log.ticks["solve_time_us"].astype(float) for log in logs])
    solve = solve[solve > 0]
    if solve.size:
        ax.hist(solve, bins=80, range=(0.0, float(np.percentile(solve, 99.5))), color="tab:green")
        ax.set_title(f"median {np.median(solve):.1f} µs, p99 {np.percentile(solve, 99):.1f} µs")
    ax.set_xlabel("QP solve time per tick [µs]")
    ax.set_ylabel("ticks")
    p = stem.with_name(stem.name + "-solve-time.png")
    out["Solve time"] = (png(fig, p), p)

    p = stem.with_name(stem.name + "-fixtures.png")
    out["Active fixtures over time"] = (png(activity_figure(logs), p), p)
    return out


FIG7 = "Workspace and fixtures (Fig. 7)"
FIG9 = "Goal paths and tracked tip (Fig. 9)"


def activity_figure(logs: list[RunLog]) -> Any:
    """A figure with one row per fixture and run: a mark on every tick the fixture was active."""
    import matplotlib.pyplot as plt

    rows: list[tuple[str, FloatArray]] = []
    for log in logs:
        t = log.ticks["time_s"].astype(np.float64)
        active = [str(a).split(";") for a in log.ticks.get("active", [])]
        names = sorted({n for a in active for n in a if n})
        for name in names:
            hit = np.array([name in a for a in active], dtype=bool)
            label = name if len(logs) == 1 else f"{log.name}: {name}"
            rows.append((label, t[hit] - (t[0] if t.size else 0.0)))
    fig, ax = plt.subplots(figsize=(8, 0.9 + 0.28 * max(len(rows), 1)))
    for i, (_, when) in enumerate(rows):
        ax.plot(when, np.full(when.size, i), "|", ms=6, color="tab:red", alpha=0.6)
    ax.set_yticks(range(len(rows)), [label for label, _ in rows], fontsize=7)
    ax.set_ylim(-0.7, max(len(rows), 1) - 0.3)
    ax.set_xlabel("time since the start of the run [s]")
    if not rows:
        ax.set_title("no fixture was active")
    return fig


#: Settings that tell runs of different setups apart, named in a table's title (the rest: "…").
_SHOWN_DIFFERENCES = 4


#: Per setup: what sets it apart from the others ("" when there is only one), and its runs.
Setups = dict[str, tuple[str, list[RunLog]]]


def _waypoints_digest(log: RunLog) -> str:
    """The first 8 hex digits of the sha256 of the run's waypoints (float64, mm)."""
    wp = np.ascontiguousarray(log.waypoints_mm, dtype=np.float64)
    return hashlib.sha256(wp.tobytes()).hexdigest()[:8]


def _goal_paths(logs: list[RunLog]) -> dict[str, FloatArray]:
    """Each distinct goal path [m] by its name; a name two different paths share gets its digest.

    Keyed by the name alone, a run was drawn against the other run's path of the same name.
    """
    digests: dict[str, set[str]] = {}
    for log in logs:
        digests.setdefault(str(log.meta["path"]), set()).add(_waypoints_digest(log))
    goals: dict[str, FloatArray] = {}
    for log in logs:
        name = str(log.meta["path"])
        if len(digests[name]) > 1:
            name = f"{name} (sha256 {_waypoints_digest(log)})"
        goals.setdefault(name, log.waypoints_mm / 1e3)
    return goals


def _setup(log: RunLog) -> str:
    """The run's setup, as one string.

    Its controller mode, every setting it ran with, what its controller believed of the setup
    (the calibration) and its path's waypoints (two files of one name may hold other paths).
    """
    setup = {
        "controller": log.meta.get("controller"),
        "settings": log.meta.get("settings"),
        "controller_calibration": log.meta.get("controller_calibration"),
        "waypoints": f"{len(log.waypoints_mm)}, sha256 {_waypoints_digest(log)}",
    }
    return json.dumps(setup, sort_keys=True, default=str)


def _by_setup(logs: list[RunLog]) -> Setups:
    """The runs of each setup with what sets it apart from the others ("" when only one)."""
    groups: dict[str, list[RunLog]] = {}
    for log in logs:
        groups.setdefault(_setup(log), []).append(log)
    flat = {key: flatten_keys(json.loads(key)) for key in groups}
    keys = dict.fromkeys(k for f in flat.values() for k in f)
    differing = [k for k in keys if len({json.dumps(f.get(k)) for f in flat.values()}) > 1]
    out = {}
    for key, members in groups.items():
        shown = [f"{k} = {flat[key].get(k)}" for k in differing[:_SHOWN_DIFFERENCES]]
        more = ", …" if len(differing) > _SHOWN_DIFFERENCES else ""
        out[key] = (", ".join(shown) + more, members)
    return out


def _table_one(setups: Setups) -> str:
    """Table I per path, and per setup where the runs' settings differ (never pooled)."""
    parts = []
    for what, members in setups.values():
        for path in dict.fromkeys(log.meta["path"] for log in members):
            rs = [log.meta.get("results") or {} for log in members if log.meta["path"] == path]
            head = "".join(f"<th>Trial {i + 1}</th>" for i in range(len(rs)))
            body = ""
            for label, key, fmt in TABLE_I_ROWS:
                cells = "".join(f"<td>{_cell(fmt, _result(r, key))}</td>" for r in rs)
                body += f"<tr><th>{html.escape(label)}</th>{cells}</tr>"
            title = f"Path {path}" + (f" ({what})" if what else "")
            parts.append(
                f"<h3>{html.escape(title)}</h3><table><tr><th></th>{head}</tr>{body}</table>"
            )
    return "".join(parts)


def _t_tests(setups: Setups, logs: list[RunLog], tracked: list[Tracked]) -> str:
    """The one-sided t-test on the tracked errors of each setup's runs (pooled over paths)."""
    errors = {id(log): e for log, (*_, e) in zip(logs, tracked, strict=True)}
    lines = []
    for what, all_members in setups.values():
        # As Table I: a run never closed (killed: no results) is left out, not pooled in part;
        # so is one that stopped or was interrupted (its errors are of part of a path).
        members = [log for log in all_members if _completed(log)]
        pooled = np.concatenate([errors[id(log)] for log in members] or [np.empty(0)])
        test = (
            upper_bound_test(pooled).describe() if pooled.size > 1 else "Too few tracked samples."
        )
        left_out = [log.name for log in all_members if not log.meta.get("results")]
        if left_out:
            test += f" Left out, never closed (no results): {', '.join(left_out)}."
        partial = [
            f"{log.name} ({log.meta.get('status')})"
            for log in all_members
            if log.meta.get("results") and not _completed(log)
        ]
        if partial:
            test += f" Left out, did not complete: {', '.join(partial)}."
        lines.append(f"<p>{html.escape(f'{what}: {test}' if what else test)}</p>")
    return "".join(lines)


#: Results keys of runs recorded before a key was renamed: the key then held the value.
_EARLIER_KEYS = {"traversal_s": "duration_s"}  # (duration_s was the traversal until 2026-12-25)


def _result(results: dict[str, Any], key: str) -> Any:
    """``results[key]``, or the key it had in a run recorded before it was renamed."""
    if key in results or key not in _EARLIER_KEYS:
        return results.get(key)
    return results.get(_EARLIER_KEYS[key])


def _completed(log: RunLog) -> bool:
    """Whether the run closed having reached the end of its path."""
    return bool(log.meta.get("results")) and log.meta.get("status") == "completed"


def _check_table_values(log: RunLog) -> None:
    """Table I's values in meta.json are numbers (or null), before anything is written."""
    results = log.meta.get("results") or {}
    for _, key, _ in TABLE_I_ROWS:
        value = _result(results, key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise InvalidInputError(
                f"{log.directory / 'meta.json'} is damaged: results.{key} must be a number or "
                f"null; got {value!r}"
            )


def _cell(fmt: str, value: object) -> str:
    """A table cell: the value formatted, or a dash where a trial has none (never scored)."""
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "—"
    return fmt.format(value)


def page(title: str, body: str) -> str:
    """A self-contained HTML page in the report's style."""
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em auto; max-width: 60em; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }}
th, td {{ border: 1px solid #bbb; padding: 0.25em 0.7em; text-align: right; }}
th:first-child {{ text-align: left; }}
img {{ max-width: 100%; }}
.warn {{ color: #a00; }}
</style></head><body>
{body}
</body></html>
"""


def figures_html(plots: dict[str, tuple[str, Path]], level: int = 2) -> str:
    """Each figure under its title (a heading of ``level``), embedded."""
    return "".join(
        f"<h{level}>{html.escape(title)}</h{level}>"
        f"<img alt='{html.escape(title)}' src='data:image/png;base64,{b64}'>"
        for title, (b64, _) in plots.items()
    )


def write_report(run_dirs: list[Path], out: Path) -> list[Path]:
    """Write the HTML report and its PNG figures; returns the files written.

    Teleoperation runs get their own page (:func:`tandem.report.teleop.write_teleop_report`).
    """
    labels = unique_names(run_dirs)  # runs of the same name from different folders
    logs = [replace(RunLog.read(d), label=n) for d, n in zip(run_dirs, labels, strict=True)]
    for log in logs:
        log.check_recorded("report")
    teleop = [log for log in logs if log.meta.get("teleop")]
    for log in logs:
        if not log.meta.get("teleop"):
            _check_table_values(log)
    if teleop and len(teleop) < len(logs):
        names = ", ".join(log.name for log in teleop)
        raise InvalidInputError(
            f"cannot report teleoperation runs ({names}) together with path-following runs: "
            "give each kind its own tandem report"
        )
    if teleop:
        from tandem.report.teleop import write_teleop_report

        return write_teleop_report(logs, out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stem = out.with_suffix("")
    tracked = [log.tracked_errors() for log in logs]
    setups = _by_setup(logs)
    plots = _plots(logs, tracked, stem)
    incomplete = [log.name for log in logs if log.meta.get("status") != "completed"]
    warn = (
        f"<p class='warn'>Runs that did not complete: {html.escape(', '.join(incomplete))}</p>"
        if incomplete
        else ""
    )
    runs = "".join(
        f"<li>{html.escape(log.name)}: {html.escape(str(log.meta.get('status')))}"
        + (f" ({html.escape(str(why))})" if (why := log.meta.get("stop_reason")) else "")
        + f", {len(log)} ticks, seed {html.escape(str(log.meta.get('seed')))}</li>"
        for log in logs
    )
    body = f"""<h1>tandem run report</h1>
{warn}
<h2>Summary of CDM tip errors (cf. paper Table I)</h2>
{_table_one(setups)}
{_t_tests(setups, logs, tracked)}
{figures_html(plots)}
<h2>Runs</h2><ul>{runs}</ul>
<p>Made by tandem from {len(logs)} run director{"y" if len(logs) == 1 else "ies"}.</p>"""
    out.write_text(page("tandem report", body))
    return [out, *(p for _, p in plots.values())]
