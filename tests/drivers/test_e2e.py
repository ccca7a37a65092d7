"""AUTOSAR E2E Profile 2 on the command frames, against the ``autosar-e2e`` library.

The gateway's codecs and a standard E2E implementation must agree both ways: frames protected
by the library pass the codecs' check, the codecs' frames pass the library's check, for every
counter value (DataIDList indexing) and across the wrap. The counter state machine follows
E2E_P02Check. An independent CRC-8H2F here cross-checks the library itself.
"""

from __future__ import annotations

import math

import can
import cantools.database
import e2e.crc
import e2e.p02
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs import Codecs, build_codecs_from_db
from drivers.common import Invalid, load_dbc
from drivers.e2e import (
    E2EState,
    E2EStatus,
    check,
    data_id_list,
    next_counter,
    undetected_counter_changes,
)
from drivers.errors import DriverError
from drivers.plc import PlcCommand, PlcMode
from drivers.valve import ValveCommand
from tests.drivers.conftest import DBC, NODES

PROTECTED = ("PLC_COMMAND", "VALVE_RPDO1")


# --- an independent reference, bit by bit (not the library's, not a table) -----------------


def ref_crc8h2f(data: bytes, crc: int = 0xFF) -> int:
    """CRC-8H2F: polynomial 0x2F, init 0xFF, xorout 0xFF, not reflected."""
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def ref_p02_crc(data: bytes, ids: bytes) -> int:
    """Profile 2: CRC-8H2F over data bytes 1..N-1, then DataIDList[counter]."""
    return ref_crc8h2f(bytes(data[1:]) + bytes([ids[data[1] & 0x0F]]))


def ids_of(db: cantools.database.can.Database, name: str) -> bytes:
    ids = data_id_list(db.get_message_by_name(name))
    assert ids is not None, name
    return ids


def test_reference_crc_matches_the_library() -> None:
    assert ref_crc8h2f(b"123456789") == 0xDF == e2e.crc.CRC8H2F_CHECK  # AUTOSAR check value
    assert e2e.crc.calculate_crc8_h2f(b"123456789") == 0xDF


@settings(max_examples=500)
@given(data=st.binary(min_size=0, max_size=64))
def test_reference_crc_matches_the_library_on_random_data(data: bytes) -> None:
    assert e2e.crc.calculate_crc8_h2f(data) == ref_crc8h2f(data)


@settings(max_examples=500)
@given(data=st.binary(min_size=2, max_size=8), ids=st.binary(min_size=16, max_size=16))
def test_library_profile2_is_the_reference(data: bytes, ids: bytes) -> None:
    buf = bytearray(data)
    e2e.p02.e2e_p02_protect(buf, ids, length=len(buf), increment_counter=False)
    assert buf[1:] == data[1:]  # only the CRC byte changes
    assert buf[0] == ref_p02_crc(bytes(buf), ids)


# --- the DBC's layout and DataIDLists ----------------------------------------------------------


def test_dbc_layout_is_profile2(codecs: Codecs) -> None:
    for name in PROTECTED:
        msg = codecs.db.get_message_by_name(name)
        sig = {s.name: s for s in msg.signals}
        assert (sig["Crc"].start, sig["Crc"].length) == (0, 8)
        assert (sig["AliveCounter"].start, sig["AliveCounter"].length) == (8, 4)
        assert all(s.start >= 16 for n, s in sig.items() if n not in ("Crc", "AliveCounter"))
    assert codecs.db.get_message_by_name("PLC_COMMAND").length == 8
    assert codecs.db.get_message_by_name("VALVE_RPDO1").length == 5


def test_data_id_lists(codecs: Codecs) -> None:
    plc, valve = (ids_of(codecs.db, n) for n in PROTECTED)
    assert plc == bytes(0xC0 + i for i in range(16))  # (frame id & 0xFF) + i
    assert valve == bytes(0x30 + i for i in range(16))
    assert all(a != b for a, b in zip(plc, valve, strict=True))  # differ at every counter
    assert len(set(plc + valve)) == 32
    for name, ids in zip(PROTECTED, (plc, valve), strict=True):
        length = codecs.db.get_message_by_name(name).length
        assert undetected_counter_changes(ids, length) == [], name
    assert codecs.plc_command.data_id_list == plc
    assert codecs.valve_command.data_id_list == valve


