"""A sweep's output directory: one JSON per finished trial, and the table of every trial.

Layout of ``--out DIR``::

    DIR/trials/<trial id>.json   one record per finished trial, written atomically as it finishes
    DIR/results.parquet          one row per trial (pyarrow)
    DIR/results.csv              the same table as CSV
    DIR/sweep.html               the report (error against each swept parameter, failures)
    DIR/sweep.json               the sweep: file, trials, backend, machine, wall time

A rerun into the same directory skips the trials whose JSON is there (a trial id is a hash of
its run configuration, so a changed setting is a new trial). Table columns: ``trial_id``,
``path``, ``seed``, each swept key (e.g. ``sim.truth.backlash_mm``), ``status``
(completed / stopped / failed), ``error_type``, ``error``, ``trial_wall_s``, ``trial_cpu_s``,
``worker``, ``tandem_version`` (the release that ran the trial), then the run summary's keys, nested ones flattened with dots (``fixture_active_ticks.rcm``; one whose name
a swept key has, as a table swept whole, ``controller``, is ``result.controller``). Missing
values (a failed trial's summary, an empty ``stop_reason``) are nulls, empty cells in the CSV.
"""

from __future__ import annotations

import csv
import fcntl
import json
import math
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tandem.config.loading import flatten_keys
from tandem.io.runlog import write_json_atomic
from tandem.sweep.exceptions import SweepError
from tandem.sweep.runner import TrialStatus

__all__ = [
    "CSV_FILE",
    "LEADING_COLUMNS",
    "MANIFEST_FILE",
    "REPORT_FILE",
    "TABLE_FILE",
    "ResultStore",
    "flatten_record",
    "table_columns",
    "write_tables",
]

TABLE_FILE = "results.parquet"
CSV_FILE = "results.csv"
REPORT_FILE = "sweep.html"
MANIFEST_FILE = "sweep.json"
TRIALS_DIR = "trials"
#: The lock a running sweep holds in its trials folder (:meth:`ResultStore.lock`).
LOCK_FILE = ".lock"
#: The columns before the swept keys, and those after them (then the summary's keys).
LEADING_COLUMNS = ("trial_id", "path", "seed")
STATUS_COLUMNS = (
    "status",
    "error_type",
    "error",
    "trial_wall_s",
    "trial_cpu_s",
    "worker",
    "tandem_version",
)
#: The types of the fixed columns when no trial gives a value (a sweep stopped before any).
_EMPTY_KINDS = {"seed": "int", "trial_wall_s": "float", "trial_cpu_s": "float"}
#: Summary keys the leading columns already hold (the summary's ``path`` is the file's stem).
_DROPPED = frozenset({"path", "seed", "status"})
#: The prefix of a summary key whose name a swept key has (``result.controller``).
RESULT_PREFIX = "result."
_NON_FINITE = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}
_FINISHED = {s.value for s in TrialStatus if s.finished}


