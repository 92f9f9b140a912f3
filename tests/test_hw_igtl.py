"""The OpenIGTLink streamer, read back by a client written from the spec and by pyigtl."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pyigtl
import pytest
from scipy.spatial.transform import Rotation

from igtl_client import (
    CRC64_POLY,
    Message,
    ProtocolError,
    RawIGTLClient,
    crc64,
    parse_header,
    points_from_content,
    transform_from_content,
)
from tandem.errors import InvalidInputError, TandemError
from tandem.hardware.igtl import IGTLSettings, IGTLStreamer

TIMEOUT_S = 10.0  # generous: a slow 2-core machine under load
F32_RTOL = 2e-7  # float32 has a 24-bit significand: relative error ≤ 2**-24 ≈ 6e-8


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(condition: Callable[[], bool], what: str, timeout_s: float = TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def pose(rotvec: list[float], p_m: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = p_m
    return T


# Three distinct poses whose rotations are far from symmetric, so that a transposed rotation
# or a swapped device name fails the comparisons.
T_FLANGE = pose([0.3, -0.2, 0.9], [0.41, -0.12, 0.33])
T_CDMBASE = pose([0.3, -0.2, 1.2], [0.45, -0.13, 0.30])
T_TIP = pose([1.1, 0.4, -0.7], [0.4562, -0.1378, 0.2891])
PATH_M = np.array([[0.45, -0.10, 0.28], [0.46, -0.11, 0.275], [0.47, -0.125, 0.27]])


def expected_mm(T: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, 3] *= 1000.0
    return out


@pytest.fixture
def streamer() -> Iterator[IGTLStreamer]:
    s = IGTLStreamer(IGTLSettings(port=free_port()))
    s.start()
    yield s
    s.stop()


@contextlib.contextmanager
def raw_client(s: IGTLStreamer) -> Iterator[RawIGTLClient]:
    assert s.address is not None
    connections = s.counts.connections
    with RawIGTLClient(*s.address, timeout_s=TIMEOUT_S) as client:
        wait_for(lambda: s.counts.connections > connections and s.client_connected, "connection")
        yield client


def by_name(messages: list[Message]) -> dict[str, Message]:
    return {m.header.device_name: m for m in messages}


def test_settings_defaults_are_loopback_and_every_call() -> None:
    settings = IGTLSettings(port=18944)
    assert (settings.host, settings.rate_hz) == ("127.0.0.1", None)


@pytest.mark.parametrize(
    ("kwargs", "field", "shown"),
    [
        ({"port": 0}, "port", "0"),
        ({"port": 65536}, "port", "65536"),
        ({"port": True}, "port", "True"),
        ({"port": 18944.0}, "port", "18944.0"),
        ({"port": 18944, "host": ""}, "host", "''"),
        ({"port": 18944, "host": "local host"}, "host", "'local host'"),
        ({"port": 18944, "rate_hz": 0.0}, "rate_hz", "0.0"),
        ({"port": 18944, "rate_hz": -5.0}, "rate_hz", "-5.0"),
        ({"port": 18944, "rate_hz": float("nan")}, "rate_hz", "nan"),
        ({"port": 18944, "rate_hz": float("inf")}, "rate_hz", "inf"),
    ],
)
def test_settings_refuse_bad_values_naming_field_and_value(
    kwargs: dict[str, object], field: str, shown: str
) -> None:
    with pytest.raises(InvalidInputError) as info:
        IGTLSettings(**kwargs)  # type: ignore[arg-type]
    message = str(info.value)
    assert message.startswith(field) and shown in message


def test_client_crc64_is_the_specs_ecma182_crc() -> None:
    """The test client's CRC reproduces the reference table of igtl_util.c and the check value."""
    assert crc64(b"") == 0
    assert crc64(b"\x01") == CRC64_POLY == 0x42F0E1EBA9EA3693  # table[1]
    assert crc64(b"\x02") == 0x85E1C3D753D46D26  # table[2]
    assert crc64(b"\xff") == 0x9AFCE626CE85B507  # table[255]
    assert crc64(b"123456789") == 0x6C40DF5F0B497347  # CRC-64/ECMA-182 check value


