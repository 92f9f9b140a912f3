"""What several commands share: run options, output paths checked before anything runs."""

from __future__ import annotations

import argparse
import json
import os
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from rich.console import Console
from rich.markup import escape

from tandem._validate import MAX_SEED
from tandem.cli.parser import OPTION_KEYS
from tandem.config.loading import UnreadSettingWarning
from tandem.config.model import IGTLSection, NoEffectWarning, changed_keys
from tandem.errors import InvalidInputError

if TYPE_CHECKING:
    from tandem.config.model import RunConfig

#: The built-in paths a ``--path`` names (tandem.sim.paths.BUILTIN_PATHS; a test keeps them
#: equal without importing the simulator for ``--help``).
BUILTIN_PATH_NAMES = (
    "paper1",
    "paper2",
    "wide1",
    "stress-cone",
    "stress-wall",
    "stress-cable",
)


def path_help(default: str) -> str:
    """The help of a ``--path`` option: the built-in names or a CSV file; ``default`` said last."""
    return (
        f"{', '.join(BUILTIN_PATH_NAMES)}, or a CSV file x_mm,y_mm,z_mm in the cup frame "
        f"(default: {default})"
    )


def _port_number(text: str, lowest: int, what: str) -> int:
    """``text`` as a port number in ``lowest``..65535, else an argparse error saying ``what``."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}; got {text!r}") from None
    if not lowest <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{what}; got {value}")
    return value


def port(text: str) -> int:
    """Argparse type: a TCP port, 0–65535 (0: any free port)."""
    return _port_number(text, 0, "a port must be in 0-65535")


def igtl_port(text: str) -> int:
    """Argparse type: the OpenIGTLink server's port, 1–65535 (3D Slicer connects to its number)."""
    return _port_number(
        text, 1, "the OpenIGTLink port must be in 1-65535 (3D Slicer connects to it by number)"
    )


