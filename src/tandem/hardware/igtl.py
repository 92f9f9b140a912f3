"""Stream the robot's poses and the goal path to 3D Slicer over OpenIGTLink (with ``pyigtl``).

The streamer is an OpenIGTLink *server*: Slicer's OpenIGTLinkIF module connects to it as a client
(its default port is 18944). Each control tick :meth:`IGTLStreamer.send_poses` sends three
TRANSFORM messages, ``Flange``, ``CDMBase`` and ``Tip``, each the pose of that frame in the robot
``base`` frame; :meth:`IGTLStreamer.send_path` sends the goal path as one POINT message, ``Path``.

Units: the library's inputs are SI (metres); OpenIGTLink and Slicer work in millimetres, so
translations and point positions are converted to mm at this boundary. Rotations are sent as they
are. The frames are the robot's, not Slicer's RAS/LPS; registering to image data is Slicer's job.

Why the server class replaces ``pyigtl.OpenIGTLinkServer.__init__`` and its request handler:

* pyigtl's constructor installs SIGTERM/SIGINT handlers. Off the main thread that raises
  ``ValueError``; on the main thread it takes over the application's Ctrl-C handling.
* It binds only 127.0.0.1 or the address of a named network interface, not a given host.
* It sets ``allow_reuse_address`` on the standard library's ``TCPServer`` class, for every
  server in the process, and its ``start()`` spawns a thread that logs every 5 s.
* Its request handler never notices a client that has closed its socket (it spins until a send
  fails, then prints a traceback), and it cannot tell anyone that a new client has connected.

So :class:`_StreamServer` calls ``OpenIGTLinkBase.__init__`` and ``socketserver.TCPServer.__init__``
itself and serves clients with :class:`_ClientHandler`. pyigtl's message classes, outgoing queue
and shutdown are used unchanged, except that the path's POINT message is packed once, in linear
time (:class:`_PathMessage`): pyigtl's own packing is quadratic in the number of points.

One client is served at a time (``socketserver.TCPServer`` is synchronous); a second client's
connection waits until the first one closes. When a client connects, anything queued for an
earlier client is dropped and the last path is sent to it first, so a Slicer that reconnects sees
the path again without a periodic re-send. Bytes a client sends are read and discarded.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import selectors
import socket
import socketserver
import struct
import threading
import time
from dataclasses import dataclass
from numbers import Integral, Real
from types import TracebackType
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from tandem.errors import InvalidInputError
from tandem.hardware.interfaces import DeviceError, DeviceFault
from tandem.units import mm_from_m

try:
    import pyigtl
    from pyigtl.comm import OpenIGTLinkBase
except ImportError as exc:  # pragma: no cover - pyigtl is in the hardware and dev extras
    raise ImportError(
        "tandem.hardware.igtl needs pyigtl; install it with `pip install 'tandem[hardware]'`"
    ) from exc

logger = logging.getLogger(__name__)

#: Device names of the messages, as they appear in Slicer.
FLANGE_DEVICE = "Flange"
CDMBASE_DEVICE = "CDMBase"
TIP_DEVICE = "Tip"
PATH_DEVICE = "Path"
#: Slicer's OpenIGTLinkIF default port.
SLICER_DEFAULT_PORT = 18944

_DEVICE = "OpenIGTLink"  # the device named in DeviceError messages
_MAX_PLAUSIBLE_M = 10.0  # a translation beyond this [m] was almost surely given in millimetres
_RATE_SLACK_S = 1e-9  # float rounding of the caller's time stamps [s]
_POLL_S = 0.05  # longest wait of the client handler between checks [s]
_SEND_TIMEOUT_S = 2.0  # a client that accepts no data for this long is dropped [s]
_PATH_RGBA = (0, 170, 255, 255)
_PATH_DIAMETER_MM = 1.0


@dataclass(frozen=True)
class IGTLSettings:
    """Where and how often to stream.

    Attributes:
        port: TCP port to listen on, 1–65535 (Slicer's default is 18944).
        host: address to bind, exactly as given. Loopback by default: only programs on this
            machine can connect. ``"0.0.0.0"`` accepts every IPv4 interface.
        rate_hz: at most this many pose updates per second [Hz], judged by the ``time_s`` the
            caller passes; ``None`` sends every update.

    Raises:
        InvalidInputError: a field is out of range; the message names it, its value and what is
            allowed.

    """

    port: int
    host: str = "127.0.0.1"
    rate_hz: float | None = None

    def __post_init__(self) -> None:
        port = self.port
        if isinstance(port, bool) or not isinstance(port, Integral) or not 1 <= port <= 65535:
            raise InvalidInputError(f"port must be an integer in 1–65535; got {port!r}")
        object.__setattr__(self, "port", int(port))
        host = self.host
        if not isinstance(host, str) or not host or host != host.strip() or " " in host:
            raise InvalidInputError(
                f"host must be a non-empty address or host name without spaces (such as "
                f"'127.0.0.1', or '0.0.0.0' for every interface); got {host!r}"
            )
        rate = self.rate_hz
        if rate is not None and (
            isinstance(rate, bool)
            or not isinstance(rate, Real)
            or not math.isfinite(rate)
            or rate <= 0.0
        ):
            raise InvalidInputError(
                f"rate_hz must be None (send every update) or a finite rate > 0 Hz; got {rate!r}"
            )
        if rate is not None:
            object.__setattr__(self, "rate_hz", float(rate))


@dataclass(frozen=True)
class IGTLCounts:
    """What a streamer has done so far.

    Attributes:
        updates_sent: ``send_poses`` calls that sent at least one pose.
        updates_rate_limited: calls dropped because they came sooner than ``1 / rate_hz``.
        updates_without_client: calls dropped because no client was connected.
        nonfinite_poses: poses skipped because they held NaN or infinity (counted on every call).
        connections: clients that have connected.

    """

    updates_sent: int
    updates_rate_limited: int
    updates_without_client: int
    nonfinite_poses: int
    connections: int


class _StreamServer(pyigtl.OpenIGTLinkServer):  # type: ignore[misc]  # pyigtl is untyped
    """pyigtl's server without its constructor: no signal handlers, binds ``address`` exactly."""

    allow_reuse_address = True  # restart on a port whose old connections are in TIME_WAIT

    def __init__(self, address: tuple[Any, ...], family: socket.AddressFamily) -> None:
        OpenIGTLinkBase.__init__(self)
        self.host, self.port = address[0], address[1]
        self.address_family = family
        self.path_message: Any = None  # re-sent first to every client that connects
        self.connections = 0
        self.wake = threading.Event()  # set when there is something to send
        self._client: socket.socket | None = None
        self._thread: threading.Thread | None = None
        socketserver.TCPServer.__init__(self, address, _ClientHandler)  # binds and listens

    def start(self) -> None:
        """Serve clients on a daemon thread (without pyigtl's status-printing thread)."""
        self._thread = threading.Thread(
            target=self.serve_forever, kwargs={"poll_interval": _POLL_S}, daemon=True
        )
        self._thread.name = f"tandem-igtl-{self.port}"
        self._thread.start()

    def queue(self, messages: list[Any]) -> bool:
        """Queue messages for the connected client; False (nothing queued) when none is."""
        with self.lock_outgoing_messages:
            if not self._connected:
                return False
            self.outgoing_messages.extend(messages)
        self.wake.set()
        return True

    def set_path(self, message: Any) -> bool:
        """Remember the path and queue it for the connected client, if there is one."""
        with self.lock_outgoing_messages:
            self.path_message = message
            if not self._connected:
                return False
            self.outgoing_messages.append(message)
        self.wake.set()
        return True

    def client_connected(self, client: socket.socket) -> None:
        """Called by the handler: drop what was queued for an earlier client, queue the path."""
        with self.lock_outgoing_messages:
            self.outgoing_messages.clear()
            if self.path_message is not None:
                self.outgoing_messages.append(self.path_message)
            self._client = client
            self._connected = True
            self.connections += 1
        self.wake.set()

    def client_gone(self) -> None:
        """Called by the handler when its client has gone."""
        with self.lock_outgoing_messages:
            self._connected = False
            self._client = None
            self.outgoing_messages.clear()

    def stop(self) -> None:
        """Drop the client, stop serving and close the listening socket."""
        self.communication_thread_stop_requested = True
        self.wake.set()
        client = self._client  # no lock: the handler may hold it while it packs a message
        if client is not None:
            # Unblocks a handler stuck in sendall to a client that does not read.
            with contextlib.suppress(OSError):
                client.shutdown(socket.SHUT_RDWR)
        self._close_server()  # pyigtl: shutdown() (waits for serve_forever), server_close()
        if self._thread is not None:
            self._thread.join(timeout=_SEND_TIMEOUT_S)


class _PathMessage(pyigtl.PointMessage):  # type: ignore[misc]  # pyigtl is untyped
    """pyigtl's POINT message, packed once and in linear time.

    pyigtl's ``PointMessage`` builds its body by ``+=`` on bytes, which is quadratic in the number
    of points (about 12 s for 10 000), and would run again, holding the send queue's lock, at
    every reconnect. This packs the same fields, in pyigtl's layout, once, on the caller's thread.
    """

    _ITEM = struct.Struct(">64s32s4B3ff20s")  # name, group, RGBA, X Y Z [mm], diameter [mm], owner

    def __init__(self, positions_mm: npt.NDArray[np.float64], names: list[str]) -> None:
        super().__init__(
            positions=positions_mm,
            names=names,
            rgba_colors=_PATH_RGBA,
            diameters=_PATH_DIAMETER_MM,
            groups=PATH_DEVICE,
            device_name=PATH_DEVICE,
        )
        self._packed: bytes = super().pack()

    def _pack_content(self) -> bytes:
        names, groups, rgba, xyz, diameters, owners = self._get_properties_as_arrays()
        return b"".join(
            self._ITEM.pack(
                names[i].encode("utf8"),
                groups[i].encode("utf8"),
                *(int(c) for c in rgba[i]),
                *(float(v) for v in xyz[i]),
                float(diameters[i]),
                owners[i].encode("utf8"),
            )
            for i in range(len(names))
        )

    def pack(self) -> bytes:
        """The whole message (header and body), as packed when it was made."""
        return self._packed


class _ClientHandler(socketserver.BaseRequestHandler):
    """Serves one connected client until it closes, fails, or the server stops."""

    def handle(self) -> None:
        server = cast(_StreamServer, self.server)
        client = cast(socket.socket, self.request)
        client.settimeout(_SEND_TIMEOUT_S)
        incoming = selectors.DefaultSelector()  # not select.select: it fails for fds ≥ 1024
        incoming.register(client, selectors.EVENT_READ)
        server.client_connected(client)
        logger.info("OpenIGTLink client connected from %s", self.client_address)
        try:
            while not server.communication_thread_stop_requested:
                server.wake.wait(_POLL_S)
                server.wake.clear()
                while server._send_queued_message_from_socket(client):
                    pass
                if _peer_closed(client, incoming):
                    break
        except OSError as exc:
            logger.info("OpenIGTLink client %s dropped: %s", self.client_address, exc)
        except Exception:  # never let a client take the server down
            logger.exception("OpenIGTLink client %s failed", self.client_address)
        finally:
            incoming.close()
            server.client_gone()
        logger.info("OpenIGTLink client %s disconnected", self.client_address)


def _peer_closed(client: socket.socket, incoming: selectors.BaseSelector) -> bool:
    """Read and discard what the client sent; True when it has closed the connection."""
    return bool(incoming.select(timeout=0.0)) and client.recv(65536) == b""


def _pose_mm(name: str, value: npt.ArrayLike) -> np.ndarray[Any, np.dtype[np.float64]] | None:
    """``value`` as a (4, 4) pose with its translation in mm; None when it is not finite."""
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a numeric (4, 4) pose [m]; got {value!r}") from exc
    if T.shape != (4, 4):
        raise InvalidInputError(f"{name} must have shape (4, 4); got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        return None
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InvalidInputError(f"{name} last row must be [0, 0, 0, 1]; got {T[3].tolist()}")
    distance_m = float(np.linalg.norm(T[:3, 3]))
    if distance_m > _MAX_PLAUSIBLE_M:
        raise InvalidInputError(
            f"{name} translation is {distance_m:g} m from the robot base, beyond the plausible "
            f"{_MAX_PLAUSIBLE_M:g} m; poses are in metres (did you pass millimetres? use "
            "tandem.units.m_from_mm)"
        )
    T_mm = T.copy()
    T_mm[:3, 3] = mm_from_m(T[:3, 3])
    return T_mm


class IGTLStreamer:
    """An OpenIGTLink server that streams tandem's poses and goal path to 3D Slicer.

    Build it anywhere (any thread); :meth:`start` opens the server, :meth:`stop` closes it. It
    never installs signal handlers. ``send_*`` calls come from one thread (the control loop);
    they queue messages and return at once, and a background thread sends them.

    Example::

        with IGTLStreamer(IGTLSettings(port=18944, rate_hz=30.0)) as igtl:
            igtl.send_path(p_base_path_m)
            igtl.send_poses(time_s, T_base_flange, T_base_cdmbase, T_base_tip)

    Args:
        settings: port, bind address and rate limit.

    """

    def __init__(self, settings: IGTLSettings) -> None:
        self.settings = settings
        self._server: _StreamServer | None = None
        self._path_message: Any = None
        self._last_sent_s: float | None = None
        self._sent = 0
        self._rate_limited = 0
        self._without_client = 0
        self._nonfinite = 0
        self._connections_before = 0  # clients of servers that have been stopped

    def start(self) -> None:
        """Open the server; does nothing if it is already open.

        Raises:
            DeviceError: the address cannot be resolved or bound (for example the port is in use);
                its one-line message names the host and port.

        """
        if self._server is not None:
            return
        host, port = self.settings.host, self.settings.port
        try:
            family, _, _, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
            server = _StreamServer(address, family)
        except OSError as exc:
            reason = exc.strerror or str(exc)
            if exc.errno == errno.EADDRINUSE:
                reason += " (another program, such as a running tandem or Slicer, uses it; pick another port)"
            raise DeviceError(
                _DEVICE,
                DeviceFault.CONFIGURATION,
                f"cannot listen for OpenIGTLink clients on {host}:{port}: {reason}",
            ) from exc
        server.path_message = self._path_message
        server.start()
        self._server = server
        logger.info("OpenIGTLink server listening on %s:%d", host, port)

    def stop(self) -> None:
        """Close the server and drop the client; idempotent, never raises."""
        server, self._server = self._server, None
        if server is None:
            return
        self._connections_before += server.connections
        try:
            server.stop()
        except Exception:  # stop() is called on every exit path: it must not raise
            logger.exception("closing the OpenIGTLink server failed")

    def __enter__(self) -> IGTLStreamer:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    @property
    def address(self) -> tuple[str, int] | None:
        """The (host, port) the server listens on; None when it is not open."""
        if self._server is None:
            return None
        bound = self._server.server_address
        return str(bound[0]), int(bound[1])

    @property
    def client_connected(self) -> bool:
        """Whether a client (Slicer) is connected now."""
        return self._server is not None and bool(self._server.is_connected())

    @property
    def counts(self) -> IGTLCounts:
        """What the streamer has sent and skipped so far."""
        connections = self._connections_before
        if self._server is not None:
            connections += self._server.connections
        return IGTLCounts(
            self._sent, self._rate_limited, self._without_client, self._nonfinite, connections
        )

    def send_poses(
        self,
        time_s: float,
        T_base_flange: npt.ArrayLike,
        T_base_cdmbase: npt.ArrayLike,
        T_base_tip: npt.ArrayLike,
    ) -> bool:
        """Send the three poses as TRANSFORM messages ``Flange``, ``CDMBase`` and ``Tip``.

        Each is the frame's pose in the robot base frame, with its translation converted from
        metres to millimetres. A pose holding NaN or infinity is skipped and counted (the others
        are still sent). With ``rate_hz`` set, an update is sent only when at least
        ``1 / rate_hz`` seconds of ``time_s`` have passed since the last one sent, so the rate
        never exceeds ``rate_hz``; a ``time_s`` earlier than the last one restarts the clock.
        The header time stamp is the wall-clock time of the call (seconds since 1970, UTC), as
        the protocol defines it; ``time_s`` may be on any clock.

        Args:
            time_s: the caller's time of this update [s] (runner or simulator clock).
            T_base_flange: (4, 4) pose of the UR flange in the base frame [m].
            T_base_cdmbase: (4, 4) pose of the CDM base in the base frame [m].
            T_base_tip: (4, 4) pose of the CDM tip in the base frame [m].

        Returns:
            Whether the update was sent: False when rate-limited, when no client is connected
            or when every pose was non-finite.

        Raises:
            DeviceError: the streamer is not started.
            InvalidInputError: ``time_s`` is not finite, or a pose is not a (4, 4) transform in
                metres.

        """
        server = self._require_server()
        if not math.isfinite(time_s):
            raise InvalidInputError(f"time_s must be a finite time [s]; got {time_s!r}")
        named = (
            (FLANGE_DEVICE, T_base_flange),
            (CDMBASE_DEVICE, T_base_cdmbase),
            (TIP_DEVICE, T_base_tip),
        )
        poses_mm = [(device, _pose_mm(f"T_base_{device.lower()}", T)) for device, T in named]
        nonfinite = [device for device, T_mm in poses_mm if T_mm is None]
        if nonfinite:
            if self._nonfinite == 0:
                logger.warning("skipping non-finite poses %s (counted from now on)", nonfinite)
            self._nonfinite += len(nonfinite)
        rate = self.settings.rate_hz
        last = self._last_sent_s
        if (
            rate is not None
            and last is not None
            and 0.0 <= time_s - last < 1.0 / rate - _RATE_SLACK_S
        ):
            self._rate_limited += 1
            return False
        if not server.is_connected():
            self._without_client += 1
            return False
        wall_s = time.time()
        messages = [
            pyigtl.TransformMessage(T_mm, timestamp=wall_s, device_name=device)
            for device, T_mm in poses_mm
            if T_mm is not None
        ]
        if not messages:
            return False
        if not server.queue(messages):  # the client left since the check above
            self._without_client += 1
            return False
        self._last_sent_s = time_s
        self._sent += 1
        return True

    def send_path(self, points_base_m: npt.ArrayLike) -> bool:
        """Send the goal path as one POINT message ``Path`` and remember it for new clients.

        The points are named ``wp0``, ``wp1``, …, in order, with positions in millimetres. The
        path is re-sent first to every client that connects later. May be called before
        :meth:`start`; the path is then sent when a client connects.

        Args:
            points_base_m: (N, 3) waypoints in the robot base frame [m], N ≥ 1.

        Returns:
            Whether it was queued for a client connected now.

        Raises:
            InvalidInputError: the points are not a finite (N, 3) array in metres.

        """
        try:
            p = np.asarray(points_base_m, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(
                f"points_base_m must be a numeric (N, 3) array [m]; got {points_base_m!r}"
            ) from exc
        if p.ndim != 2 or p.shape[0] < 1 or p.shape[1] != 3:
            raise InvalidInputError(
                f"points_base_m must have shape (N, 3), N ≥ 1; got shape {p.shape}"
            )
        if not np.all(np.isfinite(p)):
            raise InvalidInputError("points_base_m must be finite")
        farthest_m = float(np.max(np.linalg.norm(p, axis=1)))
        if farthest_m > _MAX_PLAUSIBLE_M:
            raise InvalidInputError(
                f"points_base_m reaches {farthest_m:g} m from the robot base, beyond the "
                f"plausible {_MAX_PLAUSIBLE_M:g} m; points are in metres (did you pass "
                "millimetres? use tandem.units.m_from_mm)"
            )
        message = _PathMessage(mm_from_m(p), [f"wp{i}" for i in range(p.shape[0])])
        self._path_message = message
        return self._server is not None and bool(self._server.set_path(message))

    def _require_server(self) -> _StreamServer:
        if self._server is None:
            raise DeviceError(
                _DEVICE,
                DeviceFault.CONFIGURATION,
                "the streamer is not started; call start() or use it in a `with` block",
            )
        return self._server


__all__ = [
    "CDMBASE_DEVICE",
    "FLANGE_DEVICE",
    "PATH_DEVICE",
    "SLICER_DEFAULT_PORT",
    "TIP_DEVICE",
    "IGTLCounts",
    "IGTLSettings",
    "IGTLStreamer",
]
