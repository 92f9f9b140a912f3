"""Calibration errors."""

from tandem.errors import InvalidInputError


class CalibrationInputError(InvalidInputError):
    """The data cannot give a well-defined calibration; the message says what is needed."""


class PoorFitWarning(UserWarning):
    """A calibration fitted its data badly (large residuals); the message says how badly."""
