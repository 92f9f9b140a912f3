"""The supervisor's limits shared by its settings, its compiled check and the run configuration."""

from __future__ import annotations

import math

__all__ = ["MAX_SUBSTEPS", "MIN_RATE_HZ", "MOST_WAIT_S", "MOST_WAIT_WHY", "substeps"]

#: The longest each wait may be [s]: beyond, a frozen tracker or a lost marker goes unnoticed.
MOST_WAIT_S = {
    "tracker_max_age_s": 1.0,
    "tracker_loss_stop_s": 30.0,
    "hold_stop_s": 60.0,
    "stall_stop_s": 600.0,
}

#: Why each limit is there (said when a value above it is refused).
MOST_WAIT_WHY = {
    "tracker_max_age_s": "a tracker delivers 20-400 frames a second: data a second old mean a "
    "frozen tracker, which the supervisor must catch; milliseconds?",
    "tracker_loss_stop_s": "the robot holds still while the marker is out of sight, this long",
    "hold_stop_s": "the robot holds still while no safe step is found, this long",
    "stall_stop_s": "a path's tip held short of its waypoint by the fixtures sits still, this long",
}

#: The most parts a step is checked in (its ends and the points between them); a step that
#: would need more is refused.
MAX_SUBSTEPS = 64


def substeps(distance_m: float, resolution_m: float) -> int:
    """Into how many parts a step is checked whose tip, CDM base or flange moves ``distance_m``."""
    return max(1, math.ceil(distance_m / resolution_m))


#: The lowest control rate a run configuration accepts [Hz]: the supervisor's limits are a
#: fraction of a second.
MIN_RATE_HZ = 10.0
