"""The argument parser of tandem's commands: an option given twice with two values is refused.

argparse keeps the last of two values silently (``--lesion a.stl --lesion b.ply`` ran on
``b.ply``); a run that uses another file, path or port than the user believes must not start.
Options that collect values (``--set``) and flags are not concerned.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

#: Where, in the namespace being parsed, the values given so far are kept (removed after).
_GIVEN = "_tandem_given_options"


class _StoreOnce(argparse._StoreAction):
    """argparse's ``store``, refusing a second, different value for the same option."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        given: dict[str, Any] = namespace.__dict__.setdefault(_GIVEN, {})
        if option_string is not None and self.dest in given and given[self.dest] != values:
            parser.error(
                f"argument {'/'.join(self.option_strings)}: given twice, as {given[self.dest]!r} "
                f"and {values!r}; give it once"
            )
        given[self.dest] = values
        super().__call__(parser, namespace, values, option_string)


#: The run options that stand for one configuration key each (``add_run_options``): a command
#: without the option (``tandem sweep``) takes the key with ``--set``.
OPTION_KEYS = {
    "--controller": "controller.mode",
    "--jacobian": "controller.jacobian",
    "--tracking": "controller.tracking",
    "--tip-speed-mm-s": "controller.tip_speed_mm_s",
    "--cable-max-mm": "fixtures.cable_max_mm",
}


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose options refuse two different values (its subcommands' too)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.register("action", None, _StoreOnce)
        self.register("action", "store", _StoreOnce)

    def error(self, message: str) -> Any:  # (argparse's NoReturn: it exits)
        """argparse's, naming the key of a run option this command does not take."""
        if message.startswith("unrecognized arguments:"):
            words = message.split(":", 1)[1].split()
            hints = [
                f"{w.split('=')[0]} stands for {OPTION_KEYS[w.split('=')[0]]}: give --set "
                f"{OPTION_KEYS[w.split('=')[0]]}=VALUE where the command has no such option"
                for w in words
                if w.split("=")[0] in OPTION_KEYS
            ]
            if hints:
                message += " (" + "; ".join(hints) + ")"
        super().error(message)

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        """As argparse's, without the record of the values given."""
        ns, rest = super().parse_known_args(args, namespace)
        ns.__dict__.pop(_GIVEN, None)
        return ns, rest
