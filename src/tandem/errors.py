"""One error hierarchy for the whole package: every tandem error is a ``TandemError``."""

from __future__ import annotations


class TandemError(Exception):
    """Base class of every error raised by tandem."""


class InvalidInputError(TandemError, ValueError):
    """An argument has the wrong shape, a non-finite value, or lies outside what is allowed.

    The message names the field, the value received and what is allowed.
    """


class OutputError(TandemError, OSError):
    """An output file could not be written (a full or read-only disk) once a run had started.

    The message names the file and the system's reason. What was written before stays.
    """


class UnknownNameError(TandemError, KeyError):
    """A name (arm model, solver, path) is not one tandem knows; the message lists the known ones."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""
