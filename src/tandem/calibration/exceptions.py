"""Calibration errors."""

from tandem.errors import InvalidInputError


class CalibrationInputError(InvalidInputError):
    """The data cannot give a well-defined calibration; the message says what is needed."""


class GrossFitError(CalibrationInputError):
    """A fit so poor that its result is no calibration (the poses are wrong, not noisy)."""


class PoorFitWarning(UserWarning):
    """A calibration fitted its data badly (large residuals); the message says how badly."""


def largest_residuals(residuals_m: object, rows: object, shown: int = 3) -> str:
    """'The largest residuals: pose 4 (20.1 mm), ...': the poses a bad fit most disagrees with.

    ``residuals_m``: (n,) each fitted pose's residual [m]; ``rows``: (n,) each one's index in
    the files' poses (visible or not), counted from 0 (shown from 1).
    """
    import numpy as np

    r = np.asarray(residuals_m, dtype=np.float64)
    idx = np.asarray(rows, dtype=np.int64)
    order = np.argsort(-r)[:shown]
    listed = ", ".join(f"pose {int(idx[i]) + 1} ({r[i] * 1e3:.3g} mm)" for i in order)
    return f"The largest residuals (the files' poses counted from 1): {listed}."
