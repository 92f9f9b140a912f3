"""Reading a run configuration: TOML file, ``--set KEY=VALUE`` overrides, and clear errors.

Every error names the key, the value and what is allowed (a typo in a key gets a "did you mean"),
and is a :class:`ConfigError` (exit code 2 on the command line, before anything moves).
"""

from __future__ import annotations

import difflib
import math
import tomllib
import types
import typing
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from tandem.config.model import RunConfig
from tandem.errors import InvalidInputError


class ConfigError(InvalidInputError):
    """The run configuration is not valid; the message says which key and why."""


def _section_models(annotation: Any) -> list[type[BaseModel]]:
    """The model classes an annotation may hold (through Optional, unions and Annotated)."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _section_models(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        out: list[type[BaseModel]] = []
        for arg in typing.get_args(annotation):
            out += _section_models(arg)
        return out
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return []


def _walk(loc: Sequence[int | str]) -> tuple[list[str], list[type[BaseModel]]]:
    """The key path of an error location (union tags dropped) and the models at its end."""
    keys: list[str] = []
    models: list[type[BaseModel]] = [RunConfig]
    for index in loc:
        if isinstance(index, int) and keys:  # an item of a list: key[i]
            keys[-1] += f"[{index}]"
            models = []
            continue
        part = str(index)
        fields = {name: f for m in models for name, f in m.model_fields.items()}
        if part in fields:
            keys.append(part)
            models = _section_models(fields[part].annotation)
            continue
        tagged = [m for m in models if _tag(m) == part]
        if tagged:
            models = tagged
            continue
        keys.append(part)
        models = []
    return keys, models


def _all_keys(model: type[BaseModel], prefix: str = "") -> list[str]:
    """Every dotted key of ``model``'s tables (each kind of a device table once)."""
    out: list[str] = []
    for name, f in model.model_fields.items():
        key = f"{prefix}{name}"
        sections = _section_models(f.annotation)
        if not sections:
            out.append(key)
        for section in sections:
            out += [k for k in _all_keys(section, key + ".") if k not in out]
    return out


def _tag(model: type[BaseModel]) -> str | None:
    field = model.model_fields.get("kind")
    if field is None:
        return None
    args = typing.get_args(field.annotation)
    return str(args[0]) if args else None


def _where(keys: Sequence[str]) -> str:
    """A table's dotted name (``the top level`` for none)."""
    return ".".join(keys) or "the top level"


def _kinds_with(loc: Sequence[int | str], name: str) -> list[str]:
    """The other ``kind`` values of the table at ``loc`` whose tables have the key ``name``.

    ``loc`` ends in the tag of the kind given (``("devices", "arm", "sim")``); empty where the
    table is no union by kind.
    """
    if len(loc) < 2:
        return []
    variants = _walk(loc[:-1])[1]
    if not any(_tag(m) == loc[-1] for m in variants):
        return []
    return [t for m in variants if name in m.model_fields and (t := _tag(m)) is not None]