def test_a_weak_or_shared_list_is_refused(tmp_path: pytest.TempPathFactory) -> None:
    text = DBC.read_text()
    weak = "".join(f"{0xC0 ^ (0x11 * i):02X}" for i in range(16))  # 112 pairs cancel at 8 B
    assert len(undetected_counter_changes(bytes.fromhex(weak), 8)) == 112
    plc_list = 'BO_ 448 "C0C1C2C3C4C5C6C7C8C9CACBCCCDCECF"'
    cases = {
        "weak": text.replace(plc_list, f'BO_ 448 "{weak}"'),
        "shared": text.replace(
            'BO_ 560 "303132333435363738393A3B3C3D3E3F"',
            'BO_ 560 "C0C1C2C3C4C5C6C7C8C9CACBCCCDCE30"',  # shares 15 of 16 with the PLC's
        ),
        "missing": text.replace(f'BA_ "E2E_DataIDList" {plc_list};\n', ""),
        "short": text.replace(plc_list, 'BO_ 448 "C0C1"'),
    }
    reasons = {
        "weak": "lets the CRC miss 112",
        "shared": "share E2E data id",
        "missing": "has no E2E_DataIDList",
        "short": "has 2 bytes, expected 16",
    }
    for label, body in cases.items():
        assert body != text, label
        path = tmp_path / f"{label}.dbc"  # type: ignore[operator]
        path.write_text(body)
        with pytest.raises(DriverError, match=reasons[label]):
            build_codecs_from_db(load_dbc(str(path)), NODES, 4096)


def test_the_dbc_loads_in_canmatrix_too() -> None:
    canmatrix_formats = pytest.importorskip("canmatrix.formats")
    cm = canmatrix_formats.loadp_flat(str(DBC))
    for name, want in zip(PROTECTED, ("C0C1C2C3", "30313233"), strict=True):
        frame = cm.frame_by_name(name)
        assert frame.attributes["E2E_DataIDList"].startswith(want)
        assert {s.name: (s.start_bit, s.size) for s in frame.signals}["AliveCounter"] == (8, 4)


# --- the library's frames pass the gateway; the gateway's frames pass the library -------------


def _plc_payload(codecs: Codecs, counter: int) -> bytearray:
    """A PLC_COMMAND a standard PLC would build: its signals by cantools, CRC by the library."""
    msg = codecs.db.get_message_by_name("PLC_COMMAND")
    data = msg.encode(
        {
            "Crc": 0,
            "AliveCounter": counter,
            "ModeRequest": 1,
            "FaultReset": 0,
            "EmergencyStop": 0,
            "RateSetpoint": 2000.0,
            "ManualCurrent": -1.5,
        }
    )
    return bytearray(data)


def test_library_protected_frames_pass_the_gateway_across_the_wrap(codecs: Codecs) -> None:
    """A standard sender: the library increments the counter in byte 1 with every protect
    (from 15, so the first frame is counter 0), 40 frames: every counter, wrapped twice."""
    ids = ids_of(codecs.db, "PLC_COMMAND")
    buf = _plc_payload(codecs, 15)
    state = E2EState()
    seen = []
    for k in range(40):
        e2e.p02.e2e_p02_protect(buf, ids, length=8)  # increment_counter=True: the standard
        msg = can.Message(
            timestamp=k * 0.1,
            arbitration_id=codecs.plc_command.frame_id,
            data=bytes(buf),
            is_extended_id=False,
        )
        r = codecs.plc_command.decode(msg)
        assert isinstance(r, PlcCommand), r
        assert (r.mode, r.setpoint_t_h, r.manual_current_ma) == (PlcMode.AUTO, 2000.0, -1.5)
        state, status = check(state, r.counter, max_delta=2)
        assert status == (E2EStatus.INITIAL if k == 0 else E2EStatus.OK)
        seen.append(r.counter)
    assert seen == [k % 16 for k in range(40)]


