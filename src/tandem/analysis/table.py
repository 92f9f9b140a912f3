"""The paper's Table I layout and its one-sided t-test (§VII), shared by the CLI and the report."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: The rows of the paper's Table I, then the simulator's truth: label, trial-summary key, format.
TABLE_I_ROWS: tuple[tuple[str, str, str], ...] = (
    ("Mean Error (mm)", "mean_error_mm", "{:.2f}"),
    ("Maximum Error (mm)", "max_error_mm", "{:.2f}"),
    ("Stdev of Error (mm)", "std_error_mm", "{:.2f}"),
    ("True mean error (mm)", "true_mean_error_mm", "{:.2f}"),
    ("True max error (mm)", "true_max_error_mm", "{:.2f}"),
    ("Traversal (s, simulated)", "traversal_s", "{:.0f}"),
    ("Waypoints reached", "waypoints_reached", "{}"),
    ("Constraint violations", "constraint_violations", "{}"),
)


@dataclass(frozen=True)
class UpperBoundTest:
    """One-sided t-test of the pooled tracked error against an upper bound (paper §VII)."""

    bound_mm: float
    samples: int
    mean_mm: float
    t: float
    p: float

    def describe(self) -> str:
        """One line for terminals and reports."""
        if self.samples < 2 or not np.isfinite(self.t):
            return (
                f"One-sided t-test, H0: mean tracked error >= {self.bound_mm:.1f} mm: "
                f"not computed ({self.samples} samples with spread needed: at least 2)"
            )
        p = "< 1e-300" if self.p == 0.0 else f"= {self.p:.2g}"
        return (
            f"One-sided t-test, H0: mean tracked error >= {self.bound_mm:.1f} mm: n = {self.samples}, "
            f"mean = {self.mean_mm:.3f} mm, t = {self.t:.1f}, p {p}"
        )

    def to_dict(self) -> dict[str, float | int]:
        """JSON-ready record."""
        return {
            "bound_mm": self.bound_mm,
            "samples": self.samples,
            "mean_mm": self.mean_mm,
            "t": self.t,
            "p": self.p,
        }


def upper_bound_test(errors_mm: FloatArray, bound_mm: float = 1.0) -> UpperBoundTest:
    """H0: mean error ≥ ``bound_mm``; H1: below. Small p supports "error stays below the bound".

    ``scipy.stats.ttest_1samp(errors_mm, bound_mm, alternative="less")``, written out: the t
    statistic from the sample's mean and unbiased variance, p from Student's t distribution with
    n - 1 degrees of freedom (``scipy.special.stdtr``, what SciPy's own test calls). It spares
    the second that importing ``scipy.stats`` takes; ``tests/test_runlog_report.py`` compares
    the two.
    """
    e = np.asarray(errors_mm, dtype=np.float64).ravel()
    mean = float(np.mean(e)) if e.size else float("nan")
    if e.size < 2 or float(np.ptp(e)) == 0.0:
        return UpperBoundTest(bound_mm, int(e.size), mean, float("nan"), float("nan"))
    from scipy.special import stdtr

    n = e.size
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # as SciPy's, silent
        t = (np.mean(e) - bound_mm) / np.sqrt(np.var(e, ddof=1) / n)
    return UpperBoundTest(bound_mm, int(n), mean, float(t), float(stdtr(n - 1, t)))
