"""A minimal OpenIGTLink client written from the protocol specification, independent of pyigtl.

Only ``socket`` and ``struct`` (plus numpy for the results). It follows the OpenIGTLink
documents (openigtlink/OpenIGTLink, ``Documents/Protocol``):

* ``header.md``: a 58-byte big-endian header, ``V`` uint16, ``TYPE`` char[12], ``DEVICE_NAME``
  char[20] (unused bytes padded with 0), ``TIME_STAMP`` uint64, ``BODY_SIZE`` uint64 and ``CRC``
  uint64, the ECMA-182 CRC-64 of the body (polynomial 0x42F0E1EBA9EA3693, processed most
  significant bit first from 0, no final xor, as ``crc64()`` in ``Source/igtlutil/igtl_util.c``).
* ``timestamp.md``: the time stamp is 32.32 fixed point, seconds since 1970 UTC.
* ``transform.md``: 12 float32, R11 R21 R31 R12 R22 R32 R13 R23 R33 (the rotation's columns),
  then TX TY TZ in millimetres.
* ``point.md``: per point, name char[64], group char[32], RGBA 4×uint8, X Y Z float32 [mm],
  diameter float32 [mm], owner char[20] (136 bytes).
* ``v3_proposal.md``: with header version 2 the body starts with an extended header
  (uint16 size, uint16 metadata header size, uint32 metadata size, uint32 message id) and ends
  with the metadata; the content lies between.
"""

from __future__ import annotations

import socket
import struct
import time
from dataclasses import dataclass

import numpy as np

HEADER = struct.Struct(">H12s20sQQQ")
HEADER_SIZE = 58
assert HEADER.size == HEADER_SIZE
CRC64_POLY = 0x42F0E1EBA9EA3693
_MASK64 = (1 << 64) - 1
TRANSFORM_BODY = struct.Struct(">12f")
POINT_ITEM = struct.Struct(">64s32s4B3ff20s")
POINT_ITEM_SIZE = 136
assert POINT_ITEM.size == POINT_ITEM_SIZE
EXTENDED_HEADER = struct.Struct(">HHII")


class ProtocolError(Exception):
    """The bytes on the wire do not follow the OpenIGTLink specification."""


def _crc64_of_byte(byte: int) -> int:
    """CRC-64 register after one byte from 0, bit by bit, most significant bit first."""
    crc = byte << 56
    for _ in range(8):
        crc = ((crc << 1) ^ CRC64_POLY) if crc & (1 << 63) else (crc << 1)
        crc &= _MASK64
    return crc


_CRC64_TABLE = [_crc64_of_byte(b) for b in range(256)]


def crc64(data: bytes, crc: int = 0) -> int:
    """CRC-64 (ECMA-182) of ``data``: the table-driven form of the bitwise definition."""
    table = _CRC64_TABLE
    for byte in data:
        crc = table[byte ^ (crc >> 56)] ^ ((crc << 8) & _MASK64)
    return crc


def _fixed_string(field: bytes, what: str) -> str:
    """An ASCII string in a fixed-size field: text, then only zero bytes."""
    text, _, padding = field.partition(b"\0")
    if padding.strip(b"\0"):
        raise ProtocolError(f"{what} {field!r} is not zero-padded")
    try:
        return text.decode("ascii")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"{what} {field!r} is not ASCII") from exc


@dataclass(frozen=True)
class Header:
    version: int
    type_name: str
    device_name: str
    timestamp_s: float
    body_size: int
    crc: int


@dataclass(frozen=True)
class Message:
    header: Header
    body: bytes

    @property
    def content(self) -> bytes:
        """The body without the version-3 extended header and metadata."""
        if self.header.version < 2:
            return self.body
        ext_size, meta_header_size, meta_size, _ = EXTENDED_HEADER.unpack_from(self.body)
        end = len(self.body) - meta_header_size - meta_size
        if ext_size < EXTENDED_HEADER.size or end < ext_size:
            raise ProtocolError(f"bad extended header in {self.header.device_name}")
        return self.body[ext_size:end]