@pytest.mark.parametrize("counter", range(16))
def test_gateway_frames_pass_the_library_at_every_counter(codecs: Codecs, counter: int) -> None:
    plc_ids, valve_ids = (ids_of(codecs.db, n) for n in PROTECTED)
    plc = codecs.plc_command.encode(
        PlcCommand(0.0, PlcMode.MANUAL, 1234.4, 3.25, True, False, counter)
    )
    valve = codecs.valve_command.encode(ValveCommand(0.0, True, True, -7.5, counter))
    for msg, ids, length in ((plc, plc_ids, 8), (valve, valve_ids, 5)):
        data = bytes(msg.data)
        assert len(data) == length and data[1] == counter  # byte 1: counter, high nibble 0
        assert e2e.p02.e2e_p02_check(data, ids, length=length)
        assert data[0] == ref_p02_crc(data, ids)
        # the library's protect of the same bytes gives the same CRC
        again = bytearray(data)
        again[0] = 0
        e2e.p02.e2e_p02_protect(again, ids, length=length, increment_counter=False)
        assert bytes(again) == data


def test_the_next_counter_wraps() -> None:
    assert [next_counter(c) for c in (0, 14, 15)] == [1, 15, 0]


# --- what must fail -------------------------------------------------------------------------


def _frame(codecs: Codecs, name: str, counter: int) -> can.Message:
    if name == "PLC_COMMAND":
        return codecs.plc_command.encode(PlcCommand(0.0, PlcMode.AUTO, 2000.0, counter=counter))
    return codecs.valve_command.encode(ValveCommand(0.0, True, False, 2.5, counter))


def _decode(codecs: Codecs, name: str, msg: can.Message) -> PlcCommand | ValveCommand | Invalid:
    codec = codecs.plc_command if name == "PLC_COMMAND" else codecs.valve_command
    return codec.decode(msg)


@pytest.mark.parametrize("name", PROTECTED)
def test_right_crc_for_the_wrong_counter_fails(codecs: Codecs, name: str) -> None:
    """The counter changed, the CRC kept (or made for the old counter's DataID): invalid."""
    for c in range(16):
        good = _frame(codecs, name, c)
        for c2 in set(range(16)) - {c}:
            data = bytearray(good.data)
            data[1] = (data[1] & 0xF0) | c2
            bad = can.Message(arbitration_id=good.arbitration_id, data=data, is_extended_id=False)
            r = _decode(codecs, name, bad)
            assert isinstance(r, Invalid) and "CRC" in r.reason, (c, c2)


@pytest.mark.parametrize("name", PROTECTED)
def test_wrong_data_id_list_fails(codecs: Codecs, name: str) -> None:
    """A frame protected with another DataIDList (the other message's, or one id changed at the
    frame's counter) fails, at every counter value."""
    ids = ids_of(codecs.db, name)
    other = ids_of(codecs.db, next(n for n in PROTECTED if n != name))
    for c in range(16):
        good = _frame(codecs, name, c)
        changed = bytearray(ids)
        changed[c] ^= 0x01
        for wrong in (other, bytes(changed)):
            data = bytearray(good.data)
            e2e.p02.e2e_p02_protect(data, wrong, length=len(data), increment_counter=False)
            bad = can.Message(arbitration_id=good.arbitration_id, data=data, is_extended_id=False)
            r = _decode(codecs, name, bad)
            assert isinstance(r, Invalid) and "CRC" in r.reason, (c, wrong.hex())
            assert not e2e.p02.e2e_p02_check(bytes(good.data), wrong, length=len(data))


def test_copied_onto_the_other_id_fails(codecs: Codecs) -> None:
    for c in range(16):
        plc, valve = _frame(codecs, "PLC_COMMAND", c), _frame(codecs, "VALVE_RPDO1", c)
        for src, dst in (("PLC_COMMAND", "VALVE_RPDO1"), ("VALVE_RPDO1", "PLC_COMMAND")):
            frame, target = (plc, valve) if src == "PLC_COMMAND" else (valve, plc)
            moved = can.Message(
                arbitration_id=target.arbitration_id, data=frame.data, is_extended_id=False
            )
            assert isinstance(_decode(codecs, dst, moved), Invalid)  # the length already
            # The same bytes at the target's length, CRC by the source's DataIDList: still fails.
            data = bytearray(frame.data[: len(target.data)].ljust(len(target.data), b"\0"))
            e2e.p02.e2e_p02_protect(
                data, ids_of(codecs.db, src), length=len(data), increment_counter=False
            )
            forged = can.Message(
                arbitration_id=target.arbitration_id, data=data, is_extended_id=False
            )
            r = _decode(codecs, dst, forged)
            assert isinstance(r, Invalid) and "CRC" in r.reason, (src, c)