def test_client_rejects_a_corrupted_body() -> None:
    """The client's CRC check can fail: one flipped bit in the body is caught."""
    listener = socket.create_server(("127.0.0.1", 0))
    with listener, RawIGTLClient("127.0.0.1", listener.getsockname()[1]) as client:
        peer, _ = listener.accept()
        with peer:
            body = struct.pack(">12f", *range(12))
            header = struct.pack(">H12s20sQQQ", 1, b"TRANSFORM", b"Tip", 0, 48, crc64(body))
            corrupted = bytes([body[0] ^ 0x01]) + body[1:]
            peer.sendall(header + body + header + corrupted)
            assert transform_from_content(client.read_message().content)[0, 1] == 3.0
            with pytest.raises(ProtocolError, match="CRC"):
                client.read_message()


def test_raw_client_reads_three_transforms_in_mm(streamer: IGTLStreamer) -> None:
    """Flange, CDMBase and Tip arrive as spec-conformant TRANSFORMs with translations in mm."""
    assert not np.allclose(T_TIP[:3, :3], T_TIP[:3, :3].T, atol=0.1)  # a transpose would fail
    with raw_client(streamer) as client:
        before_s = time.time()
        assert streamer.send_poses(1.0, T_FLANGE, T_CDMBASE, T_TIP)
        messages = by_name(client.read_until("Tip", TIMEOUT_S))
        after_s = time.time()
    assert set(messages) == {"Flange", "CDMBase", "Tip"}
    for name, T in [("Flange", T_FLANGE), ("CDMBase", T_CDMBASE), ("Tip", T_TIP)]:
        header = messages[name].header
        assert header.type_name == "TRANSFORM" and header.body_size == 48
        assert before_s - 1e-3 <= header.timestamp_s <= after_s + 1e-3  # 32.32 s since 1970
        received = transform_from_content(messages[name].content)
        np.testing.assert_allclose(received, expected_mm(T), rtol=F32_RTOL, atol=1e-6)
    # The first three floats on the wire are the rotation's first column (R11, R21, R31) and
    # the last three the translation in mm.
    floats = struct.unpack(">12f", messages["Tip"].content)
    np.testing.assert_allclose(floats[0:3], T_TIP[:3, 0], rtol=F32_RTOL, atol=1e-7)
    np.testing.assert_allclose(floats[3:6], T_TIP[:3, 1], rtol=F32_RTOL, atol=1e-7)
    np.testing.assert_allclose(floats[9:12], [456.2, -137.8, 289.1], rtol=F32_RTOL)


def test_raw_client_reads_path_points_in_mm(streamer: IGTLStreamer) -> None:
    """The path is one POINT message with one point per waypoint, named wp0.., in mm."""
    with raw_client(streamer) as client:
        assert streamer.send_path(PATH_M)
        (message,) = client.read_until("Path", TIMEOUT_S)
    assert message.header.type_name == "POINT"
    points = points_from_content(message.content)
    assert [p.name for p in points] == ["wp0", "wp1", "wp2"]
    np.testing.assert_allclose([p.xyz_mm for p in points], PATH_M * 1000.0, rtol=F32_RTOL)
    assert all(p.diameter_mm > 0 and p.rgba[3] == 255 for p in points)


def test_path_is_sent_to_each_client_that_connects(streamer: IGTLStreamer) -> None:
    """A path set before any client connects reaches the first client and, again, the next one."""
    assert not streamer.send_path(PATH_M)  # nobody connected yet: only remembered
    for _ in range(2):
        with raw_client(streamer) as client:
            (message,) = client.read_until("Path", TIMEOUT_S)
            points = points_from_content(message.content)
            np.testing.assert_allclose(points[-1].xyz_mm, PATH_M[-1] * 1000.0, rtol=F32_RTOL)
        wait_for(lambda: not streamer.client_connected, "the client to be noticed gone")
    assert streamer.counts.connections == 2


