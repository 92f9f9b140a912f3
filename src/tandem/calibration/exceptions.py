"""Calibration errors."""

from tandem.errors import InvalidInputError


class CalibrationInputError(InvalidInputError):
    """The data cannot give a well-defined calibration; the message says what is needed."""
