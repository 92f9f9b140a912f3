"""DAQP called from compiled code: the C solver behind ``daqp.solve``, without its Python wrapper.

``daqp.solve`` spends ≈ 7 µs of its ≈ 9 µs per tick in the Python wrapper (keyword defaults,
memoryviews, output arrays, the info dict); DAQP itself, setup included, takes ≈ 2 µs on this
problem. :class:`DaqpCall` calls DAQP's C entry point ``daqp_quadprog`` (the function the
wrapper calls) from a numba kernel, on the controller's own preallocated arrays, with the same
problem and settings as one call of :func:`tandem.control.solvers.daqp_once`, so its results are
the same bits (an infeasible answer goes back to :func:`~tandem.control.solvers.solve_daqp`,
which rechecks it).

The C structures are DAQP's (``DAQPProblem``, ``DAQPResult``; the settings are filled by DAQP's
own ``daqp_default_settings``). Their layout is that of the DAQP releases checked here
(:data:`CHECKED_VERSIONS`); with any other release, or when the one-time self-check against
``daqp.solve`` (:func:`direct_available`) disagrees, the compiled tick calls ``daqp.solve``
instead — slower, never different.
"""

from __future__ import annotations

import ctypes
import sys
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.control.solvers import PRIMAL_TOLERANCE, _daqp_bounds
from tandem.kinematics.jit import njit

FloatArray = NDArray[np.float64]

#: DAQP releases whose ``DAQPProblem``/``DAQPResult`` layout matches :data:`PROBLEM` (checked
#: against their headers: unchanged from 0.8.0, when ``problem_type`` was added, to 0.11).
CHECKED_VERSIONS = ((0, 8), (0, 12))

#: ``DAQPProblem``: n, m, ms, then pointers H, f, A, bupper, blower, sense, break_points, nh,
#: problem_type (C alignment).
PROBLEM = np.dtype(
    [
        ("n", np.int32),
        ("m", np.int32),
        ("ms", np.int32),
        ("H", np.uintp),
        ("f", np.uintp),
        ("A", np.uintp),
        ("bupper", np.uintp),
        ("blower", np.uintp),
        ("sense", np.uintp),
        ("break_points", np.uintp),
        ("nh", np.int32),
        ("problem_type", np.int32),
    ],
    align=True,
)
#: ``DAQPResult``: x, lam (pointers), fval, soft_slack, exitflag, iter, nodes, solve/setup time.
RESULT = np.dtype(
    [
        ("x", np.uintp),
        ("lam", np.uintp),
        ("fval", np.float64),
        ("soft_slack", np.float64),
        ("exitflag", np.int32),
        ("iter", np.int32),
        ("nodes", np.int32),
        ("solve_time", np.float64),
        ("setup_time", np.float64),
    ],
    align=True,
)


def _offset(dtype: np.dtype[Any], name: str) -> int:
    """Byte offset of a field of a structure dtype."""
    assert dtype.fields is not None
    return int(dtype.fields[name][1])


