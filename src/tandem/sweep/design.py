"""The sweep file (``tandem sweep --config SWEEP.toml``) and the trials it stands for.

A sweep is a design over run-configuration keys, crossed with paths and seeds::

    base = "sim.toml"                 # optional run configuration (relative to this file)
    paths = ["paper1", "short.csv"]   # built-in names or CSV files (relative to this file)
    seeds = {start = 0, count = 3}    # or a list: [0, 1, 2]
    design = "grid"                   # grid: every combination; random: `samples` draws
    samples = 20                      # random only: how many parameter points
    random_seed = 0                   # random only: the seed of the draws

    [parameters]                      # any run-configuration key, dotted
    "sim.truth.backlash_mm" = [0.0, 0.4, 0.8]                   # values (grid) / choices (random)
    "sim.tracker.noise_rms_mm" = {low = 0.1, high = 1.0, log = true}  # random: (log-)uniform
    "fixtures.rcm_planes" = {low = 8, high = 32, integer = true}      # random: integers

Trials are the parameter points (the grid's product, or the random draws) × paths × seeds, in
that order; every path and seed sees the same points. Each trial's whole run configuration is
built and checked here, before anything runs, so that a typo in a key or a value out of range
fails at once and names the key. A trial's id is a hash of that configuration, of what the
files it reads say (a path CSV's waypoints, a CDM model's and calibration files' JSON content:
:func:`content_digest`) and of the scorer's version: a rerun of the same sweep finds the trials
it has already finished, and reruns those whose files' values, or whose scoring rules, have
changed.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    field_validator,
    model_validator,
)

from tandem._validate import MAX_SEED
from tandem.config import ConfigError, RunConfig, load_config
from tandem.config.devices import Section
from tandem.config.loading import (
    apply_overrides,
    files_read,
    override_leaves,
    override_without_effect,
    read_toml,
    refuse_conflicting,
    resolve_paths,
    validate,
    warn_unread_tables,
)
from tandem.config.model import (
    CalibrationSection,
    ControllerSection,
    NoEffectWarning,
    SimCalibrationSection,
)
from tandem.errors import InvalidInputError
from tandem.sweep.exceptions import SweepError

__all__ = [
    "MAX_TRIALS",
    "Parameter",
    "SeedRange",
    "Sweep",
    "SweepFile",
    "TrialSpec",
    "load_sweep",
    "plan_sweep",
    "toml_literal",
    "trial_id",
]

#: The most trials one sweep file may stand for (a guard against a runaway grid).
MAX_TRIALS = 100_000
#: Keys of a parameter's table: a ``{low, high}`` range, or ``{values = [...]}``.
_RANGE_KEYS = frozenset({"low", "high", "log", "integer", "values"})
#: Keys a sweep may not vary, and what to use instead.
_RESERVED = {
    "run.path": "list the paths in `paths = [...]`",
    "run.seed": "list the seeds in `seeds = [...]` or `seeds = {start, count}`",
    "devices": "sweeps run on the simulator's devices",
    "igtl": "sweeps do not stream to 3D Slicer",
    "teleop": "sweeps run path-following experiments, not teleoperation",
}
#: Of those, the keys a ``--set`` may not name either (run.path and run.seed: see plan_sweep).
_NOT_SET = ("devices", "igtl", "teleop")


#: A whole number or a flag as written (no "5" for 5, no "yes" or 1 for true), as run.seed is.
_StrictInt = Annotated[int, Strict()]
_StrictBool = Annotated[bool, Strict()]

#: Pydantic error types that only say a union's other member did not match.
_UNION_MISMATCH = frozenset({"list_type", "model_type", "model_attributes_type", "dict_type"})
#: What a union key takes, where neither of its members matched.
_UNION_HINTS = {"seeds": "give a list of seeds, e.g. [0, 1], or a range {start = 0, count = 2}"}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _same(value: Any) -> Any:
    """``value`` with its numbers as floats (bools kept), for telling repeated values apart."""
    if isinstance(value, bool) or not isinstance(value, int | float | list | dict):
        return value
    if isinstance(value, list):
        return [_same(v) for v in value]
    if isinstance(value, dict):
        return {k: _same(v) for k, v in value.items()}
    return float(value)


class Parameter(_Model):
    """One swept key: a list of ``values``, or a range ``low``..``high`` (random designs)."""

    values: tuple[Any, ...] | None = None
    low: float | None = None
    high: float | None = None
    log: _StrictBool = False
    integer: _StrictBool = False

    @model_validator(mode="after")
    def _one_kind(self) -> Parameter:
        if self.values is not None:
            if self.low is not None or self.high is not None or self.log or self.integer:
                raise ValueError("give a list of values or a range {low, high}, not both")
            if not self.values:
                raise ValueError("the list of values is empty")
            # 1 and 1.0 are the same setting (a float key reads both as 1.0): compared as numbers.
            seen = [json.dumps(_same(v), sort_keys=True, default=str) for v in self.values]
            twice = sorted({s for s in seen if seen.count(s) > 1})
            if twice:
                raise ValueError(f"the value {twice[0]} is listed twice")
            return self
        if self.low is None or self.high is None:
            raise ValueError("a range needs both low and high, e.g. {low = 0.1, high = 1.0}")
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            raise ValueError("low and high must be finite numbers")
        if self.high <= self.low:
            raise ValueError(f"high ({self.high:g}) must be above low ({self.low:g})")
        if self.log and self.low <= 0:
            raise ValueError(f"log = true needs low > 0; got low = {self.low:g}")
        if self.integer and math.ceil(self.low) > math.floor(self.high):
            raise ValueError(f"no integer lies in {self.low:g}..{self.high:g}")
        if self.integer and math.ceil(self.low) == math.floor(self.high):
            # Every draw would be that one value: "has no effect" blamed the key, not the range.
            raise ValueError(
                f"integer = true draws whole numbers, and only {math.ceil(self.low)} lies in "
                f"{self.low:g}..{self.high:g}: every trial would get it; widen the range, or "
                "leave integer out"
            )
        return self

    @property
    def is_range(self) -> bool:
        """Whether this is a ``{low, high}`` range (else a list of values)."""
        return self.values is None

    def _bounds(self) -> tuple[float, float]:
        if self.low is None or self.high is None:  # pragma: no cover - the validator refuses it
            raise SweepError("a range needs both low and high")
        return self.low, self.high

    def leaves(self, key: str) -> set[str]:
        """The settings this parameter's values set: ``key``, or the keys inside its tables."""
        if self.values is None:
            return {key}
        out: set[str] = set()
        for value in self.values:
            out |= _leaves(key, value)
        return out

    def corners(self) -> list[Any]:
        """The values worth checking on their own: every listed value, or both ends of the range."""
        if self.values is not None:
            return list(self.values)
        lo, hi = self._bounds()
        if self.integer:
            return [math.ceil(lo), math.floor(hi)]
        return [lo, hi]

    def inside(self) -> list[float]:
        """Draws of a range of real numbers to check beside its ends (where they are new values).

        The draws nearest each end, and one between that is no whole number. A setting may be
        allowed at a range's ends but not inside it (a play of 0, or at least 0.001 mm; an
        integer's range without ``integer``): checked with the ends, a refusal is the range's,
        said before anything is drawn, whatever the seed.
        """
        if self.values is not None or self.integer:
            return []
        lo, hi = self._bounds()
        near = [math.nextafter(lo, hi), lo + (hi - lo) * _INNER, math.nextafter(hi, lo)]
        return [v for v in dict.fromkeys(map(self._rounded, near)) if v not in (lo, hi)]

    def _rounded(self, x: float) -> float:
        """A draw ``x`` as the table gives it: 6 significant digits, within the range."""
        lo, hi = self._bounds()
        return min(max(float(f"{x:.6g}"), lo), hi)  # (rounding may leave it: the end, then)

    def draw(self, rng: np.random.Generator) -> Any:
        """One random value: a uniform choice, or uniform (log-uniform with ``log``) in the range."""
        if self.values is not None:
            return self.values[int(rng.integers(len(self.values)))]
        lo, hi = self._bounds()
        if self.integer:
            lo_i, hi_i = math.ceil(lo), math.floor(hi)
            if not self.log:
                return int(rng.integers(lo_i, hi_i + 1))
            # log-uniform over the integers' cells (lo_i >= 1: log needs low > 0)
            x = math.exp(rng.uniform(math.log(lo_i - 0.5), math.log(hi_i + 0.5)))
            return int(min(max(round(x), lo_i), hi_i))
        x = math.exp(rng.uniform(math.log(lo), math.log(hi))) if self.log else rng.uniform(lo, hi)
        return self._rounded(x)  # 6 significant digits: readable tables, exact round trips


