"""Secondary objective terms: ``weight · ‖M dq - v‖²`` added to the tip objective.

The paper has one objective (the tip). With 7 variables and 3 tip rows, four directions are
left to the regulariser; a secondary term can use them. :class:`CenterShaftOnRCM` (tandem's
addition, off in the paper) prefers pivoting about ``p_RCM`` to sliding the shaft sideways, so the
RCM fixture is rarely reached.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from tandem._validate import as_vector, positive
from tandem.fixtures.base import FixtureContext, FloatArray
from tandem.kinematics.coupled import N_ARM, N_Q


class Terms(NamedTuple):
    """Rows of a least-squares term: minimise ``‖M @ dq - v‖²``; M is (k, 7), v is (k,)."""

    M: FloatArray
    v: FloatArray


class ObjectiveTerm(ABC):
    """A weighted least-squares term (units: the term's residual, squared, times ``weight``)."""

    def __init__(self, name: str, weight: float) -> None:
        self.name = name
        self.weight = positive(f"{name} weight", weight)

    @abstractmethod
    def terms(self, ctx: FixtureContext) -> Terms:
        """Rows at the linearisation point."""


class CenterShaftOnRCM(ObjectiveTerm):
    """Move the shaft axis back towards ``p_rcm`` by ``gain`` of its offset per tick.

    Rows: ``P⊥ J_c dq ≈ -gain · P⊥ (p_c - p_RCM)`` with ``p_c`` the closest shaft-axis point and
    ``P⊥`` the projector perpendicular to the shaft (sliding along the axis is free).
    """

    def __init__(
        self,
        p_rcm: npt.ArrayLike,
        *,
        weight: float = 0.01,
        gain: float = 0.05,
        name: str = "center_shaft",
    ) -> None:
        super().__init__(name, weight)
        self.p_rcm = as_vector("p_rcm", p_rcm, 3)
        self.gain = positive("gain", gain)

    def terms(self, ctx: FixtureContext) -> Terms:
        """Three rows on the arm columns."""
        st = ctx.state
        p_c, _ = st.closest_axis_point(self.p_rcm)
        s = st.axis
        P = np.eye(3) - np.outer(s, s)
        M = np.zeros((3, N_Q))
        M[:, :N_ARM] = P @ st.linear_jacobian(p_c)
        return Terms(M, -self.gain * (P @ (p_c - self.p_rcm)))
