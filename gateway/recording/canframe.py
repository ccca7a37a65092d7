"""The ``/can/frames`` message: ROS ``can_msgs/Frame`` extended for CAN FD, direction, channel.

``reclaimer_msgs/msg/CanFrame`` keeps every field of ``can_msgs/msg/Frame`` (as written by
ros2_socketcan) with the same names and meanings, so tools that know that message read ours:

- ``header.stamp``: receive (rx) or send (tx) time, UNIX epoch, s + ns;
- ``header.frame_id``: the bus channel (e.g. ``can0``), the ros2_socketcan convention;
- ``id``: arbitration id (11 or 29 bit);
- ``is_rtr``, ``is_extended``, ``is_error``: remote, extended-id and error frame flags;
- ``dlc``: data length code as python-can reports it (the payload length in bytes; for a
  remote frame the requested length);
- ``data``: the payload, widened from ``uint8[8]`` to ``uint8[]`` so CAN FD's 64 bytes fit.

and adds ``is_fd``, ``bitrate_switch``, ``error_state_indicator`` (CAN FD flags) and
``direction`` (0 = rx, 1 = tx). The CDR encoder here packs a whole MCAP Message record (record
header + CDR payload) with one precompiled struct per (channel, payload length): this is the
recorder's per-frame hot path in the writer process.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Final

import can

from drivers.contracts import Direction
from gateway.errors import RecordingError

__all__ = [
    "CAN_FRAME_MSGDEF",
    "CAN_FRAME_SCHEMA_NAME",
    "FRAMES_TOPIC",
    "DecodedFrame",
    "Direction",
    "FrameRecordEncoder",
    "decode_frame",
    "frame_to_message",
]

FRAMES_TOPIC: Final = "/can/frames"
CAN_FRAME_SCHEMA_NAME: Final = "reclaimer_msgs/msg/CanFrame"

CAN_FRAME_MSGDEF: Final = """\
# A CAN / CAN FD frame seen (rx) or sent (tx) by the gateway.
# Field-compatible superset of can_msgs/msg/Frame (ros2_socketcan): same names and meanings,
# data widened from uint8[8] to uint8[] for CAN FD (up to 64 bytes).
std_msgs/Header header  # stamp: bus time of the frame (UNIX epoch); frame_id: channel, e.g. can0
uint32 id  # arbitration id, 11 or 29 bit
bool is_rtr  # remote transmission request
bool is_extended  # 29-bit identifier
bool is_error  # error frame
uint8 dlc  # data length code as python-can reports it (bytes)
uint8[] data  # payload, 0..8 bytes (classic) or 0..64 bytes (FD)
bool is_fd  # CAN FD frame
bool bitrate_switch  # CAN FD BRS flag
bool error_state_indicator  # CAN FD ESI flag
uint8 DIRECTION_RX=0
uint8 DIRECTION_TX=1
uint8 direction  # 0 = received by the gateway, 1 = sent by the gateway
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

_NS: Final = 1_000_000_000
_MSG_OPCODE: Final = 0x05
#: MCAP Message record body before the payload: channel_id u16, sequence u32, log/publish u64.
_MSG_HEADER_LEN: Final = 2 + 4 + 8 + 8


