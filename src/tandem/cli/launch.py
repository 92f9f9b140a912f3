"""The ``tandem`` command's entry point: a Ctrl-C while the program loads exits cleanly.

Loading the command line (numpy, numba, the commands) takes about half a second, before
:func:`tandem.cli.main.main` can handle an interrupt; this module imports nothing of tandem's
until it is guarded, so an early Ctrl-C prints ``interrupted`` and exits 130, as a later one does.
"""

from __future__ import annotations

import sys

#: The exit status of an interrupted command (128 + SIGINT), as :mod:`tandem.cli.main` uses.
EXIT_INTERRUPTED = 130


def interrupted() -> int:
    """Say that the command was interrupted; returns its exit status."""
    print("interrupted", file=sys.stderr)
    return EXIT_INTERRUPTED


def main() -> int:
    """Load the command line and run it; returns the exit status."""
    try:
        from tandem.cli.main import main as run
    except KeyboardInterrupt:
        return interrupted()
    return run()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
