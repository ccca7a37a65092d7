"""Bus load: the bits each classic CAN frame takes on the wire, per id and in total (pure).

A classic data frame with an 11-bit id and ``n`` data bytes is 47 + 8n bits unstuffed:
SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, data 8n, CRC 15 (the 34 + 8n bits that are
stuffed), then CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7 and the 3-bit intermission.
A 29-bit id adds SRR, the 18-bit id extension and r1: 67 + 8n bits, 54 + 8n of them stuffed.
The transmitter inserts a complementary bit after five equal bits (stuff bits count toward the
next run), from SOF through the CRC.

Per frame :func:`frame_bits` gives the unstuffed length, the worst case (the bound
``floor((g + 8n - 1) / 4)`` stuff bits, g = 34 or 54: Davis, Burns, Bril, Lukkien 2007) and the
exact length with the stuff bits of the frame's own id, data and CRC-15 (what the wire carries;
"expected" stuffing for real payloads). Error frames are controller reports, not wire frames:
they are not counted. CAN FD frames are counted at their classic length (an estimate).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import can

CRC15_POLY = 0x4599
TAIL_BITS = 13
"""CRC delimiter, ACK slot and delimiter, EOF, intermission: never stuffed."""
EXTENDED_KEY = 0x80000000
"""Added to a 29-bit id in the per-id tables (as in ``can_id``'s CAN_EFF_FLAG)."""


@dataclass(frozen=True, slots=True)
class FrameBits:
    """One frame's length on the wire, in bits.

    Attributes:
        nominal: without stuff bits.
        worst: with the worst-case number of stuff bits for its id width and length.
        stuffed: with the stuff bits this frame's content produces.
    """

    nominal: int
    worst: int
    stuffed: int


def _crc15_bits(bits: str, crc: int = 0) -> int:
    """The CRC-15 register after shifting in ``bits`` ("0"/"1", first bit first)."""
    for b in bits:
        nxt = (b == "1") ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


#: The CRC-15 register change for each byte shifted in (most significant bit first): the
#: register after ``(crc << 8) & 0x7FFF ^ _CRC15_TABLE[((crc >> 7) ^ byte) & 0xFF]``.
_CRC15_TABLE = tuple(_crc15_bits(f"{i:08b}") for i in range(256))


def _stuff_run(state: int, bits: str) -> tuple[int, int]:
    """Shift ``bits`` ("0"/"1") through the stuffing rule from ``state`` (0: no bit yet, else
    ``1 + 5 x level + run``, the last bit's level and how many equal bits end the stream, a
    stuff bit included): the new state and the stuff bits inserted."""
    prev, run = (-1, 0) if state == 0 else divmod(state - 1, 5)
    n = 0
    for c in bits:
        b = 1 if c == "1" else 0
        if b == prev:
            run += 1
        else:
            prev, run = b, 1
        if run == 5:  # five equal bits: a stuff bit of the other level starts the next run
            n += 1
            prev, run = 1 - b, 1
    return 1 + 5 * prev + run if prev >= 0 else 0, n


#: ``_STUFF_TABLE[state][byte]``: :func:`_stuff_run` of the byte's 8 bits, as ``(state, n)``.
_STUFF_TABLE = tuple(
    tuple(_stuff_run(state, f"{byte:08b}") for byte in range(256)) for state in range(11)
)


def stuff_bits(bits: Sequence[int]) -> int:
    """How many stuff bits a transmitter inserts into ``bits`` (five equal bits, then one
    of the other level, which starts the next run)."""
    return _stuff_run(0, "".join("1" if b else "0" for b in bits))[1]


@lru_cache(maxsize=1024)
def _header(can_id: int, extended: bool, remote: bool, dlc: int) -> tuple[int, int, int, int]:
    """SOF through DLC: its length in bits, the CRC-15 register and the stuffing state after
    it, and the stuff bits in it."""
    if extended:
        head = f"0{can_id >> 18:011b}11{can_id & 0x3FFFF:018b}{int(remote)}00{dlc & 0xF:04b}"
    else:
        head = f"0{can_id:011b}{int(remote)}00{dlc & 0xF:04b}"
    state, n = _stuff_run(0, head)
    return len(head), _crc15_bits(head), state, n


@lru_cache(maxsize=8192)
def _bits(can_id: int, extended: bool, remote: bool, dlc: int, data: bytes) -> FrameBits:
    # table-driven, a byte at a time: tests/test_can_faults.py checks it bit by bit
    n = 0 if remote else min(len(data), 8)
    length, crc, state, stuffed = _header(can_id, extended, remote, dlc)
    crc_table, stuff_table = _CRC15_TABLE, _STUFF_TABLE
    for byte in data[:n]:
        crc = ((crc << 8) & 0x7FFF) ^ crc_table[((crc >> 7) ^ byte) & 0xFF]
        state, k = stuff_table[state][byte]
        stuffed += k
    state, k = stuff_table[state][crc >> 7]  # the CRC's first 8 bits, then its last 7
    stuffed += k + _stuff_run(state, f"{crc & 0x7F:07b}")[1]
    g = 54 if extended else 34
    nominal = length + 8 * n + 15 + TAIL_BITS
    return FrameBits(nominal, nominal + (g + 8 * n - 1) // 4, nominal + stuffed)


def frame_bits(msg: can.Message) -> FrameBits:
    """The frame's length on the wire (classic CAN; see the module doc)."""
    data = bytes(msg.data)[:8]
    dlc = min(int(msg.dlc), 8) if msg.is_remote_frame else len(data)
    return _bits(
        int(msg.arbitration_id) & (0x1FFFFFFF if msg.is_extended_id else 0x7FF),
        bool(msg.is_extended_id),
        bool(msg.is_remote_frame),
        dlc,
        data,
    )


def id_key(msg: can.Message) -> int:
    """The per-id table key: the id, plus :data:`EXTENDED_KEY` for a 29-bit one."""
    return int(msg.arbitration_id) | (EXTENDED_KEY if msg.is_extended_id else 0)


@dataclass(frozen=True, slots=True)
class LoadTotals:
    """Bits counted so far (cumulative since start).

    Attributes:
        time_s: when taken (the counter's clock, s).
        by_id: (id key, frames, stuffed bits, worst-case bits) per id, sorted by id.
        frames, bits, worst_bits: the same over every id.
    """

    time_s: float = 0.0
    by_id: tuple[tuple[int, int, int, int], ...] = ()
    frames: int = 0
    bits: int = 0
    worst_bits: int = 0


@dataclass(frozen=True, slots=True)
class LoadRates:
    """Bit rates between two :class:`LoadTotals`.

    Attributes:
        window_s: the interval, s.
        by_id: (id key, frames/s, bits/s, worst-case bits/s), sorted by id.
        frames_s, bits_s, worst_bits_s: in total.
        load, worst_load: ``bits_s`` and ``worst_bits_s`` over the bit rate (0..1+).
    """

    window_s: float
    by_id: tuple[tuple[int, float, float, float], ...]
    frames_s: float
    bits_s: float
    worst_bits_s: float
    load: float
    worst_load: float


class LoadCounter:
    """Counts every frame's bits per id (thread-safe; :meth:`add` is cheap: cached per
    distinct frame content)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_id: dict[int, list[int]] = {}

    def add(self, msg: can.Message) -> None:
        """Count one frame (error frames are ignored)."""
        if msg.is_error_frame:
            return
        fb = frame_bits(msg)
        key = id_key(msg)
        with self._lock:
            row = self._by_id.get(key)
            if row is None:
                self._by_id[key] = [1, fb.stuffed, fb.worst]
            else:
                row[0] += 1
                row[1] += fb.stuffed
                row[2] += fb.worst

    def totals(self, time_s: float) -> LoadTotals:
        """What has been counted up to now (``time_s`` on the caller's clock)."""
        with self._lock:
            rows = tuple(sorted((k, r[0], r[1], r[2]) for k, r in self._by_id.items()))
        return LoadTotals(
            time_s,
            rows,
            sum(r[1] for r in rows),
            sum(r[2] for r in rows),
            sum(r[3] for r in rows),
        )


def rates(before: LoadTotals, after: LoadTotals, bitrate_bit_s: float) -> LoadRates:
    """The rates between two totals of one counter (zero for an empty interval)."""
    dt = after.time_s - before.time_s
    old = {r[0]: r for r in before.by_id}
    rows: list[tuple[int, float, float, float]] = []
    for key, frames, bits, worst in after.by_id:
        o = old.get(key, (key, 0, 0, 0))
        if dt > 0.0:
            rows.append((key, (frames - o[1]) / dt, (bits - o[2]) / dt, (worst - o[3]) / dt))
        else:
            rows.append((key, 0.0, 0.0, 0.0))
    bits_s = sum(r[2] for r in rows)
    worst_s = sum(r[3] for r in rows)
    return LoadRates(
        window_s=max(dt, 0.0),
        by_id=tuple(rows),
        frames_s=sum(r[1] for r in rows),
        bits_s=bits_s,
        worst_bits_s=worst_s,
        load=bits_s / bitrate_bit_s if bitrate_bit_s > 0 else 0.0,
        worst_load=worst_s / bitrate_bit_s if bitrate_bit_s > 0 else 0.0,
    )