def test_newest_path_replaces_the_old_one(streamer: IGTLStreamer) -> None:
    streamer.send_path(PATH_M)
    streamer.send_path(PATH_M[:2] + 0.01)
    with raw_client(streamer) as client:
        (message,) = client.read_until("Path", TIMEOUT_S)
        assert streamer.send_poses(0.0, T_FLANGE, T_CDMBASE, T_TIP)
        later = by_name(client.read_until("Tip", TIMEOUT_S))
    points = points_from_content(message.content)
    np.testing.assert_allclose(
        [p.xyz_mm for p in points], (PATH_M[:2] + 0.01) * 1000.0, rtol=F32_RTOL
    )
    assert "Path" not in later  # sent once on connect, not repeated


def test_large_path_arrives_whole(streamer: IGTLStreamer) -> None:
    """5000 waypoints arrive in order, in mm, with a matching CRC (pyigtl's packer is quadratic)."""
    path_m = np.random.default_rng(7).uniform(-0.5, 0.5, (5000, 3))
    with raw_client(streamer) as client:
        assert streamer.send_path(path_m)
        (message,) = client.read_until("Path", TIMEOUT_S)
    points = points_from_content(message.content)
    assert [p.name for p in points[:2] + points[-1:]] == ["wp0", "wp1", "wp4999"]
    np.testing.assert_allclose(
        [p.xyz_mm for p in points], path_m * 1000.0, rtol=F32_RTOL, atol=1e-4
    )


def test_stop_does_not_hang_on_a_client_that_stopped_reading(streamer: IGTLStreamer) -> None:
    """A client that never reads a 4 MB path (full socket buffers) does not block stop()."""
    with raw_client(streamer):  # connected, never reads
        streamer.send_path(np.random.default_rng(0).uniform(-0.5, 0.5, (30000, 3)))
        time.sleep(0.2)  # let the handler block in sendall
        stopper = threading.Thread(target=streamer.stop)
        stopper.start()
        stopper.join(TIMEOUT_S)
        assert not stopper.is_alive()
    assert streamer.address is None


def test_pyigtl_client_reads_tip_and_path(streamer: IGTLStreamer) -> None:
    """A second, independent reader: pyigtl's own client sees the same values."""
    assert streamer.address is not None
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=streamer.address[1])
    try:
        wait_for(lambda: streamer.client_connected, "pyigtl to connect")
        streamer.send_path(PATH_M)
        assert streamer.send_poses(2.0, T_FLANGE, T_CDMBASE, T_TIP)
        tip = client.wait_for_message("Tip", timeout=TIMEOUT_S)
        path = client.wait_for_message("Path", timeout=TIMEOUT_S)
        flange = client.wait_for_message("Flange", timeout=TIMEOUT_S)
    finally:
        client.stop()
    assert tip is not None and path is not None and flange is not None
    np.testing.assert_allclose(tip.matrix, expected_mm(T_TIP), rtol=F32_RTOL, atol=1e-6)
    np.testing.assert_allclose(flange.matrix, expected_mm(T_FLANGE), rtol=F32_RTOL, atol=1e-6)
    np.testing.assert_allclose(path.positions, PATH_M * 1000.0, rtol=F32_RTOL)
    assert path.names == ["wp0", "wp1", "wp2"]


def _non_loopback_ipv4() -> str | None:
    """The outgoing IPv4 address of this machine (a UDP connect sends no packet), if it has one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("198.51.100.1", 9))  # TEST-NET-2: only picks a route
        except OSError:
            return None
        address = str(s.getsockname()[0])
    return None if address.startswith("127.") or address == "0.0.0.0" else address


def _listening_ipv4_addresses(port: int) -> list[str] | None:
    """Local addresses of the sockets listening on ``port``, from the kernel's table."""
    if not os.path.exists("/proc/net/tcp"):
        return None
    found = []
    with open("/proc/net/tcp") as table:
        for line in table.readlines()[1:]:
            local, _, state = line.split()[1:4]
            address_hex, port_hex = local.split(":")
            if state == "0A" and int(port_hex, 16) == port:  # 0A: LISTEN
                found.append(socket.inet_ntoa(struct.pack("<I", int(address_hex, 16))))
    return found


def _refused(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=2.0):
            return False
    except (ConnectionRefusedError, TimeoutError):
        return True


