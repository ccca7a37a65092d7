"""Authenticated PLC commands in the style of AUTOSAR SecOC: the PLC_AUTH frame and its MAC.

Optional (``plc.authentication: secoc``, off by default: the plant's PLC must support it).
The 8-byte PLC_COMMAND frame is full (E2E Profile 2 header and payload), so the
authenticator travels in a second frame, **PLC_AUTH** (DBC id 0x2C0 = PLC TPDO2, 0x280 + the
PLC's node id; no other DBC message uses function code 0x280 with the PLC's node id, and node
ids are distinct), sent by the PLC right after every PLC_COMMAND::

    bytes 0..3  Freshness  32-bit monotonic counter, little endian (like every DBC signal)
    bytes 4..7  Mac        the first 4 bytes of the CMAC, in CMAC output order

``Mac`` = the first :data:`MAC_BYTES` bytes of CMAC-AES-128 (RFC 4493; the
``cryptography`` package) with the 16-byte key over the 14 bytes of
:func:`authenticated_data`: the PLC_COMMAND COB-ID as 2 bytes big endian, the 8
PLC_COMMAND data bytes exactly as sent (E2E header included), the freshness as 4 bytes big
endian (SecOC's DataID | Authentic PDU | complete freshness value).

Freshness: the full 32-bit counter is carried, not SecOC's truncated freshness. With a
separate authenticator frame there is room for it (32 + 32 bits = 8 bytes), and a full value
needs no reconstruction from low bits and no resynchronisation after lost frames (a
truncated value is ambiguous after a loss of more than its range). 2^32 frames last 13.6
years at 10 Hz. The receiver accepts a verified frame only with a freshness strictly greater
than the last accepted one, so a replayed command + authenticator pair fails.

32 MAC bits: a forger without the key guesses right with probability 2^-32 per frame, and
each wrong guess is an E2E-style error at the gateway (``safety.e2e_errors_trip`` of them in
``safety.e2e_error_window_s`` trip FOREIGN_PLC).

Pure: no I/O; the key is passed in, wrapped in :class:`SecOcKey`, whose ``repr`` never shows
it. Reading the key file is the gateway's (:mod:`gateway.plc_auth`).
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass

import can
import cantools.database
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from drivers.common import FrameCodec, Invalid
from drivers.errors import DriverError

AUTH_MESSAGE = "PLC_AUTH"
"""The DBC message of the authenticator."""

KEY_BYTES = 16
"""AES-128: the key is 16 bytes."""

MAC_BYTES = 4
"""The truncated MAC: 32 bits."""

FRESHNESS_MAX = (1 << 32) - 1
"""The largest freshness value (32 bits)."""


class SecOcKey:
    """A 16-byte AES-128 key. Its ``repr`` and ``str`` never show the key material.

    Args:
        material: the 16 key bytes.

    Raises:
        DriverError: not 16 bytes (the message gives the length, never the bytes).
    """

    __slots__ = ("_material",)

    def __init__(self, material: bytes) -> None:
        if not isinstance(material, bytes | bytearray) or len(material) != KEY_BYTES:
            n = len(material) if isinstance(material, bytes | bytearray) else "no"
            raise DriverError(f"SecOC key: {n} bytes, expected {KEY_BYTES} (AES-128)")
        self._material = bytes(material)

    def __repr__(self) -> str:
        return "SecOcKey(<16 bytes, hidden>)"

    __str__ = __repr__

    def __reduce__(self) -> tuple[object, ...]:  # never pickled into a recording or a process
        raise TypeError("a SecOcKey is not picklable")

    def cmac(self, message: bytes) -> bytes:
        """The full 16-byte CMAC-AES-128 (RFC 4493) of ``message``."""
        c = cmac.CMAC(algorithms.AES(self._material))
        c.update(bytes(message))
        return c.finalize()


def authenticated_data(frame_id: int, data: bytes, freshness: int) -> bytes:
    """What the MAC covers: the COB-ID (2 bytes big endian), the command's data bytes as sent,
    the freshness (4 bytes big endian). Raises DriverError for values out of range."""
    if not 0 <= frame_id <= 0x7FF:
        raise DriverError(f"SecOC: frame id 0x{frame_id:X} is not an 11-bit id")
    if not 0 <= freshness <= FRESHNESS_MAX:
        raise DriverError(f"SecOC: freshness {freshness} outside 0..2^32-1")
    return frame_id.to_bytes(2, "big") + bytes(data) + freshness.to_bytes(4, "big")


def authenticator(key: SecOcKey, frame_id: int, data: bytes, freshness: int) -> bytes:
    """The truncated MAC (:data:`MAC_BYTES` bytes) of a command frame at ``freshness``."""
    return key.cmac(authenticated_data(frame_id, data, freshness))[:MAC_BYTES]


def verify(key: SecOcKey, frame_id: int, data: bytes, freshness: int, mac: bytes) -> bool:
    """Whether ``mac`` authenticates the command frame (``frame_id``, ``data``) at
    ``freshness`` (constant-time comparison). Freshness ordering is the receiver's."""
    if len(mac) != MAC_BYTES or not 0 <= freshness <= FRESHNESS_MAX:
        return False
    want = authenticator(key, frame_id, data, freshness)
    return hmac.compare_digest(want, bytes(mac))


