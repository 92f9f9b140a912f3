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

from tandem._validate import point_in_reach, positive, readonly
from tandem.errors import InvalidInputError
from tandem.fixtures.base import FixtureContext, FloatArray, Revised
from tandem.kinematics.coupled import N_ARM, N_Q


class Terms(NamedTuple):
    """Rows of a least-squares term: minimise ``‖M @ dq - v‖²``; M is (k, 7), v is (k,)."""

    M: FloatArray
    v: FloatArray


class ObjectiveTerm(Revised, ABC):
    """A weighted least-squares term (units: the term's residual, squared, times ``weight``).

    Its public attributes are counted as a fixture's are (:class:`~tandem.fixtures.base.Revised`):
    a controller lays its problem out again after an assignment to one.
    """

    def __init__(self, name: str, weight: float) -> None:
        self.name = name
        self.weight = weight

    @property
    def weight(self) -> float:
        """The term's weight (> 0)."""
        return self._weight

    @weight.setter
    def weight(self, value: float) -> None:
        self._weight = positive(f"{self.name} weight", value)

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
        self.p_rcm = p_rcm
        self.gain = gain

    @property
    def p_rcm(self) -> FloatArray:
        """(3,) the remote centre of motion (base frame [m]); a read-only copy."""
        return self._p_rcm

    @p_rcm.setter
    def p_rcm(self, value: npt.ArrayLike) -> None:
        self._p_rcm = readonly(point_in_reach("p_rcm", value))

    @property
    def gain(self) -> float:
        """The fraction of the offset taken back per tick, in (0, 1]."""
        return self._gain

    @gain.setter
    def gain(self, value: float) -> None:
        gain = positive("gain", value)
        if gain > 1.0:
            raise InvalidInputError(
                f"{self.name}: gain is the fraction of the offset taken back per tick, in (0, 1]; "
                f"got {value!r} (more than 1 overshoots)"
            )
        self._gain = gain

    def terms(self, ctx: FixtureContext) -> Terms:
        """Three rows on the arm columns."""
        st = ctx.state
        p_c, _ = st.closest_axis_point(self.p_rcm)
        s = st.axis
        P = np.eye(3) - np.outer(s, s)
        M = np.zeros((3, N_Q))
        M[:, :N_ARM] = P @ st.linear_jacobian(p_c)
        return Terms(M, -self.gain * (P @ (p_c - self.p_rcm)))
