"""End-to-end protection of the safety-relevant command frames: AUTOSAR E2E Profile 2.

The PLC command (PLC_COMMAND, 8 bytes) and the gateway's valve command (VALVE_RPDO1, 5 bytes)
are protected by **AUTOSAR E2E Profile 2** exactly (AUTOSAR PRS E2E Protocol / SWS E2E
Library, Profile 2), so that a PLC or ECU with a standard E2E library talks to the gateway
with no project-specific code. The CRC is computed and checked by the ``autosar-e2e`` package
(import name ``e2e``, a C extension): :func:`protect` and :func:`crc_ok` call
``e2e.p02.e2e_p02_protect`` / ``e2e.p02.e2e_p02_check``; this module has no CRC code of its own.

Layout (Profile 2, the header at offset 0; bit numbers as in the DBC, little endian, bit 0 =
bit 0 of byte 0)::

    byte 0        Crc           bits 0..7    CRC-8H2F, see below
    byte 1        AliveCounter  bits 8..11   0..15, +1 (mod 16) with every frame sent
                  (reserved)    bits 12..15  0
    bytes 2..N-1  the payload (PLC_COMMAND: ModeRequest 16|8, FaultReset 24, EmergencyStop 25,
                  RateSetpoint 32|16, ManualCurrent 48|16, byte 7 reserved; VALVE_RPDO1:
                  Enable 16, FaultReset 23 (control word bits 0 and 7), CurrentSetpoint 24|16)

``Crc`` = CRC-8H2F (polynomial 0x2F, initial value 0xFF, final XOR 0xFF, not reflected; check
value 0xDF over ``"123456789"``) over data bytes 1..N-1 and then the one byte
``DataIDList[AliveCounter]``. N is the DBC message length (DataLength = 8 N bits).

DataIDList: 16 data ids per message, one per counter value, held in the DBC as the message
attribute ``E2E_DataIDList`` (32 hex digits, ``DataIDList[0]`` first; read by
:func:`data_id_list`). The shipped values are ``DataIDList[i] = (DBC frame id & 0xFF) + i``::

    PLC_COMMAND  (0x1C0)  C0 C1 C2 C3 C4 C5 C6 C7 C8 C9 CA CB CC CD CE CF
    VALVE_RPDO1  (0x230)  30 31 32 33 34 35 36 37 38 39 3A 3B 3C 3D 3E 3F

What a list must satisfy (``tests/drivers/test_e2e.py`` checks both for the DBC's lists):

- the lists of two messages differ at every counter value (here all 32 ids differ), so a frame
  of one message copied onto the other's id fails its CRC (masquerading), on top of failing
  its length;
- within a list, no change of the counter is cancelled by the change of its DataID: the CRC
  is linear, and for each message length and each pair of counters exactly one DataID
  difference makes a frame whose counter nibble was altered keep a valid CRC. A structured
  list can hit it: ``(id & 0xFF) XOR (0x11 * i)`` would leave 112 of the 240 ordered counter
  pairs of the 8-byte PLC_COMMAND undetected by the CRC. The shipped lists leave none.

The list is the message's, not the node's: re-basing a COB-ID on another node id
(:func:`drivers.common.cob_id`) keeps it, so two senders of the same DBC message at different
node ids on one bus share it (this plant has one PLC and one amplifier).

A codec checks the CRC when decoding (a wrong CRC makes the frame
:class:`~drivers.common.Invalid`) and computes it when encoding, with the counter the caller
put in the reading (the sender's counter state is the sender's: :func:`next_counter`).

The receiver checks the counter sequence with :func:`check` (pure), the counter evaluation of
``E2E_P02Check``:

- the first frame is ``INITIAL`` (``WaitForFirstData``); a fresh :class:`E2EState` is
  ``E2E_P02CheckInit``;
- every call first widens the accepted increment by one (``MaxDeltaCounter``, capped at 15);
  a frame in sequence resets it to its initial value. Our ``max_delta`` is the increment
  accepted for the frame right after a valid one, i.e. ``MaxDeltaCounterInit + 1`` (the
  profile's own example: with MaxDeltaCounterInit 1, after counter 1 the counters 2 and 3 are
  accepted, 4 is not); ``max_delta`` 2 is MaxDeltaCounterInit 1;
- delta 0 is ``REPEATED``, delta 1 ``OK``, delta 2..MaxDeltaCounter ``OK_SOME_LOST`` (the last
  valid counter moves to this frame's), a larger delta ``WRONG_SEQUENCE``; after a REPEATED or
  a WRONG_SEQUENCE the last valid counter stays where it was (``SyncCounterInit`` 0: no
  resynchronisation on the rejected frame itself), so one forged frame with a jump is one
  error and does not disturb the real sender's sequence.

Deviations from ``E2E_P02Check``, and why:

- the receiver is event-driven: :func:`check` runs once per received frame that passed its
  CRC, not once per receive cycle, so there is no ``NONEWDATA`` call and a frame that fails
  its CRC (counted as an E2E error by the caller) does not widen the window either. A gap of
  lost frames is therefore ``WRONG_SEQUENCE`` where a cyclic AUTOSAR receiver would have
  widened the window and seen ``OK_SOME_LOST``: stricter; staleness is the receiver's timeout;
- ``SyncCounter``, ``MaxNoNewOrRepeatedData`` and the ``SYNC`` status are not modelled
  (SyncCounterInit 0, as in AUTOSAR R4.0); what to do past how many errors is the receiver's
  configuration (``safety.e2e_errors_trip`` in ``safety.e2e_error_window_s``), the role of
  the E2E state machine (E2E_SM) in AUTOSAR;
- after a real counter jump (a sender restarted with a new counter) the frames stay
  ``WRONG_SEQUENCE`` until the widening window or the counter's wrap catches up (at most 16
  frames): the receiver trips on them, which a restarted PLC should see. A receiver that
  re-initialises on a timeout starts from a fresh :class:`E2EState`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import e2e.p02
from cantools.database.can import Message as DbcMessage

COUNTER_MODULO = 16
"""The alive counter counts 0..15 and wraps."""

MAX_DELTA_CAP = 15
"""E2E_P02Check's MaxDeltaCounter never exceeds 15."""