def non_negative_int(text: str) -> int:
    """Argparse type: an integer >= 0 (seeds)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0; got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0; got {value}")
    if value > MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_SEED} (2^63 - 1); got {value}")
    return value


def add_json_option(p: argparse.ArgumentParser, what: str) -> None:
    """``--json FILE`` (``what`` says what it holds) and the ``--force`` that lets it replace a file."""
    p.add_argument("--json", dest="json_file", metavar="FILE", help=what)
    p.add_argument(
        "--force",
        action="store_true",
        help="overwrite the --json file if it exists already (default: refuse before anything "
        "runs; an --out directory is never overwritten)",
    )


def add_run_options(p: argparse.ArgumentParser, *, follows_paths: bool = True) -> None:
    """The options every run command takes (each is a config key; ``--set`` reaches any key).

    ``follows_paths=False`` (teleoperation) leaves out those of path following: --tracking and
    --tip-speed-mm-s (the operator's speed is capped by ``teleop.max_speed_mm_s``).
    """
    g = p.add_argument_group("controller and run settings")
    g.add_argument(
        "--controller",
        choices=("paper", "tandem"),
        help="paper: the paper's objective and fixtures only; tandem: plus the documented "
        "secondary objective (default: tandem) [controller.mode]",
    )
    g.add_argument(
        "--jacobian",
        choices=("static", "adaptive"),
        help="the CDM Jacobian: the fitted model (static, the paper's) or updated online from "
        "the tracker (adaptive) (default: static) [controller.jacobian]",
    )
    if follows_paths:
        g.add_argument(
            "--tracking",
            choices=("auto", "waypoint", "path"),
            help="follow the path by heading for the next waypoint (the paper's) or by tracking "
            "the path's closest point and tangent; auto: waypoint with the static Jacobian, path "
            "with the adaptive one (default: auto) [controller.tracking]",
        )
        g.add_argument(
            "--tip-speed-mm-s",
            type=float,
            metavar="V",
            help="tip speed limit in mm/s (default: 0.5, the paper's) [controller.tip_speed_mm_s]",
        )
    g.add_argument(
        "--cable-max-mm",
        type=float,
        metavar="L",
        help="top of the cable range in mm (default: 5, about 90 deg of bend) "
        "[fixtures.cable_max_mm]",
    )
    g.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set any configuration key, e.g. --set sim.truth.backlash_mm=0.2 (repeatable)",
    )


#: An option and the ``--set`` item it stands for: ``("--controller paper", "controller.mode=…")``.
OptionItem = tuple[str, str]


#: What ``tandem run`` does not read (``--set`` of it would have no effect).
RUN_UNUSED = {"teleop": "tandem run follows a path (tandem teleop reads it)"}
#: Configuration tables a simulated experiment (``experiment``, ``compare``) does not read.
EXPERIMENT_UNUSED = {
    "igtl": "experiments do not stream to 3D Slicer (tandem run and teleop do)",
    "teleop": "experiments follow paths (tandem teleop reads it)",
}


def refuse_unused_sets(
    items: Sequence[str], unused: Mapping[str, str], flag: str = "--set"
) -> None:
    """Refuse a ``--set`` of a table the command does not read (it would have no effect)."""
    from tandem.config.loading import override_without_effect

    why = override_without_effect(items, unused)
    if why is not None:
        raise InvalidInputError(f"{flag} {why}")


def refuse_path_with_paper(args: argparse.Namespace) -> None:
    """Refuse ``--path``, ``--trials`` or ``--set run.path`` beside ``--paper`` (no effect).

    ``--paper`` runs the paper's own paths and trials.
    """
    if not args.paper:
        return
    given = [f for f, v in (("--path", args.path), ("--trials", args.trials)) if v is not None]
    if "run.path" in set_keys(args.set):
        given.append("--set run.path")
    if given:
        raise InvalidInputError(
            "--paper runs the paper's own paths and trials; it cannot be combined with "
            + ", ".join(given)
        )


def warn_path_under_paper(cfg: RunConfig, command: str) -> None:
    """A configuration's ``run.path`` has no effect with ``--paper``: said, not dropped."""
    from tandem.config.model import RunSection

    if cfg.run.path != RunSection().path:
        warnings.warn(
            f"run.path = {cfg.run.path!r} has no effect in {command} --paper: it runs the "
            "paper's own paths, paper1 and paper2",
            UnreadSettingWarning,
            2,
        )


def run_overrides(args: argparse.Namespace, extra: Sequence[OptionItem] = ()) -> list[OptionItem]:
    """The run options (and ``extra``), then the user's own ``--set``: (as given, the item).

    Each is ``(what the user typed, the --set item it stands for)``, so that a refusal names
    the option given (``--tip-speed-mm-s nan``), not an item the user never wrote. Two of them
    that set one key differently (``--controller paper --set controller.mode=tandem``) are
    refused, naming both: neither would silently win.
    """
    options: list[OptionItem] = list(extra)
    for option, key in OPTION_KEYS.items():
        value = getattr(args, option[2:].replace("-", "_"), None)
        if value is not None:  # (a string as a TOML string; a number as itself, repr: no rounding)
            shown = value if isinstance(value, str) else repr(value)
            literal = f"'{value}'" if isinstance(value, str) else repr(value)
            options.append((f"{option} {shown}", f"{key}={literal}"))
    given = [*options, *((f"--set {item}", item) for item in args.set)]
    refuse_conflicting(given)
    return given


def path_seed_items(args: argparse.Namespace) -> list[OptionItem]:
    """``--path`` and ``--seed`` (where the command has them) as the keys they stand for."""
    items: list[OptionItem] = []
    path = getattr(args, "path", None)
    if path is not None and not path.strip():  # it once ran the default path, paper1, silently
        raise InvalidInputError(
            f"--path is empty ({path!r}); give {', '.join(BUILTIN_PATH_NAMES)} or a CSV file"
        )
    if path is not None:
        items.append((f"--path {args.path}", f"run.path={json.dumps(args.path)}"))
    if getattr(args, "seed", None) is not None:
        items.append((f"--seed {args.seed}", f"run.seed={args.seed}"))
    return items


def refuse_conflicting(items: Sequence[OptionItem]) -> None:
    """Refuse two command-line items that set one key to different values (naming both)."""
    from tandem.config.loading import refuse_conflicting as refuse

    refuse(items)


def set_keys(items: Sequence[str]) -> set[str]:
    """The dotted keys that ``--set`` items set (a table-valued item sets each of its leaves)."""
    from tandem.config.loading import override_leaves

    return {key for item in items for key in override_leaves(item)}


def _not_empty(value: str, flag: str, what: str) -> None:
    """An empty name (``--out ''``) would be the current directory: refused as empty."""
    if not value.strip():
        raise InvalidInputError(f"{flag} is empty ({value!r}); give {what}")


def refuse_force_alone(force: bool, **outputs: str | None) -> None:
    """Refuse ``--force`` without an output file to replace (``outputs``: option → value)."""
    if force and all(v is None for v in outputs.values()):
        names = " or ".join(f"--{k.replace('_', '-')}" for k in outputs)
        raise InvalidInputError(
            f"--force has no effect without {names}: it only lets {names} replace a file that "
            "exists; leave it out, or give the file"
        )


def output_file(
    value: str | None,
    flag: str,
    *,
    force: bool | None = None,
    reads: Mapping[str, str | Path | None] | None = None,
    outside: Mapping[str, str | None] | None = None,
) -> Path | None:
    """A file the command will write: its folder must exist and it must not be a folder.

    With ``force=False`` an existing file is refused (the command has a ``--force`` to replace
    it: a calibration result or a report is not overwritten by mistake); ``None`` replaces it.
    ``reads``: what the command reads, by the option or key that names it; the output may be
    none of them, ``--force`` or not (it would replace its own input). ``outside``: the new
    directories the command fills (``--out``), which the file may not lie in.
    """
    if value is None:
        return None
    _not_empty(value, flag, "a file name")
    p = Path(value)
    if p.is_dir():
        raise InvalidInputError(f"{flag} {value}: is a directory; give a file name")
    for option, folder in (outside or {}).items():
        if folder is not None and p.resolve().is_relative_to(Path(folder).resolve()):
            raise InvalidInputError(
                f"{flag} {value} lies inside {option} {folder}, a new directory the command "
                f"fills with its own files: give {flag} a file elsewhere"
            )
    for source, read in (reads or {}).items():
        if read is not None and _same_file(p, Path(read)):
            raise InvalidInputError(
                f"{flag} {value} is an input of this command ({source}); it would be overwritten: give "
                f"{flag} another file"
            )
    if force is False and p.exists():
        raise InvalidInputError(
            f"{flag} {value} exists already; give {flag} another file or --force to overwrite it"
        )
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        above = next((a for a in (parent, *parent.parents) if a.exists()), None)
        if above is not None and not above.is_dir():
            raise InvalidInputError(f"{flag} {value}: {above} is a file, not a folder")
        raise InvalidInputError(f"{flag} {value}: the folder {parent} does not exist")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise InvalidInputError(f"{flag} {value}: cannot write there (permission denied)")
    return p


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and a.samefile(b)
    except OSError:
        return False


def config_reads(config_file: str | None, cfg: RunConfig) -> dict[str, str | Path | None]:
    """What a run of ``cfg`` reads: the configuration file and the files it names."""
    from tandem.config.loading import files_read

    return {"--config": config_file, **files_read(cfg)}


#: The folders :func:`output_dir` created in this command (removed again if still empty when
#: the command is refused: :func:`remove_unused_output_dirs`).
_created: list[Path] = []


def output_dir(value: str | None, flag: str) -> Path | None:
    """A new or empty folder the command will fill; created now."""
    if value is None:
        return None
    _not_empty(value, flag, "a new directory")
    p = Path(value)
    made = not p.exists()
    if p.exists() and not p.is_dir():
        raise InvalidInputError(f"{flag} {value}: exists and is not a directory")
    if p.is_dir() and any(p.iterdir()):
        raise InvalidInputError(
            f"{flag} {value} is not empty; choose a new directory (runs are never mixed or "
            "overwritten)"
        )
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidInputError(f"{flag} {value}: cannot create it: {exc.strerror}") from None
    if made:
        _created.append(p)
    if not os.access(p, os.W_OK):
        raise InvalidInputError(f"{flag} {value}: cannot write there (permission denied)")
    return p


def forget_output_dirs() -> None:
    """A new command starts: the folders made before are not its own."""
    _created.clear()


def remove_unused_output_dirs() -> None:
    """Remove the folders this command created and left empty (a refusal after they were made)."""
    while _created:
        with suppress(OSError):  # not empty (something was written), or gone
            _created.pop().rmdir()


def add_igtl_options(p: argparse.ArgumentParser, what: str) -> None:
    """``--igtl PORT`` and ``--igtl-host`` (the ``[igtl]`` section of the configuration)."""
    p.add_argument(
        "--igtl", type=igtl_port, metavar="PORT", help=f"stream {what} to 3D Slicer (1-65535)"
    )
    p.add_argument(
        "--igtl-host",
        help="address the OpenIGTLink server binds; needs --igtl PORT or igtl.port "
        "(default 127.0.0.1)",
    )


def igtl_overrides(args: argparse.Namespace) -> list[OptionItem]:
    """The ``--set`` items ``--igtl`` and ``--igtl-host`` stand for, with their options."""
    out = []
    if args.igtl is not None:
        out.append((f"--igtl {args.igtl}", f"igtl.port={args.igtl}"))
    if args.igtl_host is not None:
        out.append((f"--igtl-host {args.igtl_host}", f"igtl.host={json.dumps(args.igtl_host)}"))
    return out


#: The live view's address unless ``--host`` and ``--port`` say otherwise.
VIEW_HOST, VIEW_PORT = "127.0.0.1", 8080


def add_view_address(p: argparse.ArgumentParser) -> None:
    """``--port`` and ``--host`` of a live view (given without the view, they are refused)."""
    p.add_argument(
        "--port", type=port, help=f"port of the live view (0-65535, default {VIEW_PORT})"
    )
    p.add_argument("--host", help=f"address of the live view (default {VIEW_HOST})")


def view_address(args: argparse.Namespace, view: bool) -> tuple[str, int]:
    """``(host, port)`` of the live view; ``--host`` or ``--port`` without a view is refused."""
    given = [f"--{k} {v}" for k, v in (("host", args.host), ("port", args.port)) if v is not None]
    if given and not view:
        one = len(given) == 1
        raise InvalidInputError(
            f"{' and '.join(given)} without a live view {'has' if one else 'have'} no effect; "
            f"add --view (or leave {'it' if one else 'them'} out)"
        )
    return args.host or VIEW_HOST, VIEW_PORT if args.port is None else args.port


def refuse_host_without_port(args: argparse.Namespace, cfg: RunConfig) -> None:
    """``--igtl-host`` streams nothing unless a port is set (``--igtl`` or ``igtl.port``).

    The configuration's ``igtl.host`` or ``igtl.rate_hz`` without a port is warned about (a
    run file may keep them beside a port commented out, as ``examples/sim.toml`` does).
    """
    if args.igtl_host is not None and cfg.igtl.port is None:
        raise InvalidInputError(
            f"--igtl-host {args.igtl_host} has no effect without a port: the stream is off; "
            "give --igtl PORT (or igtl.port in the configuration)"
        )
    if cfg.igtl.port is None:
        for key in changed_keys("igtl", cfg.igtl, IGTLSection()):
            warnings.warn(
                f"{key} has no effect without igtl.port: the stream is off (give --igtl PORT, "
                "or igtl.port in the configuration)",
                NoEffectWarning,
                stacklevel=2,
            )


def exit_status(summary: dict[str, Any]) -> int:
    """0 completed, 130 interrupted, 1 stopped (the commands' documented exit status).

    A simulated run that completed with a violation on the true geometry is 1 too (as
    ``tandem experiment``): the simulator saw what hardware could not.
    """
    if summary["status"] == "interrupted":
        return 130
    if summary["status"] == "completed" and not summary.get("constraint_violations"):
        return 0
    return 1


def _shower(act: Callable[[Warning | str], None], then: Any = None) -> Any:
    """A ``warnings.showwarning`` that calls ``act(message)``, then ``then`` (another one)."""

    def show(
        message: Warning | str,
        category: type[Warning],
        filename: str,
        lineno: int,
        file: TextIO | None = None,
        line: str | None = None,
    ) -> None:
        act(message)
        if then is not None:
            then(message, category, filename, lineno, file, line)

    return show


@contextmanager
def warnings_kept(into: list[str]) -> Iterator[None]:
    """Warnings raised meanwhile are shown as before, and their messages added to ``into``."""
    previous = warnings.showwarning
    warnings.showwarning = _shower(lambda message: into.append(str(message)), previous)
    try:
        yield
    finally:
        warnings.showwarning = previous


@contextmanager
def warnings_shown(err: Console, *, every: bool = False) -> Iterator[None]:
    """Warnings raised meanwhile print as ``warning: ...`` lines on ``err`` (stderr).

    ``every``: each one, not only the first from its place (the default filters otherwise).
    """
    show = _shower(
        lambda message: err.print(f"[yellow]warning:[/] {escape(str(message))}", highlight=False)
    )

    with warnings.catch_warnings():
        if every:
            warnings.simplefilter("always")
        warnings.showwarning = show
        yield