def test_default_listens_on_loopback_only(streamer: IGTLStreamer) -> None:
    assert streamer.address is not None
    host, port = streamer.address
    assert host == "127.0.0.1"
    listening = _listening_ipv4_addresses(port)
    if listening is not None:  # Linux: the kernel's socket table (psutil is not installed)
        assert listening == ["127.0.0.1"]
    other = _non_loopback_ipv4()
    if other is None:
        pytest.skip("no non-loopback IPv4 address to show a remote connect is refused")
    assert _refused(other, port)


def test_binds_exactly_the_given_host() -> None:
    """A non-loopback host is bound as given (pyigtl's constructor cannot do this)."""
    other = _non_loopback_ipv4()
    if other is None:
        pytest.skip("this machine has no non-loopback IPv4 address to bind")
    port = free_port()
    with IGTLStreamer(IGTLSettings(port=port, host=other)) as s:
        assert s.address == (other, port)
        with socket.create_connection((other, port), timeout=2.0):
            pass
        assert _refused("127.0.0.1", port)


def test_port_in_use_gives_a_one_line_error() -> None:
    with socket.create_server(("127.0.0.1", 0)) as blocker:
        port = blocker.getsockname()[1]
        s = IGTLStreamer(IGTLSettings(port=port))
        with pytest.raises(TandemError) as info:
            s.start()
        s.stop()  # after a failed start: nothing to close, must not raise
    message = str(info.value)
    assert "\n" not in message
    assert f"127.0.0.1:{port}" in message and "in use" in message
    assert s.address is None


def test_unresolvable_host_gives_a_one_line_error() -> None:
    s = IGTLStreamer(IGTLSettings(port=free_port(), host="no-such-host.invalid"))
    with pytest.raises(TandemError, match=r"no-such-host\.invalid:\d+") as info:
        s.start()
    assert "\n" not in str(info.value)


def test_rate_hz_limits_sends(streamer: IGTLStreamer) -> None:
    """At 10 Hz, 100 updates 10 ms apart send 10; the client receives exactly those 10."""
    limited = IGTLStreamer(IGTLSettings(port=free_port(), rate_hz=10.0))
    with limited, raw_client(limited) as client:
        sent = [limited.send_poses(0.01 * i, T_FLANGE, T_CDMBASE, T_TIP) for i in range(100)]
        limited.send_path(PATH_M)  # sent after every queued pose: a marker for "all arrived"
        messages = client.read_until("Path", TIMEOUT_S)
    assert [i for i, ok in enumerate(sent) if ok] == list(range(0, 100, 10))
    assert sum(m.header.device_name == "Tip" for m in messages) == 10
    assert limited.counts.updates_sent == 10 and limited.counts.updates_rate_limited == 90
    # The default (no limit) sends every call.
    with raw_client(streamer):
        assert all(streamer.send_poses(0.001 * i, T_FLANGE, T_CDMBASE, T_TIP) for i in range(5))


def test_rate_limit_restarts_when_the_clock_goes_back() -> None:
    with IGTLStreamer(IGTLSettings(port=free_port(), rate_hz=1.0)) as s, raw_client(s):
        assert s.send_poses(100.0, T_FLANGE, T_CDMBASE, T_TIP)
        assert not s.send_poses(100.5, T_FLANGE, T_CDMBASE, T_TIP)
        assert s.send_poses(0.0, T_FLANGE, T_CDMBASE, T_TIP)  # e.g. the simulator restarted


def test_nothing_is_queued_without_a_client(streamer: IGTLStreamer) -> None:
    """Updates made while nobody listens are dropped, not delivered stale to a later client."""
    assert not streamer.send_poses(0.0, T_FLANGE, T_CDMBASE, T_TIP)
    assert streamer.counts.updates_without_client == 1
    fresh = T_TIP.copy()
    fresh[0, 3] += 0.01
    with raw_client(streamer) as client:
        assert streamer.send_poses(1.0, T_FLANGE, T_CDMBASE, fresh)
        messages = client.read_until("Tip", TIMEOUT_S)
    assert [m.header.device_name for m in messages] == ["Flange", "CDMBase", "Tip"]
    received = transform_from_content(messages[-1].content)
    np.testing.assert_allclose(received, expected_mm(fresh), rtol=F32_RTOL, atol=1e-6)