#: Where between a range's ends :meth:`Parameter.inside` checks a draw (irrational: no whole
#: number or round value between whole-numbered ends).
_INNER = (3.0 - math.sqrt(5.0)) / 2.0


class SeedRange(_Model):
    """``seeds = {start, count}``: the seeds start, start + 1, ... (count of them)."""

    start: _StrictInt = Field(0, ge=0, le=MAX_SEED)
    count: _StrictInt = Field(ge=1)

    def seeds(self) -> list[int]:
        """The seeds."""
        return list(range(self.start, self.start + self.count))


class SweepFile(_Model):
    """The tables of a sweep file, checked (see the module docstring for the format)."""

    base: str | None = Field(None, description="a run configuration (TOML), relative to this file")
    paths: list[str] | None = Field(
        None, min_length=1, description="built-in paths or CSV files (default: the base's path)"
    )
    seeds: list[_StrictInt] | SeedRange = Field(
        default_factory=lambda: [0], description="default: the base configuration's run.seed"
    )
    design: Literal["grid", "random"] = "grid"
    samples: _StrictInt | None = Field(
        None, ge=1, description="random designs: the parameter points"
    )
    random_seed: _StrictInt = Field(
        0, ge=0, le=MAX_SEED, description="random designs: the seed of the draws"
    )
    parameters: dict[str, Parameter] = Field(default_factory=dict)

    @field_validator("parameters", mode="before")
    @classmethod
    def _flatten(cls, value: Any) -> Any:
        if not isinstance(value, dict):
            return value
        return _flatten_parameters(value, "")

    @field_validator("seeds", mode="after")
    @classmethod
    def _seeds(cls, value: list[int] | SeedRange) -> list[int] | SeedRange:
        if isinstance(value, list):
            if not value:
                raise ValueError("give at least one seed")
            bad = [s for s in value if not 0 <= s <= MAX_SEED]
            if bad:
                raise ValueError(f"seeds must be in 0..{MAX_SEED} (2^63 - 1); got {bad[0]}")
            if len(set(value)) != len(value):
                raise ValueError("a seed is listed twice")
        elif value.start + value.count - 1 > MAX_SEED:
            raise ValueError(
                f"the last seed, {value.start} + {value.count} - 1, is above {MAX_SEED} (2^63 - 1)"
            )
        return value

    @model_validator(mode="after")
    def _consistent(self) -> SweepFile:
        ranges = [k for k, p in self.parameters.items() if p.is_range]
        if self.design == "grid":
            if ranges:
                raise ValueError(
                    f"parameters.{ranges[0]} is a range {{low, high}}; a grid needs a list of "
                    "values (or set design = 'random' and samples = N)"
                )
            if self.samples is not None:
                raise ValueError("samples is for design = 'random'; a grid runs every combination")
            if "random_seed" in self.model_fields_set:
                raise ValueError(
                    "random_seed is for design = 'random' (the seed of its draws); a grid draws "
                    "nothing (the trials' own seeds are seeds = ...)"
                )
        elif self.samples is None:
            raise ValueError("design = 'random' needs samples = N (the parameter points to draw)")
        leaves = {key: param.leaves(key) for key, param in self.parameters.items()}
        for key, set_here in leaves.items():
            for reserved, hint in _RESERVED.items():
                if key == reserved or key.startswith(reserved + "."):
                    raise ValueError(f"parameters.{key} cannot be swept: {hint}")
                hit = next((leaf for leaf in set_here if overlap(leaf, reserved)), None)
                if hit is not None:  # a table that sets it: run = [{seed = 1}]
                    raise ValueError(f"parameters.{key} sets {hit}, which cannot be swept: {hint}")
        keys = list(self.parameters)
        for i, a in enumerate(keys):
            for b in keys[i + 1 :]:
                both = next((x for x in leaves[a] for y in leaves[b] if overlap(x, y)), None)
                if both is not None:
                    raise ValueError(
                        f"parameters.{a} and parameters.{b} both set {both}: one trial's value "
                        "would silently replace the other's; sweep one of them"
                    )
        return self

    def seed_list(self) -> list[int]:
        """The seeds, as a list."""
        return self.seeds.seeds() if isinstance(self.seeds, SeedRange) else list(self.seeds)


