"""Scoring shared by the simulator, run logs, the viewer and reports: one home for each rule."""

from tandem.analysis.table import TABLE_I_ROWS, UpperBoundTest, upper_bound_test
from tandem.analysis.tracking import distance_to_polyline, is_tracked_sample, tracked_sample_mask

__all__ = [
    "TABLE_I_ROWS",
    "UpperBoundTest",
    "distance_to_polyline",
    "is_tracked_sample",
    "tracked_sample_mask",
    "upper_bound_test",
]
