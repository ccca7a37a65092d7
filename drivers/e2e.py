"""End-to-end protection of the safety-relevant command frames, AUTOSAR E2E Profile 2 style.

The PLC command (PLC_COMMAND) and the gateway's valve command (VALVE_RPDO1) each carry:

- an **alive counter**, 4 bits, incremented by one (modulo 16) with every frame the sender
  transmits;
- a **CRC-8** in its own byte: CRC-8H2F of AUTOSAR (SAE-J1850 family, polynomial 0x2F,
  initial value 0xFF, final XOR 0xFF, not reflected; check value 0xDF over ``"123456789"``),
  computed over the two bytes of the **data id** (the frame's COB-ID, low byte first) and then
  every data byte except the CRC byte itself. The data id makes a frame copied onto another id
  fail its CRC (masquerading).

A codec checks the CRC when decoding (a wrong CRC makes the frame :class:`~drivers.common.Invalid`)
and computes it when encoding. The receiver checks the counter sequence with :func:`check`
(pure): a repeated counter (a replay or a second sender with the same count), a jump larger than
``max_delta`` (lost frames beyond the tolerance, or a second sender) are errors; what to do past
how many errors is the receiver's configuration.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

COUNTER_MODULO = 16
"""The alive counter counts 0..15 and wraps."""

_POLY = 0x2F


def _table() -> tuple[int, ...]:
    out = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        out.append(crc)
    return tuple(out)


_TABLE = _table()


def crc8h2f(data: bytes, start: int = 0xFF) -> int:
    """AUTOSAR CRC-8H2F (poly 0x2F, init 0xFF, xorout 0xFF) of ``data``; 0xDF for b"123456789"."""
    crc = start
    for b in data:
        crc = _TABLE[crc ^ b]
    return crc ^ 0xFF


def frame_crc(data_id: int, data: bytes, crc_byte: int) -> int:
    """The E2E CRC of a frame's ``data`` with id ``data_id``, skipping the byte ``crc_byte``."""
    payload = bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)) + bytes(
        b for i, b in enumerate(data) if i != crc_byte
    )
    return crc8h2f(payload)


class E2EStatus(Enum):
    """What :func:`check` concluded about one frame's counter."""

    INITIAL = "initial"
    """The first frame seen: nothing to compare with."""
    OK = "ok"
    """The counter advanced by exactly one."""
    OK_SOME_LOST = "ok_some_lost"
    """The counter advanced by 2..max_delta: frames were lost, within the tolerance."""
    REPEATED = "repeated"
    """The same counter again: a replayed frame or a second sender."""
    WRONG_SEQUENCE = "wrong_sequence"
    """The counter jumped by more than max_delta (or went back): a second sender or a gap."""

    @property
    def is_error(self) -> bool:
        """Whether this status counts against the tolerance."""
        return self in (E2EStatus.REPEATED, E2EStatus.WRONG_SEQUENCE)


@dataclass(frozen=True, slots=True)
class E2EState:
    """What the checker remembers: the last counter received, or None before the first."""

    last_counter: int | None = None


def check(state: E2EState, counter: int, max_delta: int) -> tuple[E2EState, E2EStatus]:
    """Check one frame's alive counter against the previous one. Pure.

    Args:
        state: the checker's memory.
        counter: this frame's counter, 0..15.
        max_delta: the largest accepted increment (1 = no frame may be lost), 1..15.
    """
    if state.last_counter is None:
        return E2EState(counter), E2EStatus.INITIAL
    delta = (counter - state.last_counter) % COUNTER_MODULO
    new = E2EState(counter)
    if delta == 0:
        return new, E2EStatus.REPEATED
    if delta == 1:
        return new, E2EStatus.OK
    if delta <= max_delta:
        return new, E2EStatus.OK_SOME_LOST
    return new, E2EStatus.WRONG_SEQUENCE


def next_counter(counter: int) -> int:
    """The counter of the next frame a sender transmits."""
    return (counter + 1) % COUNTER_MODULO