def parse_header(raw: bytes) -> Header:
    """Parse the 58-byte message header."""
    if len(raw) != HEADER_SIZE:
        raise ProtocolError(f"header must be {HEADER_SIZE} bytes; got {len(raw)}")
    version, type_field, name_field, stamp, body_size, crc = HEADER.unpack(raw)
    if version not in (1, 2):
        raise ProtocolError(f"unknown header version {version}")
    seconds, fraction = stamp >> 32, stamp & 0xFFFFFFFF
    return Header(
        version=version,
        type_name=_fixed_string(type_field, "type name"),
        device_name=_fixed_string(name_field, "device name"),
        timestamp_s=seconds + fraction / 2**32,
        body_size=body_size,
        crc=crc,
    )


def transform_from_content(content: bytes) -> np.ndarray:
    """The (4, 4) matrix of a TRANSFORM body (translation as sent, in mm)."""
    if len(content) != TRANSFORM_BODY.size:
        raise ProtocolError(f"TRANSFORM body must be 48 bytes; got {len(content)}")
    v = TRANSFORM_BODY.unpack(content)
    T = np.eye(4)
    T[:3, 0] = v[0:3]  # R11 R21 R31: first column
    T[:3, 1] = v[3:6]
    T[:3, 2] = v[6:9]
    T[:3, 3] = v[9:12]
    return T


@dataclass(frozen=True)
class Point:
    name: str
    group: str
    rgba: tuple[int, int, int, int]
    xyz_mm: tuple[float, float, float]
    diameter_mm: float
    owner: str


def points_from_content(content: bytes) -> list[Point]:
    """The points of a POINT body."""
    if len(content) % POINT_ITEM_SIZE:
        raise ProtocolError(f"POINT body of {len(content)} bytes is not a multiple of 136")
    points = []
    for offset in range(0, len(content), POINT_ITEM_SIZE):
        name, group, r, g, b, a, x, y, z, diameter, owner = POINT_ITEM.unpack_from(content, offset)
        points.append(
            Point(
                _fixed_string(name, "point name"),
                _fixed_string(group, "point group"),
                (r, g, b, a),
                (x, y, z),
                diameter,
                _fixed_string(owner, "point owner"),
            )
        )
    return points


class RawIGTLClient:
    """Connects to an OpenIGTLink server and reads whole, CRC-checked messages."""

    def __init__(self, host: str, port: int, timeout_s: float = 5.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout_s)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> RawIGTLClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read_exactly(self, n: int, deadline: float) -> bytes:
        chunks = []
        while n > 0:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError("no complete OpenIGTLink message in time")
            self.sock.settimeout(remaining)
            chunk = self.sock.recv(min(n, 1 << 16))
            if not chunk:
                raise ConnectionError("server closed the connection")
            chunks.append(chunk)
            n -= len(chunk)
        return b"".join(chunks)

    def read_message(self, timeout_s: float = 5.0) -> Message:
        """Read one message; raises ProtocolError if its CRC does not match its body."""
        deadline = time.monotonic() + timeout_s
        header = parse_header(self._read_exactly(HEADER_SIZE, deadline))
        body = self._read_exactly(header.body_size, deadline) if header.body_size else b""
        if crc64(body) != header.crc:
            raise ProtocolError(
                f"CRC of {header.device_name!r}: header says {header.crc:#018x}, "
                f"body gives {crc64(body):#018x}"
            )
        return Message(header, body)

    def read_until(self, device_name: str, timeout_s: float = 5.0) -> list[Message]:
        """Read messages up to and including the first one named ``device_name``."""
        deadline = time.monotonic() + timeout_s
        messages = []
        while True:
            message = self.read_message(max(deadline - time.monotonic(), 0.001))
            messages.append(message)
            if message.header.device_name == device_name:
                return messages
