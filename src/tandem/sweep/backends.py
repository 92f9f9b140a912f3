"""Where a sweep's trials run: in this process, a local process pool, or Ray.

:func:`execute` yields one record per trial as trials finish (in the order they finish), and
stops cleanly when ``stop()`` turns true (SIGINT/SIGTERM): trials not started are not run, the
running ones end at their next tick with the status ``interrupted`` (a rerun runs them again).

- ``serial``: one after the other, in this process.
- ``process``: a :class:`concurrent.futures.ProcessPoolExecutor` with one worker per core by
  default. ``spawn`` (default) starts clean interpreters, each importing tandem once (about 1 s,
  in parallel, once per sweep). ``fork`` skips that only when this process has already imported
  the simulator, and copies this process's state mid-flight (the progress bar's thread, locks);
  measured on the 2-core machine (``python -m tandem.sweep.bench``), the two run 40 trials within
  10 % of each other, so the safe one is the default.
- ``ray``: ``@ray.remote`` tasks (one CPU each) on a running cluster (``address``), or on a local
  Ray of ``num_cpus = workers`` that tandem starts and stops: a lean head (:func:`_lean_head`:
  no autoscaler, log monitor or dashboard; the workers' output stays in Ray's session folder),
  or ``ray.init``'s where this Ray's node class does not fit it. Ray is optional:
  ``pip install "ray>=2.11,<3"``. On a cluster, every node needs tandem installed and the
  sweep's CSV and calibration files at the same paths.
"""

from __future__ import annotations

import inspect
import logging
import multiprocessing
import os
import signal
import socket
import time
import warnings
from collections.abc import Callable, Generator, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from enum import Enum
from typing import Any

from tandem.provenance import available_cores
from tandem.runtime import signals
from tandem.sim.pool import end_broken
from tandem.sweep.design import TrialSpec
from tandem.sweep.exceptions import BackendUnavailableError, SweepError
from tandem.sweep.runner import failed_record, not_run_record, run_trial

__all__ = [
    "DEFAULT_START_METHOD",
    "Backend",
    "Records",
    "TrialFunction",
    "available_cores",
    "check_available",
    "check_reachable",
    "execute",
]

TrialFunction = Callable[[TrialSpec], dict[str, Any]]
#: The records of a sweep's trials as they finish; ``close()`` stops the backend.
Records = Generator[dict[str, Any], None, None]
#: The process pool's default start method (see the module docstring and ``tandem.sweep.bench``).
DEFAULT_START_METHOD = "spawn"
#: How long a Ray address may take to accept a connection [s].
_CONNECT_TIMEOUT_S = 5.0
#: HTTP/2's client connection preface (RFC 9113, 3.4), which a gRPC server answers.
_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
#: How often a waiting backend checks for a stop request [s].
_POLL_S = 0.2
_RAY_HINT = 'pip install "ray>=2.11,<3" (into the environment tandem runs in)'


class Backend(Enum):
    """Where the trials run."""

    SERIAL = "serial"
    PROCESS = "process"
    RAY = "ray"

    @classmethod
    def parse(cls, name: str) -> Backend:
        """The backend called ``name``."""
        try:
            return cls(name)
        except ValueError:
            known = ", ".join(b.value for b in cls)
            raise SweepError(f"unknown backend {name!r}; use one of {known}") from None


def check_available(backend: Backend) -> None:
    """Raise :class:`BackendUnavailableError` now if ``backend`` cannot run here (Ray missing)."""
    if backend is Backend.RAY:
        _import_ray()


def _never() -> bool:
    return False