def test_nonfinite_pose_is_skipped_and_counted(streamer: IGTLStreamer) -> None:
    bad_tip = T_TIP.copy()
    bad_tip[1, 3] = np.nan
    with raw_client(streamer) as client:
        assert streamer.send_poses(0.0, T_FLANGE, T_CDMBASE, bad_tip)
        streamer.send_path(PATH_M)  # marker
        names = [m.header.device_name for m in client.read_until("Path", TIMEOUT_S)]
    assert names == ["Flange", "CDMBase", "Path"]
    assert streamer.counts.nonfinite_poses == 1
    all_bad = np.full((4, 4), np.inf)
    assert not streamer.send_poses(1.0, all_bad, all_bad, all_bad)
    assert streamer.counts.nonfinite_poses == 4


@pytest.mark.parametrize(
    ("poses", "match"),
    [
        ((np.eye(3), T_CDMBASE, T_TIP), r"T_base_flange must have shape \(4, 4\)"),
        ((T_FLANGE, T_CDMBASE, expected_mm(T_TIP)), "T_base_tip .*millimetres"),
        ((T_FLANGE, np.zeros((4, 4)), T_TIP), r"T_base_cdmbase last row"),
    ],
)
def test_send_poses_refuses_malformed_poses(
    streamer: IGTLStreamer, poses: tuple[np.ndarray, ...], match: str
) -> None:
    with pytest.raises(InvalidInputError, match=match):
        streamer.send_poses(0.0, *poses)


@pytest.mark.parametrize(
    ("points", "match"),
    [(np.zeros((0, 3)), "shape"), (np.zeros((3, 2)), "shape"), (PATH_M * 1000.0, "millimetres")],
)
def test_send_path_refuses_malformed_paths(points: np.ndarray, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        IGTLStreamer(IGTLSettings(port=free_port())).send_path(points)


def test_start_on_main_thread_leaves_signal_handlers_alone() -> None:
    """Starting on the main thread changes no handler (pyigtl's constructor would)."""
    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    with IGTLStreamer(IGTLSettings(port=free_port())):
        during = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    assert during == before
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_built_and_started_off_the_main_thread() -> None:
    """Built and started on a worker thread it serves (pyigtl's constructor raises there)."""
    sigint_before = signal.getsignal(signal.SIGINT)
    result: dict[str, object] = {}

    def build() -> None:
        try:
            s = IGTLStreamer(IGTLSettings(port=free_port()))
            s.start()
            result["streamer"] = s
        except Exception as exc:  # reported in the main thread
            result["error"] = exc

    thread = threading.Thread(target=build)
    thread.start()
    thread.join(TIMEOUT_S)
    assert "error" not in result, result.get("error")
    s = result["streamer"]
    assert isinstance(s, IGTLStreamer)
    try:
        assert signal.getsignal(signal.SIGINT) is sigint_before
        with raw_client(s) as client:
            assert s.send_poses(0.0, T_FLANGE, T_CDMBASE, T_TIP)
            assert "Tip" in by_name(client.read_until("Tip", TIMEOUT_S))
    finally:
        s.stop()


def test_stop_is_idempotent_frees_the_port_and_send_after_stop_raises() -> None:
    port = free_port()
    s = IGTLStreamer(IGTLSettings(port=port))
    with s, raw_client(s):  # stop with a client still connected must not hang
        pass
    s.stop()
    assert s.address is None and not s.client_connected
    with pytest.raises(TandemError, match="not started"):
        s.send_poses(0.0, T_FLANGE, T_CDMBASE, T_TIP)
    with IGTLStreamer(IGTLSettings(port=port)) as again:  # the same port can be served again
        assert again.address == ("127.0.0.1", port)


def test_header_parser_reads_the_spec_layout() -> None:
    """The 58-byte header: version, zero-padded names, 32.32 time stamp, body size, CRC."""
    raw = struct.pack(">H12s20sQQQ", 1, b"POINT", b"Path", (5 << 32) | (1 << 31), 136, 7)
    header = parse_header(raw)
    assert (header.version, header.type_name, header.device_name) == (1, "POINT", "Path")
    assert (header.timestamp_s, header.body_size, header.crc) == (5.5, 136, 7)
    with pytest.raises(ProtocolError, match="zero-padded"):
        parse_header(raw[:2] + b"POINT\0X" + raw[9:])