def split_timestamp(timestamp_s: float) -> tuple[int, int, int]:
    """A float UNIX time in s -> (ns since epoch, whole s, ns within the s), exact to 1 ns."""
    sec = int(timestamp_s // 1)
    nsec = round((timestamp_s - sec) * 1e9)
    if nsec >= _NS:
        sec += 1
        nsec -= _NS
    return sec * _NS + nsec, sec, nsec


class FrameRecordEncoder:
    """Builds complete MCAP Message records for ``/can/frames`` (record header + CDR).

    ``channel_id`` is the MCAP channel id of ``/can/frames`` in the file being written.
    :meth:`pack` takes the frame fields (time in s since the UNIX epoch) and returns
    ``(log_time_ns, record_bytes)``.
    """

    def __init__(self, channel_id: int) -> None:
        self.channel_id = channel_id
        self._cache: dict[tuple[str, int], tuple[Callable[..., bytes], bytes, int]] = {}

    def entry(self, channel: str, n: int) -> tuple[Callable[..., bytes], bytes, int]:
        """(struct pack, frame_id bytes with NUL, record length) for a channel + data length."""
        cached = self._cache.get((channel, n))
        if cached is not None:
            return cached
        fid = channel.encode() + b"\x00"
        L = len(fid)
        off = 12 + L  # CDR offset (after encapsulation) past sec, nanosec, strlen, frame_id
        pad = (-off) % 4
        cdr_len = 4 + off + pad + 4 + 4 + 4 + n + 4  # encap..id, flags+dlc, len, data, tail
        rec_len = _MSG_HEADER_LEN + cdr_len
        fmt = (
            f"<BQHIQQ"  # MCAP record: opcode, length, channel, sequence, log, publish
            f"4siII{L}s{pad}x"  # CDR: encapsulation, stamp.sec, stamp.nanosec, frame_id
            f"I???BI{n}s"  # id, is_rtr, is_extended, is_error, dlc, len(data), data
            f"???B"  # is_fd, bitrate_switch, error_state_indicator, direction
        )
        st = struct.Struct(fmt)
        assert st.size == 9 + rec_len
        entry = (st.pack, fid, rec_len)
        self._cache[(channel, n)] = entry
        return entry

    def pack(
        self,
        timestamp_s: float,
        arbitration_id: int,
        is_extended: bool,
        is_rtr: bool,
        is_error: bool,
        is_fd: bool,
        bitrate_switch: bool,
        error_state_indicator: bool,
        direction: int,
        dlc: int,
        data: bytes,
        channel: str,
        sequence: int,
    ) -> tuple[int, bytes]:
        """One frame -> ``(log_time_ns, MCAP Message record)``; ``timestamp_s`` in s (epoch)."""
        n = len(data)
        entry = self._cache.get((channel, n)) or self.entry(channel, n)
        sec = int(timestamp_s // 1)
        nsec = round((timestamp_s - sec) * 1e9)
        if nsec >= _NS:
            sec += 1
            nsec -= _NS
        log_ns = sec * _NS + nsec
        return log_ns, entry[0](
            _MSG_OPCODE,
            entry[2],
            self.channel_id,
            sequence,
            log_ns,
            log_ns,
            b"\x00\x01\x00\x00",
            sec,
            nsec,
            len(entry[1]),
            entry[1],
            arbitration_id,
            is_rtr,
            is_extended,
            is_error,
            dlc,
            n,
            data,
            is_fd,
            bitrate_switch,
            error_state_indicator,
            direction,
        )


class DecodedFrame:
    """A decoded ``/can/frames`` payload (plain attributes, units as in the message)."""

    __slots__ = (
        "bitrate_switch",
        "channel",
        "data",
        "direction",
        "dlc",
        "error_state_indicator",
        "id",
        "is_error",
        "is_extended",
        "is_fd",
        "is_rtr",
        "nanosec",
        "sec",
    )

    def __init__(
        self,
        sec: int,
        nanosec: int,
        channel: str,
        id: int,
        is_rtr: bool,
        is_extended: bool,
        is_error: bool,
        dlc: int,
        data: bytes,
        is_fd: bool,
        bitrate_switch: bool,
        error_state_indicator: bool,
        direction: int,
    ) -> None:
        self.sec = sec
        self.nanosec = nanosec
        self.channel = channel
        self.id = id
        self.is_rtr = is_rtr
        self.is_extended = is_extended
        self.is_error = is_error
        self.dlc = dlc
        self.data = data
        self.is_fd = is_fd
        self.bitrate_switch = bitrate_switch
        self.error_state_indicator = error_state_indicator
        self.direction = direction

    @property
    def timestamp_s(self) -> float:
        """Frame time, s since the UNIX epoch."""
        return self.sec + self.nanosec * 1e-9

    def as_dict(self) -> dict[str, object]:
        """All fields as a dict (``timestamp_s`` in s added)."""
        d: dict[str, object] = {k: getattr(self, k) for k in self.__slots__}
        d["timestamp_s"] = self.timestamp_s
        return d


_HEAD: Final = struct.Struct("<iII")
_MID: Final = struct.Struct("<I???BI")
_TAIL: Final = struct.Struct("<???B")


def decode_frame(payload: bytes) -> DecodedFrame:
    """Decode a ``reclaimer_msgs/msg/CanFrame`` CDR payload (raises RecordingError if corrupt)."""
    try:
        if payload[1] != 1:
            raise RecordingError("CanFrame payload is not little-endian CDR")
        sec, nsec, L = _HEAD.unpack_from(payload, 4)
        fid_end = 16 + L
        channel = payload[16 : fid_end - 1].decode() if L > 1 else ""
        p = fid_end + ((-(fid_end - 4)) % 4)
        aid, rtr, ext, err, dlc, n = _MID.unpack_from(payload, p)
        d0 = p + _MID.size
        data = bytes(payload[d0 : d0 + n])
        if len(data) != n:
            raise RecordingError("CanFrame payload truncated in data")
        fd, brs, esi, direction = _TAIL.unpack_from(payload, d0 + n)
    except (struct.error, IndexError, UnicodeError) as e:
        raise RecordingError(f"corrupt CanFrame payload: {e}") from e
    return DecodedFrame(sec, nsec, channel, aid, rtr, ext, err, dlc, data, fd, brs, esi, direction)


def frame_to_message(frame: DecodedFrame) -> can.Message:
    """A decoded frame -> :class:`can.Message` (``is_rx`` from the direction)."""
    return can.Message(
        timestamp=frame.timestamp_s,
        arbitration_id=frame.id,
        is_extended_id=frame.is_extended,
        is_remote_frame=frame.is_rtr,
        is_error_frame=frame.is_error,
        channel=frame.channel or None,
        dlc=frame.dlc,
        data=frame.data,
        is_fd=frame.is_fd,
        is_rx=frame.direction == Direction.RX,
        bitrate_switch=frame.bitrate_switch,
        error_state_indicator=frame.error_state_indicator,
        check=False,
    )


def check_channel_name(channel: object) -> str:
    """A python-can channel (str, int or None) -> the string stored in ``header.frame_id``."""
    if channel is None:
        return ""
    name = str(channel)
    if "\x00" in name:
        raise RecordingError(f"channel name {name!r} contains NUL")
    return name