def execute(
    specs: Sequence[TrialSpec],
    *,
    backend: Backend = Backend.PROCESS,
    workers: int | None = None,
    address: str | None = None,
    start_method: str = DEFAULT_START_METHOD,
    fn: TrialFunction = run_trial,
    stop: Callable[[], bool] = _never,
) -> Records:
    """Run ``fn`` on every spec; yield the records as the trials finish (close it when done).

    ``workers``: processes (``process``) or the CPUs of a local Ray (``ray``); default: every
    core. ``fn`` must be a module-level function for ``process`` and ``ray`` (it is pickled).

    Raises:
        SweepError: a bad option (``workers < 1``, ``address`` without Ray, an unknown start
            method).
        BackendUnavailableError: Ray is not installed or cannot start or connect.

    """
    if workers is not None and workers < 1:
        raise SweepError(f"--workers must be >= 1; got {workers}")
    if address is not None and backend is not Backend.RAY:
        raise SweepError(f"--address {address} is a Ray cluster's; use it with --backend ray")
    if not specs:
        return _serial((), fn, stop)
    if backend is Backend.SERIAL:
        return _serial(specs, fn, stop)
    if backend is Backend.PROCESS:
        methods = multiprocessing.get_all_start_methods()
        if start_method not in methods:
            raise SweepError(
                f"start method {start_method!r} is not available here; use one of {methods}"
            )
        n = min(workers or available_cores(), len(specs))
        return _process(specs, fn, stop, n, start_method)
    return _ray(specs, fn, stop, workers, address)


def _serial(specs: Sequence[TrialSpec], fn: TrialFunction, stop: Callable[[], bool]) -> Records:
    for spec in specs:
        if stop():
            return
        yield fn(spec)


# -- the process pool ---------------------------------------------------------------------------
_worker: dict[str, Any] = {}


#: How many new pools a sweep starts after workers died (for the trials the dead ones did not run).
POOL_RESTARTS = 3


def _init_worker(flag: Any, started: Any) -> None:
    """In each worker: SIGINT/SIGTERM and the driver's stop flag end the running trial cleanly."""
    catching = signals.enter_worker(flag)  # the runner stops at its next tick
    _worker.update(flag=flag, started=started, catching=catching)


def _call(fn: TrialFunction, spec: TrialSpec) -> dict[str, Any]:
    flag = _worker.get("flag")
    if (flag is not None and flag.value) or signals.requested() is not None:
        return not_run_record(spec)
    started = _worker.get("started")
    if started is not None:
        started[spec.index] = os.getpid()  # if this process dies now, it dies running this trial
    return fn(spec)


def _process(
    specs: Sequence[TrialSpec],
    fn: TrialFunction,
    stop: Callable[[], bool],
    n: int,
    start_method: str,
) -> Records:
    """The pool's records; a worker that dies fails its own trial only.

    When a worker process dies (killed for memory), the pool breaks and every trial it holds
    fails with it, the other workers' running ones included. Only the trial of the worker that
    died is recorded as failed (its process ended with a signal or an error code); the others,
    started or not, run again in a new pool (at most :data:`POOL_RESTARTS` new pools).
    """
    ctx = multiprocessing.get_context(start_method)
    flag = signals.new_stop_flag(ctx)
    started = ctx.RawArray("i", max(spec.index for spec in specs) + 1)  # the pid running each
    remaining = list(specs)
    for restart in range(POOL_RESTARTS + 1):
        last = restart == POOL_RESTARTS
        remaining = yield from _pool_round(remaining, fn, stop, n, (ctx, flag, started), last)
        if not remaining:
            return