def _leaves(key: str, value: Any) -> set[str]:
    """The dotted keys a value set at ``key`` sets: a table's own keys, recursively."""
    if not isinstance(value, dict):
        return {key}
    out: set[str] = set()
    for k, v in value.items():
        out |= _leaves(f"{key}.{k}", v)
    return out


def overlap(a: str, b: str) -> bool:
    """Whether dotted keys ``a`` and ``b`` name the same setting, or one a table of the other."""
    return a == b or a.startswith(b + ".") or b.startswith(a + ".")


def _flatten_parameters(table: dict[str, Any], prefix: str) -> dict[str, Any]:
    """``{"sim": {"truth": {"backlash_mm": [..]}}}`` (TOML dotted keys) → ``{"sim.truth.backlash_mm": ..}``."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}.{k.strip()}" if prefix else k.strip()
        if isinstance(v, dict) and not set(v) & _RANGE_KEYS:
            found = _flatten_parameters(v, key)
        elif isinstance(v, list):
            found = {key: {"values": v}}
        elif isinstance(v, dict):
            found = {key: v}
        else:
            raise ValueError(
                f"parameters.{key} = {v!r}: give a list of values or a range {{low, high}}; "
                "a constant belongs in the base configuration or --set"
            )
        twice = next((name for name in found if name in out), None)
        if twice is not None:  # TOML keeps "a.b" (quoted), a.b (dotted) and [a] b apart
            raise ValueError(
                f"{twice} is given twice, written in two ways (a quoted key, a "
                "dotted key, a table or spaces around the name): one list would silently "
                "replace the other; give it once"
            )
        out.update(found)
    return out


@dataclass(frozen=True)
class TrialSpec:
    """One trial: what it runs (the whole run configuration) and what it is called."""

    trial_id: str
    index: int
    path: str  # as the sweep file names it
    seed: int
    parameters: dict[str, Any]  # the swept keys' values
    config: dict[str, Any] = field(repr=False)  # the run configuration (JSON), checked
    #: The swept keys this trial does not read (the static Jacobian's adaptive keys, ...): its
    #: record holds their values as planned, which its results say nothing about.
    unread: tuple[str, ...] = ()

    def set_items(self) -> list[str]:
        """The ``--set KEY=VALUE`` items of this trial (``tandem run`` reproduces it with them)."""
        items = _items(self.parameters)
        return [
            *items,
            f"run.path={toml_literal(self.config['run']['path'])}",
            f"run.seed={self.seed}",
        ]


@dataclass(frozen=True)
class Sweep:
    """A checked sweep: its file, the swept keys (in file order) and the trials (in run order)."""

    source: Path
    file: SweepFile
    parameters: tuple[str, ...]
    trials: tuple[TrialSpec, ...]
    # Trials that repeat an earlier one (run once): a random draw again, or a point that differs
    # only in keys that change nothing it runs (effective_config).
    duplicates: int = 0
    overrides: tuple[str, ...] = ()  # the command's --set items (every trial has them)

    @property
    def name(self) -> str:
        """The sweep's name (the file's stem)."""
        return self.source.stem


def toml_literal(value: Any) -> str:
    """``value`` as a TOML literal (the right-hand side of ``--set KEY=VALUE``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    if isinstance(value, dict):
        return (
            "{"
            + ", ".join(f"{json.dumps(str(k))} = {toml_literal(v)}" for k, v in value.items())
            + "}"
        )
    raise SweepError(f"the value {value!r} ({type(value).__name__}) cannot be a run setting")


def unread_keys(config: RunConfig) -> set[str]:
    """The dotted keys :func:`effective_config` puts at their defaults: the trial reads none.

    (``auto`` tracking, which it resolves, is read: it chooses the mode.)
    """
    keys = {f"calibration.{k}" for k in config.unused_calibration_keys() if k != "cdm"}
    if config.calibration.source != "simulated":
        keys |= {f"sim.calibration.{k}" for k in SimCalibrationSection.model_fields}
    if config.controller.jacobian == "static":
        keys |= {f"controller.{k}" for k in ADAPTIVE_ONLY}
    if config.controller.path_tracking:
        keys.add("controller.kd")
    return keys


def effective_config(config: RunConfig) -> RunConfig:
    """``config`` with the keys that change nothing its trial runs at their defaults.

    Those of ``calibration`` that its ``calibration.source`` ignores, and ``sim.calibration``'s
    unless the source is ``simulated``; ``calibration.cdm`` whatever the source (a simulated
    calibration's controller does not get it, but the simulator's true CDM and the built-in
    paths are made from it). Of the controller's, as
    :func:`~tandem.config.build.settings_in_effect` leaves them out: the tracking mode as
    ``auto`` chooses it, the adaptive Jacobian's keys with the static one, and ``kd`` with path
    tracking. A trial's id is that of its effective configuration: a sweep that crosses the
    source with ``calibration.seed``, or the Jacobian with ``controller.tracking`` or
    ``controller.tracker_noise_mm``, runs each trial once, not once per such value (the same
    trial, which counted twice in the table). ``config`` itself when nothing changes.
    """
    unread = unread_keys(config)
    update: dict[str, Any] = {}
    calibration = _under(unread, "calibration")
    if calibration:
        default = CalibrationSection()
        update["calibration"] = config.calibration.model_copy(
            update={k: getattr(default, k) for k in calibration}
        )
    if _under(unread, "sim.calibration") and config.sim.calibration != SimCalibrationSection():
        update["sim"] = config.sim.model_copy(update={"calibration": SimCalibrationSection()})
    controller = _controller_in_effect(config.controller, _under(unread, "controller"))
    if controller != config.controller:
        update["controller"] = controller
    return config.model_copy(update=update) if update else config


def _under(keys: set[str], table: str) -> list[str]:
    """The names of ``keys`` (dotted) that are ``table``'s own (``calibration.seed``: ``seed``)."""
    return sorted(k[len(table) + 1 :] for k in keys if k.startswith(table + "."))


def _controller_in_effect(c: ControllerSection, unread: list[str]) -> ControllerSection:
    """``c`` with its ``unread`` keys at their defaults, ``auto`` tracking resolved."""
    default = ControllerSection()
    update: dict[str, Any] = {"tracking": "path" if c.path_tracking else "waypoint"}
    update |= {k: getattr(default, k) for k in unread}
    return c.model_copy(update=update)


#: The controller's keys only the adaptive Jacobian reads.
ADAPTIVE_ONLY = ("tracker_noise_mm", "max_play_mm")


def trial_id(config: RunConfig, inputs: dict[str, str] | None = None) -> str:
    """A stable id of a trial: 16 hex digits of the SHA-256 of its configuration and inputs.

    ``inputs``: the digests of the files it reads (:func:`input_digests`), keyed by the setting
    that names each. A file's digest stands for its name: a sweep folder moved or renamed, or a
    copy of its files, keeps its trials' ids (an unreadable file's name is kept: two of them are
    two trials, each failing with its own name). The scorer's version
    (:data:`~tandem.sim.scoring.SCORING_VERSION`) is hashed too: records scored by other rules
    are not reused.
    """
    from tandem.sim.scoring import SCORING_VERSION

    dumped = config.model_dump(mode="json")
    for key, digest in (inputs or {}).items():
        if digest != UNREADABLE:
            table, name = key.split(".")
            dumped[table][name] = "file"
    record = {
        "config": dumped,
        "inputs": inputs or {},
        "scoring": SCORING_VERSION,
    }
    text = json.dumps(record, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def input_digests(config: RunConfig, cache: dict[str, str] | None = None) -> dict[str, str]:
    """Per configuration key naming a file the trial reads, a SHA-256 of what the file says.

    The path CSV, the CDM model and, with ``calibration.source = "files"``, the hand-eye and
    pivot results. Built-in names (``paper1``, ``standin``) read no file. ``cache`` holds digests
    by file name (a sweep reads each file once). See :func:`content_digest`: a file written
    again with the same values (a blank line, a comment, another layout) keeps its trials' ids.
    """
    named = files_read(config)
    keys = ["run.path", "calibration.cdm"]
    if config.calibration.source == "files":
        keys += ["calibration.handeye", "calibration.pivot"]
    files = {k: named.get(k) for k in keys}
    memo = {} if cache is None else cache
    out: dict[str, str] = {}
    for key, name in files.items():
        if name is None:
            continue
        if name not in memo:
            memo[name] = content_digest(name, waypoints=key == "run.path")
        out[key] = memo[name]
    return out


#: :func:`content_digest` of a file that cannot be read.
UNREADABLE = "unreadable"


def content_digest(name: str | Path, *, waypoints: bool = False) -> str:
    """SHA-256 of what a file says: a path file's waypoints as read, a JSON file's content.

    ``waypoints``: ``name`` is a path CSV; its digest is that of the (N, 3) waypoints in metres
    (float64), so rows written ``1.0`` or ``1.00``, comments and blank lines change nothing. A
    JSON file's is that of its canonical form (keys sorted, no spaces). A file neither reads as
    is digested byte for byte, and one that cannot be read is ``"unreadable"`` (the trial's own
    check names the file and the error).
    """
    try:
        data = Path(name).read_bytes()
    except OSError:
        return UNREADABLE
    if waypoints:
        from tandem.sim.paths import load_path_csv

        try:
            points = np.ascontiguousarray(load_path_csv(name), dtype="<f8")
        except (InvalidInputError, OSError, ValueError):
            pass
        else:
            return hashlib.sha256(
                f"waypoints {points.shape}".encode() + points.tobytes()
            ).hexdigest()
    try:
        value = json.loads(data.decode("utf-8"))  # as tandem's loaders read it (no BOM, UTF-8)
    except (ValueError, RecursionError):  # (UnicodeDecodeError is a ValueError)
        return hashlib.sha256(b"bytes " + data).hexdigest()
    text = json.dumps(value, sort_keys=True, separators=(",", ":"))  # ASCII, with \u escapes
    return hashlib.sha256(b"json " + text.encode("ascii")).hexdigest()


def _format(exc: ValidationError, source: str) -> str:
    lines = []
    errors = exc.errors()
    tops = [e["loc"][:1] for e in errors]
    for e in errors:
        top = e["loc"][:1]
        if e["type"] in _UNION_MISMATCH and tops.count(top) > 1:
            if all(x["type"] in _UNION_MISMATCH for x in errors if x["loc"][:1] == top):
                # Neither member matched (``seeds = 3``): say what the key takes.
                name = str(top[0])
                hint = _UNION_HINTS.get(name, "of the wrong type")
                lines.append(f"{name} = {e.get('input')!r}: {hint}")
            continue  # the other member of a union (``seeds``: a list or a table) says more
        loc = [str(p) for p in e["loc"] if p not in ("list[int]", "SeedRange")]
        key = ".".join(loc) or "(the whole file)"
        msg = str(e["msg"]).removeprefix("Value error, ")
        value = e.get("input")
        if e["type"] == "extra_forbidden":
            msg = "unknown key (known: " + ", ".join(_known_keys(loc)) + ")"
        if not loc:
            lines.append(msg)
        else:
            shown = "" if isinstance(value, dict) else f" = {value!r}"
            lines.append(f"{key}{shown}: {msg}")
    return f"{source}: " + "; ".join(dict.fromkeys(lines))


def _known_keys(loc: list[str]) -> list[str]:
    if len(loc) >= 2 and loc[0] == "parameters":
        return sorted(Parameter.model_fields)
    if loc and loc[0] == "seeds":
        return sorted(SeedRange.model_fields)
    return sorted(SweepFile.model_fields)


def load_sweep(path: str | Path, overrides: Sequence[str] = ()) -> Sweep:
    """Read and check a sweep file; ``overrides`` (``--set KEY=VALUE``) apply to every trial.

    Raises:
        SweepError: the file, a key or a value is not valid (nothing has run).

    """
    p = Path(path)
    try:
        raw = read_toml(p)
    except ConfigError as exc:
        raise SweepError(str(exc).replace("config", "sweep file", 1)) from None
    run_tables = sorted(set(raw) & set(RunConfig.model_fields) - set(SweepFile.model_fields))
    if run_tables and "paths" not in raw:  # (a sweep file holds neither)
        raise SweepError(
            f"{p} is a run configuration (it has {', '.join(f'[{t}]' for t in run_tables)}), not a "
            "sweep file: a sweep file lists paths = [...] and [parameters]; name this one in it "
            f"as base = {toml_literal(str(p))} (see examples/sweep-small.toml)"
        )
    try:
        file = SweepFile.model_validate(raw)
    except ValidationError as exc:
        raise SweepError(_format(exc, str(p))) from None
    return plan_sweep(file, source=p, overrides=overrides)


def plan_sweep(file: SweepFile, *, source: Path, overrides: Sequence[str] = ()) -> Sweep:
    """The trials of a checked sweep file; ``source`` is its path (relative names start there)."""
    folder = source.resolve().parent
    label = str(source)
    base_path = _file(folder, file.base, "base") if file.base is not None else None
    swept = set(file.parameters)
    try:
        refuse_conflicting([(f"--set {item}", item) for item in overrides])
    except ConfigError as exc:
        raise SweepError(str(exc)) from None
    swept_leaves = {k: file.parameters[k].leaves(k) for k in swept}
    for item in overrides:
        set_here = set(override_leaves(item))  # a table sets its own keys only
        for taken in ("run.seed", *(["run.path"] if file.paths else [])):
            if any(overlap(leaf, taken) for leaf in set_here):
                raise SweepError(
                    f"--set {item}: a sweep's trials take {taken} from {label}'s "
                    f"{'seeds' if taken == 'run.seed' else 'paths'} list; set it there"
                )
        clash = next(
            (k for k, ls in swept_leaves.items() for x in set_here for y in ls if overlap(x, y)),
            None,
        )
        if clash is not None:
            raise SweepError(
                f"--set {item}: {clash} is swept in {label} [parameters]; set it in one place"
            )
        why = override_without_effect([item], {table: _RESERVED[table] for table in _NOT_SET})
        if why is not None:
            raise SweepError(f"--set {why}")
    base, base_raw = _base(base_path, overrides, label)
    # The base's [igtl] and [teleop] are dropped (a base may be a lab's run file): said so.
    warn_unread_tables(base, {t: _RESERVED[t] for t in ("igtl", "teleop")}, "tandem sweep", 3)
    paths = [_path(folder, p) for p in (file.paths or [base.run.path])]
    resolved = [str(Path(where).resolve()) if where != name else name for name, where in paths]
    twice = [paths[i][0] for i, r in enumerate(resolved) if r in resolved[:i]]
    if twice:
        raise SweepError(f"{label}: paths: {twice[0]!r} is listed twice (the same path)")
    from tandem.sim.paths import BUILTIN_PATHS

    digests: dict[str, str] = {}  # by file name: each file read once (input_digests)
    said = {}
    for name, where in paths:
        if name not in BUILTIN_PATHS:
            said[name] = digests[where] = content_digest(where, waypoints=True)
    first: dict[str, str] = {}
    for name, digest in said.items():  # (a trial's id is its path's content, not its name)
        if digest != UNREADABLE and first.setdefault(digest, name) != name:
            raise SweepError(
                f"{label}: paths: {name!r} holds the same waypoints as {first[digest]!r} (the "
                "same trials twice); list one of them"
            )
    keys = tuple(file.parameters)
    for key, param in file.parameters.items():  # each key and value on its own: a clear message
        for value in param.corners():
            _check_value(base_raw, key, value, f"{label} [parameters]", folder)
        for value in param.inside():
            try:
                _check_value(base_raw, key, value, f"{label} [parameters]", folder)
            except SweepError as exc:
                hint = (
                    "; for whole numbers, add integer = true to the range"
                    if "integer" in str(exc)
                    else ""
                )
                raise SweepError(
                    f"{exc} (a value that a draw of {key} = {{low = {param.low!r}, high = "
                    f"{param.high!r}}} may take: the range holds values the setting refuses; "
                    f"start and end it where every value is allowed{hint})"
                ) from None
    # The base's own seed where the file lists none (as its path where the file lists none).
    seeds = file.seed_list() if "seeds" in file.model_fields_set else [base.run.seed]
    n_points = (
        file.samples
        if file.design == "random" and file.samples is not None
        else math.prod(len(p.values or ()) for p in file.parameters.values())
    )
    total = n_points * len(paths) * len(seeds)
    if total > MAX_TRIALS:  # before anything is drawn: samples = 1e8 took 18 GB
        raise SweepError(
            f"{label}: {total} trials ({n_points} points x {len(paths)} paths x {len(seeds)} "
            f"seeds) is more than {MAX_TRIALS}; split the sweep"
        )
    points = _points(file)
    trials: list[TrialSpec] = []
    seen: dict[str, str] = {}  # trial id -> the point that gave it first
    seen_written: dict[str, str] = {}  # the same, of the trials as written (unread keys too)
    duplicates = 0
    checked: dict[tuple[Any, ...], str | None] = {}
    unread: dict[str, tuple[Any, set[str]] | None] = {}  # see _note_unread
    errors: list[list[str]] = [[] for _ in paths]  # per entry of paths, per trial
    for point, (entry, (name, resolved)), seed in itertools.product(
        points, enumerate(paths), seeds
    ):
        items = _items(point)
        items += [f"run.path={toml_literal(resolved)}", f"run.seed={seed}"]
        shown = ", ".join(f"{k} = {v!r}" for k, v in point.items()) or "no parameters"
        cfg = _config(base_raw, items, f"{label} trial ({shown}; path {name}, seed {seed})", folder)
        _note_unread(cfg, unread)
        error = _path_error(cfg, checked)
        if error is not None:
            errors[entry].append(f"({shown}; seed {seed}): {error}")
        written = trial_id(cfg, input_digests(cfg, digests))
        if file.design == "grid" and written in seen_written:  # none of a grid's may vanish
            raise SweepError(
                f"{label} [parameters]: ({shown}) gives the same trial as "
                f"({seen_written[written]}) (path {name}, seed {seed}): the same settings "
                "written twice; list each once"
            )
        seen_written.setdefault(written, shown)
        used = effective_config(cfg)
        tid = written if used is cfg else trial_id(used, input_digests(used, digests))
        if tid in seen:
            duplicates += 1  # a draw again, or another value of a key its source does not read
            continue
        seen[tid] = shown
        config = cfg.model_dump(mode="json")
        unread_here = unread_keys(cfg)
        ignored = tuple(
            k for k in point if (leaves := _leaves(k, point[k])) <= unread_here and leaves
        )
        trials.append(TrialSpec(tid, len(trials), name, seed, dict(point), config, ignored))
    # One configuration is refused for a calibration key its source does not read (load_config);
    # a sweep, when no trial's source reads it: it may cross calibration.source with the key.
    key, never = next(((k, v) for k, v in unread.items() if v is not None), ("", None))
    if never is not None:
        value, sources = never
        raise SweepError(
            f"{label}: {key} = {value!r} has no effect in any trial: it is set only "
            f"where calibration.source is {' or '.join(map(repr, sorted(sources)))}, which does "
            "not read it; remove it, or set (or sweep) calibration.source"
        )
    _refuse_keys_without_effect(file, label, base_raw, folder, points, paths[0][1], seeds[0])
    _refuse_overrides_without_effect(
        file, overrides, base_path, base_raw, label, folder, points, paths[0][1], seeds[0]
    )
    # A path no trial can run is a bad file, refused now; one that only some settings cannot
    # reach is a result, and those trials run (and are recorded as failed, with the reason).
    bad = [k for k in range(len(paths)) if len(errors[k]) == len(points) * len(seeds)]
    if bad:
        others = ", ".join(paths[k][0] for k in bad[1:])
        raise SweepError(
            f"{label}: no trial of path {paths[bad[0]][0]} can run (nothing ran): "
            f"{errors[bad[0]][0]}" + (f"; nor of paths {others}" if others else "")
        )
    return Sweep(source, file, keys, tuple(trials), duplicates, tuple(overrides))


#: The most settings of the other keys at which a swept key is tried for an effect.
EFFECT_POINTS = 32


def _contexts(file: SweepFile, key: str, points: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The other keys' settings at which ``key``'s values are tried for an effect.

    A grid's: every combination of the other keys' values where there are at most
    :data:`EFFECT_POINTS` (so a key refused has no effect in any trial), else that many: ones
    that give each of their values once (their first EFFECT_POINTS) and others spread over the
    grid (its first points share its first keys' first values: ``controller.jacobian =
    ["static", ...]`` first, its static points alone). A random design's: its first points'
    (each drawn alike).
    """
    others = [k for k in file.parameters if k != key]
    if file.design != "grid":
        out: list[dict[str, Any]] = []
        for point in points:
            context = {k: point[k] for k in others}
            if context not in out:
                out.append(context)
            if len(out) == EFFECT_POINTS:
                break
        return out
    lists = [file.parameters[k].values or () for k in others]
    shape = [len(v) for v in lists]
    total = math.prod(shape)
    if total <= EFFECT_POINTS:
        picked = list(range(total))
    else:
        # Each value of each other key once (the j-th combination takes value j mod its count;
        # a key of more values than EFFECT_POINTS, its first ones) ...
        picked = [
            int(np.ravel_multi_index([j % n for n in shape], shape))
            for j in range(min(max(shape), EFFECT_POINTS))
        ]
        # ... then combinations spread evenly over the grid.
        for i in np.linspace(0, total - 1, EFFECT_POINTS).round().astype(int):
            if len(picked) >= EFFECT_POINTS:
                break
            if int(i) not in picked:
                picked.append(int(i))
    return [
        {k: v[i] for k, v, i in zip(others, lists, np.unravel_index(c, shape), strict=True)}
        for c in picked
    ]


def _base(
    base_path: Path | None, overrides: Sequence[str], label: str
) -> tuple[RunConfig, dict[str, Any]]:
    """The base configuration with the ``--set`` items, and its raw table for the trials."""
    try:  # calibration keys that a trial's source does not read: checked over the trials
        base = load_config(base_path, overrides, check_unused=False)
    except ConfigError as exc:
        raise SweepError(f"{label}: base: {exc}") from None
    base = resolve_paths(base, Path.cwd())  # --set file names are the current folder's
    raw = base.model_dump(mode="python")
    raw["devices"] = {}  # the simulator's devices, whatever the base names
    raw["igtl"] = {**raw["igtl"], "port": None}
    return base, raw


def _refuse_overrides_without_effect(
    file: SweepFile,
    overrides: Sequence[str],
    base_path: Path | None,
    base_raw: dict[str, Any],
    label: str,
    folder: Path,
    points: list[dict[str, Any]],
    path: str,
    seed: int,
) -> None:
    """Refuse a ``--set`` item that changes no trial's settings in effect (as a swept key).

    Each is tried at the swept keys' settings of :func:`_contexts` (each value of each key, and
    others spread over the design): the trials with and without it, in
    :func:`~tandem.config.build.settings_in_effect`. Else it would only change the trials' ids,
    and a rerun would run the same trials again.
    """
    from tandem.config.build import settings_in_effect

    fixed = [f"run.path={toml_literal(path)}", f"run.seed={seed}"]

    def differs(items: list[str], unset: dict[str, Any]) -> bool:
        with warnings.catch_warnings():  # (a trial's own warnings are its run's)
            warnings.simplefilter("ignore")
            try:
                a, b = (_config(raw, items, label, folder) for raw in (unset, base_raw))
            except SweepError:  # no trial without it: it has an effect
                return True
        return settings_in_effect(a) != settings_in_effect(b)

    # The swept keys' settings tried: every value of each, and more spread over the design.
    tried = _contexts(file, "", points) if file.parameters else [{}]
    for item in overrides:
        with warnings.catch_warnings():  # (the base's warnings were said with the base)
            warnings.simplefilter("ignore")
            try:
                unset = _base(base_path, [o for o in overrides if o is not item], label)[1]
            except SweepError:  # the others are no configuration without it: it has an effect
                continue
        if unset == base_raw:  # the value the base has already: the same trials, the same ids
            continue
        if not any(differs([*_items(p), *fixed], unset) for p in tried):
            raise SweepError(
                f"--set {item} has no effect in these trials: they run the same settings "
                "without it (an adaptive Jacobian's key with the static one, controller.kd with "
                "path tracking, ...); remove it, or set (or sweep) what it depends on"
            )


def _items(point: dict[str, Any]) -> list[str]:
    """A point's settings as ``--set`` items."""
    return [f"{k}={toml_literal(v)}" for k, v in point.items()]


def _refuse_keys_without_effect(
    file: SweepFile,
    label: str,
    base_raw: dict[str, Any],
    folder: Path,
    points: list[dict[str, Any]],
    path: str,
    seed: int,
) -> None:
    """Refuse a swept key none of whose values changes what a trial runs with.

    Each key's values (a range's bounds) are tried at the other keys' settings of
    :func:`_contexts`; where none gives trials that differ in
    :func:`~tandem.config.build.settings_in_effect`, the key's trials would all be the same
    (``controller.tracker_noise_mm`` with the static Jacobian): refused, as a duplicate point.
    A combination the configuration refuses (a random design's bound beside another key's
    draw) is no trial, and is passed over.
    """
    from tandem.config.build import settings_in_effect

    fixed = [f"run.path={toml_literal(path)}", f"run.seed={seed}"]
    for key, param in file.parameters.items():
        values = param.corners()
        if len(values) < 2:
            continue
        compared = differs = False  # (compared: two of its values side by side somewhere)
        for context in _contexts(file, key, points):
            seen = []
            for value in values:
                tried = {k: value if k == key else context[k] for k in file.parameters}
                items = _items(tried) + fixed
                with warnings.catch_warnings():  # (a trial's own warnings are its run's)
                    warnings.simplefilter("ignore")
                    try:
                        cfg = _config(base_raw, items, label, folder)
                    except SweepError:
                        continue
                    seen.append(settings_in_effect(cfg))
                if len(set(seen)) > 1:
                    break
            compared = compared or len(seen) > 1
            differs = len(set(seen)) > 1
            if differs:
                break
        if compared and not differs:
            raise SweepError(
                f"{label} [parameters]: {key} has no effect in these trials: every value of it "
                f"({', '.join(map(repr, values))}) runs the same settings, all else equal (an "
                "adaptive Jacobian's key with the static one, controller.kd with path "
                "tracking, ...); remove it, or sweep what it depends on"
            )


def _note_unread(cfg: RunConfig, unread: dict[str, tuple[Any, set[str]] | None]) -> None:
    """Note the calibration keys a trial sets, in ``unread`` (dotted names).

    Per key: None once a trial's calibration.source reads it; until then its first value and
    the sources that ignored it. The ``sim.calibration`` keys are read by ``simulated`` alone.
    """
    unused = [f"calibration.{k}" for k in cfg.unused_calibration_keys()]
    if cfg.calibration.source != "simulated":
        unused += [f"sim.calibration.{k}" for k in SimCalibrationSection.model_fields]
    sections: tuple[tuple[str, Section, Section], ...] = (
        ("calibration", cfg.calibration, CalibrationSection()),
        ("sim.calibration", cfg.sim.calibration, SimCalibrationSection()),
    )
    for prefix, section, default in sections:
        for name in type(section).model_fields:
            key, value = f"{prefix}.{name}", getattr(section, name)
            if value == getattr(default, name) or (key in unread and unread[key] is None):
                continue
            if key not in unused:
                unread[key] = None
            else:
                first, sources = unread.get(key) or (value, set())
                unread[key] = (first, {*sources, cfg.calibration.source})


def _path_error(cfg: RunConfig, checked: dict[tuple[Any, ...], str | None]) -> str | None:
    """Why the trial cannot follow its path, as the trial will say; or None.

    Malformed, unreachable, or a CDM model that does not cover the cable range: the check a
    trial makes before it moves (the file, every waypoint and segment in the workspace of its
    fixtures and CDM model), made here once per path, model, workspace and waypoint tolerance,
    with the trial's warning of a path that lies within that tolerance of its first waypoint.
    """
    from tandem.config.build import anatomy_for, load_cdm, step_settings
    from tandem.sim.campaign import resolve_path
    from tandem.sim.paths import warn_if_within_tolerance

    anatomy = anatomy_for(cfg)  # the workspace: what reachability depends on, and nothing else
    tolerance_m = step_settings(cfg).waypoint_tolerance_m  # and a too short path, on this
    key = (cfg.run.path, cfg.calibration.cdm, anatomy, tolerance_m)
    if key not in checked:
        try:
            name, points = resolve_path(cfg.run.path, load_cdm(cfg), anatomy)
            checked[key] = None
        except InvalidInputError as exc:
            checked[key] = str(exc)
        else:
            warn_if_within_tolerance(points, tolerance_m, name)
    return checked[key]


def _check_value(base_raw: dict[str, Any], key: str, value: Any, source: str, folder: Path) -> None:
    """Refuse a swept key's value that the configuration refuses on its own."""
    with warnings.catch_warnings():  # (no trial: its settings' warnings are the trials')
        warnings.simplefilter("ignore", NoEffectWarning)
        _config(base_raw, [f"{key}={toml_literal(value)}"], source, folder)


def _config(base_raw: dict[str, Any], items: list[str], source: str, folder: Path) -> RunConfig:
    try:
        raw = apply_overrides(base_raw, items)
    except ConfigError as exc:  # the items are the sweep file's, not the command's --set
        raise SweepError(f"{source}: {str(exc).removeprefix('--set ')}") from None
    try:
        cfg = validate(raw, source)
    except ConfigError as exc:
        raise SweepError(str(exc)) from None
    return resolve_paths(cfg, folder)


def _points(file: SweepFile) -> list[dict[str, Any]]:
    params = file.parameters
    if file.design == "grid":
        lists = [params[k].values or () for k in params]
        return [dict(zip(params, combo, strict=True)) for combo in itertools.product(*lists)]
    assert file.samples is not None
    rng = np.random.default_rng(file.random_seed)
    order = sorted(params)  # draws do not depend on the order of the keys in the file
    points = []
    for _ in range(file.samples):
        drawn = {k: params[k].draw(rng) for k in order}
        points.append({k: drawn[k] for k in params})
    return points


def _file(folder: Path, name: str, key: str) -> Path:
    p = Path(name).expanduser()
    p = p if p.is_absolute() else folder / p
    if not p.is_file():
        raise SweepError(f"{key} = {name!r}: no such file ({p})")
    return p


def _path(folder: Path, name: str) -> tuple[str, str]:
    from tandem.sim.campaign import warn_if_shadowed
    from tandem.sim.paths import BUILTIN_PATHS

    if name in BUILTIN_PATHS:
        warn_if_shadowed(name, folder / name, stacklevel=4)
        return name, name
    p = Path(name).expanduser()
    p = p if p.is_absolute() else folder / p
    if not p.is_file():
        why = "is a directory" if p.is_dir() else "does not exist"  # ("" names the folder)
        raise SweepError(
            f"paths: {name!r} is neither a built-in path ({', '.join(BUILTIN_PATHS)}) nor a file "
            f"({p} {why})"
        )
    return name, str(p)
