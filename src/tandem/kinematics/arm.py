"""Serial arms described by standard Denavit–Hartenberg parameters (UR5 CB3, UR5e, UR10).

Standard DH: ``T_{i-1,i} = Rz(q_i) · Tz(d_i) · Tx(a_i) · Rx(α_i)``. Joint ``i`` turns about the
z axis of frame ``i-1``. Everything is in metres and radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem._validate import as_vector, readonly
from tandem.errors import InvalidInputError, UnknownNameError

FloatArray = NDArray[np.float64]

# Link twist classes for the forward-kinematics fast paths.
_GENERIC, _ALPHA_ZERO, _ALPHA_PLUS, _ALPHA_MINUS = 0, 1, 2, 3


@dataclass(frozen=True)
class DHParameters:
    """Standard DH table of a 6-joint arm: ``a`` [m], ``d`` [m], ``alpha`` [rad], each (6,)."""

    a: FloatArray
    d: FloatArray
    alpha: FloatArray

    def __post_init__(self) -> None:
        for name in ("a", "d", "alpha"):
            object.__setattr__(
                self, name, readonly(as_vector(f"DH {name}", getattr(self, name), 6))
            )


@dataclass(frozen=True)
class JointLimits:
    """Joint position limits [rad] and speed limits [rad/s], each (6,)."""

    lower: FloatArray
    upper: FloatArray
    speed: FloatArray

    def __post_init__(self) -> None:
        for name in ("lower", "upper", "speed"):
            object.__setattr__(
                self, name, readonly(as_vector(f"limit {name}", getattr(self, name), 6))
            )
        if np.any(self.lower >= self.upper):
            raise InvalidInputError("joint limits: every lower bound must be below its upper bound")
        if np.any(self.speed <= 0.0):
            raise InvalidInputError("joint speed limits must be > 0 rad/s")


def dh_link(
    qj: float,
    a: float,
    d: float,
    ca: float,
    sa: float,
    kind: float,
    x0: float,
    x1: float,
    x2: float,
    y0: float,
    y1: float,
    y2: float,
    z0: float,
    z1: float,
    z2: float,
    px: float,
    py: float,
    pz: float,
) -> tuple[float, float, float, float, float, float, float, float, float, float, float, float]:
    """One standard-DH link on plain floats: the frame (axes x, y, z, origin p) → the next.

    Link j turns the axes by Rz(q_j) then Rx(α_j) and moves the origin:
    ``x' = c x + s y``, ``w = -s x + c y``, ``y' = ca w + sa z``, ``z' = -sa w + ca z``,
    ``p' = p + a x' + d z``; ``kind`` (the twist class of ``ArmModel._dh``) skips the zero
    products of α = 0 and ±π/2 (every UR joint). This one function is the recurrence of the
    arm's forward kinematics everywhere: :meth:`ArmModel.chain`, the simulator's flange pose,
    and, compiled by numba from this same source, the compiled tick's state
    (:func:`tandem.kinematics.compiled.dh_link`), so all of them give the same bits.
    """
    c, s = math.cos(qj), math.sin(qj)
    nx0, nx1, nx2 = c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2
    w0, w1, w2 = c * y0 - s * x0, c * y1 - s * x1, c * y2 - s * x2
    px, py, pz = px + a * nx0 + d * z0, py + a * nx1 + d * z1, pz + a * nx2 + d * z2
    x0, x1, x2 = nx0, nx1, nx2
    if kind == _ALPHA_ZERO:
        y0, y1, y2 = w0, w1, w2
    elif kind == _ALPHA_PLUS:
        y0, y1, y2, z0, z1, z2 = z0, z1, z2, -w0, -w1, -w2
    elif kind == _ALPHA_MINUS:
        y0, y1, y2, z0, z1, z2 = -z0, -z1, -z2, w0, w1, w2
    else:
        y0, y1, y2, z0, z1, z2 = (
            ca * w0 + sa * z0,
            ca * w1 + sa * z1,
            ca * w2 + sa * z2,
            ca * z0 - sa * w0,
            ca * z1 - sa * w1,
            ca * z2 - sa * w2,
        )
    return x0, x1, x2, y0, y1, y2, z0, z1, z2, px, py, pz


@dataclass(frozen=True)
class ArmModel:
    """A 6-joint arm: name, DH table and limits.

    ``forward(q)`` gives ``T_base_flange``; ``jacobian(q, point)`` the (6, 6) geometric Jacobian,
    rows [linear; angular] in the base frame, of a point fixed in the flange frame.
    """

    name: str
    dh: DHParameters
    limits: JointLimits
    _dh: tuple[tuple[float, float, float, float, int], ...] = field(
        init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        rows = []
        for a, d, alpha in zip(self.dh.a, self.dh.d, self.dh.alpha, strict=True):
            ca, sa = float(np.cos(alpha)), float(np.sin(alpha))
            kind = _GENERIC
            if abs(sa) < 1e-15:
                kind = _ALPHA_ZERO if ca > 0 else _GENERIC
            elif abs(ca) < 1e-15:
                kind = _ALPHA_PLUS if sa > 0 else _ALPHA_MINUS
            # A joint classified as special uses the exact 0/±1 values.
            rows.append((float(a), float(d), ca, sa, kind))
        object.__setattr__(self, "_dh", tuple(rows))

    @property
    def dh_rows(self) -> tuple[tuple[float, float, float, float, int], ...]:
        """Per link ``(a [m], d [m], cos α, sin α, twist class)``, as :func:`dh_link` takes them."""
        return self._dh

    def check_q(self, q: npt.ArrayLike) -> FloatArray:
        """Validate joint angles: shape (6,), finite, within the position limits."""
        arr = as_vector(f"{self.name} joint angles q", q, 6)
        bad = (arr < self.limits.lower) | (arr > self.limits.upper)
        if np.any(bad):
            j = int(np.argmax(bad))
            raise InvalidInputError(
                f"{self.name} joint {j + 1} angle {arr[j]:.6g} rad is outside its limits "
                f"[{self.limits.lower[j]:.6g}, {self.limits.upper[j]:.6g}] rad"
            )
        return arr

    def _angles(self, q: npt.ArrayLike) -> FloatArray:
        """Validate shape and finiteness only.

        Geometry is defined at any angle; limits are checked by :meth:`check_q` (and enforced by
        the position-limit fixture).
        """
        return as_vector(f"{self.name} joint angles q", q, 6)

    def frames(self, q: npt.ArrayLike) -> FloatArray:
        """(7, 4, 4) poses ``T_base_i`` of frames 0 (base) to 6 (flange), any finite angles."""
        out: list[FloatArray] = []
        self._chain(self._angles(q).tolist(), out)
        return np.stack(out)

    def chain(self, q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(T_base_flange (4, 4), Z, O, Z×O)`` for a validated ``q``, each (6, 3) after T.

        Row i of ``Z``/``O`` is the axis/origin of joint i+1 (z axis and origin of frame i);
        ``Z×O`` holds ``z_i × o_i``, so that ``z_i × (p - o_i) = z_i × p - z_i × o_i``.
        """
        return self._chain(q.tolist(), None)

    def _chain(
        self, q: list[float], keep: list[FloatArray] | None
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        # Plain floats: six 4×4 products are faster this way than through numpy (dh_link).
        x0, x1, x2, y0, y1, y2, z0, z1, z2 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
        px = py = pz = 0.0
        Z: list[tuple[float, float, float]] = []
        O: list[tuple[float, float, float]] = []
        ZxO: list[tuple[float, float, float]] = []
        for (a, d, ca, sa, kind), qi in zip(self._dh, q, strict=True):
            if keep is not None:
                keep.append(_as_transform(x0, y0, z0, x1, y1, z1, x2, y2, z2, px, py, pz))
            Z.append((z0, z1, z2))
            O.append((px, py, pz))
            ZxO.append((z1 * pz - z2 * py, z2 * px - z0 * pz, z0 * py - z1 * px))
            x0, x1, x2, y0, y1, y2, z0, z1, z2, px, py, pz = dh_link(
                qi, a, d, ca, sa, kind, x0, x1, x2, y0, y1, y2, z0, z1, z2, px, py, pz
            )
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = x0, y0, z0, x1, y1, z1, x2, y2, z2
        T = _as_transform(r00, r01, r02, r10, r11, r12, r20, r21, r22, px, py, pz)
        if keep is not None:
            keep.append(T)
        Z_O_ZxO = np.array((Z, O, ZxO))  # one conversion instead of three
        return T, Z_O_ZxO[0], Z_O_ZxO[1], Z_O_ZxO[2]

    def forward(self, q: npt.ArrayLike) -> FloatArray:
        """``T_base_flange`` (4, 4), metres."""
        return np.asarray(self.frames(q)[6], dtype=np.float64)

    def jacobian(self, q: npt.ArrayLike, point: npt.ArrayLike | None = None) -> FloatArray:
        """(6, 6) geometric Jacobian of a point fixed to the flange.

        Args:
            q: (6,) joint angles [rad].
            point: (3,) point in the flange frame [m]; the flange origin when omitted.

        Returns:
            Rows [v; ω] in the base frame: ``v = J[:3] @ qdot`` [m/s], ``ω = J[3:] @ qdot``.

        """
        T, Z, O, _ = self.chain(self._angles(q))
        p_flange = np.zeros(3) if point is None else as_vector("point", point, 3)
        p = T[:3, :3] @ p_flange + T[:3, 3]
        J = np.empty((6, 6))
        J[:3] = linear_jacobian(Z, O, p)
        J[3:] = Z.T
        return J


def _as_transform(*v: float) -> FloatArray:
    r00, r01, r02, r10, r11, r12, r20, r21, r22, px, py, pz = v
    return np.array(
        [[r00, r01, r02, px], [r10, r11, r12, py], [r20, r21, r22, pz], [0.0, 0.0, 0.0, 1.0]]
    )


def linear_jacobian(Z: FloatArray, O: FloatArray, p_base: FloatArray) -> FloatArray:
    """(3, 6) linear Jacobian ``z_i × (p - o_i)`` of the material point at ``p_base``.

    Args:
        Z: (6, 3) joint axes in the base frame (from :meth:`ArmModel.chain`).
        O: (6, 3) joint origins in the base frame [m].
        p_base: (3,) the point, base frame [m].

    """
    D = p_base - O
    J = np.empty((3, 6))
    J[0] = Z[:, 1] * D[:, 2] - Z[:, 2] * D[:, 1]
    J[1] = Z[:, 2] * D[:, 0] - Z[:, 0] * D[:, 2]
    J[2] = Z[:, 0] * D[:, 1] - Z[:, 1] * D[:, 0]
    return J


_HALF_PI = np.pi / 2.0
_FULL_TURN = 2.0 * np.pi


def _ur_limits(speed_deg_s: list[float]) -> JointLimits:
    return JointLimits(
        lower=np.full(6, -_FULL_TURN), upper=np.full(6, _FULL_TURN), speed=np.deg2rad(speed_deg_s)
    )


def UR5() -> ArmModel:
    """UR5 (CB3) with the DH table of the UR manual; ±360° and 180°/s on every joint."""
    return ArmModel(
        name="UR5",
        dh=DHParameters(
            a=np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0]),
            d=np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823]),
            alpha=np.array([_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0]),
        ),
        limits=_ur_limits([180.0] * 6),
    )


