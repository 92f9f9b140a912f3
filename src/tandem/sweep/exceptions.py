"""The sweep's errors: a bad sweep file, and a backend that cannot run."""

from __future__ import annotations

from tandem.errors import InvalidInputError


class SweepError(InvalidInputError):
    """The sweep file, a parameter or an option is not valid; the message names it and why.

    Raised before any trial runs (exit status 2 on the command line).
    """


class BackendUnavailableError(SweepError):
    """A backend cannot start here (Ray missing, a cluster unreachable); the message says how to fix it."""
