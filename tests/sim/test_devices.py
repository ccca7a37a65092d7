"""The simulated plant as CAN devices on a virtual bus, in simulated time."""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import can
import pytest

from drivers.codecs import Codecs
from drivers.common import Invalid
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from drivers.plc import PlcCommand, PlcMode
from drivers.valve import ValveCommand, ValveStatus
from gateway.sim.config import SimConfig
from gateway.sim.devices import RESET_HOLD_FRAMES, SimDevices
from gateway.sim.faults import (
    Bias,
    BusFlood,
    CommandInjection,
    FaultSchedule,
    HeartbeatLoss,
    OutOfRange,
    SensorDropout,
    StuckValue,
    ValveAmpFault,
)
from gateway.sim.plant import SimulatedReclaimer
from tests.sim.busutil import drain

Buses = tuple[can.BusABC, can.BusABC]


def make(codecs: Codecs, faults: FaultSchedule | None = None, **overrides: Any) -> SimDevices:
    cfg = SimConfig.model_validate(overrides)
    return SimDevices(SimulatedReclaimer(cfg, faults), codecs)


def decode_all(codecs: Codecs, frames: list[can.Message]) -> list[tuple[str, Any]]:
    out = []
    for msg in frames:
        name, reading = codecs.decode(msg)
        assert not isinstance(reading, Invalid), reading
        out.append((name, reading))
    return out


def test_frames_at_their_configured_rates(codecs: Codecs, bus_pair: Buses) -> None:
    sim_bus, gw_bus = bus_pair
    dev = make(codecs)
    dev.run_until(sim_bus, 2.0)
    frames = drain(gw_bus)
    counts = Counter(name for name, _ in decode_all(codecs, frames))
    d, p = dev.rates, dev.plant.cfg.panel
    expected = {
        "encoder": d.encoder_rate_hz,
        "loadcell": d.loadcell_rate_hz,
        "valve": d.valve_status_rate_hz,
        "plc": p.command_rate_hz,
        "heartbeat.encoder": d.heartbeat_rate_hz,
        "heartbeat.loadcell": d.heartbeat_rate_hz,
        "heartbeat.valve": d.heartbeat_rate_hz,
        "heartbeat.plc": d.heartbeat_rate_hz,
    }
    # streams start at t = 0 and are due at k / rate: floor(2 s * rate) + 1 frames in [0, 2]
    assert counts == {name: math.floor(2.0 * rate + 1e-9) + 1 for name, rate in expected.items()}
    enc_times = [m.timestamp for m in frames if m.arbitration_id == codecs.encoder.frame_id]
    assert enc_times == pytest.approx([k / d.encoder_rate_hz for k in range(201)], abs=1e-12)
    assert sum(dev.counters.sent.values()) == len(frames)


def test_heartbeats_boot_up_then_operational(codecs: Codecs, bus_pair: Buses) -> None:
    sim_bus, gw_bus = bus_pair
    make(codecs).run_until(sim_bus, 1.0)
    beats = [r for n, r in decode_all(codecs, drain(gw_bus)) if n == "heartbeat.valve"]
    assert isinstance(beats[0], Heartbeat) and beats[0].state is NmtState.BOOTUP
    assert all(b.state is NmtState.OPERATIONAL for b in beats[1:])
    assert beats[0].node_id == codecs.heartbeat["valve"].node_id


def cosimulate(
    dev: SimDevices,
    sim_bus: can.BusABC,
    gw_bus: can.BusABC,
    codecs: Codecs,
    t_end: float,
    current_ma: float | None,
    t_start: float = 0.0,
    tick_s: float = 0.02,
) -> list[tuple[str, Any]]:
    """A 50 Hz 'gateway' that sends a constant command (None: nothing) while the sim polls."""
    received: list[tuple[str, Any]] = []
    n = round((t_end - t_start) / tick_s)
    for k in range(1, n + 1):
        t = t_start + k * tick_s
        dev.poll(sim_bus, t)
        received.extend(decode_all(codecs, drain(gw_bus)))
        if current_ma is not None:
            gw_bus.send(
                codecs.valve_command.encode(
                    ValveCommand(
                        timestamp_s=t,
                        enable=True,
                        fault_reset=False,
                        current_ma=current_ma,
                        counter=k % 16,  # the E2E alive counter, as the gateway sends it
                    )
                )
            )
    return received