# --- random payloads ----------------------------------------------------------------------------


@settings(max_examples=400)
@given(
    name=st.sampled_from(PROTECTED),
    counter=st.integers(0, 15),
    high_nibble=st.integers(0, 15),
    payload=st.binary(min_size=6, max_size=6),
    any_mode=st.booleans(),
)
def test_random_payloads_agree(
    codecs: Codecs, name: str, counter: int, high_nibble: int, payload: bytes, any_mode: bool
) -> None:
    """Any payload the library protects passes the gateway's CRC check (it may still be out
    of a signal's range), and the codec's values are cantools' own decode of the layout."""
    msg_def = codecs.db.get_message_by_name(name)
    n = msg_def.length
    data = bytearray(bytes([0, (high_nibble << 4) | counter]) + payload[: n - 2])
    if name == "PLC_COMMAND" and not any_mode:
        data[2] %= 3  # a ModeRequest in range, so that most examples decode
    e2e.p02.e2e_p02_protect(data, ids_of(codecs.db, name), length=n, increment_counter=False)
    frame_id = (
        codecs.plc_command.frame_id if name == "PLC_COMMAND" else codecs.valve_command.frame_id
    )
    msg = can.Message(arbitration_id=frame_id, data=bytes(data), is_extended_id=False)
    r = _decode(codecs, name, msg)
    if isinstance(r, Invalid):
        assert "CRC" not in r.reason and "outside its range" in r.reason, r.reason
        return
    ref = msg_def.decode(bytes(data), decode_choices=False)
    assert isinstance(ref, dict)
    assert r.counter == counter == ref["AliveCounter"]
    if isinstance(r, PlcCommand):
        assert int(r.mode) == ref["ModeRequest"]
        assert r.fault_reset == bool(ref["FaultReset"])
        assert r.emergency_stop == bool(ref["EmergencyStop"])
        assert math.isclose(r.setpoint_t_h, float(ref["RateSetpoint"]))  # type: ignore[arg-type]
        assert math.isclose(r.manual_current_ma, float(ref["ManualCurrent"]))  # type: ignore[arg-type]
        assert codecs.plc_command.raw_stop_bits(msg) == (
            r.emergency_stop,
            r.mode == PlcMode.STOP,
        )
    else:
        assert isinstance(r, ValveCommand)
        assert (r.enable, r.fault_reset) == (bool(ref["Enable"]), bool(ref["FaultReset"]))
        assert math.isclose(r.current_ma, float(ref["CurrentSetpoint"]))  # type: ignore[arg-type]


@settings(max_examples=300)
@given(
    mode=st.sampled_from(list(PlcMode)),
    setpoint=st.floats(0.0, 12000.0),
    current=st.floats(-32.0, 32.0),
    reset=st.booleans(),
    estop=st.booleans(),
    counter=st.integers(0, 15),
)
def test_random_gateway_frames_pass_the_library(
    codecs: Codecs,
    mode: PlcMode,
    setpoint: float,
    current: float,
    reset: bool,
    estop: bool,
    counter: int,
) -> None:
    msg = codecs.plc_command.encode(PlcCommand(0.0, mode, setpoint, current, reset, estop, counter))
    assert e2e.p02.e2e_p02_check(bytes(msg.data), ids_of(codecs.db, "PLC_COMMAND"), length=8)
    vmsg = codecs.valve_command.encode(ValveCommand(0.0, estop, reset, current, counter))
    assert e2e.p02.e2e_p02_check(bytes(vmsg.data), ids_of(codecs.db, "VALVE_RPDO1"), length=5)


# --- the counter state machine (E2E_P02Check's counter evaluation) ------------------------------


def run(counters: list[int], max_delta: int = 2) -> list[E2EStatus]:
    state, out = E2EState(), []
    for c in counters:
        state, status = check(state, c, max_delta)
        out.append(status)
    return out


def test_sequence_wraps_at_16() -> None:
    seq = [(14 + i) % 16 for i in range(5)]
    assert run(seq) == [E2EStatus.INITIAL] + [E2EStatus.OK] * 4


