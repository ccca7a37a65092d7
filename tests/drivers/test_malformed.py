"""Malformed frames decode to Invalid with a reason; they never raise and are never clamped."""

from __future__ import annotations

import can
import e2e.p02
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs import Codecs, build_codecs_from_db
from drivers.common import Invalid, load_dbc
from drivers.e2e import data_id_list
from drivers.encoder import EncoderReading
from drivers.loadcell import LoadCellReading
from drivers.plc import PlcCommand, PlcMode
from drivers.valve import ValveCommand
from gateway.errors import DriverError
from tests.drivers.conftest import DBC, NODES


def test_wrong_length(codecs: Codecs) -> None:
    good = codecs.encoder.encode(EncoderReading(1.0, 10.0, 0.1))
    short = can.Message(
        arbitration_id=good.arbitration_id,
        data=bytes(good.data[:5]),
        timestamp=1,
        is_extended_id=False,
    )
    r = codecs.encoder.decode(short)
    assert isinstance(r, Invalid)
    assert "DLC 5" in r.reason and "expected 8" in r.reason


def test_wrong_id(codecs: Codecs) -> None:
    msg = codecs.loadcell.encode(LoadCellReading(0.0, 100.0, 50.0))
    msg.arbitration_id = 0x1A1
    r = codecs.loadcell.decode(msg)
    assert isinstance(r, Invalid) and "0x1A1" in r.reason


def test_extended_and_remote_and_error(codecs: Codecs) -> None:
    msg = codecs.encoder.encode(EncoderReading(0.0, 1.0, 0.0))
    ext = can.Message(arbitration_id=msg.arbitration_id, data=msg.data, is_extended_id=True)
    assert isinstance(codecs.encoder.decode(ext), Invalid)
    rtr = can.Message(
        arbitration_id=msg.arbitration_id, is_remote_frame=True, dlc=8, is_extended_id=False
    )
    r = codecs.encoder.decode(rtr)
    assert isinstance(r, Invalid) and "remote" in r.reason
    err = can.Message(
        arbitration_id=msg.arbitration_id, is_error_frame=True, data=msg.data, is_extended_id=False
    )
    assert isinstance(codecs.encoder.decode(err), Invalid)


def test_out_of_range_is_invalid_not_clamped(codecs: Codecs) -> None:
    # MassFlow raw int24 can carry 50000 t/h, but the DBC range ends at 30000 t/h.
    raw = int(50000 / 0.01)
    data = raw.to_bytes(3, "little", signed=True) + bytes(5)
    msg = can.Message(arbitration_id=codecs.loadcell.frame_id, data=data, is_extended_id=False)
    r = codecs.loadcell.decode(msg)
    assert isinstance(r, Invalid)
    assert "MassFlow" in r.reason and "50000" in r.reason


def test_mode_out_of_range(codecs: Codecs) -> None:
    fid = codecs.plc_command.frame_id
    data = bytearray(8)
    data[2] = 7  # ModeRequest, byte 2 in the Profile 2 layout
    ids = data_id_list(codecs.db.get_message_by_name("PLC_COMMAND"))
    assert ids is not None
    # a correct CRC, from the library: the range check must catch it
    e2e.p02.e2e_p02_protect(data, ids, length=8, increment_counter=False)
    msg = can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=False)
    r = codecs.plc_command.decode(msg)
    assert isinstance(r, Invalid) and "ModeRequest" in r.reason