@dataclass(frozen=True, slots=True)
class PlcAuth:
    """The authenticator of one PLC command frame.

    Attributes:
        timestamp_s: frame timestamp, in s.
        freshness: the freshness value, 0..2^32-1 (a counter, +1 per command frame).
        mac: the truncated MAC, :data:`MAC_BYTES` bytes.
    """

    timestamp_s: float
    freshness: int
    mac: bytes


class PlcAuthCodec:
    """Pure codec of the PLC_AUTH frame."""

    def __init__(self, db: cantools.database.can.Database, node_id: int) -> None:
        self._frame = FrameCodec(db, AUTH_MESSAGE, node_id)
        self._frame.require_signals("Freshness", "Mac")
        sig = {s.name: s for s in self._frame.message.signals}
        layout = [(s.start, s.length, s.byte_order) for s in (sig["Freshness"], sig["Mac"])]
        if self._frame.length != 8 or layout != [
            (0, 32, "little_endian"),
            (32, 32, "little_endian"),
        ]:
            raise DriverError(
                f"DBC message {AUTH_MESSAGE} needs 8 bytes, Freshness 0|32 and Mac 32|32, "
                "little endian"
            )
        self.frame_id = self._frame.frame_id

    def decode(self, msg: can.Message) -> PlcAuth | Invalid:
        """Decode an authenticator frame (its MAC is not checked here); never raises."""
        v = self._frame.decode_values(msg)
        if isinstance(v, Invalid):
            return v
        return PlcAuth(
            timestamp_s=float(msg.timestamp),
            freshness=int(v["Freshness"]),
            mac=int(v["Mac"]).to_bytes(MAC_BYTES, "little"),
        )

    def encode(self, auth: PlcAuth) -> can.Message:
        """Encode an authenticator. Raises DriverError out of range."""
        if len(auth.mac) != MAC_BYTES:
            raise DriverError(f"{AUTH_MESSAGE}: MAC of {len(auth.mac)} bytes, expected 4")
        return self._frame.encode_values(
            {"Freshness": auth.freshness, "Mac": int.from_bytes(auth.mac, "little")},
            auth.timestamp_s,
        )

    def sign(self, key: SecOcKey, command: can.Message, freshness: int) -> can.Message:
        """The PLC_AUTH frame authenticating the encoded PLC_COMMAND frame ``command`` at
        ``freshness``, stamped like it."""
        mac = authenticator(key, command.arbitration_id, bytes(command.data), freshness)
        return self.encode(PlcAuth(float(command.timestamp), freshness, mac))