def test_repeat_loss_and_jumps() -> None:
    assert run([3, 3]) == [E2EStatus.INITIAL, E2EStatus.REPEATED]
    assert run([3, 5]) == [E2EStatus.INITIAL, E2EStatus.OK_SOME_LOST]
    assert run([3, 6]) == [E2EStatus.INITIAL, E2EStatus.WRONG_SEQUENCE]
    assert run([3, 2]) == [E2EStatus.INITIAL, E2EStatus.WRONG_SEQUENCE]  # backwards
    assert run([15, 1]) == [E2EStatus.INITIAL, E2EStatus.OK_SOME_LOST]  # across the wrap


def test_max_delta_is_max_delta_counter_init_plus_one() -> None:
    """The profile's example: MaxDeltaCounterInit 1, after counter 1 the counters 2 and 3
    are accepted, 4 is not. Our max_delta 2 is MaxDeltaCounterInit 1."""
    assert run([1, 2], 2)[1] == E2EStatus.OK
    assert run([1, 3], 2)[1] == E2EStatus.OK_SOME_LOST
    assert run([1, 4], 2)[1] == E2EStatus.WRONG_SEQUENCE
    assert run([1, 3], 1)[1] == E2EStatus.WRONG_SEQUENCE  # max_delta 1: no frame may be lost


def test_a_rejected_frame_does_not_move_the_last_valid_counter() -> None:
    """REPEATED and WRONG_SEQUENCE keep LastValidCounter: one forged frame with a jump is one
    error and the real sender's next frame is in sequence."""
    assert run([3, 10, 4]) == [E2EStatus.INITIAL, E2EStatus.WRONG_SEQUENCE, E2EStatus.OK]
    assert run([3, 3, 4]) == [E2EStatus.INITIAL, E2EStatus.REPEATED, E2EStatus.OK]
    # a forged frame with the next counter is taken; the real one after it is REPEATED
    assert run([3, 4, 4, 5]) == [
        E2EStatus.INITIAL,
        E2EStatus.OK,
        E2EStatus.REPEATED,
        E2EStatus.OK,
    ]


def test_each_rejected_frame_widens_the_window_by_one() -> None:
    """MaxDeltaCounter grows by one per call and is reset by a valid frame (capped at 15)."""
    # after 3: window 2; a wrong frame (9) widens it to 3, so 6 (delta 3) is accepted
    assert run([3, 9, 6]) == [E2EStatus.INITIAL, E2EStatus.WRONG_SEQUENCE, E2EStatus.OK_SOME_LOST]
    # ... and a valid frame resets it: 6 -> 9 (delta 3) is wrong again
    assert run([3, 9, 6, 9])[-1] == E2EStatus.WRONG_SEQUENCE
    # without the widening frame, 3 -> 6 is wrong
    assert run([3, 6])[-1] == E2EStatus.WRONG_SEQUENCE
    state = E2EState(0)
    for _ in range(40):
        state, _status = check(state, 0, 2)  # repeated for ever
    assert state.rejected == 15 and state.last_counter == 0
    assert check(state, 15, 2)[1] == E2EStatus.OK_SOME_LOST  # window capped at 15


def test_a_restarted_sender_resynchronises_within_16_frames() -> None:
    """A counter jump of a real sender (no resync on the rejected frame, SyncCounterInit 0):
    errors until the widening window or the wrap catches up, never more than 16 frames."""
    for last in range(16):
        for start in range(16):
            state = E2EState(last)
            statuses = []
            for k in range(17):
                state, s = check(state, (start + k) % 16, 2)
                statuses.append(s)
            assert not statuses[-1].is_error, (last, start)
            assert sum(s.is_error for s in statuses) <= 16


def test_a_second_sender_is_an_error_at_every_frame_of_its_own() -> None:
    """Two senders interleaved, each counting on its own: the checker keeps the first, and
    every frame of the second is an error."""
    a, b = [(i % 16) for i in range(10)], [((i + 7) % 16) for i in range(10)]
    mixed = [x for pair in zip(a, b, strict=True) for x in pair]
    out = run(mixed)
    assert all(s.is_error for s in out[1::2])
    assert not any(s.is_error for s in out[0::2])


def test_counter_out_of_range_raises() -> None:
    with pytest.raises(ValueError, match=r"outside 0\.\.15"):
        check(E2EState(), 16, 2)