DATA_ID_LIST_ATTRIBUTE = "E2E_DataIDList"
"""The DBC message attribute holding a message's DataIDList (32 hex digits)."""

DATA_ID_LIST_LENGTH = 16
"""One data id per counter value."""

CRC_SIGNAL = "Crc"
"""The DBC signal of the Profile 2 CRC: byte 0."""

COUNTER_SIGNAL = "AliveCounter"
"""The DBC signal of the Profile 2 counter: the low nibble of byte 1."""

MIN_LENGTH = 2
"""Profile 2 needs the CRC byte and the counter byte at least."""


def parse_data_id_list(text: str) -> bytes:
    """The 16 data ids of a DataIDList written as 32 hex digits. Raises ValueError."""
    try:
        ids = bytes.fromhex(text)
    except ValueError as e:
        raise ValueError(f"DataIDList {text!r} is not hex: {e}") from e
    if len(ids) != DATA_ID_LIST_LENGTH:
        raise ValueError(f"DataIDList {text!r} has {len(ids)} bytes, expected 16")
    return ids


def data_id_list(message: DbcMessage) -> bytes | None:
    """The DataIDList of a DBC message (its ``E2E_DataIDList`` attribute), None if it has none.

    Raises:
        ValueError: the attribute is there but not 16 bytes of hex.
    """
    dbc = message.dbc
    attr = None if dbc is None else dbc.attributes.get(DATA_ID_LIST_ATTRIBUTE)
    if attr is None or not str(attr.value).strip():
        return None
    return parse_data_id_list(str(attr.value))


def protect(data: bytes, ids: bytes) -> bytes:
    """``data`` with its Profile 2 CRC in byte 0, for the counter already in byte 1.

    Computed by ``autosar-e2e`` (``e2e_p02_protect`` without incrementing the counter): the
    caller's counter is the frame's.
    """
    buf = bytearray(data)
    e2e.p02.e2e_p02_protect(buf, ids, length=len(buf), increment_counter=False)
    return bytes(buf)


