"""Conversions between the SI units used inside tandem and the units users read and write."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

MM_PER_M = 1000.0


def m_from_mm(value_mm: npt.ArrayLike) -> NDArray[np.float64]:
    """Millimetres to metres."""
    return np.asarray(value_mm, dtype=np.float64) / MM_PER_M


def mm_from_m(value_m: npt.ArrayLike) -> NDArray[np.float64]:
    """Metres to millimetres."""
    return np.asarray(value_m, dtype=np.float64) * MM_PER_M


def rad_from_deg(value_deg: npt.ArrayLike) -> NDArray[np.float64]:
    """Degrees to radians."""
    return np.deg2rad(np.asarray(value_deg, dtype=np.float64))


def deg_from_rad(value_rad: npt.ArrayLike) -> NDArray[np.float64]:
    """Radians to degrees."""
    return np.rad2deg(np.asarray(value_rad, dtype=np.float64))
