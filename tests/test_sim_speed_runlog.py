"""The run log's row, formatted in cached pieces, is byte for byte the one-format row."""

from __future__ import annotations

import numpy as np

from tandem.io import runlog
from tandem.io.runlog import RunLogWriter


def test_rows_in_pieces_are_the_one_format_rows(tmp_path):
    """Repeating, changing, zero (±0.0) and NaN joints: each row as ``_ROW_FORMAT`` writes it."""
    rng = np.random.default_rng(3)
    waypoints = rng.normal(size=(4, 3)) * 0.01
    writer = RunLogWriter(tmp_path / "run", {}, waypoints)
    want = []
    q = rng.normal(size=7)
    for k in range(600):
        if k % 3 == 0:
            q = q.copy()
            q[rng.integers(7)] = rng.choice([rng.normal(), 0.0, -0.0, np.nan])
        q[5:] = rng.normal(size=2)
        dq = rng.normal(size=7) * 1e-3
        marker, tip, true_tip = rng.normal(size=(3, 3)) * 0.01
        command = None if k % 2 else rng.normal(size=3)
        active = ("rcm",) if k % 5 else ()
        goal = int(k // 200)
        writer.write(
            time_s=k * 0.008, q=q, dq=dq, frame=k // 2, marker_cup_m=marker, tip_cup_m=tip,
            true_tip_cup_m=true_tip, goal_index=goal, status="solved", supervision="run",
            active=active, solve_time_s=1e-5, iterations=k % 4, command_mps=command,
        )  # fmt: skip
        ql, dql = q.tolist(), dq.tolist()
        extra = (
            runlog._NAN_EXTRA if command is None else runlog._EXTRA_FORMAT % tuple(command * 1e3)
        )
        want.append(
            runlog._HEAD_FORMAT % (k * 0.008, *ql[:6], ql[6] * 1e3, *dql[:6], dql[6] * 1e3)
            + runlog._MARKER_FORMAT % (k // 2, *(marker * 1e3).tolist())
            + runlog._TIPS_FORMAT % (*(tip * 1e3).tolist(), *(true_tip * 1e3).tolist())
            + runlog._GOAL_FORMAT % (goal, *(waypoints[goal] * 1e3).tolist())
            + extra
            + runlog._NAN_EXTRA
            + runlog._TEXT_FORMAT % ("solved", "run", ";".join(active))
            + runlog._TAIL_FORMAT % (10.0, k % 4)
        )
    writer.close()
    rows = (tmp_path / "run" / "ticks.csv").read_text().splitlines(keepends=True)[1:]
    assert rows == want
    assert any(",-0," in r for r in rows)  # the -0.0 joints kept their sign
