"""Run directories: what a run was (``meta.json``) and every tick of it (``ticks.csv``).

A run directory holds

* ``meta.json`` — format version, tandem version, start time, the settings, the scene (frames,
  anatomy, the controller's CDM parameters), the path; ``status`` is ``running`` until the run
  ends, then ``completed``, ``stopped`` or ``interrupted`` with ``stop_reason`` and the results;
* ``waypoints.csv`` — ``x_mm,y_mm,z_mm`` in the cup frame;
* ``ticks.csv`` — one row per control tick, handed to the OS as the run goes (at least every
  :data:`FLUSH_INTERVAL_S` of wall time, and at the end), so a Ctrl-C leaves a readable table of
  every tick and a crash or kill of every tick up to a fraction of a second before it. Plain CSV
  with a header: ``pandas.read_csv`` reads it directly.

A run directory is created by one writer only: an existing directory is refused, so two runs can
never write into the same files. Units are in the column names (millimetres for positions,
radians for joints); see ``docs/run-directory.md``.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as dt
import hashlib
import io
import json
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np
from numpy.typing import NDArray

from tandem import __version__
from tandem._validate import is_number
from tandem.analysis.tracking import distance_to_polyline, tracked_sample_mask
from tandem.errors import InvalidInputError, OutputError
from tandem.kinematics.transforms import invert

if TYPE_CHECKING:  # annotations only: the run log is read without importing the runner
    from tandem.runtime.events import RunContext, RunOutcome, TickEvent

FloatArray = NDArray[np.float64]
FORMAT = "tandem-run-v2"
READABLE_FORMATS = ("tandem-run-v1", FORMAT)

_XYZ = ("x", "y", "z")
COLUMNS: tuple[str, ...] = (
    "time_s",
    *(f"q{i}_rad" for i in range(1, 7)),
    "cable_mm",
    *(f"dq{i}_rad" for i in range(1, 7)),
    "dcable_mm",
    "frame",
    *(f"marker_{a}_mm" for a in _XYZ),
    *(f"tip_{a}_mm" for a in _XYZ),
    *(f"true_tip_{a}_mm" for a in _XYZ),
    "goal_index",
    *(f"goal_{a}_mm" for a in _XYZ),
    *(f"cmd_v{a}_mm_s" for a in _XYZ),
    *(f"force_{a}_n" for a in _XYZ),
    "status",
    "supervision",
    "active",
    "solve_time_us",
    "iterations",
)
TEXT_COLUMNS = ("status", "supervision", "active")
#: meta.json's ``holds`` keeps at most this many episodes (the ticks of later ones are counted in
#: ``holds_left_out``): a message that changes every tick (a number in it) makes one each.
MAX_HOLD_EPISODES = 500
# One row is ``_ROW_FORMAT % values`` (text columns hold no commas: statuses are enum values,
# fixture names are separated by ";"). The writer formats it in pieces, the same bytes: the
# columns that change every tick, and cached pieces for those that repeat from tick to tick (the
# tracker frame, the goal, the texts, joints 1-5), joined by one format (_ROW_PIECES_FORMAT).
_HEAD_FORMAT = "%.4f," + "%.9g," * 6 + "%.7g," + "%.6g," * 6 + "%.6g,"  # time, q, dq
_MARKER_FORMAT = "%d," + "%.6f," * 3  # frame, marker
_TIPS_FORMAT = "%.6f," * 6  # tip estimate, true tip
_GOAL_FORMAT = "%d," + "%.5f," * 3  # goal index, goal
_EXTRA_FORMAT = "%.5g," * 3  # teleoperation command, guidance force (each)
_TEXT_FORMAT = "%s,%s,%s,"  # status, supervision, active
_TAIL_FORMAT = "%.2f,%d\n"  # solve time, iterations
_ROW_FORMAT = (
    _HEAD_FORMAT
    + _MARKER_FORMAT
    + _TIPS_FORMAT
    + _GOAL_FORMAT
    + _EXTRA_FORMAT * 2
    + _TEXT_FORMAT
    + _TAIL_FORMAT
)
#: The whole row in one format: the cached pieces (joints 1-5, marker, goal, extras, texts) as
#: ``%s``, the same bytes as ``_ROW_FORMAT``'s numbers.
_JOINTS_FORMAT = "%.9g," * 5  # q1-q5 (most ticks repeat them: the encoders' resolution)
_ROW_PIECES_FORMAT = (
    "%.4f,%s%.9g,%.7g,"  # time, q1-q5, q6, cable
    + "%.6g," * 7  # dq
    + "%s"  # marker
    + _TIPS_FORMAT
    + "%s%s%s%s"  # goal, command, force, texts
    + _TAIL_FORMAT
)
_NAN3 = (float("nan"),) * 3
_NAN_EXTRA = _EXTRA_FORMAT % _NAN3
#: The writer hands its rows to the OS at least this often [s of wall time], and at close.
FLUSH_INTERVAL_S = 0.1
#: ... and whenever this many rows are waiting.
FLUSH_ROWS = 512


#: The longest file name :func:`file_name` makes (file systems allow 255 bytes).
MAX_NAME = 100


def file_name(text: str) -> str:
    """``text`` (a path's name) as part of a file name: itself, or its start and a digest.

    Where longer than :data:`MAX_NAME` bytes: its start and 12 hex digits of its SHA-256.
    """
    data = text.encode("utf-8", "surrogateescape")
    if len(data) <= MAX_NAME:
        return text
    digest = hashlib.sha256(data).hexdigest()[:12]
    head = data[: MAX_NAME - len(digest) - 1].decode("utf-8", "ignore")
    return f"{head}-{digest}"


def _reason(exc: OSError) -> str:
    """The system's reason for an OSError (``No space left on device``)."""
    return exc.strerror or str(exc)


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON data: enums by value, arrays as lists, nan as null, ±inf as text."""
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.floating | np.integer):
        return value.item()
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None if np.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def json_text(data: Any, indent: int | None = 2) -> str:
    """Strict JSON of ``data`` (:func:`jsonable`: no bare NaN, which other readers refuse)."""
    return json.dumps(jsonable(data), indent=indent, allow_nan=False) + "\n"


def _file_mode() -> int:
    """The mode ``open()`` gives a new file: 0666 less the process's umask.

    Linux says the umask in /proc; elsewhere it is read by setting it (for an instant, at
    import: a thread creating a file then would get mode 0666).
    """
    try:
        status = Path("/proc/self/status").read_text()
        umask = next(
            int(line.split()[1], 8) for line in status.splitlines() if line.startswith("Umask:")
        )
    except (OSError, StopIteration, ValueError, IndexError):
        umask = os.umask(0)
        os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _file_mode()


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to ``path`` through a private temporary file and a rename (never half-written)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if hasattr(os, "fchmod"):  # mkstemp's mode is private (0600): as other files written here
            os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "w") as f:
            f.write(json_text(data))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class RunLogWriter:
    """Writes one run directory as the run goes. Use as a context manager.

    The directory must not exist yet (its parents may): creating it is how one writer claims it.
    """

    def __init__(
        self, directory: str | Path, meta: dict[str, Any], waypoints_cup_m: FloatArray
    ) -> None:
        self.directory = Path(directory)
        try:
            self.directory.parent.mkdir(parents=True, exist_ok=True)
            self.directory.mkdir()
        except FileExistsError:
            raise InvalidInputError(
                f"run directory {self.directory} already exists: another run wrote (or is writing) "
                "there; choose a new --out or remove it"
            ) from None
        except OSError as exc:
            raise InvalidInputError(
                f"cannot make the run directory {self.directory}: {_reason(exc)} (nothing ran)"
            ) from None
        try:
            self._start(meta, waypoints_cup_m)
        except OSError as exc:  # (a full disk): nothing of the run directory is left
            for name in ("ticks.csv", "waypoints.csv", "meta.json"):
                with contextlib.suppress(OSError):
                    (self.directory / name).unlink(missing_ok=True)
            with contextlib.suppress(OSError):
                self.directory.rmdir()
            raise InvalidInputError(
                f"cannot write the run directory {self.directory}: {_reason(exc)} (nothing ran)"
            ) from None

    def _start(self, meta: dict[str, Any], waypoints_cup_m: FloatArray) -> None:
        """Write the files a run directory starts with, and open the table."""
        self._file: TextIO | None = None
        self.meta = {
            "format": FORMAT,
            "tandem_version": __version__,
            "started": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "status": "running",
            **jsonable(meta),
        }
        self._waypoints = np.asarray(waypoints_cup_m, dtype=np.float64).reshape(-1, 3)
        self._write_meta()
        lines = ["x_mm,y_mm,z_mm"] + [
            ",".join(f"{v * 1e3:.5f}" for v in p) for p in self._waypoints
        ]
        (self.directory / "waypoints.csv").write_text("\n".join(lines) + "\n")
        self._file = open(self.directory / "ticks.csv", "w", newline="")  # noqa: SIM115
        self._file.write(",".join(COLUMNS) + "\n")
        self._file.flush()
        self._failed: str | None = None  # why the table could not be written, once it could not
        self._pending: list[str] = []
        self._flushed_at = time.monotonic()
        # The last formatted pieces that repeat from tick to tick, with what they show.
        self._marker_key: tuple[object, ...] = ()
        self._marker_text = ""
        self._rows_pending = 0
        self._goal_index = -1
        self._goal_text = ""
        self._text_key: tuple[object, ...] = ()
        self._text = ""
        self._joints_key: list[float] = []
        self._joints_text = ""

    def _write_meta(self) -> None:
        write_json_atomic(self.directory / "meta.json", self.meta)

    def write(
        self,
        *,
        time_s: float,
        q: FloatArray,
        dq: FloatArray,
        frame: int,
        marker_cup_m: FloatArray,
        tip_cup_m: FloatArray | None,
        true_tip_cup_m: FloatArray | None,
        goal_index: int,
        status: str,
        supervision: str,
        active: tuple[str, ...],
        solve_time_s: float,
        iterations: int,
        command_mps: FloatArray | None = None,
        force_n: FloatArray | None = None,
    ) -> None:
        """Append one tick (SI in, the file's units out).

        Rows reach the OS in batches: at least every :data:`FLUSH_INTERVAL_S` of wall time (and
        every :data:`FLUSH_ROWS` rows), and at :meth:`close`, so a kill loses at most the last
        fraction of a second.
        """
        self._append(
            time_s,
            q,
            dq,
            self._marker_piece(frame, marker_cup_m),
            tip_cup_m,
            true_tip_cup_m,
            goal_index,
            status,
            supervision,
            active,
            solve_time_s,
            iterations,
            command_mps,
            force_n,
        )

    def _append(
        self,
        time_s: float,
        q: FloatArray,
        dq: FloatArray,
        marker_text: str,
        tip_cup_m: FloatArray | None,
        true_tip_cup_m: FloatArray | None,
        goal_index: int,
        status: str,
        supervision: str,
        active: tuple[str, ...],
        solve_time_s: float,
        iterations: int,
        command_mps: FloatArray | None,
        force_n: FloatArray | None,
    ) -> None:
        """:meth:`write` with the marker's piece already formatted (positional: once per tick).

        Products are taken on plain floats: the same IEEE products as numpy's, one by one.
        """
        ql = q.tolist()
        dql = dq.tolist()
        joints = ql[:5]
        # Formatted again when they changed (a zero, maybe -0.0, which == 0.0, always).
        if joints != self._joints_key or 0.0 in joints:
            self._joints_key = joints
            self._joints_text = _JOINTS_FORMAT % tuple(joints)
        tip = _NAN3 if tip_cup_m is None else [v * 1e3 for v in tip_cup_m.tolist()]
        true_tip = _NAN3 if true_tip_cup_m is None else [v * 1e3 for v in true_tip_cup_m.tolist()]
        if goal_index != self._goal_index:
            n = self._waypoints.shape[0]
            goal = self._waypoints[min(goal_index, n - 1)] if n else np.full(3, np.nan)
            self._goal_index = goal_index
            self._goal_text = _GOAL_FORMAT % (goal_index, *(goal * 1e3).tolist())
        text_key = (status, supervision, active)
        if text_key != self._text_key:
            self._text_key = text_key
            self._text = _TEXT_FORMAT % (status, supervision, ";".join(active))
        self._pending.append(
            _ROW_PIECES_FORMAT
            % (
                time_s,
                self._joints_text,
                ql[5],
                ql[6] * 1e3,
                *dql[:6],
                dql[6] * 1e3,
                marker_text,
                *tip,
                *true_tip,
                self._goal_text,
                _NAN_EXTRA
                if command_mps is None
                else _EXTRA_FORMAT % tuple((command_mps * 1e3).tolist()),
                _NAN_EXTRA if force_n is None else _EXTRA_FORMAT % tuple(force_n.tolist()),
                self._text,
                solve_time_s * 1e6,
                iterations,
            )
        )
        self._rows_pending += 1
        if (
            self._rows_pending >= FLUSH_ROWS
            or time.monotonic() - self._flushed_at >= FLUSH_INTERVAL_S
        ):
            self.flush()

    def _marker_piece(self, frame: int, marker_cup_m: FloatArray) -> str:
        """``frame,x,y,z,`` of the marker, formatted again only when it changed."""
        key = (frame, *marker_cup_m.tolist())
        if key != self._marker_key:  # NaN never compares equal: a lost marker is formatted again
            self._marker_key = key
            self._marker_text = _MARKER_FORMAT % (frame, *(marker_cup_m * 1e3).tolist())
        return self._marker_text

    def flush(self) -> None:
        """Hand the rows written so far to the OS.

        Raises:
            OutputError: they could not be written (a full disk); the rows handed over before
                stay, and so does every later write's refusal.

        """
        if self._failed is not None:
            raise OutputError(self._failed)
        file = self._file
        assert file is not None
        try:
            if self._pending:
                file.write("".join(self._pending))
            file.flush()
        except OSError as exc:
            self._failed = (
                f"cannot write {self.directory / 'ticks.csv'}: {_reason(exc)} (its rows up to "
                "the last one handed over before are kept)"
            )
            raise OutputError(self._failed) from None
        finally:
            self._pending.clear()
            self._rows_pending = 0
            self._flushed_at = time.monotonic()

    def close(
        self,
        results: dict[str, Any] | None = None,
        *,
        status: str = "completed",
        stop_reason: str = "",
    ) -> None:
        """Finish the run: close the table and record how it ended in ``meta.json``.

        Raises:
            OutputError: the table's last rows or ``meta.json`` could not be written (what could
                be is; the table is closed either way).

        """
        failed = self._failed
        file = self._file
        if file is not None and not file.closed:
            if failed is None:
                with contextlib.suppress(OutputError):
                    self.flush()
                failed = self._failed
            with contextlib.suppress(OSError):  # (its buffer was handed over or given up)
                file.close()
        self.meta["status"] = status
        self.meta["stop_reason"] = stop_reason
        if failed is not None and failed not in stop_reason:
            self.meta["log_error"] = failed
        self.meta["ended"] = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
        if results is not None:
            self.meta["results"] = jsonable(results)
        try:
            self._write_meta()
        except OSError as exc:
            raise OutputError(
                f"cannot write {self.directory / 'meta.json'}: {_reason(exc)} (it still says "
                "the run is running)" + (f"; and {failed}" if failed else "")
            ) from None
        if failed is not None:
            raise OutputError(failed)

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._file is None or self._file.closed

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if not self.closed:
            self.close(status="interrupted" if exc_type is not None else "completed")


class RunLogObserver:
    """Runner observer that writes every tick to a :class:`RunLogWriter` (cup frame, mm).

    Args:
        writer: the open run directory.
        true_tip_cup: in simulation, gives the true tip in the true cup frame [m] for the tick
            just run (called after the simulator's scorer has seen it); None on hardware.
        extra: per tick, the teleoperation command [m/s] and guidance force [N] (or None).
        close: close the run directory with the run's outcome when it ends (False: the caller
            closes it, with the results it computes afterwards).

    """

    def __init__(
        self,
        writer: RunLogWriter,
        *,
        true_tip_cup: Callable[[], FloatArray] | None = None,
        extra: Callable[[], tuple[FloatArray | None, FloatArray | None]] | None = None,
        close: bool = True,
    ) -> None:
        self.writer = writer
        self._close = close
        self._true_tip = true_tip_cup
        self._extra = extra
        self._R = np.eye(3)
        self._t = np.zeros(3)
        self.results: dict[str, Any] | None = None
        # The last tick's marker and frame number, the marker in the cup frame, and its piece.
        self._marker_base: FloatArray | None = None
        self._marker_cup = np.full(3, np.nan)
        self._marker_frame = -1
        self._marker_text = ""
        self._period_s = 0.0
        self._origin_s: float | None = None  # the time a row's time_s counts from [s]
        # The ticks that held (sent no step), as episodes of one reason each (meta.json "holds").
        self.holds: list[dict[str, Any]] = []
        self._hold: dict[str, Any] | None = None
        self._holds_left_out = 0

    def on_start(self, context: RunContext) -> None:
        """Remember the believed cup frame."""
        T = invert(context.T_base_cup)
        self._R, self._t = T[:3, :3], T[:3, 3]
        self._period_s = context.period_s
        self._origin_s = None
        self.holds, self._hold, self._holds_left_out = [], None, 0

    def on_tick(self, tick: TickEvent) -> None:
        """Write one row (its time from the run's start: the first tick at one period)."""
        if self._origin_s is None:  # 0 in the simulator; the runner's clock on real devices
            self._origin_s = tick.time_s - self._period_s
        step = tick.step
        result = step.result
        tip = step.tip_estimate
        command, force = self._extra() if self._extra is not None else (None, None)
        if tick.sent:
            self._hold = None
        else:
            self._held(tick.time_s - self._origin_s, tick)
        frame = tick.frame.frame if tick.frame is not None else 0
        marker = tick.marker_base
        if marker is not self._marker_base or frame != self._marker_frame:
            if marker is not self._marker_base:  # the runner repeats a frame's array
                self._marker_base = marker
                self._marker_cup = self._R @ marker + self._t
            self._marker_frame = frame
            self._marker_text = self.writer._marker_piece(frame, self._marker_cup)
        self.writer._append(
            tick.time_s - self._origin_s,
            tick.q,
            tick.dq_sent,
            self._marker_text,
            None if tip is None else self._R @ tip + self._t,
            self._true_tip() if self._true_tip is not None else None,
            int(getattr(step.goal, "index", 0)),
            result.status.value,
            tick.verdict.action.value,
            tick.active,
            result.solve_time_s,
            result.iterations,
            command,
            force,
        )

    def _held(self, time_s: float, tick: TickEvent) -> None:
        """A tick that held (sent no step): extend the hold episode of its reason, or start one."""
        time_s = round(time_s, 6)  # (a sum of periods: 2.0320000000000014)
        verdict = tick.verdict
        reason = (
            verdict.reason
            if verdict.action.value != "run" and verdict.reason  # (no import of the runtime)
            else tick.step.result.message
        )
        hold = self._hold
        if hold is not None and hold["reason"] == reason:
            hold["to_s"] = time_s
            hold["ticks"] += 1
            return
        if len(self.holds) >= MAX_HOLD_EPISODES:
            self._holds_left_out += 1
            self._hold = None
            return
        self._hold = {
            "from_s": time_s,
            "to_s": time_s,
            "ticks": 1,
            "status": tick.step.result.status.value,
            "supervision": verdict.action.value,
            "reason": reason,
        }
        self.holds.append(self._hold)

    def on_end(self, outcome: RunOutcome) -> None:
        """Record the holds in meta.json; close the run directory (unless the caller closes it)."""
        self.writer.meta["holds"] = self.holds
        if self._holds_left_out:
            self.writer.meta["holds_left_out"] = self._holds_left_out
        if self._close:
            self.writer.close(
                self.results, status=outcome.status.value, stop_reason=outcome.stop_reason
            )


def _read_json(path: Path) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InvalidInputError(f"cannot read {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InvalidInputError(f"{path} is not UTF-8 text") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInputError(
            f"{path} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from None


#: What every run directory's meta.json records, and readers (report, view) use.
_META_KEYS = (("path",), ("scene", "anatomy"), ("controller_calibration", "cdm"))
#: The columns of ticks.csv the reports and the viewer read (besides the key columns).
_READ_COLUMNS = ("solve_time_us", *(f"q{i}_rad" for i in range(1, 7)), "cable_mm")


def _check_meta(meta_file: Path, meta: dict[str, Any]) -> None:
    """A damaged meta.json (a key the readers need missing) is a clear error, not a KeyError."""
    for keys in _META_KEYS:
        node: Any = meta
        for depth, key in enumerate(keys):
            if not isinstance(node, dict) or key not in node:
                name = ".".join(keys[: depth + 1])
                raise InvalidInputError(
                    f"{meta_file} is damaged: it has no {name!r}, which every run directory's "
                    "meta.json records"
                )
            node = node[key]
    results = meta.get("results")
    if results is not None and not isinstance(results, dict):
        raise InvalidInputError(
            f"{meta_file} is damaged: its 'results' must be the run's record (a JSON object, or "
            f"null for a run that never closed); got a {type(results).__name__}"
        )
    _check_meta_values(meta_file, meta)


def _is_real(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_meta_values(meta_file: Path, meta: dict[str, Any]) -> None:
    """The values the readers build from: each as the writer records it, or a clear error."""
    from tandem.anatomy import Anatomy
    from tandem.kinematics import CDMParameters
    from tandem.kinematics.arm import arm_model

    def damaged(key: str, value: Any, why: object) -> InvalidInputError:
        shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
        return InvalidInputError(f"{meta_file} is damaged: {key} = {shown}: {why}")

    if not isinstance(meta["path"], str):
        raise damaged("path", meta["path"], "a path's name is a text")
    seed = meta.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise damaged("seed", seed, "a seed is a whole number (or null on real devices)")
    teleop = meta.get("teleop")
    if teleop is not None and not isinstance(teleop, dict):
        raise damaged("teleop", teleop, "a teleoperation's settings are a JSON object")
    scene = meta["scene"]
    anatomy = scene["anatomy"]
    try:
        if not isinstance(anatomy, dict):
            raise TypeError("a JSON object of the anatomy's sizes")
        cable = anatomy.get("cable_range_m")
        if not (isinstance(cable, list) and len(cable) == 2 and all(map(_is_real, cable))):
            raise TypeError(f"its cable_range_m must be two numbers [m]; got {cable!r}")
        Anatomy(**{**anatomy, "cable_range_m": tuple(cable)})
    except (TypeError, ValueError, InvalidInputError) as exc:
        raise damaged("scene.anatomy", anatomy, exc) from None
    if "arm" in scene:
        try:
            arm_model(scene["arm"])
        except (TypeError, InvalidInputError) as exc:
            raise damaged("scene.arm", scene["arm"], exc) from None
    for key in ("T_flange_cdmbase", "T_base_cup", "T_base_ref"):
        if key in scene:
            try:
                T = np.asarray(scene[key], dtype=np.float64)
            except (TypeError, ValueError):
                T = np.zeros(0)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise damaged(f"scene.{key}", scene[key], "a pose is a finite 4x4 matrix")
    cdm = meta["controller_calibration"]["cdm"]
    try:
        if not isinstance(cdm, dict):
            raise TypeError("the CDM parameter file's content, a JSON object")
        CDMParameters.from_dict(cdm)
    except (TypeError, ValueError, KeyError, InvalidInputError) as exc:
        raise damaged("controller_calibration.cdm", cdm, exc) from None


@dataclass(frozen=True)
class RunLog:
    """A run directory read back: ``meta``, ``waypoints_mm`` (N, 3) and ``ticks`` by column."""

    directory: Path
    meta: dict[str, Any]
    waypoints_mm: FloatArray
    ticks: dict[str, NDArray[Any]]
    label: str = ""  # how reports name the run (default: the directory's name)

    @property
    def name(self) -> str:
        """The run's name in reports: its label, or its directory's name."""
        return self.label or self.directory.name

    @classmethod
    def read(cls, directory: str | Path) -> RunLog:
        """Read a run directory (also one whose run was interrupted); damage is a clear error."""
        d = Path(directory)
        meta_file = d / "meta.json"
        if not meta_file.is_file():
            raise InvalidInputError(f"{d} is not a tandem run directory: it has no meta.json")
        meta = _read_json(meta_file)
        if not isinstance(meta, dict) or meta.get("format") not in READABLE_FORMATS:
            got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
            raise InvalidInputError(
                f"{meta_file}: format must be one of {', '.join(READABLE_FORMATS)}; got {got!r}"
            )
        wp = _read_waypoints(d / "waypoints.csv")
        ticks = _read_ticks(d / "ticks.csv")
        _warn_if_cut_short(d / "ticks.csv", meta, ticks)
        return cls(d, meta, wp, ticks)

    def __len__(self) -> int:
        return len(self.ticks["time_s"])

    def check_recorded(self, what: str, *, joints: bool = False) -> None:
        """Refuse a log with nothing to ``what`` (report, replay): no ticks at all.

        Also one whose meta.json lacks what the readers use (the path, the scene, the CDM).

        A run always logs a closing tick, so an empty table is a damaged one. With ``joints``,
        also a log none of whose ticks recorded the joints (a run stopped before its first
        reading has only its closing tick: it can be reported, not replayed).
        """
        _check_meta(self.directory / "meta.json", self.meta)
        missing = [c for c in _READ_COLUMNS if c not in self.ticks]
        if missing:
            raise InvalidInputError(
                f"{self.directory / 'ticks.csv'} is damaged: its header lacks the column"
                f"{'s' if len(missing) > 1 else ''} {', '.join(missing)}"
            )
        if not np.all(np.isfinite(self.waypoints_mm)):
            raise InvalidInputError(
                f"{self.directory / 'waypoints.csv'} is damaged: a waypoint is not finite"
            )
        if not len(self):
            raise InvalidInputError(f"{self.directory} has no ticks to {what}")
        times = np.asarray(self.ticks["time_s"], dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(times))
        if bad.size:  # a tick's time is always a number: the rows are damaged
            raise InvalidInputError(
                f"{self.directory / 'ticks.csv'} is damaged: time_s is {float(times[bad[0]])!r} on line "
                f"{int(bad[0]) + 2}" + (f" ({bad.size} rows)" if bad.size > 1 else "")
            )
        for prefix in ("marker", "tip", "true_tip", "goal"):
            self.xyz(prefix)  # (three columns or none)
        if joints and "arm" not in self.meta["scene"]:
            raise InvalidInputError(
                f"{self.directory / 'meta.json'} is damaged: it has no 'scene.arm', the arm to "
                f"draw: nothing to {what}"
            )
        if joints and not np.all(np.isfinite(self.q()), axis=1).any():
            raise InvalidInputError(
                f"{self.directory}: no tick recorded the joints (q is nan in every row of "
                f"ticks.csv): nothing to {what}"
            )

    def xyz(self, prefix: str) -> FloatArray:
        """(T, 3) columns ``{prefix}_x_mm`` … ``{prefix}_z_mm`` (NaN when the log lacks them).

        Raises:
            InvalidInputError: the log has some of the three, not all (a damaged table).

        """
        names = [f"{prefix}_{a}_mm" for a in _XYZ]
        present = [n in self.ticks for n in names]
        if not any(present):
            return np.full((len(self), 3), np.nan)
        if not all(present):
            lacking = ", ".join(n for n, p in zip(names, present, strict=True) if not p)
            raise InvalidInputError(
                f"{self.directory / 'ticks.csv'} is damaged: its header lacks {lacking} (the "
                f"other columns of {prefix}_x_mm, _y_mm, _z_mm are there)"
            )
        return np.column_stack([self.ticks[n] for n in names]).astype(np.float64)

    def column(self, name: str) -> FloatArray:
        """A numeric column (NaN when the log lacks it)."""
        if name not in self.ticks:
            return np.full(len(self), np.nan)
        return np.asarray(self.ticks[name], dtype=np.float64)

    def tracked_errors(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The tracked-error samples (:mod:`tandem.analysis.tracking`): time [s], marker [mm], error [mm]."""
        t = self.ticks["time_s"].astype(np.float64)
        if not len(t):
            return np.zeros(0), np.zeros((0, 3)), np.zeros(0)
        m = self.xyz("marker")
        started = self.ticks["goal_index"].astype(np.float64) >= 1
        visible = np.all(np.isfinite(m), axis=1)
        if "frame" in self.ticks:
            frame = self.ticks["frame"].astype(np.float64)
            frames = np.where(np.isfinite(frame), frame, -1.0).astype(np.int64)
        else:  # tandem-run-v1 did not log the frame number: a new frame changes the reading
            frames = np.cumsum(np.concatenate([[True], np.any(m[1:] != m[:-1], axis=1)]))
        keep = tracked_sample_mask(frames, visible, started)
        if not keep.any():
            return np.zeros(0), np.zeros((0, 3)), np.zeros(0)
        return t[keep], m[keep], distance_to_polyline(m[keep], self.waypoints_mm)

    def q(self) -> FloatArray:
        """(T, 7) joints [rad] and cable [m]."""
        cols = [self.ticks[f"q{i}_rad"] for i in range(1, 7)] + [self.ticks["cable_mm"] / 1e3]
        return np.column_stack(cols).astype(np.float64)


def _read_waypoints(path: Path) -> FloatArray:
    from tandem.io.csvfile import read_numeric_csv

    values, _ = read_numeric_csv(path, ("x_mm", "y_mm", "z_mm"), what="run waypoints")
    return values


def _read_ticks(path: Path) -> dict[str, NDArray[Any]]:
    try:
        with open(path, newline="", encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise InvalidInputError(f"cannot read {path}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise InvalidInputError(f"{path} is not a readable CSV file: {exc}") from None
    if not text.endswith("\n") and "\n" in text:
        # Every row the writer writes ends its line: one that does not is torn (a kill, a full
        # disk), however many fields it has; its last value may be cut short ("12" of "125").
        text = text[: text.rindex("\n") + 1]
    header = text.split("\n", 1)[0].rstrip("\r").split(",")
    twice = sorted({name for name in header if header.count(name) > 1})
    if twice:  # (one of the two would silently win)
        raise InvalidInputError(f"{path} is damaged: its header names {', '.join(twice)} twice")
    _warn_damaged_rows(path, text)
    fast = _arrow_ticks(text) if _use_arrow(text) else _plain_ticks(text)
    ticks = fast if fast is not None else _csv_ticks(path, text)
    t = np.asarray(ticks["time_s"], dtype=np.float64)
    if np.any(np.diff(t[np.isfinite(t)]) < 0.0):
        warnings.warn(
            f"{path}: time_s goes back between rows (was the file edited or reordered?); its "
            "figures are of the rows as they stand",
            DamagedLogWarning,
            stacklevel=3,
        )
    return ticks


def _warn_if_cut_short(path: Path, meta: dict[str, Any], ticks: dict[str, Any]) -> None:
    """Warn when the table holds fewer control ticks than the finished run's results count.

    The results count the ticks the controller stepped (``ticks``, or the statuses' sum); the
    table has one row for each, and one more for a stop no tick's verdict carried.
    """
    results = meta.get("results")
    if meta.get("status") == "running" or not isinstance(results, dict):
        return
    counted = results.get("ticks")
    statuses = results.get("statuses")
    if not isinstance(counted, int) and isinstance(statuses, dict):
        counted = sum(v for v in statuses.values() if isinstance(v, int))
    rows = len(next(iter(ticks.values()), ()))
    if isinstance(counted, int) and 0 < rows < counted:  # no row at all is refused where read
        warnings.warn(
            f"{path}: {rows} rows, but meta.json's results count {counted} ticks: the table is "
            "cut short (copied or written in part?); its figures are of the rows it holds, "
            "Table I is meta.json's",
            DamagedLogWarning,
            stacklevel=3,
        )


class DamagedLogWarning(UserWarning):
    """A run log has rows with the wrong number of fields before its last (they are skipped)."""


def _warn_damaged_rows(path: Path, text: str) -> None:
    """Warn of rows of the wrong width before the last line (a torn last line is a crash's)."""
    if '"' in text:  # quoted fields may hold commas: the readers judge those rows themselves
        return
    lines = text.rstrip("\n").split("\n")
    width = lines[0].count(",")
    bad = [i + 2 for i, line in enumerate(lines[1:-1]) if line.count(",") != width]
    if bad:
        shown = ", ".join(map(str, bad[:5])) + (", …" if len(bad) > 5 else "")
        warnings.warn(
            f"{path}: {len(bad)} damaged row(s) skipped (line {shown}: not "
            f"{width + 1} fields: was the file edited?)",
            DamagedLogWarning,
            stacklevel=3,
        )


#: A table this long (characters, about 8,000 ticks) is parsed by Arrow's CSV reader, which
#: takes a twentieth of numpy's time but half a second to import the first time.
ARROW_MIN_CHARS = 2_000_000


def _use_arrow(text: str) -> bool:
    return len(text) >= ARROW_MIN_CHARS or "pyarrow.csv" in sys.modules


def _arrow_ticks(text: str) -> dict[str, NDArray[Any]] | None:
    """:func:`_plain_ticks` by ``pyarrow.csv`` (the same columns, values and dtypes), or None.

    Every numeric column is read as float64 (``nan`` as NaN, an empty field refused), the text
    columns as strings (empty ones kept), and a row with the wrong number of fields is dropped,
    as both other readers drop it. Anything else unusual leaves the file to :func:`_csv_ticks`.
    """
    if '"' in text or "\r" in text or "nan(" in text:  # Arrow reads 'nan(123)', the others refuse
        return None
    header = text[: text.find("\n")].split(",")
    if len(header) < 2 or any(c not in header for c in ("time_s", "goal_index", "status")):
        return None
    if len(set(header)) != len(header):
        return None
    import pyarrow as pa
    import pyarrow.csv as pacsv

    types = {n: pa.string() if n in TEXT_COLUMNS else pa.float64() for n in header}
    try:
        table = pacsv.read_csv(
            io.BytesIO(text.encode()),
            read_options=pacsv.ReadOptions(use_threads=False),
            parse_options=pacsv.ParseOptions(invalid_row_handler=lambda row: "skip"),
            convert_options=pacsv.ConvertOptions(
                column_types=types,
                null_values=["nan"],
                strings_can_be_null=False,
                quoted_strings_can_be_null=False,
            ),
        )
    except (pa.ArrowInvalid, ValueError):
        return None
    if table.num_rows == 0 or table.column_names != header:
        return None
    ticks: dict[str, NDArray[Any]] = {}
    for name in header:
        column = table.column(name)
        if name in TEXT_COLUMNS:
            ticks[name] = np.array(column.to_pylist(), dtype=object)
        else:
            ticks[name] = np.array(column.to_numpy(), dtype=np.float64)  # writeable, as numpy's
    return ticks


def _plain_ticks(text: str) -> dict[str, NDArray[Any]] | None:
    """The columns of a plain table (as the writer writes it) parsed by numpy, or None.

    None (anything unusual: quotes, carriage returns, a header without the key columns, no
    rows, a value numpy does not parse) leaves the file to :func:`_csv_ticks`, which reads
    everything the csv module reads and names what is wrong.
    """
    if '"' in text or "\r" in text:
        return None
    lines = text.split("\n")
    header = lines[0].split(",")
    n = len(header)
    if n < 2 or any(c not in header for c in ("time_s", "goal_index", "status")):
        return None
    rows = [line for line in lines[1:] if line.count(",") == n - 1]  # a torn last line is dropped
    if not rows:
        return None
    numeric = [j for j, name in enumerate(header) if name not in TEXT_COLUMNS]
    try:
        values = np.loadtxt(
            rows, delimiter=",", usecols=numeric, dtype=np.float64, comments=None, ndmin=2
        )
    except ValueError:
        return None
    columns = np.ascontiguousarray(values.T)
    fields = [row.split(",") for row in rows] if len(numeric) < n else []
    ticks: dict[str, NDArray[Any]] = {}
    k = 0
    for j, name in enumerate(header):
        if name in TEXT_COLUMNS:
            ticks[name] = np.array([r[j] for r in fields], dtype=object)
        else:
            ticks[name] = columns[k]
            k += 1
    return ticks


def _csv_ticks(path: Path, text: str) -> dict[str, NDArray[Any]]:
    """The columns of any table the csv module reads; a clear error for a damaged one."""
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader)
    except StopIteration:
        raise InvalidInputError(f"{path} is empty: it has no header line") from None
    except csv.Error as exc:
        raise InvalidInputError(f"{path} is not a readable CSV file: {exc}") from None
    missing = [c for c in ("time_s", "goal_index", "status") if c not in header]
    if missing:
        raise InvalidInputError(f"{path}: header lacks the columns {', '.join(missing)}")
    try:
        rows = [r for r in reader if len(r) == len(header)]  # a torn last line is dropped
    except csv.Error as exc:
        raise InvalidInputError(f"{path} is not a readable CSV file: {exc}") from None
    ticks: dict[str, NDArray[Any]] = {}
    for j, name in enumerate(header):
        col = [r[j] for r in rows]
        if name in TEXT_COLUMNS:
            ticks[name] = np.array(col, dtype=object)
            continue
        try:
            ticks[name] = np.array(col, dtype=np.float64)
        except ValueError:
            bad = next(i for i, v in enumerate(col) if not is_number(v))
            raise InvalidInputError(
                f"{path} line {bad + 2}: column {name} must be a number; got {col[bad]!r}"
            ) from None
    return ticks


#: How deep below a given folder run directories are looked for (runs/paper/trial-01-...: 2).
RUN_SEARCH_DEPTH = 3


def run_directories(paths: list[str | Path]) -> Iterator[Path]:
    """Run directories among ``paths`` (each a run directory or a folder holding them), sorted.

    A folder's run directories are its children's, or where it has none, those found up to
    :data:`RUN_SEARCH_DEPTH` levels down (a folder of ``tandem experiment --out`` folders).
    A run named twice (the same folder given twice, or inside a folder also given) is given once.
    """
    seen: set[Path] = set()
    for d in _run_directories(paths):
        key = d.resolve()
        if key not in seen:
            seen.add(key)
            yield d


def _run_directories(paths: list[str | Path]) -> Iterator[Path]:
    for p in map(Path, paths):
        if (p / "meta.json").is_file():
            yield p
        elif p.is_dir():
            found: list[Path] = []
            for depth in range(1, RUN_SEARCH_DEPTH + 1):  # every depth: runs beside campaigns
                pattern = "/".join(["*"] * depth + ["meta.json"])
                found += sorted(
                    m.parent
                    for m in p.glob(pattern)
                    if m.is_file() and not any(m.parent.is_relative_to(r) for r in found)
                )
            if not found:
                sweep = (
                    f"; it is a sweep's folder, whose trials keep no run logs: its page is "
                    f"{p / 'sweep.html'} (each trial's record in trials/ holds its whole run "
                    "configuration, which tandem run repeats with a log)"
                    if (p / "sweep.json").is_file()
                    else ""
                )
                raise InvalidInputError(
                    f"{p} holds no tandem run directory (no meta.json up to {RUN_SEARCH_DEPTH} "
                    f"levels down){sweep}"
                )
            yield from found
        else:
            what = (
                "does not exist" if not p.exists() else "is not a run directory or a folder of them"
            )
            raise InvalidInputError(f"{p} {what}")


def unique_names(directories: Sequence[Path]) -> list[str]:
    """A name per run directory: its own, or with as many parent folders as tell it apart."""
    parts = [d.resolve().parts for d in directories]
    names = []
    for mine in parts:
        k = 1
        while k < len(mine) and sum(p[-k:] == mine[-k:] for p in parts) > 1:
            k += 1
        names.append("/".join(mine[-k:]))
    return names
