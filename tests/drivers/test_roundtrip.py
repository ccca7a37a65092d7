"""Every signal of every codec survives encode -> decode, up to its range edges."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs import Codecs
from drivers.common import Invalid
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from drivers.plc import GatewayStatus, GatewayStatus2, PlcCommand, PlcMode
from drivers.valve import ValveCommand, ValveStatus

DEG_PER_COUNT = 360.0 / (1 << 18)


def _in_range(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Floats in [lo, hi] with the edges themselves drawn often."""
    return st.one_of(st.sampled_from([lo, hi]), st.floats(lo, hi, allow_nan=False))


def _close(a: float, b: float, scale: float) -> bool:
    return math.isclose(a, b, abs_tol=scale / 2 + 1e-9)


@settings(max_examples=200)
@given(
    angle=_in_range(-(2**31) * DEG_PER_COUNT, (2**31 - 1) * DEG_PER_COUNT),
    speed=_in_range(-(2**24) * DEG_PER_COUNT, 2**24 * DEG_PER_COUNT),
    ts=st.floats(0, 1e9),
)
def test_encoder(codecs: Codecs, angle: float, speed: float, ts: float) -> None:
    msg = codecs.encoder.encode(EncoderReading(ts, angle, speed))
    assert msg.arbitration_id == 0x190 and msg.dlc == 8
    r = codecs.encoder.decode(msg)
    assert isinstance(r, EncoderReading)
    assert r.timestamp_s == ts
    assert _close(r.angle_deg, angle, DEG_PER_COUNT)
    assert _close(r.speed_deg_s, speed, DEG_PER_COUNT)


@settings(max_examples=200)
@given(
    flow=_in_range(-1000.0, 30000.0),
    load=_in_range(0.0, 6000.0),
    bits=st.tuples(st.booleans(), st.booleans(), st.booleans()),
    speed=_in_range(0.0, 65.535),
    speed_fault=st.booleans(),
)
def test_loadcell(
    codecs: Codecs,
    flow: float,
    load: float,
    bits: tuple[bool, bool, bool],
    speed: float,
    speed_fault: bool,
) -> None:
    reading = LoadCellReading(1.5, flow, load, *bits, belt_speed_m_s=speed, speed_fault=speed_fault)
    r = codecs.loadcell.decode(codecs.loadcell.encode(reading))
    assert isinstance(r, LoadCellReading)
    assert _close(r.mass_flow_t_h, flow, 0.01)
    assert _close(r.belt_load_kg_m, load, 0.1)
    assert (r.overload, r.sensor_fault, r.calibrating) == bits
    assert _close(r.belt_speed_m_s, speed, 0.001)
    assert r.speed_fault == speed_fault and r.speed_valid == (not speed_fault)


def test_loadcell_without_a_speed_reports_a_speed_fault(codecs: Codecs) -> None:
    r = codecs.loadcell.decode(codecs.loadcell.encode(LoadCellReading(0.0, 100.0, 5.0)))
    assert isinstance(r, LoadCellReading)
    assert r.speed_fault and not r.speed_valid and r.mass_flow_t_h == 100.0


@settings(max_examples=200)
@given(current=_in_range(-32.0, 32.0), enable=st.booleans(), reset=st.booleans())
def test_valve_command(codecs: Codecs, current: float, enable: bool, reset: bool) -> None:
    msg = codecs.valve_command.encode(ValveCommand(2.0, enable, reset, current))
    assert msg.arbitration_id == 0x230 and msg.dlc == 5  # with the E2E counter and CRC
    r = codecs.valve_command.decode(msg)
    assert isinstance(r, ValveCommand)
    assert (r.enable, r.fault_reset) == (enable, reset)
    assert _close(r.current_ma, current, 0.001)