def test_valve_commands_drive_the_boom_and_status_follows(codecs: Codecs, bus_pair: Buses) -> None:
    sim_bus, gw_bus = bus_pair
    dev = make(codecs)
    rx = cosimulate(dev, sim_bus, gw_bus, codecs, 10.0, 2.2)
    state = dev.plant.state
    assert state.omega_deg_s > 0.3 and state.amp_state == "enabled"
    assert dev.counters.commands == 499  # the 500th is still on the bus, unpolled
    last_status = [r for n, r in rx if n == "valve"][-1]
    assert isinstance(last_status, ValveStatus)
    assert last_status.enabled and last_status.ready and not last_status.fault
    assert last_status.current_ma == pytest.approx(2.2, abs=1e-3)
    last_enc = [r for n, r in rx if n == "encoder"][-1]
    assert isinstance(last_enc, EncoderReading)
    assert last_enc.speed_deg_s == pytest.approx(state.omega_deg_s, abs=0.01)
    assert last_enc.angle_deg == pytest.approx(state.theta_deg, abs=0.01)
    # the amplifier's watchdog: the gateway goes silent -> null current, disabled
    rx = cosimulate(dev, sim_bus, gw_bus, codecs, 10.5, None, t_start=10.0)
    assert dev.plant.amp.watchdog_trips == 1
    status = [r for n, r in rx if n == "valve"][-1]
    assert not status.enabled and abs(status.current_ma) < 1e-3


def test_bus_faults(codecs: Codecs, bus_pair: Buses) -> None:
    sim_bus, gw_bus = bus_pair
    faults = FaultSchedule(
        [
            SensorDropout("encoder", start_s=1.0, end_s=1.5),
            HeartbeatLoss("valve", start_s=0.5, end_s=2.0),
            BusFlood(start_s=1.0, end_s=1.1, rate_hz=1000.0, arbitration_id=0x001),
            CommandInjection(start_s=2.0, end_s=2.5, kind="foreign", rate_hz=50.0, current_ma=4.0),
        ]
    )
    dev = make(codecs, faults)
    dev.run_until(sim_bus, 3.0)
    frames = drain(gw_bus)
    enc = [m.timestamp for m in frames if m.arbitration_id == codecs.encoder.frame_id]
    assert not [t for t in enc if 1.0 <= t < 1.5]
    assert len(enc) == 301 - 50
    hb = [m.timestamp for m in frames if m.arbitration_id == codecs.heartbeat["valve"].frame_id]
    assert not [t for t in hb if 0.5 <= t < 2.0] and [t for t in hb if t >= 2.0]
    flood = [m for m in frames if m.arbitration_id == 0x001]
    assert len(flood) == 100 and all(1.0 <= m.timestamp < 1.1 for m in flood)
    foreign = [m for m in frames if m.arbitration_id == codecs.valve_command.frame_id]
    assert len(foreign) == 25
    cmd = codecs.valve_command.decode(foreign[0])
    assert isinstance(cmd, ValveCommand) and cmd.enable and cmd.current_ma == pytest.approx(4.0)
    # the foreign master's frames repeat their alive counter: the amplifier's E2E check
    # refuses them and, past its tolerance, latches its fault (null current until FaultReset)
    assert dev.counters.injected == 25
    # (the first one follows the idle amplifier's counter and is obeyed, once)
    assert dev.counters.commands == 1 and dev.counters.e2e_errors == 24
    assert dev.counters.e2e_faults >= 1 and dev.plant.amp.state.value == "fault"
    assert dev.plant.amp.watchdog_trips == 0


def test_duplicate_command_frames_are_refused_by_the_e2e_check(
    codecs: Codecs, bus_pair: Buses
) -> None:
    sim_bus, gw_bus = bus_pair
    faults = FaultSchedule(
        [CommandInjection(start_s=1.0, end_s=1.2, kind="duplicate", rate_hz=100.0)]
    )
    dev = make(codecs, faults)
    cosimulate(dev, sim_bus, gw_bus, codecs, 0.96, 1.5)
    obeyed = dev.counters.commands
    # Before the E2E check, the replayed frames kept the amplifier alive after the gateway's
    # last frame (0.96 s) until they stopped (a real hazard). Now each replay repeats the alive
    # counter: none is obeyed, and past the tolerance the amplifier latches its fault.
    dev.run_until(sim_bus, 1.3)
    assert dev.counters.commands == obeyed + 1  # the gateway's last frame, still unpolled
    assert dev.counters.e2e_errors == dev.counters.injected == 20
    assert dev.counters.e2e_faults >= 1
    assert dev.plant.amp.state.value == "fault"
    frames = [m for m in drain(gw_bus) if m.arbitration_id == codecs.valve_command.frame_id]
    last = dev.last_gateway_command
    assert last is not None and len(frames) == 20
    assert all(bytes(m.data) == bytes(last.data) for m in frames)