def _pool_round(
    specs: Sequence[TrialSpec],
    fn: TrialFunction,
    stop: Callable[[], bool],
    n: int,
    shared: tuple[Any, Any, Any],
    last: bool,
) -> Generator[dict[str, Any], None, list[TrialSpec]]:
    """One pool's records; returns the trials to run again in a new one (its pool broke)."""
    ctx, flag, started = shared
    pool = ProcessPoolExecutor(
        max_workers=min(n, len(specs)),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(flag, started),
    )
    again: list[TrialSpec] = []
    ended: dict[int, int | None] | None = None  # once broken: each worker's exit, then killed
    try:
        # Workers start while submitting: with SIGINT/SIGTERM blocked they inherit the block, so
        # a Ctrl-C while one imports cannot kill it (its initializer unblocks them, handled).
        # Here, a signal received meanwhile is delivered when the block is lifted.
        with signals.blocked():
            futures: dict[Future[dict[str, Any]], TrialSpec] = {
                pool.submit(_call, fn, spec): spec for spec in specs
            }
        pending = set(futures)
        stopping = bool(flag.value)
        while pending:
            done, pending = wait(pending, timeout=_POLL_S, return_when=FIRST_COMPLETED)
            if not stopping and stop():
                stopping = True
                flag.value = 1
                for f in pending:
                    f.cancel()
            for f in sorted(done, key=lambda f: futures[f].index):
                if f.cancelled():
                    continue
                exc = f.exception()
                spec = futures[f]
                if exc is None:
                    yield f.result()
                elif stopping:  # a worker ended by the stop request: run again next time
                    yield not_run_record(spec)
                elif isinstance(exc, BrokenProcessPool):
                    if ended is None:
                        ended = end_broken(pool)
                    pid = started[spec.index] or None
                    code = ended.get(pid) if pid is not None else None
                    started[spec.index] = 0
                    if code is not None:
                        yield failed_record(
                            spec,
                            exc,
                            f"the worker process running this trial died ({_ended(code)}: "
                            "killed for memory?): ",
                            worker=pid,
                        )
                    elif last:
                        yield failed_record(
                            spec, exc, f"worker processes died in {POOL_RESTARTS + 1} pools: "
                        )
                    else:
                        again.append(spec)  # another worker died: run it in a new pool
                else:  # pragma: no cover - run_trial catches its own errors
                    yield failed_record(spec, exc)
    finally:
        if not again:
            flag.value = 1
        pool.shutdown(wait=True, cancel_futures=True)
    return again


def _ended(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


# -- Ray ----------------------------------------------------------------------------------------
def _ray_call(fn: TrialFunction, spec: TrialSpec) -> dict[str, Any]:
    with signals.catching():  # ray.cancel interrupts the main thread: the runner stops cleanly
        return fn(spec)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise BackendUnavailableError(
            f"--backend ray needs Ray, which is not installed: {_RAY_HINT}"
        ) from None
    return ray


def _start_ray(ray: Any, workers: int | None, address: str | None) -> Callable[[], None] | None:
    """Connect to ``address`` or start a local Ray; returns how to stop it when tandem owns it.

    Either way, SIGINT/SIGTERM stay the stop requests of :func:`tandem.runtime.signals.catching`
    (``ray.init`` puts its own handlers in their place, whose SIGTERM ends this process).
    """
    if ray.is_initialized():
        return None
    if address is not None:
        check_reachable(address)
    try:
        if address is not None:
            _connect(ray, address, log_to_driver=True)
            return None
        cpus = workers or available_cores()
        lean = _start_lean_ray(ray, cpus)
        if lean is not None:
            return lean
        # Ray's processes would inherit a block: its handlers are replaced after the start.
        ray.init(num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING)
        signals.reassert()
    except Exception as exc:
        where = f"connect to the Ray cluster at {address}" if address else "start a local Ray"
        raise BackendUnavailableError(
            f"cannot {where}: {type(exc).__name__}: {exc}"
            + ("" if address else "; try --backend process")
        ) from None
    shutdown: Callable[[], None] = ray.shutdown
    return shutdown


def _connect(ray: Any, address: str, *, log_to_driver: bool) -> None:
    """``ray.init(address)`` as a driver; SIGINT/SIGTERM stay tandem's stop requests.

    Held back while it connects (a connecting driver starts no process to inherit the block),
    then handed to :func:`tandem.runtime.signals.catching`'s handler over ``ray.init``'s own.
    """
    with signals.blocked():
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=log_to_driver)
        signals.reassert()