def _describe(error: Any) -> str:
    loc = error["loc"]
    kind = error["type"]
    keys, _ = _walk(loc)
    key = ".".join(keys) or "(the whole file)"
    if kind == "extra_forbidden":
        parent, models = _walk(loc[:-1])
        known = sorted({name for m in models for name in m.model_fields})
        close = difflib.get_close_matches(keys[-1], known, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        elsewhere = [k for k in _all_keys(RunConfig) if k.rsplit(".", 1)[-1] == keys[-1]]
        kinds = _kinds_with(loc[:-1], keys[-1])
        if kinds and not close:  # a key of another kind of this table (devices.arm.host)
            hint = (
                f"; {keys[-1]} is a key of {_where(parent)} with kind = "
                f"{' or '.join(map(repr, kinds))}"
            )
        elif elsewhere and not close:  # a key of another table (run.cable_max_mm)
            hint = f"; it is a key of another table: {' or '.join(elsewhere)}"
        return f"unknown key {key} (known keys in {_where(parent)}: {', '.join(known)}){hint}"
    if kind in ("union_tag_invalid", "union_tag_not_found"):  # a table's ``kind``
        _, models = _walk(loc)
        tags = ", ".join(repr(t) for t in (_tag(m) for m in models) if t is not None)
        value = error.get("input")
        if kind == "union_tag_not_found" or not isinstance(value, dict):
            return f"{key}.kind is missing: set it to one of {tags}"
        return f"{key}.kind = {value.get('kind')!r} is not a known kind; use one of {tags}"
    message = str(error["msg"]).removeprefix("Value error, ")
    if kind in ("value_error", "assertion_error") and not keys:
        return message
    value = error.get("input")
    shown = "" if isinstance(value, dict) else f" = {value!r}"
    return f"{key}{shown}: {message}"


def format_validation_error(exc: ValidationError, source: str) -> str:
    """One line per problem, each naming the key, the value and what is allowed."""
    lines = [_describe(e) for e in exc.errors()]
    return f"{source}: " + "; ".join(lines)


class _Overflow(float):
    """A TOML number beyond a float's range (``1e400``): inf, shown as written."""

    text = ""

    def __repr__(self) -> str:
        return f"{self.text} (beyond a float's range: read as {float(self)!r})"


def _toml_float(text: str) -> float:
    """TOML's float, remembering the text of one that overflows to inf."""
    value = float(text)
    if math.isinf(value) and "inf" not in text.lower():
        big = _Overflow(value)
        big.text = text
        return big
    return value


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"a.b=value"`` → (["a", "b"], value); the value is read as TOML (else as a string).

    What TOML does not read but a shell user means as a number or a flag is taken so: ``.5``
    and ``1.`` as numbers, ``True``/``False`` as booleans.
    """
    if "=" not in item:
        raise ConfigError(f"--set takes KEY=VALUE (e.g. controller.kp=0.6); got {item!r}")
    key, text = item.split("=", 1)
    keys = [k.strip() for k in key.strip().split(".")]
    if not all(keys):
        raise ConfigError(f"--set key {key!r} is not a dotted key such as controller.kp")
    try:
        value = tomllib.loads(f"v = {text.strip()}", parse_float=_toml_float)["v"]
    except tomllib.TOMLDecodeError:
        value = _loose_scalar(text.strip())
    return keys, value


def _loose_scalar(text: str) -> Any:
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        number = float(text)
    except ValueError:
        return text
    return number if math.isfinite(number) else text  # nan/inf stay words: refused by name


def flatten_keys(value: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` → ``{"a.b": 1}``: each leaf of nested tables under its dotted key."""
    if not isinstance(value, dict):
        return {prefix: value}
    out: dict[str, Any] = {}
    for k, v in value.items():
        out.update(flatten_keys(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def override_leaves(item: str) -> dict[str, Any]:
    """The dotted keys a ``KEY=VALUE`` item sets, with their values (a table: each of its keys)."""
    keys, value = parse_override(item)
    return flatten_keys(value, ".".join(keys))


def refuse_conflicting(items: Sequence[tuple[str, str]]) -> None:
    """Refuse two ``(source, KEY=VALUE)`` items that set one key to different values.

    ``source`` names where an item came from (``--controller paper``, ``--set …``): neither of
    two such items would silently win.
    """
    seen: dict[str, tuple[str, Any]] = {}
    for source, item in items:
        for key, value in override_leaves(item).items():
            if key in seen and seen[key][1] != value:
                raise ConfigError(
                    f"{seen[key][0]} and {source} set {key} differently; give only one of them"
                )
            seen.setdefault(key, (source, value))


def apply_overrides(raw: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A copy of ``raw`` with every ``--set KEY=VALUE`` written into it.

    A table value is merged into the table it names (``--set controller={kp=0.5}`` changes
    ``controller.kp`` and keeps the table's other keys), as each of its keys set on its own.
    """
    out = _copy(raw)
    for item in overrides:
        for dotted, leaf in override_leaves(item).items():
            path = dotted.split(".")
            node = out
            for k in path[:-1]:
                child = node.setdefault(k, {})
                if not isinstance(child, dict):
                    raise ConfigError(f"--set {item}: {k} is a value, not a table")
                node = child
            node[path[-1]] = leaf
    return out


def _copy(raw: dict[str, Any]) -> dict[str, Any]:
    return {k: _copy(v) if isinstance(v, dict) else v for k, v in raw.items()}


def read_toml(path: str | Path) -> dict[str, Any]:
    """The tables of a TOML file; unreadable or malformed files raise :class:`ConfigError`."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except IsADirectoryError:
        raise ConfigError(f"cannot read config {p}: it is a directory") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config {p}: {exc.strerror}") from None
    try:
        return tomllib.loads(data.decode("utf-8-sig"), parse_float=_toml_float)
    except UnicodeDecodeError:
        raise ConfigError(f"config {p} is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config {p} is not valid TOML: {exc}") from None


def validate(raw: dict[str, Any], source: str) -> RunConfig:
    """Check a raw configuration."""
    try:
        return RunConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


def _resolve(value: str | None, base: Path) -> str | None:
    if value is None:
        return None
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else base / p)


def resolve_paths(config: RunConfig, base: Path) -> RunConfig:
    """File names in the configuration, relative to ``base`` (the config file's folder)."""
    named = files_read(config)  # built-in names (paper1, standin, synthetic) are left alone
    cal = config.calibration
    keys = [k for k in ("handeye", "pivot", "cdm") if f"calibration.{k}" in named]
    updates: dict[str, Any] = {
        "calibration": cal.model_copy(update={k: _resolve(getattr(cal, k), base) for k in keys})
    }
    if "run.path" in named:
        updates["run"] = config.run.model_copy(update={"path": _resolve(config.run.path, base)})
    if "teleop.lesion" in named:
        lesion = _resolve(config.teleop.lesion, base)
        updates["teleop"] = config.teleop.model_copy(update={"lesion": lesion})
    devices: dict[str, Any] = {}
    tracker = config.devices.tracker
    if tracker.kind == "ndi":
        romfiles = [str(_resolve(r, base)) for r in tracker.romfiles]
        devices["tracker"] = tracker.model_copy(update={"romfiles": romfiles})
    cable = config.devices.cable
    if cable.kind == "epos" and cable.eds_file is not None:
        devices["cable"] = cable.model_copy(
            update={"eds_file": str(_resolve(cable.eds_file, base))}
        )
    if devices:
        updates["devices"] = config.devices.model_copy(update=devices)
    return config.model_copy(update=updates)


def files_read(config: RunConfig) -> dict[str, str]:
    """Per configuration key naming a file that a run reads, the file (built-in names left out)."""
    from tandem.sim.paths import BUILTIN_PATHS

    cal, lesion = config.calibration, config.teleop.lesion
    named = {
        "run.path": None if config.run.path in BUILTIN_PATHS else config.run.path,
        "calibration.cdm": None if cal.cdm == "standin" else cal.cdm,
        "calibration.handeye": cal.handeye,
        "calibration.pivot": cal.pivot,
        "teleop.lesion": None
        if lesion is None or lesion.strip().lower().startswith("synthetic")
        else lesion,
    }
    if config.devices.cable.kind == "epos":
        named["devices.cable.eds_file"] = config.devices.cable.eds_file
    if config.devices.tracker.kind == "ndi":
        named.update(
            {
                f"devices.tracker.romfiles[{i}]": r
                for i, r in enumerate(config.devices.tracker.romfiles)
            }
        )
    return {k: v for k, v in named.items() if v is not None}


def override_without_effect(items: Sequence[str], unused: Mapping[str, str]) -> str | None:
    """Why the first ``--set`` item of a key or table in ``unused`` (→ why) does nothing, or None."""
    for item in items:
        key = item.split("=", 1)[0].strip()
        for name in (key, key.split(".", 1)[0]):
            if name in unused:
                return f"{item}: it would have no effect: {unused[name]}"
    return None


def load_config(
    path: str | Path | None,
    overrides: Sequence[str | tuple[str, str]] = (),
    *,
    check_unused: bool = True,
) -> RunConfig:
    """The configuration of ``path`` (defaults when None) with the overrides applied.

    Each override is a ``--set`` item, or ``(as the user gave it, the item)`` for an option that
    stands for one (``("--tip-speed-mm-s 0.5", "controller.tip_speed_mm_s=0.5")``): a refusal
    names what the user gave. Relative file names in the file are taken from the file's folder;
    in overrides and without a file, from the current directory. ``check_unused``: refuse
    calibration keys that the configuration's calibration.source does not read (a sweep that
    varies the source checks its trials instead).
    """
    raw = read_toml(path) if path is not None else {}
    source = str(path) if path is not None else "the default configuration"
    if "paths" in raw and not set(raw) & set(RunConfig.model_fields):
        raise ConfigError(
            f"{source} is a sweep file (it has paths = [...]), not a run configuration: run it "
            f"with tandem sweep --config {path}"
        )
    if path is not None:
        config = resolve_paths(validate(raw, source), Path(path).resolve().parent)
        raw = config.model_dump(mode="python", exclude_unset=True)  # what the file set stays set
    if overrides:
        given = [(f"--set {o}", o) if isinstance(o, str) else o for o in overrides]
        source += " with " + " ".join(shown for shown, _ in given)
        raw = apply_overrides(raw, [item for _, item in given])
    config = validate(raw, source)
    unused = config.unused_calibration() if check_unused else None
    if unused is not None:
        raise ConfigError(f"{source}: {unused}")
    return config


class UnreadSettingWarning(UserWarning):
    """A configuration file's setting that the command does not read (it has no effect)."""


def warn_unread_tables(
    cfg: RunConfig, unused: Mapping[str, str], command: str, stacklevel: int = 2
) -> None:
    """Warn about each key of a table in ``unused`` (→ why) that ``cfg`` sets to a non-default.

    A configuration file may serve several commands (``tandem run`` streams ``[igtl]``); one
    that reaches a command which does not read it is said, not silently dropped.
    """
    from tandem.config.model import changed_keys

    default = RunConfig()
    for table, why in unused.items():
        for key in changed_keys(table, getattr(cfg, table), getattr(default, table)):
            warnings.warn(
                f"{key} has no effect in {command}: {why}", UnreadSettingWarning, stacklevel
            )