def crc_ok(data: bytes, ids: bytes) -> bool:
    """Whether byte 0 of ``data`` is its Profile 2 CRC (``autosar-e2e``'s ``e2e_p02_check``).

    ``data`` shorter than 2 bytes is never OK.
    """
    if len(data) < MIN_LENGTH:
        return False
    return bool(e2e.p02.e2e_p02_check(bytes(data), ids, length=len(data)))


def undetected_counter_changes(ids: bytes, length: int) -> list[tuple[int, int]]:
    """The counter pairs ``(c, c2)`` for which a frame of ``length`` bytes protected with
    counter ``c`` still passes its CRC with its counter nibble changed to ``c2`` (the DataID
    change cancels the counter change). A good DataIDList has none; the CRC is linear, so the
    answer does not depend on the payload."""
    out = []
    for c in range(COUNTER_MODULO):
        buf = bytearray(length)
        buf[1] = c
        good = protect(bytes(buf), ids)
        for c2 in range(COUNTER_MODULO):
            if c2 != c and crc_ok(bytes([good[0], c2]) + good[2:], ids):
                out.append((c, c2))
    return out


def frame_counter(data: bytes) -> int:
    """The Profile 2 counter of a frame: the low nibble of byte 1."""
    return data[1] & 0x0F


class E2EStatus(Enum):
    """What :func:`check` concluded about one frame's counter (E2E_P02CheckStatusType)."""

    INITIAL = "initial"
    """The first frame seen: nothing to compare with."""
    OK = "ok"
    """The counter advanced by exactly one."""
    OK_SOME_LOST = "ok_some_lost"
    """The counter advanced by 2..MaxDeltaCounter: frames were lost, within the tolerance."""
    REPEATED = "repeated"
    """The same counter again: a replayed frame or a second sender."""
    WRONG_SEQUENCE = "wrong_sequence"
    """The counter jumped by more than MaxDeltaCounter (or went back): a second sender or a
    gap."""

    @property
    def is_error(self) -> bool:
        """Whether this status counts against the tolerance."""
        return self in (E2EStatus.REPEATED, E2EStatus.WRONG_SEQUENCE)


@dataclass(frozen=True, slots=True)
class E2EState:
    """What the checker remembers (E2E_P02CheckStateType, the parts :func:`check` models).

    Attributes:
        last_counter: the last valid counter (LastValidCounter), None before the first frame
            (WaitForFirstData).
        rejected: frames rejected (REPEATED or WRONG_SEQUENCE) since the last valid one; each
            widens the accepted increment by one (MaxDeltaCounter's increment per call).
    """

    last_counter: int | None = None
    rejected: int = 0


def check(state: E2EState, counter: int, max_delta: int) -> tuple[E2EState, E2EStatus]:
    """Check one frame's alive counter against the last valid one (E2E_P02Check). Pure.

    Args:
        state: the checker's memory.
        counter: this frame's counter, 0..15.
        max_delta: the largest increment accepted right after a valid frame (1 = no frame may
            be lost), 1..15; MaxDeltaCounterInit + 1.
    """
    if not 0 <= counter < COUNTER_MODULO:
        raise ValueError(f"E2E counter {counter} outside 0..15")
    if state.last_counter is None:
        return E2EState(counter), E2EStatus.INITIAL
    window = min(max_delta + state.rejected, MAX_DELTA_CAP)
    delta = (counter - state.last_counter) % COUNTER_MODULO
    rejected = E2EState(state.last_counter, min(state.rejected + 1, MAX_DELTA_CAP))
    if delta == 0:
        return rejected, E2EStatus.REPEATED
    if delta > window:
        return rejected, E2EStatus.WRONG_SEQUENCE
    return E2EState(counter), (E2EStatus.OK if delta == 1 else E2EStatus.OK_SOME_LOST)


def next_counter(counter: int) -> int:
    """The counter of the next frame a sender transmits."""
    return (counter + 1) % COUNTER_MODULO