@settings(max_examples=200)
@given(current=_in_range(-32.0, 32.0), bits=st.tuples(st.booleans(), st.booleans(), st.booleans()))
def test_valve_status(codecs: Codecs, current: float, bits: tuple[bool, bool, bool]) -> None:
    r = codecs.valve_status.decode(codecs.valve_status.encode(ValveStatus(0.0, *bits, current)))
    assert isinstance(r, ValveStatus)
    assert (r.ready, r.enabled, r.fault) == bits
    assert _close(r.current_ma, current, 0.001)


@settings(max_examples=200)
@given(
    mode=st.sampled_from(list(PlcMode)),
    setpoint=_in_range(0.0, 12000.0),
    manual=_in_range(-32.0, 32.0),
    reset=st.booleans(),
    estop=st.booleans(),
)
def test_plc_command(
    codecs: Codecs, mode: PlcMode, setpoint: float, manual: float, reset: bool, estop: bool
) -> None:
    msg = codecs.plc_command.encode(PlcCommand(0.0, mode, setpoint, manual, reset, estop))
    r = codecs.plc_command.decode(msg)
    assert isinstance(r, PlcCommand)
    assert (r.mode, r.fault_reset, r.emergency_stop) == (mode, reset, estop)
    assert _close(r.setpoint_t_h, setpoint, 0.2)
    assert _close(r.manual_current_ma, manual, 0.001)


@settings(max_examples=200)
@given(
    state=st.integers(0, 5),
    trip=st.integers(0, 255),
    setpoint=_in_range(0.0, 12000.0),
    measured=_in_range(-16000.0, 16000.0),
    predicted=_in_range(-16000.0, 16000.0),
)
def test_gateway_status(
    codecs: Codecs, state: int, trip: int, setpoint: float, measured: float, predicted: float
) -> None:
    status = GatewayStatus(0.0, state, trip, setpoint, measured, predicted)
    r = codecs.gateway_status.decode(codecs.gateway_status.encode(status))
    assert isinstance(r, GatewayStatus)
    assert (r.state, r.trip_code) == (state, trip)
    assert _close(r.setpoint_t_h, setpoint, 0.2)
    assert _close(r.measured_t_h, measured, 0.5)
    assert _close(r.predicted_t_h, predicted, 0.5)


@settings(max_examples=100)
@given(
    current=_in_range(-32.0, 32.0),
    alarms=st.integers(0, 0xFFFF),
    overruns=st.integers(0, 10**6),
    tick=st.integers(0, 10**9),
)
def test_gateway_status2(
    codecs: Codecs, current: float, alarms: int, overruns: int, tick: int
) -> None:
    msg = codecs.gateway_status.encode(GatewayStatus2(0.0, current, alarms, overruns, tick))
    assert msg.arbitration_id == 0x281
    r = codecs.gateway_status.decode(msg)
    assert isinstance(r, GatewayStatus2)
    assert _close(r.commanded_current_ma, current, 0.001)
    assert (r.alarms, r.overrun_count, r.tick_counter) == (alarms, overruns % 65536, tick % 65536)


def test_heartbeats(codecs: Codecs) -> None:
    for name, codec in codecs.heartbeat.items():
        for state in NmtState:
            msg = codec.encode(Heartbeat(3.0, codec.node_id, state))
            assert msg.arbitration_id == 0x700 + codec.node_id, name
            r = codec.decode(msg)
            assert r == Heartbeat(3.0, codec.node_id, state)


def test_routing_covers_every_id(codecs: Codecs) -> None:
    ids = set(codecs.routes)
    assert {0x190, 0x1A0, 0x230, 0x1B0, 0x1C0, 0x181, 0x281} <= ids
    assert {0x701, 0x710, 0x720, 0x730, 0x740} <= ids
    assert len(codecs.filters()) == len(ids)
    name, r = codecs.decode(codecs.encoder.encode(EncoderReading(0.0, 45.0, 0.4)))
    assert name == "encoder" and isinstance(r, EncoderReading)
    name, r = codecs.decode(
        codecs.encoder.encode(EncoderReading(0.0, 45.0, 0.4)).__class__(
            arbitration_id=0x123, data=b"\x00"
        )
    )
    assert name == "unknown" and isinstance(r, Invalid)