def UR5E() -> ArmModel:
    """UR5e (e-Series) nominal DH table; ±360° and 180°/s on every joint."""
    return ArmModel(
        name="UR5e",
        dh=DHParameters(
            a=np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]),
            d=np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]),
            alpha=np.array([_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0]),
        ),
        limits=_ur_limits([180.0] * 6),
    )


def UR10() -> ArmModel:
    """UR10 (CB3) DH table; ±360°, 120°/s on base and shoulder, 180°/s on the others."""
    return ArmModel(
        name="UR10",
        dh=DHParameters(
            a=np.array([0.0, -0.612, -0.5723, 0.0, 0.0, 0.0]),
            d=np.array([0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922]),
            alpha=np.array([_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0]),
        ),
        limits=_ur_limits([120.0, 120.0, 180.0, 180.0, 180.0, 180.0]),
    )


_ARMS = {"ur5": UR5, "ur5e": UR5E, "ur10": UR10}


def arm_model(name: str) -> ArmModel:
    """Arm model by name (case-insensitive): ``ur5``, ``ur5e`` or ``ur10``."""
    try:
        return _ARMS[name.lower()]()
    except KeyError:
        raise UnknownNameError(
            f"unknown arm {name!r}; known arms: {', '.join(sorted(_ARMS))}"
        ) from None
