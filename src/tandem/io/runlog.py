"""Run directories: what a run was (``meta.json``) and every tick of it (``ticks.csv``).

A run directory holds

* ``meta.json`` — format version, tandem version, start time, the settings, the scene (frames,
  anatomy, the controller's CDM parameters), the path; ``status`` is ``running`` until the run
  ends, then ``complete`` (or ``interrupted``) with the trial's results;
* ``waypoints.csv`` — ``x_mm,y_mm,z_mm`` in the cup frame;
* ``ticks.csv`` — one row per control tick, written and flushed line by line as the run goes,
  so a crash or Ctrl-C leaves a readable table of every tick up to that moment. Plain CSV with a
  header: ``pandas.read_csv`` reads it directly.

Units are in the column names (millimetres for positions, radians for joints); see
``docs/run-directory.md``.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
from collections.abc import Iterator
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from tandem import __version__
from tandem.errors import InvalidInputError

FloatArray = NDArray[np.float64]
FORMAT = "tandem-run-v1"

_XYZ = ("x", "y", "z")
COLUMNS: tuple[str, ...] = (
    "time_s",
    *(f"q{i}_rad" for i in range(1, 7)),
    "cable_mm",
    *(f"dq{i}_rad" for i in range(1, 7)),
    "dcable_mm",
    *(f"marker_{a}_mm" for a in _XYZ),
    *(f"true_tip_{a}_mm" for a in _XYZ),
    "goal_index",
    *(f"goal_{a}_mm" for a in _XYZ),
    "status",
    "active",
    "solve_time_us",
    "iterations",
)
TEXT_COLUMNS = ("status", "active")
# One %-format for a whole row (much faster than a csv.writer of formatted fields). Text columns
# hold no commas: statuses are enum values, fixture names are separated by ";".
_ROW_FORMAT = (
    "%.4f,"
    + "%.9g," * 6
    + "%.7g,"
    + "%.6g," * 6
    + "%.6g,"
    + "%.5f," * 6
    + "%d,"
    + "%.5f," * 3
    + "%s,%s,%.2f,%d\n"
)


def _jsonable(value: Any) -> Any:
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


class RunLogWriter:
    """Writes one run directory as the run goes. Use as a context manager."""

    def __init__(
        self, directory: str | Path, meta: dict[str, Any], waypoints_cup_m: FloatArray
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.meta = {
            "format": FORMAT,
            "tandem_version": __version__,
            "started": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "status": "running",
            **_jsonable(meta),
        }
        self._waypoints = np.asarray(waypoints_cup_m, dtype=np.float64)
        self._write_meta()
        lines = ["x_mm,y_mm,z_mm"] + [
            ",".join(f"{v * 1e3:.5f}" for v in p) for p in self._waypoints
        ]
        (self.directory / "waypoints.csv").write_text("\n".join(lines) + "\n")
        self._file: TextIO = open(self.directory / "ticks.csv", "w", newline="", buffering=1)  # noqa: SIM115
        self._file.write(",".join(COLUMNS) + "\n")

    def _write_meta(self) -> None:
        tmp = self.directory / "meta.json.tmp"
        tmp.write_text(json.dumps(self.meta, indent=2) + "\n")
        tmp.replace(self.directory / "meta.json")  # atomic: never a half-written meta.json

    def write(
        self,
        *,
        time_s: float,
        q: FloatArray,
        dq: FloatArray,
        marker_cup_m: FloatArray,
        true_tip_cup_m: FloatArray,
        goal_index: int,
        status: str,
        active: tuple[str, ...],
        solve_time_s: float,
        iterations: int,
    ) -> None:
        """Append one tick (SI in, the file's units out) and flush the line."""
        n = self._waypoints.shape[0]
        goal = self._waypoints[min(goal_index, n - 1)]
        values = (
            time_s,
            *q[:6].tolist(),
            q[6] * 1e3,
            *dq[:6].tolist(),
            dq[6] * 1e3,
            *(marker_cup_m * 1e3).tolist(),
            *(true_tip_cup_m * 1e3).tolist(),
            goal_index,
            *(goal * 1e3).tolist(),
            status,
            ";".join(active),
            solve_time_s * 1e6,
            iterations,
        )
        self._file.write(_ROW_FORMAT % values)

    def close(self, results: dict[str, Any] | None = None, *, status: str = "complete") -> None:
        """Finish the run: close the table and record the results in ``meta.json``."""
        if not self._file.closed:
            self._file.close()
        self.meta["status"] = status
        self.meta["ended"] = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
        if results is not None:
            self.meta["results"] = _jsonable(results)
        self._write_meta()

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if not self._file.closed:
            self.close(status="interrupted" if exc_type is not None else "complete")


@dataclass(frozen=True)
class RunLog:
    """A run directory read back: ``meta``, ``waypoints_mm`` (N, 3) and ``ticks`` by column."""

    directory: Path
    meta: dict[str, Any]
    waypoints_mm: FloatArray
    ticks: dict[str, NDArray[Any]]

    @classmethod
    def read(cls, directory: str | Path) -> RunLog:
        """Read a run directory (also one whose run was interrupted)."""
        d = Path(directory)
        meta_file = d / "meta.json"
        if not meta_file.is_file():
            raise InvalidInputError(f"{d} is not a tandem run directory: it has no meta.json")
        meta = json.loads(meta_file.read_text())
        if meta.get("format") != FORMAT:
            raise InvalidInputError(
                f"{meta_file}: format must be {FORMAT!r}; got {meta.get('format')!r}"
            )
        wp = np.loadtxt(d / "waypoints.csv", delimiter=",", skiprows=1, ndmin=2)
        with open(d / "ticks.csv", newline="") as f:
            reader = csv.reader(f)
            header = next(reader)
            rows = [r for r in reader if len(r) == len(header)]  # a torn last line is dropped
        ticks: dict[str, NDArray[Any]] = {}
        for j, name in enumerate(header):
            col = [r[j] for r in rows]
            ticks[name] = np.array(col, dtype=object if name in TEXT_COLUMNS else np.float64)
        return cls(d, meta, wp, ticks)

    def __len__(self) -> int:
        return len(self.ticks["time_s"])

    def xyz(self, prefix: str) -> FloatArray:
        """(T, 3) columns ``{prefix}_x_mm`` … ``{prefix}_z_mm``."""
        return np.column_stack([self.ticks[f"{prefix}_{a}_mm"] for a in _XYZ]).astype(np.float64)

    def tracked_errors(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Each new tracker sample after the first waypoint: time [s], marker [mm] (N, 3), error [mm].

        The error is the paper's: distance from the marker to the closest point of the path.
        """
        from tandem.sim.geometry import distance_to_polyline

        t = self.ticks["time_s"].astype(np.float64)
        m = self.xyz("marker")
        started = self.ticks["goal_index"].astype(np.float64) >= 1
        visible = np.all(np.isfinite(m), axis=1)
        fresh = np.ones(len(t), dtype=bool)
        fresh[1:] = np.any(m[1:] != m[:-1], axis=1)  # a new frame changes the reading
        keep = started & visible & fresh
        if not keep.any():
            return np.zeros(0), np.zeros((0, 3)), np.zeros(0)
        return t[keep], m[keep], distance_to_polyline(m[keep], self.waypoints_mm)

    def q(self) -> FloatArray:
        """(T, 7) joints [rad] and cable [m]."""
        cols = [self.ticks[f"q{i}_rad"] for i in range(1, 7)] + [self.ticks["cable_mm"] / 1e3]
        return np.column_stack(cols).astype(np.float64)


def run_directories(paths: list[str | Path]) -> Iterator[Path]:
    """Run directories among ``paths`` (each a run directory or a folder of them), sorted."""
    for p in map(Path, paths):
        if (p / "meta.json").is_file():
            yield p
        elif p.is_dir():
            found = sorted(c for c in p.iterdir() if (c / "meta.json").is_file())
            if not found:
                raise InvalidInputError(f"{p} holds no tandem run directory (no meta.json)")
            yield from found
        else:
            raise InvalidInputError(f"{p} is not a run directory or a folder of them")
