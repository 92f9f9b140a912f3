"""The coupled kinematics as one compiled kernel: a whole :class:`CoupledState` in one call.

:func:`state_into` evaluates, for a validated ``q``, what :meth:`CoupledState.build` does (the UR
DH chain with its joint axes and origins, the CDM base, the model tip and the CDM's Jacobian
column) in the same order of operations, into one flat buffer laid out as :data:`SIZE` words (offsets below). The
state's arrays are views of that buffer, so the compiled fixture kernels take the whole state as
one argument.

Importing this module imports numba; :mod:`tandem.kinematics.coupled` does so only for a
kinematics built with ``compiled=True``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem.kinematics.arm import ArmModel
from tandem.kinematics.arm import dh_link as arm_dh_link
from tandem.kinematics.cdm import CDMForm, CDMModel
from tandem.kinematics.coupled import CoupledKinematics, CoupledState
from tandem.kinematics.jit import njit

FloatArray = NDArray[np.float64]

#: Layout of a packed state (float64 words): ``q`` (7), ``T_base_flange`` (4, 4) row-major,
#: ``Z``, ``O``, ``ZxO`` (6, 3) each, ``T_base_cdmbase`` (4, 4), ``p_tip`` (3), ``cdm_column`` (6),
#: ``bend_rad``; the offsets of each, then the size.
Q, T_FLANGE, Z, O, ZXO, T_CDMBASE, P_TIP, COLUMN, BEND = 0, 7, 23, 41, 59, 77, 93, 96, 102
SIZE = 103


# Offsets of the packed parameters (float64 words).
_P_DH, _P_TFC, _P_FORM, _P_NX, _P_NZ, _P_NS, _P_LO, _P_HI, _P_POLY = (
    0,
    30,
    46,
    47,
    48,
    49,
    50,
    57,
    64,
)


def kinematic_parameters(
    arm: ArmModel,
    cdm: CDMModel,
    T_flange_cdmbase: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
) -> FloatArray:
    """The numbers :func:`state_into` needs, packed into one array (built once per kinematics).

    Words: the (6, 5) DH rows ``a [m], d [m], cos α, sin α, twist class`` (``ArmModel._dh``),
    the (4, 4) ``T_flange_cdmbase``, the form (1 paper, 0 Bernstein), the sizes of the two
    power-basis polynomials (highest coefficient first) and of the paper form's sine rows, the
    (7,) lower and upper bounds of a valid ``q``, then the coefficients.
    """
    x_poly = np.array(cdm._x_poly, dtype=np.float64)
    z_poly = np.array(cdm._z_poly, dtype=np.float64)
    sine = np.array(cdm._sine, dtype=np.float64).reshape(-1)
    head = np.concatenate(
        [
            np.array(arm.dh_rows, dtype=np.float64).reshape(-1),
            np.asarray(T_flange_cdmbase, dtype=np.float64).reshape(-1),
            [
                1.0 if cdm.params.form is CDMForm.PAPER else 0.0,
                float(x_poly.size),
                float(z_poly.size),
                float(sine.size // 3),
            ],
            lower,
            upper,
        ]
    )
    return np.ascontiguousarray(np.concatenate([head, x_poly, z_poly, sine]))


@njit
def _horner(poly: FloatArray, x: float) -> tuple[float, float]:  # pragma: no cover - compiled
    value = 0.0
    slope = 0.0
    for c in poly:
        slope = slope * x + value
        value = value * x + c
    return value, slope


#: :func:`tandem.kinematics.arm.dh_link` compiled from its own source: one recurrence for the
#: reference kinematics, the simulator and the compiled state.
dh_link = njit(arm_dh_link)


@njit
def state_into(q: FloatArray, params: FloatArray, out: FloatArray) -> bool:  # pragma: no cover
    """Fill ``out`` (:data:`SIZE`,) with the packed state at ``q`` (7,), as ``CoupledState.build``.

    ``params`` from :func:`kinematic_parameters`. The arm: the same plain-float recurrence as
    ``ArmModel._chain``; the CDM: Horner's rule and the paper's sine sum as ``CDMModel._eval``.

    Returns:
        False, with ``out`` untouched, when ``q`` is outside its bounds or not finite (the
        caller then lets ``CoupledKinematics.check_q`` say why).

    """
    for i in range(7):
        if not (q[i] >= params[_P_LO + i] and q[i] <= params[_P_HI + i]):
            return False
    for i in range(7):
        out[i] = q[i]
    x0, x1, x2, y0, y1, y2, z0, z1, z2 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    px = py = pz = 0.0
    for j in range(6):
        row = _P_DH + 5 * j
        a, d, ca, sa, kind = (
            params[row],
            params[row + 1],
            params[row + 2],
            params[row + 3],
            params[row + 4],
        )
        out[Z + 3 * j] = z0
        out[Z + 3 * j + 1] = z1
        out[Z + 3 * j + 2] = z2
        out[O + 3 * j] = px
        out[O + 3 * j + 1] = py
        out[O + 3 * j + 2] = pz
        out[ZXO + 3 * j] = z1 * pz - z2 * py
        out[ZXO + 3 * j + 1] = z2 * px - z0 * pz
        out[ZXO + 3 * j + 2] = z0 * py - z1 * px
        x0, x1, x2, y0, y1, y2, z0, z1, z2, px, py, pz = dh_link(
            q[j], a, d, ca, sa, kind, x0, x1, x2, y0, y1, y2, z0, z1, z2, px, py, pz
        )
    F = out[T_FLANGE : T_FLANGE + 16]
    F[0], F[1], F[2], F[3] = x0, y0, z0, px
    F[4], F[5], F[6], F[7] = x1, y1, z1, py
    F[8], F[9], F[10], F[11] = x2, y2, z2, pz
    F[12], F[13], F[14], F[15] = 0.0, 0.0, 0.0, 1.0
    C = out[T_CDMBASE : T_CDMBASE + 16]
    for r in range(4):
        for k in range(4):
            acc = 0.0
            for m in range(4):
                acc += F[4 * r + m] * params[_P_TFC + 4 * m + k]
            C[4 * r + k] = acc
    # The CDM: p_x, p_z and their slopes in l.
    nx, nz, ns = int(params[_P_NX]), int(params[_P_NZ]), int(params[_P_NS])
    cable = q[6]
    cx, dcx = _horner(params[_P_POLY : _P_POLY + nx], cable)
    if params[_P_FORM] != 0.0:
        cz = dz_dx = 0.0
        base = _P_POLY + nx + nz
        for i in range(ns):
            a_i, b_i, c_i = params[base + 3 * i], params[base + 3 * i + 1], params[base + 3 * i + 2]
            arg = b_i * cx + c_i
            cz += a_i * math.sin(arg)
            dz_dx += a_i * b_i * math.cos(arg)
        dcz = dz_dx * dcx
    else:
        cz, dcz = _horner(params[_P_POLY + nx : _P_POLY + nx + nz], cable)
    rate = 2.0 * (cz * dcx - cx * dcz) / (cx * cx + cz * cz)
    for r in range(3):
        R0, R1, R2 = C[4 * r], C[4 * r + 1], C[4 * r + 2]
        out[COLUMN + r] = R0 * dcx + R2 * dcz
        out[P_TIP + r] = C[4 * r + 3] + (R0 * cx + R2 * cz)
        out[COLUMN + 3 + r] = R1 * rate
    out[BEND] = 2.0 * math.atan2(cx, cz)
    return True


class _View:
    """A field of :class:`PackedState`: a view of its packed buffer, made on first access."""

    def __init__(self, offset: int, shape: tuple[int, ...], stride: int = 1) -> None:
        self.offset, self.shape, self.stride = offset, shape, stride
        self.stop = offset + stride * (int(np.prod(shape)) - 1) + 1
        self.name = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: PackedState | None, owner: type | None = None) -> Any:
        if obj is None:
            return self
        value = obj.packed[self.offset : self.stop : self.stride].reshape(self.shape)
        obj.__dict__[self.name] = value
        return value


class PackedState(CoupledState):
    """A :class:`CoupledState` whose arrays are views of one packed buffer (offsets below).

    Built by the compiled kinematics; the views are made when first read, so a tick whose
    fixtures all have compiled kernels never makes them. ``packed`` must not be changed.
    """

    packed: FloatArray

    q = _View(Q, (7,))
    T_base_flange = _View(T_FLANGE, (4, 4))
    Z = _View(Z, (6, 3))
    O = _View(O, (6, 3))
    ZxO = _View(ZXO, (6, 3))
    T_base_cdmbase = _View(T_CDMBASE, (4, 4))
    p_base = _View(T_CDMBASE + 3, (3,), 4)
    axis = _View(T_CDMBASE + 2, (3,), 4)
    p_tip = _View(P_TIP, (3,))
    cdm_column = _View(COLUMN, (6,))

    @property
    def bend_rad(self) -> float:
        """The model's tip bend angle [rad]."""
        return float(self.packed[BEND])

    @classmethod
    def of(cls, packed: FloatArray, cdm_bounds: tuple[float, float]) -> PackedState:
        """Wrap a filled buffer (:data:`SIZE`,)."""
        obj = object.__new__(cls)
        obj.__dict__["packed"] = packed
        obj.__dict__["cdm_bounds"] = cdm_bounds
        return obj


