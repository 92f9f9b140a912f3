"""Run logs on disk."""

from tandem.io.runlog import RunLog, RunLogWriter

__all__ = ["RunLog", "RunLogWriter"]
