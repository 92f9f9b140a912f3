"""Estimation for the adaptive controller: the tip filter, the cable's play, the CDM column."""

from tandem.control.estimation.adaptive import AdaptiveFeedback, AdaptiveSettings, FeedbackEstimate
from tandem.control.estimation.backlash import PlayEstimator, PlaySettings
from tandem.control.estimation.jacobian import CDMColumnEstimator, JacobianSettings
from tandem.control.estimation.tip_filter import TipFilter, TipFilterSettings

__all__ = [
    "AdaptiveFeedback",
    "AdaptiveSettings",
    "CDMColumnEstimator",
    "FeedbackEstimate",
    "JacobianSettings",
    "PlayEstimator",
    "PlaySettings",
    "TipFilter",
    "TipFilterSettings",
]
