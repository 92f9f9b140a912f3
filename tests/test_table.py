"""The paper's one-sided t-test (:func:`tandem.analysis.table.upper_bound_test`) against SciPy's."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from tandem.analysis.table import upper_bound_test


@pytest.mark.parametrize(
    ("n", "mean", "sd", "seed"),
    [
        (2, 0.9, 0.1, 1),
        (3, 1.2, 0.5, 2),
        (30, 0.97, 0.2, 3),
        (400, 1.0, 0.3, 4),
        (36064, 0.37, 0.2, 5),
    ],
)
def test_upper_bound_test_is_scipys_one_sided_t_test(n, mean, sd, seed) -> None:
    """Small and large samples, means below, at and above the bound: SciPy's t and p."""
    e = np.random.default_rng(seed).normal(mean, sd, n)
    expected = stats.ttest_1samp(e, 1.0, alternative="less")
    got = upper_bound_test(e, 1.0)
    assert got.samples == n
    assert got.mean_mm == pytest.approx(float(np.mean(e)), rel=1e-15)
    assert got.t == pytest.approx(float(expected.statistic), rel=1e-12)
    assert got.p == pytest.approx(float(expected.pvalue), rel=1e-10, abs=1e-300)


def test_upper_bound_test_direction_and_bound() -> None:
    e = np.random.default_rng(6).normal(0.5, 0.2, 50)
    assert upper_bound_test(e, 1.0).p < 1e-10  # well below the bound: H0 rejected
    assert upper_bound_test(e, 0.2).p > 1 - 1e-10  # well above this bound: not rejected
    assert upper_bound_test(e, float(np.mean(e))).p == pytest.approx(0.5, abs=1e-12)


@pytest.mark.parametrize("errors", [np.zeros(0), np.array([0.4]), np.full(5, 0.4)])
def test_upper_bound_test_without_spread_is_not_computed(errors) -> None:
    got = upper_bound_test(errors)
    assert math.isnan(got.t) and math.isnan(got.p)
    assert "not computed" in got.describe()


@pytest.mark.parametrize(
    "errors", [[1e-200, 2e-200, 3e-200], [0.0, 5e-324], [1e308, 1.5e308, 1.7e308]]
)
def test_upper_bound_test_of_extreme_spreads_is_silent_as_scipys(errors) -> None:
    """Sub-normal or overflowing spreads: SciPy's t and p, and no warning SciPy does not give."""
    import warnings

    e = np.array(errors)
    with warnings.catch_warnings(record=True) as ours:
        warnings.simplefilter("always")
        got = upper_bound_test(e, 1.0)
    with warnings.catch_warnings(record=True) as scipys:
        warnings.simplefilter("always")
        expected = stats.ttest_1samp(e, 1.0, alternative="less")
    assert {str(w.message) for w in ours} <= {str(w.message) for w in scipys}
    assert np.array_equal([got.t, got.p], [expected.statistic, expected.pvalue], equal_nan=True)
