"""Calibration errors."""

from tandem.errors import InvalidInputError


class CalibrationInputError(InvalidInputError):
    """The data cannot give a well-defined calibration; the message says what is needed."""


class GrossFitError(CalibrationInputError):
    """A fit so poor that its result is no calibration (the poses are wrong, not noisy)."""


class PoorFitWarning(UserWarning):
    """A calibration fitted its data badly (large residuals); the message says how badly."""