def test_e2e_crc_protects_the_command_frames(codecs: Codecs) -> None:
    """Any single-bit change of a protected frame fails its CRC; so does a frame of one
    command message on the other's id, even with its length right (its DataIDList differs)."""
    plc = codecs.plc_command.encode(PlcCommand(1.0, PlcMode.AUTO, 2000.0, counter=5))
    valve = codecs.valve_command.encode(ValveCommand(1.0, True, False, 2.5, counter=9))
    for codec, good in ((codecs.plc_command, plc), (codecs.valve_command, valve)):
        assert not isinstance(codec.decode(good), Invalid)
        for bit in range(8 * len(good.data)):
            data = bytearray(good.data)
            data[bit // 8] ^= 1 << (bit % 8)
            bad = can.Message(arbitration_id=good.arbitration_id, data=data, is_extended_id=False)
            r = codec.decode(bad)
            assert isinstance(r, Invalid) and "CRC" in r.reason, bit
    # PLC data copied onto the valve id: wrong length, and cut to 5 bytes and re-protected
    # with the PLC's DataIDList (a PLC-side E2E frame of the valve's length): wrong CRC.
    plc_ids = data_id_list(codecs.db.get_message_by_name("PLC_COMMAND"))
    assert plc_ids is not None
    for counter in range(16):
        forged = bytearray(valve.data)
        forged[1] = (forged[1] & 0xF0) | counter
        e2e.p02.e2e_p02_protect(forged, plc_ids, length=5, increment_counter=False)
        moved = can.Message(arbitration_id=valve.arbitration_id, data=forged, is_extended_id=False)
        r = codecs.valve_command.decode(moved)
        assert isinstance(r, Invalid) and "CRC" in r.reason, counter
    copied = can.Message(arbitration_id=valve.arbitration_id, data=plc.data, is_extended_id=False)
    assert isinstance(codecs.valve_command.decode(copied), Invalid)
    decoded = codecs.valve_command.decode(valve)
    assert isinstance(decoded, ValveCommand) and decoded.counter == 9


def test_can_fd_frame_is_invalid(codecs: Codecs) -> None:
    good = codecs.encoder.encode(EncoderReading(1.0, 10.0, 0.1))
    fd = can.Message(
        arbitration_id=good.arbitration_id, data=good.data, is_extended_id=False, is_fd=True
    )
    r = codecs.encoder.decode(fd)
    assert isinstance(r, Invalid) and "CAN FD" in r.reason
    long = can.Message(
        arbitration_id=good.arbitration_id, data=bytes(12), is_extended_id=False, is_fd=True
    )
    assert isinstance(codecs.encoder.decode(long), Invalid)


def test_unknown_nmt_state(codecs: Codecs) -> None:
    hb = codecs.heartbeat["valve"]
    r = hb.decode(can.Message(arbitration_id=hb.frame_id, data=bytes([3]), is_extended_id=False))
    assert isinstance(r, Invalid) and "NMT state 3" in r.reason


def test_encode_out_of_range_raises(codecs: Codecs) -> None:
    with pytest.raises(DriverError, match="CurrentSetpoint"):
        codecs.valve_command.encode(ValveCommand(0.0, True, False, 40.0))
    with pytest.raises(DriverError, match="CurrentSetpoint"):
        codecs.valve_command.encode(ValveCommand(0.0, True, False, float("nan")))


def test_node_id_rebases_cob_id() -> None:
    nodes = dict(NODES, encoder=5, valve=0x7F)
    c = build_codecs_from_db(load_dbc(str(DBC)), nodes, 4096)
    assert c.encoder.frame_id == 0x185
    assert c.valve_command.frame_id == 0x27F
    assert c.valve_status.frame_id == 0x1FF
    assert c.heartbeat["valve"].frame_id == 0x77F


def test_bad_dbc(tmp_path: pytest.TempPathFactory) -> None:
    with pytest.raises(DriverError, match="no such DBC"):
        load_dbc("/nonexistent/x.dbc")
    bad = tmp_path / "bad.dbc"  # type: ignore[operator]
    bad.write_text("BO_ this is not a dbc")
    with pytest.raises(DriverError, match="invalid DBC"):
        load_dbc(str(bad))


@settings(max_examples=400)
@given(
    arb=st.integers(0, 0x7FF),
    data=st.binary(min_size=0, max_size=8),
    ext=st.booleans(),
)
def test_fuzz_never_raises(codecs: Codecs, arb: int, data: bytes, ext: bool) -> None:
    msg = can.Message(arbitration_id=arb, data=data, is_extended_id=ext)
    name, r = codecs.decode(msg)
    assert isinstance(name, str)
    if isinstance(r, Invalid):
        assert r.reason