def test_sensor_faults_show_in_the_frames(codecs: Codecs, bus_pair: Buses) -> None:
    sim_bus, gw_bus = bus_pair
    faults = FaultSchedule(
        [
            Bias("encoder", offset=2.0, start_s=3.0, end_s=3.5),
            OutOfRange("loadcell", value=25_000.0, start_s=3.0, end_s=3.5),
            StuckValue("valve", start_s=2.0, end_s=4.0),
            ValveAmpFault(at_s=5.0),
        ]
    )
    dev = make(codecs, faults)
    rx = cosimulate(dev, sim_bus, gw_bus, codecs, 6.0, 2.0)
    enc = {r.timestamp_s: r for n, r in rx if n == "encoder"}
    true_angle = dev.plant.state.theta_deg
    assert true_angle > 0.5
    in_bias = [r for t, r in enc.items() if 3.0 <= t < 3.5]
    assert all(r.angle_deg > 2.0 for r in in_bias)
    after = [r for t, r in enc.items() if 3.5 <= t < 4.0]
    assert all(r.angle_deg < 2.0 for r in after)
    lc = [r for n, r in rx if n == "loadcell" and isinstance(r, LoadCellReading)]
    assert {r.mass_flow_t_h for r in lc if 3.0 <= r.timestamp_s < 3.5} == {25_000.0}
    valve = [r for n, r in rx if n == "valve"]
    stuck = {(r.enabled, r.current_ma) for r in valve if 2.0 <= r.timestamp_s < 4.0}
    assert len(stuck) == 1
    faulted = [r for r in valve if r.timestamp_s >= 5.0]
    assert faulted and all(r.fault and not r.ready and not r.enabled for r in faulted)
    assert abs(faulted[-1].current_ma) < 0.01  # null current in fault


def test_unencodable_fault_value_is_counted_not_sent(codecs: Codecs, bus_pair: Buses) -> None:
    sim_bus, gw_bus = bus_pair
    faults = FaultSchedule([OutOfRange("loadcell", value=1.0e6, start_s=0.0, end_s=1.0)])
    dev = make(codecs, faults)
    dev.run_until(sim_bus, 1.5)
    lc = [m for m in drain(gw_bus) if m.arbitration_id == codecs.loadcell.frame_id]
    assert len(lc) == 11  # 1.0 .. 1.5 s only
    assert dev.counters.encode_errors == 20


def test_panel_sends_the_schedule_and_holds_a_reset(codecs: Codecs, bus_pair: Buses) -> None:
    sim_bus, gw_bus = bus_pair
    dev = make(codecs, panel={"setpoint_t_h": 1500.0, "setpoint_schedule": [(1.0, 2400.0)]})
    assert dev.panel is not None
    dev.run_until(sim_bus, 0.5)
    dev.panel.request_fault_reset()
    dev.run_until(sim_bus, 1.5)
    cmds = [r for n, r in decode_all(codecs, drain(gw_bus)) if n == "plc"]
    assert all(isinstance(c, PlcCommand) and c.mode is PlcMode.AUTO for c in cmds)
    assert {c.setpoint_t_h for c in cmds if c.timestamp_s < 1.0} == {1500.0}
    assert {c.setpoint_t_h for c in cmds if c.timestamp_s >= 1.0} == {2400.0}
    # held for RESET_HOLD_FRAMES frames from the next one (the gateway confirms the bit)
    held = [c.timestamp_s for c in cmds if c.fault_reset]
    assert held == pytest.approx([0.6 + 0.1 * k for k in range(RESET_HOLD_FRAMES)])


def test_device_layer_is_deterministic(codecs: Codecs) -> None:
    def frames(seed: int) -> list[tuple[float, int, bytes]]:
        dev = make(codecs, seed=seed)
        out: list[tuple[float, int, bytes]] = []
        for k in range(1, 201):
            dev.plant.command_valve(True, False, 2.0 + 0.5 * math.sin(k / 7))
            out.extend(
                (m.timestamp, m.arbitration_id, bytes(m.data)) for m in dev.emit_until(k * 0.02)
            )
        return out

    assert frames(5) == frames(5)
    assert frames(5) != frames(6)
