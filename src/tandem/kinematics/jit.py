"""numba for tandem's compiled tick: whether it is there, and where its on-disk cache goes.

The compiled kernels (:mod:`tandem.kinematics.compiled`, :mod:`tandem.control.compiled`) are
``@njit(cache=True)``: the first call on a machine compiles them (seconds) and writes the machine
code to disk; every later process loads it (well under a second). numba writes its cache beside
the source (``__pycache__``) when that folder is writable, else into the user's cache folder
(``~/.cache/numba``). Where neither is writable (a read-only install run by a user without a home
folder, a locked-down container), :func:`configure_cache` points ``NUMBA_CACHE_DIR`` at a folder
under the system's temporary directory, so the compile is still paid once per machine and not once
per process. ``NUMBA_CACHE_DIR`` set by the user always wins.

numba invalidates a cached function when *its own* source file changes, not when a kernel it
calls from another file does: a cached tick kernel would keep the machine code of an old fixture
kernel. :func:`njit` therefore adds the hash of every kernel file (:func:`kernel_files`: each
module of tandem that compiles with this decorator) to each cached function's source stamp, so
that any change to any of them recompiles all of them.

Nothing here imports numba: :data:`NUMBA_AVAILABLE` looks the package up without loading it, so
that importing tandem stays cheap where the compiled tick is not used.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

#: Whether numba can be imported (looked up, not imported).
NUMBA_AVAILABLE: bool = importlib.util.find_spec("numba") is not None

#: Environment variable numba reads for its cache folder.
CACHE_ENV = "NUMBA_CACHE_DIR"

_PACKAGE_DIR = Path(__file__).resolve().parent.parent  # src/tandem

_MARK = b"from tandem.kinematics.jit import njit"


def kernel_files() -> list[str]:
    """The modules whose code makes up compiled kernels, relative to the package, sorted.

    This module and every module that imports :func:`njit` from it; also
    ``control/compiled/qp.py``, whose DAQP intrinsic is compiled into the tick's kernel, and
    ``kinematics/arm.py``, whose :func:`~tandem.kinematics.arm.dh_link` is compiled from its
    Python source.
    """
    names = {"kinematics/jit.py", "kinematics/arm.py", "control/compiled/qp.py"}
    for path in _PACKAGE_DIR.rglob("*.py"):
        if _MARK in path.read_bytes():
            names.add(path.relative_to(_PACKAGE_DIR).as_posix())
    return sorted(names)


def kernels_hash() -> str:
    """SHA-256 of the kernel files' names and contents (:func:`kernel_files`)."""
    digest = hashlib.sha256()
    for name in kernel_files():
        digest.update(name.encode())
        digest.update((_PACKAGE_DIR / name).read_bytes())
    return digest.hexdigest()


def _writable(folder: Path) -> bool:
    """Whether files can be created in ``folder`` (created if missing)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError:
        return False
    return True


def _user_cache_dir() -> Path:
    """The user-wide folder numba falls back to when the source folder is read-only."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "numba"


def fallback_cache_dir() -> Path:
    """``<tmp>/tandem-numba-cache-<uid>``: the last resort, private to this user."""
    uid = os.getuid() if hasattr(os, "getuid") else 0
    return Path(tempfile.gettempdir()) / f"tandem-numba-cache-{uid}"


def configure_cache(package_dir: Path | None = None) -> str:
    """Make sure numba's on-disk cache has a writable home; call before numba is imported.

    Args:
        package_dir: the folder whose ``__pycache__`` numba would use (tandem's, by default).

    Returns:
        Where the cache goes: ``"NUMBA_CACHE_DIR=<path>"``, ``"beside the source"`` or
        ``"user cache <path>"``.

    """
    preset = os.environ.get(CACHE_ENV)
    if preset:
        return f"{CACHE_ENV}={preset}"
    pkg = package_dir or _PACKAGE_DIR
    if _writable(pkg / "kinematics" / "__pycache__"):
        return "beside the source"
    user = _user_cache_dir()
    if _writable(user):
        return f"user cache {user}"
    folder = fallback_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    os.environ[CACHE_ENV] = str(folder)
    # numba may already be imported: it reads its configuration once, so set it there as well.
    config = sys.modules.get("numba.core.config")
    if config is not None:
        config.__dict__["CACHE_DIR"] = str(folder)
    return f"{CACHE_ENV}={folder}"


#: Where the cache goes, decided when the first kernel module is imported.
CACHE_LOCATION = ""


def njit(fn: Any) -> Any:
    """``numba.njit(cache=True, error_model="numpy")`` with the cache folder configured.

    ``error_model="numpy"``: a division by zero gives inf/NaN as in numpy instead of raising;
    the kernels compute nothing that the reference would divide by zero. The cache entry is
    stamped with :func:`kernels_hash` as well as the function's own file (module docstring).
    """
    global CACHE_LOCATION, _HASH
    if not CACHE_LOCATION:
        CACHE_LOCATION = configure_cache()
        _HASH = kernels_hash()
    import numba

    dispatcher = numba.njit(cache=True, error_model="numpy")(fn)
    index = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    if index is not None and hasattr(index, "_source_stamp"):  # numba's index of this function
        index._source_stamp = (index._source_stamp, _HASH)
    return dispatcher


_HASH = ""


def stamp_of(dispatcher: Any) -> object:
    """The source stamp a kernel's cache entries are checked against (for the tests)."""
    return dispatcher._cache._cache_file._source_stamp
