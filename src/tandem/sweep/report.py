"""``DIR/sweep.html``: a self-contained page (PNG figures embedded) for a sweep's results.

For each swept parameter (and the path, when there are several): the true mean error, the true
maximum error and the tracked mean error against the parameter's value, as box plots by value
(grids, choices, few distinct values) or scatter plots (ranges); then the failed and stopped
trials with their errors, and the machine and wall time.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from tandem.viz.headless import pyplot

__all__ = ["METRICS", "write_report"]

#: The summary keys plotted against each parameter, with their axis labels.
METRICS = (
    ("true_mean_error_mm", "true mean error [mm]"),
    ("true_max_error_mm", "true max error [mm]"),
    ("mean_error_mm", "tracked mean error [mm]"),
)
#: Numeric parameters with more distinct values than this are scatter plots.
_MAX_BOXES = 12
_COLOURS = {"completed": "tab:blue", "stopped": "tab:orange"}


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def _value_of(record: dict[str, Any], key: str) -> Any:
    if key == "path":
        return record.get("path")
    return (record.get("parameters") or {}).get(key)


def _headline(finished: int, planned: int | None, status: str) -> str:
    """The page's first line: the trials and how they ended, and those not run (stopped early)."""
    if planned is None or planned == finished:
        return f"{finished} trials: {status}"
    ended = f" ({status})" if finished else ""
    return (
        f"{planned} trials in the sweep, {finished} finished{ended}, {planned - finished} not run"
    )


def _unread(record: dict[str, Any]) -> list[str]:
    """The swept keys the trial does not read (none in a record of an older tandem)."""
    keys = record.get("unread_parameters")
    return [str(k) for k in keys] if isinstance(keys, list) else []


def _metric(record: dict[str, Any], key: str) -> float | None:
    v = _number((record.get("summary") or {}).get(key))
    return v if v is not None and math.isfinite(v) else None


def _figure(records: Sequence[dict[str, Any]], key: str, order: Sequence[Any]) -> str:
    plt = pyplot()
    import numpy as np

    # A trial that does not read the key (the static Jacobian's adaptive keys) says nothing
    # about it: its errors at the planned value credited that value with another setting's.
    ran = [r for r in records if r.get("summary") and key not in _unread(r)]
    xs = [_value_of(r, key) for r in ran]
    numeric = all(_number(x) is not None for x in xs)
    distinct = list(dict.fromkeys(str(x) for x in order)) or sorted({str(x) for x in xs})
    for x in xs:
        if str(x) not in distinct:
            distinct.append(str(x))
    # ranges (no listed values) and many distinct numbers: a scatter plot; else boxes by value
    scatter = numeric and (not order or len({str(x) for x in xs}) > _MAX_BOXES)
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4.2 * len(METRICS), 3.2), squeeze=False)
    rng = np.random.default_rng(0)
    for ax, (metric, label) in zip(axes[0], METRICS, strict=True):
        for status, colour in _COLOURS.items():
            pts = [
                (x, _metric(r, metric))
                for r, x in zip(ran, xs, strict=True)
                if r.get("status") == status and _metric(r, metric) is not None
            ]
            if not pts:
                continue
            if scatter:
                px = [float(p[0]) for p in pts]
            else:
                px = [distinct.index(str(p[0])) + rng.uniform(-0.12, 0.12) for p in pts]
            ax.scatter(px, [p[1] for p in pts], s=14, alpha=0.7, color=colour, label=status)
        if not scatter:
            groups = [
                [
                    m
                    for r, x in zip(ran, xs, strict=True)
                    if str(x) == d
                    for m in [_metric(r, metric)]
                    if m is not None
                ]
                for d in distinct
            ]
            ax.boxplot(
                [g or [math.nan] for g in groups],
                positions=list(range(len(distinct))),
                widths=0.5,
                showfliers=False,
            )
            ax.set_xticks(range(len(distinct)), distinct, rotation=30 if len(distinct) > 4 else 0)
        ax.set_xlabel(key)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        axes[0][0].legend(handles, labels, fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _problems(records: Sequence[dict[str, Any]], parameters: Sequence[str]) -> str:
    bad = [r for r in records if r.get("status") in ("failed", "stopped")]
    if not bad:
        return "<p>None: every trial completed.</p>"
    head = "".join(
        f"<th>{html.escape(h)}</th>"
        for h in ("trial", "path", "seed", *parameters, "status", "error or stop reason")
    )
    rows = []
    for r in bad:
        params = r.get("parameters") or {}
        why = (
            f"{r.get('error_type')}: {r.get('error')}"
            if r.get("status") == "failed"
            else str((r.get("summary") or {}).get("stop_reason", ""))
        )
        cells = [r.get("trial_id"), r.get("path"), r.get("seed")]
        cells += [params.get(k) for k in parameters] + [r.get("status"), why]
        rows.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(rows)}</table>"


def _table(items: Sequence[tuple[str, Any]]) -> str:
    rows = "".join(
        f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>" for k, v in items
    )
    return f"<table>{rows}</table>"


def write_report(
    out: Path,
    *,
    title: str,
    records: Sequence[dict[str, Any]],
    parameters: Sequence[str],
    orders: Mapping[str, Sequence[Any]],
    run_info: Sequence[tuple[str, Any]],
    planned: int | None = None,
) -> Path:
    """Write the page; ``orders`` gives each listed parameter's values in the sweep file's order.

    A parameter without an entry in ``orders`` (a range) is drawn as a scatter plot.
    ``planned``: the sweep's trials (None: those of ``records``); those without a record are
    counted as not run.
    """
    counts: dict[str, int] = {}
    for r in records:
        counts[str(r.get("status"))] = counts.get(str(r.get("status")), 0) + 1
    keys = list(parameters)
    paths = list(dict.fromkeys(str(r.get("path")) for r in records))
    if len(paths) > 1 or not keys:
        keys.append("path")
        orders = {**orders, "path": paths}
    figures = []
    if any(r.get("summary") for r in records):
        for key in keys:
            b64 = _figure(records, key, orders.get(key, ()))
            aside = sum(key in _unread(r) for r in records if r.get("summary"))
            note = (
                f"<p>{aside} trial{'s' if aside > 1 else ''} whose settings do not read "
                f"{html.escape(key)} (it has no effect with them) "
                f"{'are' if aside > 1 else 'is'} left out of these plots.</p>"
                if aside
                else ""
            )
            figures.append(
                f"<h3>{html.escape(key)}</h3>{note}<img alt='errors against {html.escape(key)}' "
                f"src='data:image/png;base64,{b64}'>"
            )
    status = ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) or "no trials"
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em auto; max-width: 72em; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }}
th, td {{ border: 1px solid #bbb; padding: 0.25em 0.7em; text-align: left; }}
img {{ max-width: 100%; }}
</style></head><body>
<h1>{html.escape(title)}</h1>
<p>{html.escape(_headline(len(records), planned, status))}.</p>
<h2>Errors against each swept parameter</h2>
<p>Each point is one trial (completed in blue, stopped in orange); boxes span the quartiles of
the trials at one value. True errors are the simulator's true tip against the path; the tracked
error is what the tracker saw.</p>
{"".join(figures) or "<p>No trial ran to a result.</p>"}
<h2>Failed and stopped trials</h2>
{_problems(records, parameters)}
<h2>Machine and time</h2>
{_table(run_info)}
<p>Made by tandem sweep. The table of every trial: results.parquet and results.csv.</p>
</body></html>
"""
    out.write_text(page, encoding="utf-8")
    return out