class CompiledStates:
    """Builds :class:`PackedState` objects of one kinematics with the compiled kernel."""

    def __init__(self, kin: CoupledKinematics) -> None:
        self.kin = kin
        self.params = kinematic_parameters(
            kin.arm, kin.cdm, kin.T_flange_cdmbase, kin._lower, kin._upper
        )

    def state(self, q: npt.ArrayLike) -> PackedState:
        """The state at ``q`` (7,), validated as :meth:`CoupledKinematics.check_q` does."""
        buf = np.empty(SIZE)
        if not (
            isinstance(q, np.ndarray)
            and q.shape == (7,)
            and q.dtype == np.float64
            and state_into(q, self.params, buf)
        ):
            arr = self.kin.check_q(q)  # raises, naming the bad value
            state_into(np.ascontiguousarray(arr), self.params, buf)
        return PackedState.of(buf, self.kin.cdm.derivative_bounds)

    def fill(self, q: FloatArray, out: FloatArray) -> bool:
        """Write the packed state at ``q`` into ``out``; False (untouched) when ``q`` is invalid."""
        return bool(state_into(q, self.params, out))


def pack(state: CoupledState, out: FloatArray) -> FloatArray:
    """``out`` (:data:`SIZE`,) holding ``state``'s values (a reference-built state, packed)."""
    if isinstance(state, PackedState):
        return state.packed
    out[Q : Q + 7] = state.q
    out[T_FLANGE : T_FLANGE + 16] = state.T_base_flange.reshape(-1)
    out[Z : Z + 18] = state.Z.reshape(-1)
    out[O : O + 18] = state.O.reshape(-1)
    out[ZXO : ZXO + 18] = state.ZxO.reshape(-1)
    out[T_CDMBASE : T_CDMBASE + 16] = state.T_base_cdmbase.reshape(-1)
    out[P_TIP : P_TIP + 3] = state.p_tip
    out[COLUMN : COLUMN + 6] = state.cdm_column
    out[BEND] = state.bend_rad
    return out