def _lean_head(num_cpus: int) -> Any | None:
    """A local Ray head node without the processes a sweep does not use, or ``None``.

    ``ray.init`` starts, beside the GCS, the raylet (with its dashboard and runtime-env agents)
    and the workers: the autoscaler's monitor, the log monitor and the dashboard's server, each a
    Python process importing Ray (0.6-0.8 CPU-seconds each, on the cores the trials share), and
    ``ray.shutdown`` waits about 1 s for the monitor. This head leaves those three out: with one
    node of ``num_cpus`` CPUs there is nothing to autoscale and no dashboard to serve, and the
    trials' output stays in the workers' files in Ray's session folder (``log_to_driver``
    off). It is started through Ray's own node class (``ray._private``, not a public API): where
    this Ray's differs, ``None``, and :func:`_start_ray` falls back to ``ray.init``. Without a
    dashboard server the node's web address is ``None``, as Ray itself leaves it when that
    server fails to start. Its workers start with it (:data:`_PRESTART`). A head that fails
    half-way stops what it had started, and raises.
    """
    try:
        from ray._private.node import Node
        from ray._private.parameter import RayParams

        params = RayParams(
            num_cpus=num_cpus,
            include_dashboard=False,
            no_monitor=True,
            include_log_monitor=False,
        )
        options = {"head": True, "shutdown_at_exit": False, "spawn_reaper": True}
        inspect.signature(Node).bind(params, **options)
        if not callable(getattr(Node, "start_api_server", None)):
            return None
    except (ImportError, AttributeError, TypeError):
        return None
    _ensure_auth_token()

    class _Head(Node):  # type: ignore[misc]  # Ray has no type hints here
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            try:
                with _environment(_PRESTART):
                    super().__init__(*args, **kwargs)
            except BaseException:
                if getattr(self, "all_processes", None):
                    self.kill_all_processes(check_alive=False, allow_graceful=False, wait=True)
                raise

        def start_api_server(self, *args: Any, **kwargs: Any) -> None:
            self._webui_url = None

    return _Head(params, **options)


#: The workers start with the raylet, not once the driver has connected: on 2 cores, from
#: ``import ray`` to two tasks done, 2.7-3.2 s against 3.1-3.5 s (five runs each, in turn). As
#: the raylet's environment, which a Ray without the setting ignores (in ``_system_config`` the
#: GCS of such a Ray would refuse it, and the head would fail after 30 s).
_PRESTART = {"RAY_enable_worker_prestart": "1"}


@contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """``values`` in this process's environment while inside (the processes started inherit)."""
    before = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _ensure_auth_token() -> None:
    """What ``ray.init`` does before it starts a cluster: make the token token auth needs."""
    try:
        from ray._private.authentication.authentication_token_setup import (
            ensure_token_if_auth_enabled,
        )
    except ImportError:  # a Ray without token authentication
        return
    ensure_token_if_auth_enabled(None, create_token_if_missing=True)


def _start_lean_ray(ray: Any, num_cpus: int) -> Callable[[], None] | None:
    """Start :func:`_lean_head` and connect to it; returns how to stop both.

    ``None``: this Ray has no such head, or it failed to start (a warning says why), and
    nothing of it is left running; :func:`_start_ray` then starts Ray through ``ray.init``.
    """
    try:
        head = _lean_head(num_cpus)
    except Exception as exc:
        warnings.warn(
            f"the lean local Ray did not start ({type(exc).__name__}: {exc}); starting Ray "
            "through ray.init",
            RuntimeWarning,
            stacklevel=2,
        )
        return None
    if head is None:
        return None

    def stop() -> None:
        try:
            ray.shutdown()
        finally:
            try:
                head.destroy_external_storage()  # (ray.shutdown does it for a head only)
            finally:
                head.kill_all_processes(check_alive=False, allow_graceful=True, wait=True)

    try:
        _connect(ray, head.address, log_to_driver=False)
    except BaseException:
        stop()
        raise
    return stop