class ResultStore:
    """The trial records of one sweep directory (``DIR/trials/ID.json``)."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.trials_dir = directory / TRIALS_DIR

    @classmethod
    def open(
        cls,
        directory: str | Path,
        sweep_file: Path | None = None,
        trial_ids: Sequence[str] = (),
        overrides: Sequence[str] = (),
    ) -> ResultStore:
        """Create the directory, or reopen a sweep directory to resume it (:meth:`check` first).

        Raises:
            SweepError: as :meth:`check`, or the directory cannot be created.

        """
        d = cls.check(directory, sweep_file, trial_ids, overrides)
        try:
            (d / TRIALS_DIR).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SweepError(f"--out {d}: cannot create it: {exc.strerror}") from None
        return cls(d)

    @staticmethod
    def check(
        directory: str | Path,
        sweep_file: Path | None = None,
        trial_ids: Sequence[str] = (),
        overrides: Sequence[str] = (),
    ) -> Path:
        """Whether ``directory`` can hold this sweep's results; changes nothing.

        ``sweep_file``, ``trial_ids`` and ``overrides`` (its ``--set`` items): the sweep to run
        there. A directory holding the table and page of another sweep file none of whose
        trials this one shares is refused (they would be replaced), and so is one of the same
        file run with other ``--set`` items (a resume that forgot them); a renamed, moved or
        extended sweep file resumes there.

        Raises:
            SweepError: the path is a file, a non-empty folder that is not a sweep's, another
                sweep's, or in a folder that cannot be written.

        """
        d = Path(directory)
        if d.exists() and not d.is_dir():
            raise SweepError(f"--out {d}: exists and is not a directory")
        if d.is_dir() and any(d.iterdir()) and not (d / TRIALS_DIR).is_dir():
            raise SweepError(
                f"--out {d} is not empty and is not a sweep directory (it has no {TRIALS_DIR}/); "
                "choose a new directory, or the directory of an earlier run of this sweep"
            )
        earlier, earlier_ids, earlier_sets = _manifest_of(d / MANIFEST_FILE)
        unshared = (
            sweep_file is not None and earlier is not None and not earlier_ids & set(trial_ids)
        )
        if unshared and earlier != str(sweep_file.resolve()):  # type: ignore[union-attr]
            raise SweepError(
                f"--out {d} holds the results of another sweep file, {earlier}, with none of "
                "this sweep's trials (its table and page would be replaced); choose a new "
                "directory for this sweep"
            )
        if unshared and earlier_sets is not None and sorted(earlier_sets) != sorted(overrides):
            # The same file with other --set items: a resume that forgot them ran a new sweep.
            raise SweepError(
                f"--out {d} holds this sweep file's trials run with {_sets_text(earlier_sets)}, "
                f"none of them this run's, with {_sets_text(overrides)}: to finish those, rerun "
                "with the same --set items; for a new sweep, choose a new directory"
            )
        existing = next(p for p in (d, *d.absolute().parents) if p.exists())
        if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
            raise SweepError(f"--out {d}: cannot write there ({existing} is not a writable folder)")
        return d

    @contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the directory for one sweep (an advisory lock on ``trials/.lock``).

        Two sweeps into one --out passed the manifest's check (it is written at the end) and the
        last to finish replaced the other's table.

        Raises:
            SweepError: another tandem sweep holds it.

        """
        path = self.trials_dir / LOCK_FILE
        with open(path, "w") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise SweepError(
                    f"--out {self.directory}: another tandem sweep is running there; wait for it "
                    "to finish (a rerun then resumes), or choose another --out"
                ) from None
            try:
                yield
            finally:
                path.unlink(missing_ok=True)  # (then released, as the file closes)

    def path_of(self, trial_id: str) -> Path:
        """The record file of a trial."""
        return self.trials_dir / f"{trial_id}.json"

    def read(self, trial_id: str) -> dict[str, Any] | None:
        """The stored record of a trial (None when absent, unreadable or not a finished trial)."""
        try:
            data = json.loads(self.path_of(trial_id).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return None
        if not isinstance(data, dict) or data.get("trial_id") != trial_id:
            return None
        return data if data.get("status") in _FINISHED else None

    def others(self, trial_ids: Sequence[str]) -> int:
        """How many stored trial records are not among ``trial_ids`` (an earlier sweep's)."""
        mine = set(trial_ids)
        return sum(1 for f in self.trials_dir.glob("*.json") if f.stem not in mine)

    def finished(self, trial_ids: Sequence[str]) -> dict[str, dict[str, Any]]:
        """The stored records of those trials that have one."""
        out = {}
        for tid in trial_ids:
            record = self.read(tid)
            if record is not None:
                out[tid] = record
        return out

    def write(self, record: dict[str, Any]) -> dict[str, Any]:
        """Store a finished trial's record atomically; returns it as stored (JSON round trip)."""
        tid = str(record["trial_id"])
        write_json_atomic(self.path_of(tid), record)
        stored = self.read(tid)
        if stored is None:  # pragma: no cover - we just wrote it
            raise SweepError(f"cannot read back {self.path_of(tid)}")
        return stored


def flatten_record(record: dict[str, Any], parameters: Sequence[str]) -> dict[str, Any]:
    """One table row: the leading columns, the swept keys, the status, the flattened summary."""
    row: dict[str, Any] = {k: record.get(k) for k in LEADING_COLUMNS}
    params = record.get("parameters") or {}
    for key in parameters:
        value = params.get(key)
        row[key] = json.dumps(value) if isinstance(value, list | dict) else value
    for k in STATUS_COLUMNS:
        row[k] = record.get(k)
    summary = {k: v for k, v in (record.get("summary") or {}).items() if k not in _DROPPED}
    for k, v in flatten_keys(summary).items():
        # A summary key that a swept key took (a table swept whole: "controller") keeps a prefix.
        row[k if k not in row else f"{RESULT_PREFIX}{k}"] = (
            json.dumps(v) if isinstance(v, list) else v
        )
    return row


def _kind(values: list[Any]) -> str:
    """The column type: bool, int, float, or str (anything else is written as text)."""
    present = [v for v in values if v is not None]
    if not present:
        return "str"
    if all(isinstance(v, bool) for v in present):
        return "bool"
    if all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return "int"
    numeric = [v for v in present if isinstance(v, int | float) and not isinstance(v, bool)]
    if numeric and all(
        (isinstance(v, int | float) and not isinstance(v, bool)) or v in _NON_FINITE
        for v in present
    ):
        return "float"
    return "str"


def _cast(value: Any, kind: str) -> Any:
    if value is None:
        return None
    if kind == "float":
        return _NON_FINITE[value] if isinstance(value, str) else float(value)
    if kind == "str":
        text = value if isinstance(value, str) else json.dumps(value)
        return text or None  # an empty text is missing: CSV readers cannot tell them apart
    return value


def table_columns(
    records: Sequence[dict[str, Any]],
    parameters: Sequence[str],
    planned: Sequence[dict[str, Any]] = (),
) -> tuple[dict[str, list[Any]], dict[str, str]]:
    """The table as columns (one value per trial) and each column's type.

    ``planned``: every trial's parameters (``TrialSpec.parameters``), which type a swept key's
    column where no record holds a value of it (no trial finished yet).
    """
    rows = [flatten_record(r, parameters) for r in records]
    names: dict[str, None] = dict.fromkeys([*LEADING_COLUMNS, *parameters, *STATUS_COLUMNS])
    for row in rows:
        names.update(dict.fromkeys(row))
    columns: dict[str, list[Any]] = {}
    kinds: dict[str, str] = {}
    fixed = {*LEADING_COLUMNS, *parameters, *STATUS_COLUMNS}
    for name in names:
        values = [row.get(name) for row in rows]
        if (
            name not in fixed
            and all(v is None for v in values)
            and any(n.startswith(name + ".") for n in names)
        ):
            continue  # a summary's table, null where a trial has none: its keys are columns
        if any(v is not None for v in values):
            kinds[name] = _kind(values)
        elif name in parameters and any(name in p for p in planned):
            kinds[name] = _kind([p.get(name) for p in planned])
        else:
            kinds[name] = _EMPTY_KINDS.get(name, "str")
        columns[name] = [_cast(v, kinds[name]) for v in values]
    return columns, kinds


def write_tables(
    records: Sequence[dict[str, Any]],
    parameters: Sequence[str],
    directory: Path,
    planned: Sequence[dict[str, Any]] = (),
) -> list[Path]:
    """Write ``results.parquet`` (when pyarrow is installed) and ``results.csv``; returns them.

    ``planned``: as :func:`table_columns`'s.
    """
    columns, kinds = table_columns(records, parameters, planned)
    csv_path = directory / CSV_FILE
    try:
        import pyarrow as pa
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq
    except ImportError:
        _write_csv(csv_path, columns)
        return [csv_path]
    types = {"bool": pa.bool_(), "int": pa.int64(), "float": pa.float64(), "str": pa.string()}
    table = pa.table(
        {name: pa.array(values, type=types[kinds[name]]) for name, values in columns.items()}
    )
    parquet_path = directory / TABLE_FILE
    pq.write_table(table, _tmp(parquet_path))
    _tmp(parquet_path).replace(parquet_path)
    pacsv.write_csv(table, _tmp(csv_path))
    _tmp(csv_path).replace(csv_path)
    return [parquet_path, csv_path]


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp")


def _write_csv(path: Path, columns: dict[str, list[Any]]) -> None:
    """The CSV without pyarrow: empty cells for missing values, ``true``/``false`` for booleans."""

    def cell(value: Any) -> str:
        if value is None:
            return ""
        if isinstance(value, bool):
            return "true" if value else "false"
        return repr(value) if isinstance(value, float) else str(value)

    n = len(next(iter(columns.values()), []))
    with _tmp(path).open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for i in range(n):
            writer.writerow([cell(columns[c][i]) for c in columns])
    _tmp(path).replace(path)


def _sets_text(items: Sequence[str]) -> str:
    return " ".join(f"--set {o}" for o in items) if items else "no --set"


def _manifest_of(manifest: Path) -> tuple[str | None, set[str], list[str] | None]:
    """The sweep file, trial ids and ``--set`` items an earlier run here recorded.

    (None, {}, None): none, or unreadable; the items are None where the manifest has none.
    """
    try:
        data = json.loads(manifest.read_text())
        name = data.get("sweep_file")
        ids = {str(t["trial_id"]) for t in data.get("trials", [])}
        overrides = data.get("overrides")
    except (OSError, ValueError, AttributeError, KeyError, TypeError):
        return None, set(), None
    if not (isinstance(overrides, list) and all(isinstance(o, str) for o in overrides)):
        overrides = None
    return (name if isinstance(name, str) else None), ids, overrides