_EXITFLAG = _offset(RESULT, "exitflag") // 4  # int32 word of the exit flag (iter follows)
#: int64 words that hold a ``DAQPProblem``, a ``DAQPResult``, and the settings (float64 words:
#: more than ``DAQPSettings`` needs in any release; DAQP's function fills what it has).
PROBLEM_WORDS = -(-PROBLEM.itemsize // 8)
#: float64 words of a ``DAQPResult`` holding DAQP's own setup and solve times [s].
SETUP_TIME = _offset(RESULT, "setup_time") // 8
SOLVE_TIME = _offset(RESULT, "solve_time") // 8
RESULT_WORDS = -(-RESULT.itemsize // 8)
SETTINGS_WORDS = 64


def _daqp_version() -> tuple[int, int] | None:
    try:
        parts = version("daqp").split(".")
        return int(parts[0]), int(parts[1])
    except (PackageNotFoundError, ValueError, IndexError):
        return None


def _library_path() -> str | None:
    """The DAQP extension module (its C functions are exported), or None."""
    try:
        import daqp
    except ImportError:  # pragma: no cover - DAQP is a dependency
        return None
    return str(daqp.__file__)


def _layout_checked() -> bool:
    """Whether this DAQP release and machine have the structure layout above."""
    v = _daqp_version()
    return (
        v is not None
        and CHECKED_VERSIONS[0] <= v < CHECKED_VERSIONS[1]
        and sys.byteorder == "little"
        and np.dtype(np.uintp).itemsize == 8
    )


_LIBRARY = _library_path()
if _LIBRARY is not None:
    import llvmlite.binding

    # The kernels name ``daqp_quadprog``; the JIT resolves it in the libraries loaded here
    # (the call itself only runs where direct_available()).
    llvmlite.binding.load_library_permanently(_LIBRARY)


def _intrinsic() -> Any:
    from llvmlite import ir
    from numba import types
    from numba.core import cgutils
    from numba.extending import intrinsic

    @intrinsic  # type: ignore[untyped-decorator]
    def daqp_quadprog(typingctx: Any, res: Any, prob: Any, settings: Any) -> Any:
        sig = types.void(types.intp, types.intp, types.intp)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            ptr = ir.IntType(8).as_pointer()
            fnty = ir.FunctionType(ir.VoidType(), [ptr, ptr, ptr])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "daqp_quadprog")
            builder.call(fn, [builder.inttoptr(a, ptr) for a in args])
            return context.get_dummy_value()

        return sig, codegen

    return daqp_quadprog


daqp_quadprog = _intrinsic()


@njit
def solve_direct(
    res: NDArray[np.int64], prob: NDArray[np.int64], settings: FloatArray
) -> tuple[int, int]:  # pragma: no cover
    """Run ``daqp_quadprog`` on prepared structures; ``(exit flag, iterations)``."""
    daqp_quadprog(res.ctypes.data, prob.ctypes.data, settings.ctypes.data)
    flag, its = result_flag(res)
    return int(flag), int(its)


@njit
def result_flag(res: NDArray[np.int64]) -> tuple[int, int]:  # pragma: no cover
    """``(exit flag, iterations)`` of a ``DAQPResult`` held in int64 words."""
    word = res[_EXITFLAG // 2]  # exitflag and iter share one 8-byte word (little-endian)
    flag = word & 0xFFFFFFFF
    if flag >= 0x80000000:
        flag -= 0x100000000
    return int(flag), int((word >> 32) & 0xFFFFFFFF)


def write_problem(prob: NDArray[np.int64], n: int, m: int, addresses: dict[str, int]) -> None:
    """Fill a ``DAQPProblem`` (int64 words, at least :data:`PROBLEM_WORDS`) with ``A x ≥ b``.

    ``addresses``: ``H``, ``f``, ``A``, ``bupper``, ``blower`` (float64 data) and ``sense``
    (int32 data) of the problem's arrays.
    """
    p = prob[:PROBLEM_WORDS].view(np.uint8).view(PROBLEM)[0]
    p["n"], p["m"], p["ms"], p["nh"], p["problem_type"] = n, m, 0, 0, 0
    p["break_points"] = 0
    for name, value in addresses.items():
        p[name] = value


def write_result(res: NDArray[np.int64], x_address: int, lam_address: int) -> None:
    """Point a ``DAQPResult`` (int64 words, at least :data:`RESULT_WORDS`) at ``x`` and ``lam``."""
    r = res[:RESULT_WORDS].view(np.uint8).view(RESULT)[0]
    r["x"], r["lam"] = x_address, lam_address


class DaqpCall:
    """DAQP on fixed arrays ``H`` (n, n), ``f`` (n,), ``A`` (m, n), ``b`` (m,): ``A x ≥ b``.

    For the self-check and tests; the compiled tick lays the same structures out in its own
    workspace. The solution lands in :attr:`x`.
    """

    def __init__(self, H: FloatArray, f: FloatArray, A: FloatArray, b: FloatArray) -> None:
        for name, arr in (("H", H), ("f", f), ("A", A), ("b", b)):
            if not (arr.flags.c_contiguous and arr.dtype == np.float64):
                raise ValueError(f"{name} must be a C-contiguous float64 array")
        n, m = H.shape[0], b.shape[0]
        self._keep = (H, f, A, b)
        upper, sense = _daqp_bounds(m, 0)
        self.upper, self.sense = upper.copy(), sense.copy()
        self.x = np.zeros(n)
        self.lam = np.zeros(max(m, 1))
        self.prob = np.zeros(PROBLEM_WORDS, dtype=np.int64)
        write_problem(
            self.prob,
            n,
            m,
            {
                "H": H.ctypes.data,
                "f": f.ctypes.data,
                "A": A.ctypes.data,
                "bupper": self.upper.ctypes.data,
                "blower": b.ctypes.data,
                "sense": self.sense.ctypes.data,
            },
        )
        self.res = np.zeros(RESULT_WORDS, dtype=np.int64)
        write_result(self.res, self.x.ctypes.data, self.lam.ctypes.data)
        self.settings = default_settings()

    def solve(self) -> tuple[int, int]:
        """``(DAQP exit flag, iterations)``; the solution is in :attr:`x`."""
        flag, its = solve_direct(self.res, self.prob, self.settings)
        return int(flag), int(its)


def default_settings() -> FloatArray:
    """DAQP's default settings (its own function fills them), primal tolerance as tandem's."""
    if _LIBRARY is None or not _layout_checked():
        raise RuntimeError("DAQP's C interface is not available in this release")
    buf = np.zeros(SETTINGS_WORDS)
    fn = ctypes.CDLL(_LIBRARY).daqp_default_settings
    fn.argtypes, fn.restype = [ctypes.c_void_p], None
    fn(buf.ctypes.data)
    if buf[0] != 1e-6 or buf[1] != 1e-12:  # primal_tol, dual_tol: DAQP's documented defaults
        raise RuntimeError("DAQP's settings are not laid out as expected")
    buf[0] = PRIMAL_TOLERANCE
    return buf


_DIRECT: bool | None = None


def direct_available() -> bool:
    """Whether :class:`DaqpCall` may be used: a checked release that passes a self-check.

    The self-check (once per process) solves a feasible and an infeasible problem both ways and
    requires the same bits, exit flags and iteration counts as ``daqp.solve``.
    """
    global _DIRECT
    if _DIRECT is None:
        _DIRECT = _LIBRARY is not None and _layout_checked() and _self_check()
    return _DIRECT


def _self_check() -> bool:
    from tandem.control.solvers import daqp_once

    rng = np.random.default_rng(7)
    n, m = 7, 12
    M = rng.normal(size=(n, n))
    H = M @ M.T + np.eye(n)
    A = rng.normal(size=(m, n))
    cases = [
        (H, rng.normal(size=n), A, rng.normal(size=m) - 1.0),  # feasible, some rows active
        (H, rng.normal(size=n), np.vstack([A[:1], -A[:1]]), np.array([1.0, 1.0])),  # infeasible
    ]
    try:
        for H_, f_, A_, b_ in cases:
            bufs = [np.ascontiguousarray(a, dtype=np.float64) for a in (H_, f_, A_, b_)]
            call = DaqpCall(*bufs)
            flag, its = call.solve()
            x, ref_flag, ref_its = daqp_once(bufs[0], bufs[1], bufs[2], bufs[3], 0)
            if ref_flag != flag or ref_its != its:
                return False
            if flag in (1, 2) and not np.array_equal(x, call.x):
                return False
    except (RuntimeError, ValueError, OSError):
        return False
    return True
