"""The arm and the CDM as one 7-variable system, ``q = [q_arm (6) [rad], l (cable) [m]]``.

``T_base_tip = T_base_flange(q_arm) · T_flange_cdmbase · T_cdmbase_tip(l)`` with
``T_flange_cdmbase`` constant (the paper's F_Base). The shaft axis is the z axis of the CDM base
frame. Jacobians are (6, 7), rows [linear; angular] in the arm base frame.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem._validate import as_transform, as_vector, frozen_new, readonly
from tandem.errors import InvalidInputError
from tandem.kinematics.arm import ArmModel
from tandem.kinematics.cdm import RANGE_TOLERANCE_M, CDMModel

if TYPE_CHECKING:
    from tandem.kinematics.compiled import CompiledStates

FloatArray = NDArray[np.float64]

N_ARM = 6
N_Q = 7
#: The farthest a CDM base may be mounted from the flange [m] (a tool on a robot's flange).
MAX_MOUNT_OFFSET_M = 1.0


@dataclass(frozen=True)
class CoupledKinematics:
    """Arm + CDM kinematics. Build a :class:`CoupledState` once per tick with :meth:`state`.

    ``compiled``: :meth:`state` evaluates the compiled kernel of :mod:`tandem.kinematics.compiled`
    (numba; the same numbers to rounding, several times faster) instead of this module's numpy
    reference. Off by default; a :class:`~tandem.control.Controller` whose settings ask for the
    compiled tick holds a compiled twin (:meth:`with_compiled`). Not part of equality.
    """

    arm: ArmModel
    cdm: CDMModel
    T_flange_cdmbase: FloatArray
    compiled: bool = field(default=False, compare=False, kw_only=True)

    _lower: FloatArray = field(init=False, repr=False, compare=False)
    _upper: FloatArray = field(init=False, repr=False, compare=False)
    _states: CompiledStates | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        T = as_transform("T_flange_cdmbase", self.T_flange_cdmbase)
        offset = float(np.linalg.norm(T[:3, 3]))
        if offset > MAX_MOUNT_OFFSET_M:  # 0.15 given as 150: the model tip 150 m away
            raise InvalidInputError(
                f"T_flange_cdmbase puts the CDM base {offset:.4g} m from the flange (at most "
                f"{MAX_MOUNT_OFFSET_M:g} m: a tool on a robot flange); a translation in "
                "millimetres? It is in metres"
            )
        object.__setattr__(self, "T_flange_cdmbase", readonly(T))
        tol = RANGE_TOLERANCE_M
        p = self.cdm.params
        lo = np.concatenate([self.arm.limits.lower, [p.cable_min_m - tol]])
        hi = np.concatenate([self.arm.limits.upper, [p.cable_max_m + tol]])
        object.__setattr__(self, "_lower", lo)
        object.__setattr__(self, "_upper", hi)
        states = None
        if self.compiled:
            from tandem.kinematics.compiled import CompiledStates

            states = CompiledStates(self)
        object.__setattr__(self, "_states", states)

    def with_compiled(self, compiled: bool) -> CoupledKinematics:
        """The same kinematics with :meth:`state` compiled or not (``self`` when it already is)."""
        if compiled == self.compiled:
            return self
        return dataclasses.replace(self, compiled=compiled)

    def check_q(self, q: npt.ArrayLike) -> FloatArray:
        """Validate a (7,) configuration: arm joints within limits, cable within the CDM model.

        Returns a copy: a caller that reuses its array must not change a state built from it
        (the compiled kinematics copy it too).
        """
        if (
            isinstance(q, np.ndarray)
            and q.shape == (N_Q,)
            and q.dtype == np.float64
            and (q >= self._lower).all()
            and (q <= self._upper).all()
        ):
            return q.copy()  # fast path: NaN fails the comparisons and takes the slow path
        arr = as_vector("q (6 arm joints [rad] + cable length [m])", q, N_Q)
        self.arm.check_q(arr[:N_ARM])
        self.cdm.check_cable(arr[N_ARM])
        return arr

    def state(self, q: npt.ArrayLike) -> CoupledState:
        """Evaluate everything a control tick needs at ``q`` (validated)."""
        if self._states is not None:
            return self._states.state(q)
        return CoupledState.build(self, self.check_q(q))

    def forward(self, q: npt.ArrayLike) -> FloatArray:
        """``T_base_tip`` (4, 4)."""
        return self.state(q).T_base_tip

    def jacobian(self, q: npt.ArrayLike) -> FloatArray:
        """(6, 7) Jacobian of the tip: ``[J_arm at the tip | J_CDM in the base frame]``."""
        return self.state(q).tip_jacobian()

    def base_jacobian(self, q: npt.ArrayLike) -> FloatArray:
        """(6, 7) Jacobian of the CDM base (cable column zero)."""
        st = self.state(q)
        return st.point_jacobian(st.p_base)

    def axis_point_jacobian(self, q: npt.ArrayLike, offset_m: float) -> FloatArray:
        """(6, 7) Jacobian of the shaft-axis point ``offset_m`` from the CDM base along the axis."""
        st = self.state(q)
        return st.point_jacobian(st.p_base + float(offset_m) * st.axis)


class cached:  # noqa: N801 - used like @property
    """A read-only value computed once per instance (functools.cached_property locks in 3.11).

    A non-data descriptor: the first access stores the value in the instance's ``__dict__``
    under the same name, so later accesses never reach the descriptor again.
    """

    def __init__(self, fn: Callable[[Any], FloatArray]) -> None:
        self.fn = fn
        self.name = fn.__name__
        self.__doc__ = fn.__doc__

    def __get__(self, obj: Any, owner: Any = None) -> FloatArray:
        value = self.fn(obj)
        obj.__dict__[self.name] = value
        return value


@dataclass(frozen=True)
class CoupledState:
    """Kinematic quantities at one configuration (base frame, metres).

    Attributes:
        q: (7,) configuration.
        T_base_flange, T_base_cdmbase: (4, 4) poses.
        Z, O, ZxO: (6, 3) joint axes, origins and their cross products (see ``ArmModel.chain``).
        p_base: (3,) CDM base; axis: (3,) unit shaft axis; p_tip: (3,) model tip.
        cdm_column: (6,) the CDM's Jacobian column in the base frame, [dp/dl; dθ/dl · y].
        bend_rad: the model's tip bend angle.
        cdm_bounds: the CDM model's bounds on ``|dp/dl|`` and ``|d²p/dl²|`` (its whole range).

    """

    q: FloatArray
    T_base_flange: FloatArray
    Z: FloatArray = field(repr=False)
    O: FloatArray = field(repr=False)
    ZxO: FloatArray = field(repr=False)
    T_base_cdmbase: FloatArray = field(repr=False)
    p_base: FloatArray = field(repr=False)
    axis: FloatArray = field(repr=False)
    p_tip: FloatArray = field(repr=False)
    bend_rad: float = field(repr=False)
    cdm_column: FloatArray = field(repr=False)
    cdm_bounds: tuple[float, float] = field(repr=False, default=(0.0, 0.0))

    @classmethod
    def build(cls, kin: CoupledKinematics, q: FloatArray) -> CoupledState:
        """Compute the state from a validated ``q``."""
        T_base_flange, Z, O, ZxO = kin.arm.chain(q[:N_ARM])
        T_base_cdmbase = T_base_flange @ kin.T_flange_cdmbase
        px, pz, dpx, dpz = kin.cdm._eval(float(q[N_ARM]))
        R = T_base_cdmbase[:3, :3]
        p_base = T_base_cdmbase[:3, 3]
        # Columns: dp/dl and the tip offset, both in the base frame, from one product.
        M = R @ np.array([[dpx, px], [0.0, 0.0], [dpz, pz]])
        col = np.empty(6)
        col[:3] = M[:, 0]
        col[3:] = R[:, 1] * (2.0 * (pz * dpx - px * dpz) / (px * px + pz * pz))
        return frozen_new(
            cls,
            {
                "q": q,
                "T_base_flange": T_base_flange,
                "Z": Z,
                "O": O,
                "ZxO": ZxO,
                "T_base_cdmbase": T_base_cdmbase,
                "p_base": p_base,
                "axis": T_base_cdmbase[:3, 2],
                "p_tip": p_base + M[:, 1],
                "bend_rad": 2.0 * math.atan2(px, pz),
                "cdm_column": col,
                "cdm_bounds": kin.cdm.derivative_bounds,
            },
        )

    @cached
    def T_base_tip(self) -> FloatArray:
        """(4, 4) tip frame: z along the tip tangent, y normal to the bending plane."""
        c, s = math.cos(self.bend_rad), math.sin(self.bend_rad)
        R = self.T_base_cdmbase[:3, :3]
        T = np.eye(4)
        T[:3, 0] = R[:, 0] * c - R[:, 2] * s
        T[:3, 1] = R[:, 1]
        T[:3, 2] = R[:, 0] * s + R[:, 2] * c
        T[:3, 3] = self.p_tip
        return T

    def linear_jacobian(self, p_base: FloatArray) -> FloatArray:
        """(3, 6) arm linear Jacobian ``z_i × (p - o_i)`` of the point at ``p_base``."""
        x, y, z = p_base.tolist()
        # Rows z_i × p = Z @ [p]×, minus the per-state constant z_i × o_i.
        S = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        return cast(FloatArray, (self.Z @ S - self.ZxO).T)

    def directional_jacobian(self, p_base: FloatArray, n: FloatArray) -> FloatArray:
        """(6,) ``nᵀ J(p)`` for the arm columns: ``Z (p × n) - (Z×O) n``, cheaper than J itself."""
        px, py, pz = p_base.tolist()
        nx, ny, nz = n.tolist()
        c = np.array([py * nz - pz * ny, pz * nx - px * nz, px * ny - py * nx])
        return cast(FloatArray, self.Z @ c - self.ZxO @ n)

    def point_jacobian(self, p_base: FloatArray) -> FloatArray:
        """(6, 7) Jacobian of the point at ``p_base`` fixed to the flange (cable column zero)."""
        J = np.zeros((6, N_Q))
        J[:3, :N_ARM] = self.linear_jacobian(p_base)
        J[3:, :N_ARM] = self.Z.T
        return J

    @cached
    def _tip_jacobian(self) -> FloatArray:
        J = np.empty((6, N_Q))
        J[:3, :N_ARM] = self.linear_jacobian(self.p_tip)
        J[3:, :N_ARM] = self.Z.T
        J[:, N_ARM] = self.cdm_column
        J.flags.writeable = False
        return J

    def tip_jacobian(self) -> FloatArray:
        """(6, 7) combined Jacobian of the CDM tip (computed once per state, read-only)."""
        return self._tip_jacobian

    @cached
    def tip_position_jacobian(self) -> FloatArray:
        """(3, 7) position rows of :meth:`tip_jacobian` (the objective's ``J_p``), read-only."""
        J = np.empty((3, N_Q))
        J[:, :N_ARM] = self.linear_jacobian(self.p_tip)
        J[:, N_ARM] = self.cdm_column[:3]
        J.flags.writeable = False
        return J

    def closest_axis_point(self, p: FloatArray) -> tuple[FloatArray, float]:
        """Closest point on the (infinite) shaft axis to ``p`` and its offset from the CDM base."""
        t = float((p - self.p_base) @ self.axis)
        return self.p_base + t * self.axis, t
