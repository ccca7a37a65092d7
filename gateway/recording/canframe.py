"""The ``/can/frames`` messages: ROS ``can_msgs/Frame`` extended for CAN FD, direction, channel.

Two layouts. Written since format 2: ``reclaimer_msgs/msg/CanFrameBatch`` (:class:`FrameBatcher`,
:func:`decode_frame_batch`): one message per bus holding up to a few hundred frames, the bus
in ``header.frame_id`` once, each entry the fields below with its time as an int32 ns offset
from ``header.stamp``. One message per frame cost 31 B of MCAP record header plus a 16 B
uncompressed message-index entry per frame, more than the frame itself compresses to
(33.7 B/frame on disk against python-can BLF's 9.8; batched: about 8). Format 1, one
``reclaimer_msgs/msg/CanFrame`` per message, is still read (:func:`decode_frame`), and
:class:`FrameRecordEncoder` still writes it for tests and the benchmark's before/after:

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
``direction`` (0 = rx, 1 = tx). Format 2's entries keep the same fields. Its encoder packs an
entry with one precompiled struct per payload length (the writer process's per-frame hot
path, inlined in :mod:`gateway.recording.sink`).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Final

import can

from drivers.contracts import Direction
from gateway.errors import RecordingError

__all__ = [
    "CAN_FRAME_BATCH_MSGDEF",
    "CAN_FRAME_BATCH_SCHEMA_NAME",
    "CAN_FRAME_MSGDEF",
    "CAN_FRAME_SCHEMA_NAME",
    "FRAMES_TOPIC",
    "MAX_STAMP_NS",
    "DecodedFrame",
    "Direction",
    "FrameBatch",
    "FrameBatcher",
    "FrameRecordEncoder",
    "decode_frame",
    "decode_frame_batch",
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


# ------------------------------------------------------------------------------------------
# The batched layout (written since format 2): one message per bus and up to N frames.
# ------------------------------------------------------------------------------------------

CAN_FRAME_BATCH_SCHEMA_NAME: Final = "reclaimer_msgs/msg/CanFrameBatch"

CAN_FRAME_BATCH_MSGDEF: Final = """\
# CAN / CAN FD frames of one bus, seen (rx) or sent (tx) by the gateway, in arrival order.
# One message holds up to a few hundred frames of a fraction of a second: per-frame MCAP
# record and index overhead (47 B) would otherwise be 5x the compressed frame itself.
# Each entry keeps can_msgs/msg/Frame's field names and meanings (ros2_socketcan), data
# widened to uint8[] for CAN FD; its time is header.stamp + offset_ns.
std_msgs/Header header  # stamp: time of the first frame (UNIX epoch); frame_id: the bus, e.g. can0
reclaimer_msgs/CanFrameEntry[] frames  # the frames, in the order the recorder got them
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: reclaimer_msgs/CanFrameEntry
int32 offset_ns  # frame time minus header.stamp (ns); within +-2.147 s
uint32 id  # arbitration id, 11 or 29 bit
bool is_rtr  # remote transmission request
bool is_extended  # 29-bit identifier
bool is_error  # error frame
uint8 dlc  # data length code as python-can reports it (bytes)
bool is_fd  # CAN FD frame
bool bitrate_switch  # CAN FD BRS flag
bool error_state_indicator  # CAN FD ESI flag
uint8 direction  # 0 = received by the gateway, 1 = sent by the gateway
uint8[] data  # payload, 0..8 bytes (classic) or 0..64 bytes (FD)
"""

#: Largest |offset_ns| an entry holds (int32).
MAX_OFFSET_NS: Final = 2**31 - 1
#: Latest frame time a batch stamp holds (ROS Time.sec is int32), ns since the epoch.
MAX_STAMP_NS: Final = (2**31 - 1) * _NS
_ENCAP: Final = b"\x00\x01\x00\x00"
_BATCH_HEAD: Final = struct.Struct("<4siII")
_U32: Final = struct.Struct("<I")


def entry_struct(n: int) -> struct.Struct:
    """The CDR of one ``CanFrameEntry`` with ``n`` data bytes (4-aligned, position-free).

    Fields in pack order: offset_ns, id, is_rtr, is_extended, is_error, dlc, is_fd,
    bitrate_switch, error_state_indicator, direction, len(data), data.
    """
    return struct.Struct(f"<iI???B???BI{n}s{(-n) % 4}x")


class FrameBatch:
    """The open ``CanFrameBatch`` of one bus: entries packed so far and their time base."""

    __slots__ = ("channel", "count", "entries", "fid", "stamp_ns")

    def __init__(self, channel: str) -> None:
        self.channel = channel
        self.fid = check_channel_name(channel).encode() + b"\x00"
        self.entries = bytearray()
        self.count = 0
        self.stamp_ns = 0

    def payload(self) -> bytes:
        """The whole CDR message (encapsulation included) of the entries so far."""
        sec, nsec = divmod(self.stamp_ns, _NS)
        head = _BATCH_HEAD.pack(_ENCAP, sec, nsec, len(self.fid)) + self.fid
        head += b"\x00" * ((-(len(head) - 4)) % 4)
        return head + _U32.pack(self.count) + self.entries

    def reset(self) -> None:
        """Empty the batch (after its payload was written or lost)."""
        self.entries.clear()
        self.count = 0


class FrameBatcher:
    """Collects frames into one :class:`FrameBatch` per bus and emits full batches.

    A batch is emitted (returned by :meth:`add`, or by :meth:`drain`) when it holds
    ``max_frames`` frames, when a frame is more than ``max_span_ns`` from its first frame
    (either way: lanes deliver slightly out of order), and on :meth:`drain`. Times in ns since
    the UNIX epoch. Frames whose time cannot be stored (< 0 or past 2038) raise
    :class:`RecordingError` and are not added.
    """

    def __init__(self, max_frames: int = 256, max_span_ns: int = 250_000_000) -> None:
        if max_frames < 1:
            raise RecordingError("max_frames must be >= 1")
        if not 0 < max_span_ns <= MAX_OFFSET_NS:
            raise RecordingError(f"max_span_ns must be in 1..{MAX_OFFSET_NS}")
        self.max_frames = max_frames
        self.max_span_ns = max_span_ns
        self.batches: dict[str, FrameBatch] = {}
        self._structs: dict[int, Callable[..., bytes]] = {}

    def packer(self, n: int) -> Callable[..., bytes]:
        """The entry pack function for ``n`` data bytes (cached)."""
        p = self._structs.get(n)
        if p is None:
            p = self._structs[n] = entry_struct(n).pack
        return p

    def batch(self, channel: str) -> FrameBatch:
        """The open batch of ``channel`` (created empty on first use)."""
        b = self.batches.get(channel)
        if b is None:
            b = self.batches[channel] = FrameBatch(channel)
        return b

    @property
    def pending_frames(self) -> int:
        """Frames in open batches."""
        return sum(b.count for b in self.batches.values())

    def add(
        self,
        b: FrameBatch,
        log_ns: int,
        arbitration_id: int,
        is_rtr: bool,
        is_extended: bool,
        is_error: bool,
        dlc: int,
        is_fd: bool,
        bitrate_switch: bool,
        error_state_indicator: bool,
        direction: int,
        data: bytes,
    ) -> tuple[int, bytes, int] | None:
        """Add a frame to batch ``b``; returns ``(log_time_ns, payload, frames)`` of the batch
        this frame closed (the frame itself starts the next one), else None."""
        if not 0 <= log_ns <= MAX_STAMP_NS:
            raise RecordingError(f"frame time {log_ns} ns is outside 1970..2038 (int32 s)")
        out = None
        if b.count:
            off = log_ns - b.stamp_ns
            if b.count >= self.max_frames or not -self.max_span_ns <= off <= self.max_span_ns:
                out = (b.stamp_ns, b.payload(), b.count)
                b.reset()
        if not b.count:
            b.stamp_ns = log_ns
        n = len(data)
        p = self._structs.get(n) or self.packer(n)
        b.entries += p(
            log_ns - b.stamp_ns, arbitration_id, is_rtr, is_extended, is_error, dlc,
            is_fd, bitrate_switch, error_state_indicator, direction, n, data,
        )  # fmt: skip
        b.count += 1
        return out

    def drain(self) -> list[tuple[int, bytes, int]]:
        """Emit every non-empty batch: ``(log_time_ns, payload, frames)`` each."""
        out = []
        for b in self.batches.values():
            if b.count:
                out.append((b.stamp_ns, b.payload(), b.count))
                b.reset()
        return out

    def discard(self) -> int:
        """Drop every open batch (after a write error); returns the frames dropped."""
        n = 0
        for b in self.batches.values():
            n += b.count
            b.reset()
        return n


_ENTRY_HEAD: Final = struct.Struct("<iI???B???BI")


def decode_frame_batch(payload: bytes) -> list[DecodedFrame]:
    """Decode a ``reclaimer_msgs/msg/CanFrameBatch`` CDR payload (RecordingError if corrupt)."""
    try:
        if payload[1] != 1:
            raise RecordingError("CanFrameBatch payload is not little-endian CDR")
        sec, nsec, L = _HEAD.unpack_from(payload, 4)
        fid_end = 16 + L
        channel = payload[16 : fid_end - 1].decode() if L > 1 else ""
        p = fid_end + ((-(fid_end - 4)) % 4)
        (count,) = _U32.unpack_from(payload, p)
        p += 4
        base = sec * _NS + nsec
        out: list[DecodedFrame] = []
        unpack = _ENTRY_HEAD.unpack_from
        size = _ENTRY_HEAD.size
        end = len(payload)
        for _ in range(count):
            off, aid, rtr, ext, err, dlc, fd, brs, esi, direction, n = unpack(payload, p)
            d0 = p + size
            if d0 + n > end:
                raise RecordingError("CanFrameBatch payload truncated in data")
            t = base + off
            s, ns = divmod(t, _NS)
            data = bytes(payload[d0 : d0 + n])
            out.append(
                DecodedFrame(s, ns, channel, aid, rtr, ext, err, dlc, data, fd, brs, esi, direction)
            )
            p = d0 + n + ((-n) % 4)
    except (struct.error, IndexError, UnicodeError) as e:
        raise RecordingError(f"corrupt CanFrameBatch payload: {e}") from e
    return out
