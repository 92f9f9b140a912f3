"""Input checks used at the public boundary: shape, finiteness and ranges, with clear messages."""

from __future__ import annotations

import math
from enum import Enum
from typing import TypeVar

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem.errors import InvalidInputError, UnknownNameError

#: The largest seed [-]: seeds are stored as 64-bit integers (run tables, sweep tables).
MAX_SEED = 2**63 - 1

T = TypeVar("T")
E = TypeVar("E", bound=Enum)
FloatArray = NDArray[np.float64]


#: Up to this many elements, :func:`all_finite` checks plain floats (numpy's per-call cost is more).
_SMALL = 32


def is_number(text: str) -> bool:
    """Whether ``float(text)`` reads ``text`` (``"0.5"``, ``"1e3"``, ``"nan"``; not ``"0,5"``)."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def all_finite(arr: FloatArray) -> bool:
    """Whether every element of the float array ``arr`` is finite (``np.isfinite(arr).all()``).

    Small arrays (a joint vector, a pose) are checked as plain floats: the same answer at a
    fraction of numpy's per-call cost, which a control tick pays several times.
    """
    if arr.size <= _SMALL:
        return all(map(math.isfinite, arr.ravel().tolist()))
    return bool(np.isfinite(arr).all())


#: No arm tandem drives reaches farther from its base [m] (UR5 0.85, UR10 1.3): a point of the
#: workspace (a fixture's, a requested displacement) farther away is in the wrong unit.
REACH_M = 2.0


def point_in_reach(name: str, value: npt.ArrayLike) -> FloatArray:
    """``value`` as a finite (3,) point [m] no farther from the robot base than :data:`REACH_M`."""
    p = as_vector(name, value, 3)
    distance = math.sqrt(float(p @ p))
    if distance > REACH_M:
        raise InvalidInputError(
            f"{name} = {p.tolist()} m lies {distance:.4g} m from the arm's base, beyond the "
            f"reach of any arm tandem drives ({REACH_M:g} m): millimetres given as metres?"
        )
    return p


def as_vector(name: str, value: npt.ArrayLike, size: int) -> FloatArray:
    """Return ``value`` as a finite float vector of shape ``(size,)`` or raise.

    Args:
        name: field name used in the error message.
        value: anything array-like.
        size: required length.

    """
    if np.iscomplexobj(value):  # (numpy would drop the imaginary part, with only a warning)
        raise InvalidInputError(f"{name} must be real numbers with shape ({size},); got {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"{name} must be numeric with shape ({size},); got {value!r}"
        ) from exc
    if arr.shape != (size,):
        raise InvalidInputError(f"{name} must have shape ({size},); got shape {arr.shape}")
    if not all_finite(arr):
        raise InvalidInputError(f"{name} must be finite; got {arr.tolist()}")
    return arr


def as_matrix(name: str, value: npt.ArrayLike, shape: tuple[int, int]) -> FloatArray:
    """Return ``value`` as a finite float matrix of the given shape or raise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"{name} must be numeric with shape {shape}; got {value!r}"
        ) from exc
    if arr.shape != shape:
        raise InvalidInputError(f"{name} must have shape {shape}; got shape {arr.shape}")
    if not all_finite(arr):
        raise InvalidInputError(f"{name} must be finite")
    return arr


def as_transform(name: str, value: npt.ArrayLike, tol: float = 1e-6) -> FloatArray:
    """Return ``value`` as a (4, 4) rigid transform or raise if it is not one."""
    T = as_matrix(name, value, (4, 4))
    R = T[:3, :3]
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise InvalidInputError(f"{name} last row must be [0, 0, 0, 1]; got {T[3].tolist()}")
    deviation = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    if not deviation <= tol or det < 0:
        raise InvalidInputError(
            f"{name} rotation part must be orthonormal with det +1 (|RᵀR - I| at most {tol:g}); "
            f"got |RᵀR - I| = {deviation:.3g}, det = {det:.6g}"
            + (" (a mirror: a left-handed frame)" if det < 0 else "")
            + ("; give it to more decimals" if tol < deviation < 1e-2 and det > 0 else "")
        )
    return T


def unit_vector(name: str, value: npt.ArrayLike) -> FloatArray:
    """Return ``value`` as a finite (3,) vector normalised to length 1; zero length is an error."""
    v = as_vector(name, value, 3)
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        raise InvalidInputError(f"{name} must be a non-zero direction; got {v.tolist()}")
    return v / norm


def positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a float if it is finite and positive (or zero when allowed)."""
    if isinstance(value, bool | str | bytes) or np.asarray(value).dtype.kind not in "fiu":
        raise InvalidInputError(f"{name} must be a number; got {value!r}")
    if np.ndim(value) != 0:
        raise InvalidInputError(f"{name} must be one number; got {value!r}")
    v = float(value)
    ok = np.isfinite(v) and (v >= 0.0 if allow_zero else v > 0.0)
    if not ok:
        allowed = ">= 0" if allow_zero else "> 0"
        raise InvalidInputError(f"{name} must be finite and {allowed}; got {value!r}")
    return v


def lag_fraction(name: str, value: float) -> float:
    """Return a servo lag ``c`` in [0, 0.5) or raise.

    Beyond, planning on the realised motion oscillates along an active fixture
    (docs/derivations.md "Servo lag").
    """
    if not 0.0 <= value < 0.5:
        raise InvalidInputError(
            f"{name} must be in [0, 0.5); got {value!r} (beyond, the steps planned on the "
            "realised motion oscillate along an active fixture)"
        )
    return value


def readonly(arr: FloatArray) -> FloatArray:
    """Return a read-only copy of ``arr`` (for frozen dataclasses)."""
    out = np.array(arr, dtype=np.float64, copy=True)
    out.flags.writeable = False
    return out


def frozen_new(cls: type[T], values: dict[str, object]) -> T:
    """Make a frozen dataclass instance from field values without the per-field ``__init__`` cost.

    For hot paths only (one object per control tick); ``values`` must name every field.
    """
    obj = object.__new__(cls)
    obj.__dict__.update(values)
    return obj


def check_enum(name: str, value: object, cls: type[E]) -> E:
    """``value`` itself if it is a member of ``cls``; a text or anything else is refused.

    Enums, not mode strings (docs/conventions.md): ``tracked="tip"`` silently meant another
    point, and ``hardness="hard"`` was neither hard nor soft.
    """
    if isinstance(value, cls):
        return value
    members = ", ".join(f"{cls.__name__}.{m.name}" for m in cls)
    hint = ""
    if isinstance(value, str):
        match = next((m for m in cls if str(m.value).lower() == value.lower()), None)
        if match is not None:
            hint = f": the text {value!r} is {cls.__name__}.{match.name}"
    raise InvalidInputError(f"{name} must be one of {members}; got {value!r}{hint}")


def parse_enum(cls: type[E], name: str, what: str) -> E:
    """The member of ``cls`` whose value is ``name`` (case-insensitive); else list the known ones."""
    for member in cls:
        if str(member.value).lower() == name.lower():
            return member
    known = ", ".join(str(m.value) for m in cls)
    raise UnknownNameError(f"unknown {what} {name!r}; known: {known}")
