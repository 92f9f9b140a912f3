"""Reports of recorded runs."""

from tandem.report.html import write_report

__all__ = ["write_report"]