def check_reachable(address: str) -> None:
    """Refuse a ``host:port`` (or ``ray://host:port``) address where nothing accepts a connection.

    ``ray.init`` retries such an address for ever, deaf to Ctrl-C. Other forms (``auto``) are
    left to Ray.
    """
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        return
    start = (
        "ray start --head: its client server listens on port 10001"
        if address.startswith("ray://")
        else f"ray start --head --port {port}"
    )
    try:
        with socket.create_connection(
            (host.strip("[]"), int(port)), timeout=_CONNECT_TIMEOUT_S
        ) as conn:
            grpc = _speaks_http2(conn)
    except OSError as exc:
        raise BackendUnavailableError(
            f"cannot connect to the Ray cluster at {address}: nothing answers at {host}:{port} "
            f"({exc.strerror or exc}); start the cluster's head first ({start}), or leave out "
            "--address for a local Ray"
        ) from None
    if not grpc and not _ray_tls():  # ray.init would retry it for ever
        raise BackendUnavailableError(
            f"cannot connect to the Ray cluster at {address}: something answers at {host}:{port}, "
            f"but not a Ray cluster (it does not speak gRPC); give the head's address ({start})"
        )


def _ray_tls() -> bool:
    """Whether Ray is told to use TLS (``RAY_USE_TLS``): its servers then refuse plain HTTP/2."""
    return os.environ.get("RAY_USE_TLS", "").strip().lower() in ("1", "true")


def _speaks_http2(conn: socket.socket) -> bool:
    """Whether the server on ``conn`` answers HTTP/2's preface with a SETTINGS frame (gRPC does).

    Ray's GCS and its client server are gRPC servers; a web server, a database or anything else
    on the port answers otherwise, or not at all (within the connection's timeout).
    """
    conn.sendall(_HTTP2_PREFACE + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00")  # + SETTINGS
    head = b""
    try:
        while len(head) < 9:
            chunk = conn.recv(9 - len(head))
            if not chunk:
                break
            head += chunk
    except OSError:  # a timeout: no answer
        return False
    return len(head) == 9 and head[3] == 0x04  # the frame header's type byte: SETTINGS


def _ray(
    specs: Sequence[TrialSpec],
    fn: TrialFunction,
    stop: Callable[[], bool],
    workers: int | None,
    address: str | None,
) -> Records:
    ray = _import_ray()
    owner = _start_ray(ray, workers, address)
    records = _ray_loop(ray, owner, specs, fn, stop)
    next(records)  # submitted, and inside its ``try``: closing it now stops Ray too
    return records


def _ray_loop(
    ray: Any,
    owner: Callable[[], None] | None,
    specs: Sequence[TrialSpec],
    fn: TrialFunction,
    stop: Callable[[], bool],
) -> Records:
    from ray.exceptions import RayError, TaskCancelledError

    refs: dict[Any, TrialSpec] = {}
    pending: list[Any] = []
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(_ray_call)
        refs = {task.remote(fn, spec): spec for spec in specs}
        pending = list(refs)
        yield {}  # the priming step (:func:`_ray` takes it): no record
        stopping = False
        while pending:
            done, pending = ray.wait(pending, num_returns=len(pending), timeout=_POLL_S)
            if not stopping and stop():
                stopping = True
                for ref in pending:
                    ray.cancel(ref, force=False)
            for ref in sorted(done, key=lambda r: refs[r].index):
                try:
                    yield ray.get(ref)
                except TaskCancelledError:
                    continue
                except RayError as exc:  # stopping: Ray's own processes may have had the signal
                    if stopping:
                        yield not_run_record(refs[ref])
                    else:
                        yield failed_record(refs[ref], exc, "the Ray task failed: ")
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if owner is not None:
            deadline = time.monotonic() + 10.0
            while pending and time.monotonic() < deadline:
                _, pending = ray.wait(pending, num_returns=len(pending), timeout=_POLL_S)
            owner()
