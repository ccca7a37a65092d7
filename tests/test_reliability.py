"""Reliability suite: every interlock triggered by fault injection on the simulated reclaimer.

Each case runs the real gateway against the simulated plant over a virtual bus in simulated
time, with the same timeline:

- the operator requests STOP, then AUTO; the gateway reclaims;
- at ``T_FAULT`` the fault begins (it ends at ``T_CLEAR`` where it can);
- the operator presses reset at ``T_RESET``, then STOP and AUTO again.

and checks that the gateway reaches the safe state within the interlock's detection time plus
one tick, latches, records the cause, recovers only after the reset, and never sends a
non-safe valve command in between. A sniffer on the bus sees every frame with its simulated
time; a spy on the gateway's own bus sees exactly what the gateway sent.
"""

from __future__ import annotations

import copy
import random
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest

from drivers.contracts import EventKind
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from drivers.plc import PlcCommand, PlcMode
from drivers.valve import ValveCommand
from gateway.can_errors import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, error_frame
from gateway.cli.main import main
from gateway.cosim import CoSim, cosim, spy_valve_commands
from gateway.daemon import TickReport
from gateway.loop import TickCallbacks
from gateway.safety import Alarm, SafetyEvent, State, TripCode
from gateway.sim.composed import SimGatewayConfig, load_sim_config, parse_sim_config
from gateway.sim.faults import Bias as BiasFault
from gateway.sim.faults import (
    CommandInjection,
    Fault,
    HeartbeatLoss,
    OutOfRange,
    SensorDropout,
    StuckValue,
    ValveAmpFault,
)

SHIPPED = load_sim_config()
T_STOP, T_AUTO = 1.0, 2.0
T_FAULT, T_CLEAR, T_RESET = 20.0, 26.0, 30.0
T_STOP2, T_AUTO2, T_END = 32.0, 33.0, 40.0
PERIOD = 1.0 / SHIPPED.loop.rate_hz


def make_cfg(changes: dict[str, Any] | None = None) -> SimGatewayConfig:
    """The shipped config, the panel starting in STOP, plus dotted-path changes."""
    data = copy.deepcopy(SHIPPED.model_dump(mode="json"))
    data["sim"]["panel"]["mode"] = "stop"
    data["recording"]["enabled"] = False
    data["controller"]["setpoint_ramp_t_h_s"] = 200.0  # at the set-point well before T_FAULT
    data["sim"]["geometry"]["initial_angle_deg"] = 0.0  # no arc end within a run
    for path, value in (changes or {}).items():
        node = data
        *parents, leaf = path.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = value
    return parse_sim_config(data, base_dir=SHIPPED.base_dir)


@dataclass
class Run:
    """What a scenario produced."""

    cfg: SimGatewayConfig
    reports: list[TickReport] = field(default_factory=list)
    events: list[SafetyEvent] = field(default_factory=list)
    sent: list[tuple[float, ValveCommand]] = field(default_factory=list)
    frames: list[tuple[float, str, object]] = field(default_factory=list)

    def first_state_after(self, t: float, states: set[State]) -> TickReport | None:
        return next((r for r in self.reports if r.time_s >= t and r.state in states), None)

    def state_at(self, t: float) -> State:
        return next(r for r in self.reports if r.time_s >= t).state

    def commands_between(self, t0: float, t1: float) -> list[tuple[float, ValveCommand]]:
        return [(t, c) for t, c in self.sent if t0 <= t < t1]


Action = Callable[[CoSim, can.BusABC], None]


@contextmanager
def _bus(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(
        interface="virtual", channel=channel, ignore_config=True, preserve_timestamps=True
    )
    try:
        yield bus
    finally:
        bus.shutdown()


def scenario(
    cfg: SimGatewayConfig,
    faults: list[Fault] = (),  # type: ignore[assignment]
    actions: list[tuple[float, Action]] = (),  # type: ignore[assignment]
    end_s: float = T_END,
    standard: bool = True,
    setup: Callable[[CoSim, can.BusABC], None] | None = None,
) -> Run:
    """Run the gateway against the plant with ``faults`` and timed ``actions``."""
    from gateway.sim.faults import FaultSchedule

    run = Run(cfg)
    with (
        cosim(
            cfg,
            faults=FaultSchedule(faults),
            on_tick=run.reports.append,
            on_event=run.events.append,
        ) as cs,
        _bus(cs.channel) as sniffer,
        _bus(cs.channel) as injector,
    ):
        gw = cs.gateway
        run.sent = spy_valve_commands(gw)
        timeline: list[tuple[float, Action]] = []
        if standard:
            timeline += [
                (T_STOP, lambda c, b: c.panel.set_mode(PlcMode.STOP)),
                (T_AUTO, lambda c, b: c.panel.set_mode(PlcMode.AUTO)),
                (T_RESET, lambda c, b: c.panel.request_fault_reset()),
                (T_STOP2, lambda c, b: c.panel.set_mode(PlcMode.STOP)),
                (T_AUTO2, lambda c, b: c.panel.set_mode(PlcMode.AUTO)),
            ]
        timeline += list(actions)
        for t, act in timeline:
            cs.clock.at(t, lambda act=act: act(cs, injector))  # type: ignore[misc]
        if setup is not None:
            setup(cs, injector)
        cs.run_for(end_s)
        while (msg := sniffer.recv(timeout=0.0)) is not None:
            name, reading = gw.codecs.decode(msg)
            run.frames.append((float(msg.timestamp), name, reading))
    return run


@dataclass(frozen=True)
class Case:
    """One interlock: how to trigger it and how fast it must act."""

    code: TripCode
    detection_s: float
    faults: tuple[Fault, ...] = ()
    actions: tuple[tuple[float, Action], ...] = ()
    changes: dict[str, Any] = field(default_factory=dict)
    onset: Callable[[Run], float] = lambda run: T_FAULT
    state: State = State.TRIPPED
    recovers: bool = True
    setup: Callable[[CoSim, can.BusABC], None] | None = None


def first_frame(name: str, pred: Callable[[Any], bool]) -> Callable[[Run], float]:
    """Onset = the first frame of device ``name`` after T_FAULT - 5 s that shows the fault."""

    def onset(run: Run) -> float:
        return next(t for t, n, r in run.frames if n == name and t >= T_FAULT - 5 and pred(r))

    return onset


def _send_at(msg_factory: Callable[[CoSim], can.Message]) -> Action:
    def act(cs: CoSim, injector: can.BusABC) -> None:
        injector.send(msg_factory(cs))

    return act


def _slow_ticks(cs: CoSim, injector: can.BusABC) -> None:
    """From T_FAULT to T_FAULT + 1 s every tick takes 30 ms of compute (period 20 ms)."""
    gw = cs.gateway

    def slow_update(tick: Any) -> None:
        gw.update(tick)
        if T_FAULT <= cs.clock.now_ns() * 1e-9 < T_FAULT + 1.0:
            cs.clock.advance(30_000_000)

    gw.loop.handler = TickCallbacks(gw.read, slow_update, gw.write)


def _failing_recv(cs: CoSim, injector: can.BusABC) -> None:
    gw = cs.gateway
    original = gw.bus.recv

    def recv(timeout: float | None = None) -> can.Message | None:
        if cs.clock.now_ns() * 1e-9 >= T_FAULT:
            raise can.CanOperationError("Error receiving: Network is down", 100)
        return original(timeout)

    gw.bus.recv = recv  # type: ignore[method-assign]


def _enobufs(cs: CoSim, injector: can.BusABC) -> None:
    gw = cs.gateway
    original = gw.bus.send

    def send(msg: can.Message, timeout: float | None = None) -> None:
        if T_FAULT <= cs.clock.now_ns() * 1e-9 < T_FAULT + 0.5:
            raise can.CanOperationError("Failed to transmit: No buffer space available", 105)
        original(msg, timeout)

    gw.bus.send = send  # type: ignore[method-assign]


def _plc_commands_stop(cs: CoSim, injector: can.BusABC) -> None:
    """The PLC's command frames stop from T_FAULT to T_CLEAR; its heartbeat goes on."""
    (stream,) = [st for st in cs.devices._streams if st.name == "plc"]
    make = stream.make

    def silent(t: float) -> list[can.Message]:
        return [] if T_FAULT <= t < T_CLEAR else make(t)

    stream.make = silent


def _stream(cs: CoSim, name: str) -> Any:
    (stream,) = [st for st in cs.devices._streams if st.name == name]
    return stream


def _forge_after_plc(
    mode: PlcMode, *, same_counter: bool = False
) -> Callable[[CoSim, can.BusABC], None]:
    """From T_FAULT to T_CLEAR every real PLC frame is followed, in the same tick, by a forged
    one with a valid CRC: ``mode``, no e-stop, and the counter the real PLC will use next (or
    the same counter: a replay)."""

    def setup(cs: CoSim, injector: can.BusABC) -> None:
        stream = _stream(cs, "plc")
        make = stream.make
        codec = cs.gateway.codecs.plc_command

        def with_forgery(t: float) -> list[can.Message]:
            frames = make(t)
            if not (T_FAULT <= t < T_CLEAR) or not frames:
                return frames
            real = codec.decode(frames[0])
            assert isinstance(real, PlcCommand)
            counter = real.counter if same_counter else (real.counter + 1) % 16
            forged = PlcCommand(t + 0.001, mode, 2500.0, 0.0, False, False, counter)
            return [*frames, codec.encode(forged)]

        stream.make = with_forgery

    return setup


def _encoder_replaced(
    replace_frame: Callable[[CoSim, float, list[EncoderReading]], EncoderReading],
) -> Callable[[CoSim, can.BusABC], None]:
    """From T_FAULT to T_CLEAR the encoder's frames are replaced by ``replace_frame(cs, t,
    history)``, ``history`` being the real readings of the second before T_FAULT."""

    def setup(cs: CoSim, injector: can.BusABC) -> None:
        stream = _stream(cs, "encoder")
        make = stream.make
        codec = cs.gateway.codecs.encoder
        history: list[EncoderReading] = []

        def replaced(t: float) -> list[can.Message]:
            frames = make(t)
            if not (T_FAULT <= t < T_CLEAR):
                if frames and T_FAULT - 1.0 <= t < T_FAULT:
                    r = codec.decode(frames[0])
                    assert isinstance(r, EncoderReading)
                    history.append(r)
                return frames
            return [codec.encode(replace_frame(cs, t, history))]

        stream.make = replaced

    return setup


def _replay(cs: CoSim, t: float, history: list[EncoderReading]) -> EncoderReading:
    """Old frames played back in a loop, re-stamped."""
    k = round((t - T_FAULT) * 100.0) % len(history)
    old = history[k]
    return EncoderReading(t, old.angle_deg, old.speed_deg_s)


def _dither(cs: CoSim, t: float, history: list[EncoderReading]) -> EncoderReading:
    """Frozen at the last angle, dithering +-1 count, reporting no speed."""
    count = 360.0 / cs.gateway.codecs.encoder.counts_per_turn
    k = round((t - T_FAULT) * 100.0)
    return EncoderReading(t, history[-1].angle_deg + (count if k % 2 else 0.0), 0.0)


def _creep(cs: CoSim, t: float, history: list[EncoderReading]) -> EncoderReading:
    """A consistent, plausible but far too slow motion (0.05 deg/s) whatever is commanded."""
    last = history[-1]
    speed = 0.05 if last.speed_deg_s >= 0 else -0.05
    return EncoderReading(t, last.angle_deg + speed * (t - T_FAULT), speed)


def _plc_rate_doubled(cs: CoSim, injector: can.BusABC) -> None:
    """A second sender copies every PLC frame (same counter, valid CRC) from T_FAULT."""
    stream = _stream(cs, "plc")
    make = stream.make

    def doubled(t: float) -> list[can.Message]:
        frames = make(t)
        if T_FAULT <= t < T_CLEAR and frames:
            copy_ = can.Message(
                timestamp=t + 0.002,
                arbitration_id=frames[0].arbitration_id,
                is_extended_id=False,
                data=bytes(frames[0].data),
            )
            return [*frames, copy_]
        return frames

    stream.make = doubled


class FailingRecorder:
    """A recorder whose disk fills up at T_FAULT."""

    def __init__(self) -> None:
        self.now_s: Callable[[], float] = lambda: 0.0
        self.path = None

    def record_frame(self, msg: can.Message, direction: str, channel: str) -> None:
        pass

    def record(self, topic: str, value: dict[str, Any], time_ns: int) -> None:
        pass

    @property
    def failed(self) -> bool:
        return self.now_s() >= T_FAULT

    @property
    def dropped(self) -> int:
        return 0

    def flush(self) -> None:
        pass

    def poll(self) -> list[Any]:
        return []


def _recorder_fails(cs: CoSim, injector: can.BusABC) -> None:
    rec = FailingRecorder()
    rec.now_s = lambda: cs.clock.now_ns() * 1e-9
    cs.gateway.recorder = rec


s = SHIPPED.safety
ENC, LC, VALVE = 0.01, 0.05, 0.02  # frame periods, s

# The control-performance case. The threshold lies above the start-up lag of the measured rate
# behind the ramped set-point (ramp x (delay + measurement lag)), so the start-up never trips.
# The measured rate reaches the set-point only about delay + lag after the ramp ends, i.e. about
# T_FAULT, and still overshoots then (by how much depends on the tuned gains). A bias that reads
# *high* makes that overshoot add to the error (|error| = bias + overshoot) instead of eating
# the margin, as a low reading would (and a low reading cannot have a larger margin: it would
# fall below safety.loadcell_min_t_h). The error then holds until the controller's correction
# reaches the load cell, a plant delay after the onset: longer than the supervisor's window.
CP_TRACKING_S = 2.0
_RAMP_T_H_S = make_cfg().controller.setpoint_ramp_t_h_s
CP_TRACKING_T_H = _RAMP_T_H_S * (SHIPPED.plant.delay_s + SHIPPED.plant.measurement_lag_s) + 100.0
CP_BIAS_T_H = CP_TRACKING_T_H + 250.0
assert SHIPPED.plant.delay_s > CP_TRACKING_S + LC  # detected before the correction shows
# even with a 50 % overshoot the biased reading stays in range (no LOADCELL_INVALID instead)
assert s.loadcell_max_t_h > 1.5 * SHIPPED.controller.setpoint_t_h + CP_BIAS_T_H
CASES: dict[str, Case] = {
    "encoder_stale": Case(
        TripCode.ENCODER_STALE,
        s.encoder_stale_s + ENC,
        faults=(SensorDropout("encoder", T_FAULT, T_CLEAR),),
    ),
    "loadcell_stale": Case(
        TripCode.LOADCELL_STALE,
        s.loadcell_stale_s + LC,
        faults=(SensorDropout("loadcell", T_FAULT, T_CLEAR),),
    ),
    "valve_stale": Case(
        TripCode.VALVE_STALE,
        s.valve_stale_s + VALVE,
        faults=(SensorDropout("valve", T_FAULT, T_CLEAR),),
    ),
    **{
        f"heartbeat_{node}": Case(
            code, s.heartbeat_timeout_s + 0.2, faults=(HeartbeatLoss(node, T_FAULT, T_CLEAR),)
        )
        for node, code in [
            ("encoder", TripCode.HEARTBEAT_ENCODER),
            ("loadcell", TripCode.HEARTBEAT_LOADCELL),
            ("valve", TripCode.HEARTBEAT_VALVE),
            ("plc", TripCode.HEARTBEAT_PLC),
        ]
    },
    "plc_command_stale": Case(
        TripCode.PLC_STALE,
        s.plc_stale_s + 0.1,
        setup=_plc_commands_stop,
    ),
    "encoder_out_of_range": Case(
        TripCode.ENCODER_INVALID,
        ENC,
        faults=(OutOfRange("encoder", 400.0, T_FAULT, T_CLEAR),),
    ),
    "encoder_malformed": Case(  # the encoder sends garbage instead of its TPDO
        TripCode.ENCODER_INVALID,
        (SHIPPED.safety.invalid_frames_trip - 1) * ENC,
        faults=(SensorDropout("encoder", T_FAULT, T_CLEAR),),
        actions=tuple(
            (
                T_FAULT + i * ENC,
                _send_at(
                    lambda cs: can.Message(
                        arbitration_id=cs.gateway.codecs.encoder.frame_id,
                        data=b"\x01\x02\x03",
                        is_extended_id=False,
                        timestamp=cs.clock.now_ns() * 1e-9,
                    )
                ),
            )
            for i in range(5)
        ),
    ),
    "loadcell_out_of_range": Case(
        TripCode.LOADCELL_INVALID,
        LC,
        faults=(OutOfRange("loadcell", 25000.0, T_FAULT, T_CLEAR),),
    ),
    "encoder_frozen": Case(  # angle and speed stuck: the speed check alone is switched off
        TripCode.ENCODER_FROZEN,
        s.encoder_frozen_s + ENC,
        faults=(StuckValue("encoder", T_FAULT, T_CLEAR),),
        changes={"safety.encoder_plausibility_deg": 10.0},
    ),
    "encoder_stuck_with_speed": Case(  # the same fault: the speed it still reports betrays it
        TripCode.ENCODER_IMPLAUSIBLE,
        s.encoder_plausibility_window_s,
        faults=(StuckValue("encoder", T_FAULT, T_CLEAR),),
    ),
    "encoder_replayed": Case(
        TripCode.ENCODER_IMPLAUSIBLE,
        ENC,
        setup=_encoder_replaced(_replay),
    ),
    "encoder_frozen_dither": Case(
        TripCode.ENCODER_FROZEN,
        s.encoder_frozen_s + ENC,
        setup=_encoder_replaced(_dither),
    ),
    "motion_following": Case(
        TripCode.MOTION_FOLLOWING,
        s.motion_following_s + ENC,
        setup=_encoder_replaced(_creep),
    ),
    "plc_second_sender": Case(  # forged AUTO frames with a valid CRC after every real one
        TripCode.FOREIGN_PLC,
        0.35,
        setup=_forge_after_plc(PlcMode.AUTO),
    ),
    "plc_rate": Case(  # a second sender at the PLC's rate; the counter check switched off
        TripCode.FOREIGN_PLC,
        1.0,
        changes={"safety.e2e_errors_trip": 1000},
        setup=_plc_rate_doubled,
    ),
    "valve_reboot": Case(
        TripCode.VALVE_REBOOT,
        PERIOD,
        actions=(
            (
                T_FAULT,
                _send_at(
                    lambda cs: cs.gateway.codecs.heartbeat["valve"].encode(
                        Heartbeat(
                            cs.clock.now_ns() * 1e-9,
                            cs.gateway.codecs.heartbeat["valve"].node_id,
                            NmtState.BOOTUP,
                        )
                    )
                ),
            ),
        ),
    ),
    "overspeed": Case(
        TripCode.OVERSPEED,
        ENC,
        changes={"safety.overspeed_deg_s": 0.3},
        actions=(
            (T_FAULT, lambda cs, b: cs.panel.set_setpoint(3500.0)),
            (T_CLEAR, lambda cs, b: cs.panel.set_setpoint(2000.0)),
        ),
        onset=first_frame("encoder", lambda r: abs(r.speed_deg_s) > 0.3),
    ),
    "loadcell_overload": Case(
        TripCode.LOADCELL_OVERLOAD,
        PERIOD,
        actions=(
            (
                T_FAULT,
                _send_at(
                    lambda cs: cs.gateway.codecs.loadcell.encode(
                        LoadCellReading(cs.clock.now_ns() * 1e-9, 2000.0, 100.0, overload=True)
                    )
                ),
            ),
        ),
    ),
    "loadcell_sensor_fault": Case(
        TripCode.LOADCELL_FAULT,
        PERIOD,
        actions=(
            (
                T_FAULT,
                _send_at(
                    lambda cs: cs.gateway.codecs.loadcell.encode(
                        LoadCellReading(cs.clock.now_ns() * 1e-9, 2000.0, 100.0, sensor_fault=True)
                    )
                ),
            ),
        ),
    ),
    "valve_fault": Case(TripCode.VALVE_FAULT, VALVE, faults=(ValveAmpFault(T_FAULT),)),
    "valve_not_following": Case(
        TripCode.VALVE_FOLLOWING,
        s.valve_following_s + VALVE,
        faults=(BiasFault("valve", 2.0, T_FAULT, T_CLEAR),),
    ),
    "emergency_stop": Case(
        TripCode.EMERGENCY_STOP,
        0.1,
        state=State.ESTOP,
        actions=(
            (T_FAULT, lambda cs, b: cs.panel.set_emergency_stop(True)),
            (T_CLEAR, lambda cs, b: cs.panel.set_emergency_stop(False)),
        ),
    ),
    "control_performance": Case(  # supervisor configured to trip; the load cell reads high
        TripCode.CONTROL_PERFORMANCE,
        CP_TRACKING_S + LC,  # from the first biased load-cell frame
        changes={
            "supervisor.trip": True,
            "supervisor.tracking_error_s": CP_TRACKING_S,
            "supervisor.tracking_error_t_h": CP_TRACKING_T_H,
        },
        faults=(BiasFault("loadcell", CP_BIAS_T_H, T_FAULT, T_CLEAR),),
    ),
    "emergency_stop_hidden": Case(  # a forged frame after every real one says AUTO, no e-stop
        TripCode.EMERGENCY_STOP,
        0.1,
        state=State.ESTOP,
        actions=(
            (T_FAULT, lambda cs, b: cs.panel.set_emergency_stop(True)),
            (T_CLEAR, lambda cs, b: cs.panel.set_emergency_stop(False)),
        ),
        setup=_forge_after_plc(PlcMode.AUTO),
    ),
    "overrun_streak": Case(
        TripCode.OVERRUN_STREAK,
        s.overrun_streak_ticks * 0.05 + PERIOD,
        setup=_slow_ticks,
    ),
    "foreign_master": Case(
        TripCode.FOREIGN_MASTER,
        0.02,
        faults=(CommandInjection(T_FAULT, T_CLEAR, kind="foreign", current_ma=0.0),),
    ),
    "bus_error": Case(  # the controller goes bus-off, restarts (restart-ms) before the reset
        TripCode.BUS_ERROR,
        PERIOD,
        actions=(
            (
                T_FAULT,
                _send_at(
                    lambda cs: error_frame(CAN_ERR_BUSOFF, timestamp=cs.clock.now_ns() * 1e-9)
                ),
            ),
            (
                T_CLEAR,
                _send_at(
                    lambda cs: error_frame(CAN_ERR_RESTARTED, timestamp=cs.clock.now_ns() * 1e-9)
                ),
            ),
        ),
    ),
    "receive_failure": Case(
        TripCode.RECEIVE_FAILURE,
        PERIOD,
        setup=_failing_recv,
        recovers=False,
    ),
    "send_failure": Case(
        TripCode.SEND_FAILURE,
        (SHIPPED.safety.send_failure_streak_ticks + 1) * PERIOD,
        setup=_enobufs,
    ),
    "recording_failure": Case(
        TripCode.RECORDING_FAILURE,
        PERIOD,
        changes={"recording.on_write_error": "trip"},
        setup=_recorder_fails,
        recovers=False,
    ),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_interlock(name: str) -> None:
    case = CASES[name]
    run = scenario(make_cfg(case.changes), list(case.faults), list(case.actions), setup=case.setup)
    # It was reclaiming before the fault.
    assert run.state_at(T_FAULT - 0.5) == State.AUTO, name
    before = run.commands_between(T_FAULT - 1.0, T_FAULT)
    assert any(c.enable and abs(c.current_ma) > 0.5 for _, c in before)

    onset = case.onset(run)
    tripped = run.first_state_after(onset, {State.TRIPPED, State.ESTOP})
    assert tripped is not None, f"{name}: never tripped"
    assert tripped.state == case.state
    assert tripped.time_s - onset <= case.detection_s + PERIOD + 1e-6, (
        f"{name}: safe after {tripped.time_s - onset:.3f} s, allowed {case.detection_s:.3f} s "
        "+ one tick"
    )
    # The cause is recorded, with its code and values.
    trips = [e for e in run.events if e.kind == "trip" and e.code == case.code]
    assert trips and trips[0].detail, f"{name}: no trip event for {case.code.name}"
    assert tripped.trip_code == int(case.code) or case.code in {
        TripCode(e.code) for e in run.events if e.kind == "trip"
    }

    # From the trip on, every command the gateway sent is safe: zero current, then disabled.
    recovered = run.first_state_after(T_AUTO2, {State.AUTO}) if case.recovers else None
    until = recovered.time_s if recovered is not None else T_END + 1
    after = run.commands_between(tripped.time_s, until)
    assert after, f"{name}: no command sent after the trip"
    assert all(c.current_ma == 0.0 for _, c in after), f"{name}: non-safe command while tripped"
    assert all(not c.enable for _, c in after[1:]), f"{name}: valve left enabled"

    # Latched: the cause is gone (or not) but nothing recovers before the reset.
    assert run.state_at(T_RESET - 0.1) == case.state, f"{name}: did not latch"
    if case.recovers:
        assert run.state_at(T_STOP2 - 0.1) == State.STANDBY, f"{name}: reset did not recover"
        assert recovered is not None, f"{name}: AUTO not possible after the reset"
        assert any(e.kind == "reset" for e in run.events)
    else:
        assert run.state_at(T_END - 0.1) == case.state
        if case.code != TripCode.RECEIVE_FAILURE:  # a dead receive path hears no reset at all
            refused = [e for e in run.events if e.kind == "reset_refused"]
            assert refused and case.code.name in refused[0].detail


def test_soft_limit_in_manual() -> None:
    """MANUAL drives the boom outward past the soft limit: trips on the first frame beyond."""
    cfg = make_cfg({"sim.geometry.initial_angle_deg": 50.0, "sim.panel.manual_current_ma": 3.0})
    limit = cfg.safety.soft_limit_max_deg
    run = scenario(
        cfg,
        actions=[
            (T_STOP, lambda cs, b: cs.panel.set_mode(PlcMode.STOP)),
            (T_AUTO, lambda cs, b: cs.panel.set_mode(PlcMode.MANUAL)),
            (T_RESET, lambda cs, b: cs.panel.request_fault_reset()),
            (T_STOP2, lambda cs, b: cs.panel.set_mode(PlcMode.STOP)),
            (T_AUTO2, lambda cs, b: cs.panel.set_mode(PlcMode.AUTO)),
        ],
        standard=False,
    )
    onset = next(t for t, n, r in run.frames if n == "encoder" and r.angle_deg > limit)
    tripped = run.first_state_after(onset, {State.TRIPPED})
    assert tripped is not None and tripped.time_s - onset <= ENC + PERIOD + 1e-6
    assert any(e.code == TripCode.SOFT_LIMIT for e in run.events if e.kind == "trip")
    assert all(c.current_ma == 0.0 for _, c in run.commands_between(tripped.time_s, T_AUTO2))
    # Never near the hard stop; after the reset AUTO brings the boom back inside.
    angles = [r.angle_deg for t, n, r in run.frames if n == "encoder"]
    assert max(angles) < cfg.plant.arc_max_deg
    assert run.first_state_after(T_AUTO2, {State.AUTO}) is not None
    back = [r for t, n, r in run.frames if n == "encoder" and t > T_END - 1]
    assert back[-1].speed_deg_s < 0.0  # heading back inward


def test_frame_fuzzer_never_breaks_the_loop() -> None:
    """Random ids, data and lengths at flood rate among the valid traffic for 10 s."""
    rng = random.Random(7)
    cfg = make_cfg()
    limit = cfg.controller.current_limit_ma
    ids = [0x190, 0x1A0, 0x1B0, 0x1C0, 0x230, 0x710, 0x720, 0x730, 0x740]

    def flood(cs: CoSim, injector: can.BusABC) -> None:
        for _ in range(100):  # per tick at 50 Hz: 5,000 frames/s
            arb = rng.choice(ids) if rng.random() < 0.3 else rng.randrange(0x800)
            n = rng.randrange(9)
            injector.send(
                can.Message(
                    arbitration_id=arb,
                    data=bytes(rng.randrange(256) for _ in range(n)),
                    is_extended_id=rng.random() < 0.05,
                    timestamp=cs.clock.now_ns() * 1e-9,
                )
            )

    actions: list[tuple[float, Action]] = [
        (T_STOP, lambda cs, b: cs.panel.set_mode(PlcMode.STOP)),
        (T_AUTO, lambda cs, b: cs.panel.set_mode(PlcMode.AUTO)),
    ]
    actions += [(T_FAULT + k * PERIOD, flood) for k in range(int(10.0 / PERIOD))]
    run = scenario(cfg, actions=actions, end_s=T_FAULT + 12.0, standard=False)
    assert len(run.reports) == round((T_FAULT + 12.0) * cfg.loop.rate_hz)
    assert all(abs(c.current_ma) <= limit for _, c in run.sent)
    assert len(run.sent) == len(run.reports) + 1  # every tick + the final safe command
    # the flood was seen, and anything it did to safety is a trip, never an unsafe command
    assert any(e.kind == "trip" for e in run.events)
    tripped = run.first_state_after(T_FAULT, {State.TRIPPED, State.ESTOP})
    assert tripped is not None
    assert all(c.current_ma == 0.0 for _, c in run.commands_between(tripped.time_s, 1e9))


def test_final_command_is_safe_on_exception() -> None:
    """An exception inside a tick ends the loop with the safe command sent last."""
    cfg = make_cfg()
    with cosim(cfg) as cs:
        timed = spy_valve_commands(cs.gateway)
        cs.clock.at(T_STOP, lambda: cs.panel.set_mode(PlcMode.STOP))
        cs.clock.at(T_AUTO, lambda: cs.panel.set_mode(PlcMode.AUTO))

        def boom() -> None:
            raise RuntimeError("bug in a tick")

        cs.clock.at(15.0, boom)
        with pytest.raises(RuntimeError, match="bug in a tick"):
            cs.run_for(30.0)
    sent = [c for _, c in timed]
    assert any(c.enable and c.current_ma != 0.0 for c in sent)
    last = sent[-1]
    assert (last.enable, last.fault_reset, last.current_ma) == (False, False, 0.0)
    assert last.counter == (sent[-2].counter + 1) % 16  # the E2E sequence holds to the end


def test_bad_config_at_start_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("loop:\n  rate_hz: -5\nsafety:\n  overspeed: 1\n")
    assert main(["run", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "loop.rate_hz: must be >= 1" in err and "safety.overspeed: unknown key" in err


def test_missing_bus_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(["run", "--interface", "socketcan", "--channel", "can_missing9", "--no-record"]) == 2
    )
    err = capsys.readouterr().err
    assert "interface='socketcan'" in err and "can_missing9" in err
    assert "Traceback" not in err


def test_every_trip_code_has_a_reliability_case() -> None:
    covered = {case.code for case in CASES.values()} | {TripCode.SOFT_LIMIT}
    assert covered == set(TripCode) - {TripCode.NONE}


def test_estop_held_under_forged_frames_is_one_event() -> None:
    """The panel holds e-stop while a forged frame after every real one says AUTO, no e-stop:
    ESTOP within 0.1 s + a tick, every command safe, and one e-stop event for the whole hold."""
    case = CASES["emergency_stop_hidden"]
    run = scenario(make_cfg(), list(case.faults), list(case.actions), setup=case.setup)
    held = [r for r in run.reports if T_FAULT + 0.1 + PERIOD <= r.time_s < T_RESET]
    assert held and all(r.state == State.ESTOP for r in held)
    assert all(
        c.current_ma == 0.0 for _, c in run.commands_between(T_FAULT + 0.1 + PERIOD, T_RESET)
    )
    estops = [
        e for e in run.events if e.kind == EventKind.TRIP and e.code == TripCode.EMERGENCY_STOP
    ]
    assert len(estops) == 1
    trips = [e for e in run.events if e.kind == EventKind.TRIP]
    assert len(trips) == len({e.code for e in trips})  # one event per trip, not per tick


def test_forged_auto_never_overrides_a_stop() -> None:
    """The panel requests STOP; forged AUTO frames (valid CRC, the next counter) follow each
    real frame from the same instant: from the fault onset the gateway never enters AUTO or
    MANUAL again, it leaves AUTO in the tick that reads the panel's first STOP frame, never
    commands after it, and trips FOREIGN_PLC within one PLC period + one tick."""
    actions: list[tuple[float, Action]] = [
        (T_STOP, lambda c, b: c.panel.set_mode(PlcMode.STOP)),
        (T_AUTO, lambda c, b: c.panel.set_mode(PlcMode.AUTO)),
        (T_FAULT, lambda c, b: c.panel.set_mode(PlcMode.STOP)),
    ]
    run = scenario(
        make_cfg(), actions=actions, standard=False, setup=_forge_after_plc(PlcMode.AUTO)
    )
    entered = [
        e
        for e in run.events
        if e.time_s >= T_FAULT and e.kind == "transition" and e.to_state in COMMANDING_STATES
    ]
    assert not entered, entered
    # Before the panel's first STOP frame the real PLC still asks AUTO: the only frames that
    # ask it from the onset on are the forged ones.
    stop = next(
        t
        for t, n, r in run.frames
        if n == "plc" and t >= T_FAULT and isinstance(r, PlcCommand) and r.mode == PlcMode.STOP
    )
    assert stop - T_FAULT <= 0.1 + 1e-6
    after = [r for r in run.reports if r.time_s >= stop]
    assert after and all(r.state not in COMMANDING_STATES for r in after)
    assert all(c.current_ma == 0.0 for _, c in run.commands_between(stop + PERIOD, 1e9))
    trip = next(
        e for e in run.events if e.kind == EventKind.TRIP and e.code == TripCode.FOREIGN_PLC
    )
    assert trip.time_s - T_FAULT <= 0.1 + PERIOD + 1e-6


COMMANDING_STATES = {State.AUTO, State.MANUAL}
ISSUE_PERIOD_S = 1.1
"""The issue's attack: one forged frame every 1.1 s (every 11th real PLC frame)."""


def _forge_mode_every(
    every: int, start_s: float, mode: PlcMode = PlcMode.MANUAL, current_ma: float = 10.0
) -> Callable[[CoSim, can.BusABC], None]:
    """From ``start_s`` every ``every``-th real PLC frame is followed, 1 ms later, by one
    forged frame: ``mode`` at ``current_ma``, a correct CRC and the real counter + 1."""

    def setup(cs: CoSim, injector: can.BusABC) -> None:
        stream = _stream(cs, "plc")
        make = stream.make
        codec = cs.gateway.codecs.plc_command
        seen = [0]

        def with_forgery(t: float) -> list[can.Message]:
            frames = make(t)
            if t < start_s or not frames:
                return frames
            seen[0] += 1
            if (seen[0] - 1) % every:
                return frames
            real = codec.decode(frames[0])
            assert isinstance(real, PlcCommand)
            counter = (real.counter + 1) % 16
            fake = PlcCommand(t + 0.001, mode, real.setpoint_t_h, current_ma, False, False, counter)
            return [*frames, codec.encode(fake)]

        stream.make = with_forgery

    return setup


def _issue_attack(changes: dict[str, Any] | None = None) -> Run:
    """The panel holds STOP (STANDBY); from T_FAULT for 60 s the issue's forged MANUAL at
    10 mA every 1.1 s; the operator presses reset every 0.5 s, so that every forged frame
    that can meets an armed gateway (not only the first)."""
    resets: list[tuple[float, Action]] = [
        (T_FAULT + 0.5 * k, lambda c, b: c.panel.request_fault_reset()) for k in range(1, 120)
    ]
    return scenario(
        make_cfg(changes),
        actions=[(T_STOP, lambda c, b: c.panel.set_mode(PlcMode.STOP)), *resets],
        standard=False,
        end_s=T_FAULT + 60.0,
        setup=_forge_mode_every(round(ISSUE_PERIOD_S / 0.1), T_FAULT),
    )


def _forged_frames(run: Run) -> list[float]:
    """Times of the forged frames: the PLC frames asking MANUAL."""
    return [
        t
        for t, n, r in run.frames
        if n == "plc" and isinstance(r, PlcCommand) and r.mode == PlcMode.MANUAL
    ]


def test_forged_mode_change_once_a_second_never_leaves_stop() -> None:
    """Issue 18's attack: 0 ticks out of STOP, no current, and every forged frame that meets
    the gateway in STANDBY trips FOREIGN_PLC within one PLC period + one tick."""
    run = _issue_attack()
    assert run.state_at(T_FAULT - 0.1) == State.STANDBY
    forged = _forged_frames(run)
    assert len(forged) >= 54  # 60 s at 1.1 s
    assert not [r for r in run.reports if r.state in COMMANDING_STATES]
    assert all(c.current_ma == 0.0 and not c.enable for _, c in run.sent)
    trips = [
        e.time_s for e in run.events if e.kind == EventKind.TRIP and e.code == TripCode.FOREIGN_PLC
    ]
    met = 0
    for f in forged:
        if next(r for r in reversed(run.reports) if r.time_s < f).state != State.STANDBY:
            continue
        met += 1
        trip = next(t for t in trips if t >= f)
        assert trip - f <= 0.1 + PERIOD + 1e-6, f"forged frame at {f:.3f} s: trip {trip:.3f} s"
    assert met >= 50  # the resets re-armed the gateway for nearly every one


def test_forged_mode_change_baseline_one_frame_decides() -> None:
    """The same attack with one frame deciding (plc_confirm_frames 1, no hold): the gateway
    enters MANUAL on every forged frame until the real PLC's next frame trips it; the test
    above can therefore fail."""
    run = _issue_attack({"safety.plc_confirm_frames": 1, "safety.stop_hold_s": 0.0})
    entries = [e for e in run.events if e.kind == "transition" and e.to_state == State.MANUAL]
    assert len(entries) >= 50
    assert any(c.current_ma > 0.0 for _, c in run.sent)


def test_real_mode_changes_from_the_panel_act_within_half_a_second() -> None:
    """Confirmation costs (N - 1) PLC periods: the panel's changes, requested at several
    phases to its frames, still act within 0.5 s (expected <= 0.1 + 0.2 + one tick); a STOP
    within one PLC period + one tick."""
    plan: list[tuple[float, PlcMode, State]] = [
        (3.0, PlcMode.AUTO, State.AUTO),
        (6.013, PlcMode.MANUAL, State.MANUAL),
        (9.05, PlcMode.AUTO, State.AUTO),
        (12.099, PlcMode.STOP, State.STANDBY),
        (14.031, PlcMode.MANUAL, State.MANUAL),
        (17.077, PlcMode.STOP, State.STANDBY),
    ]
    actions: list[tuple[float, Action]] = [(T_STOP, lambda c, b: c.panel.set_mode(PlcMode.STOP))]
    actions += [(t, lambda c, b, m=m: c.panel.set_mode(m)) for t, m, _ in plan]  # type: ignore[misc]
    run = scenario(make_cfg(), actions=actions, standard=False, end_s=19.0)
    n = SHIPPED.safety.plc_confirm_frames
    for t, mode, state in plan:
        hit = run.first_state_after(t, {state})
        assert hit is not None, mode
        latency = hit.time_s - t
        bound = 0.1 + PERIOD if mode == PlcMode.STOP else 0.1 + (n - 1) * 0.1 + PERIOD
        assert latency <= min(bound, 0.5) + 1e-6, f"{mode.name} at {t} s: {latency:.3f} s"
        assert run.state_at(t - 0.05) != state  # it was a change


def test_setpoint_above_loadcell_max_is_clamped_with_alarm() -> None:
    cfg = make_cfg()
    limit = cfg.safety.loadcell_max_t_h
    actions: list[tuple[float, Action]] = [
        (T_STOP, lambda c, b: c.panel.set_mode(PlcMode.STOP)),
        (T_AUTO, lambda c, b: c.panel.set_mode(PlcMode.AUTO)),
        (10.0, lambda c, b: c.panel.set_setpoint(12000.0)),
    ]
    run = scenario(cfg, actions=actions, standard=False, end_s=16.0)
    # a set-point step beyond plc_confirm_setpoint_step_t_h acts once confirmed: the next
    # frame + (plc_confirm_frames - 1) PLC periods + one tick
    confirm_s = 0.1 + (cfg.safety.plc_confirm_frames - 1) * 0.1 + PERIOD
    late = [r for r in run.reports if r.time_s > 10.0 + confirm_s]
    assert all(r.setpoint_t_h <= limit for r in run.reports)
    assert all(r.alarms & Alarm.SETPOINT_CLAMPED for r in late)
    alarms = [e for e in run.events if e.kind == EventKind.ALARM]
    assert [e.alarm for e in alarms] == [Alarm.SETPOINT_CLAMPED]
    assert "12000" in alarms[0].detail


def test_plc_loss_with_continue_raises_event_log_and_alarm(
    caplog: pytest.LogCaptureFixture,
) -> None:
    cfg = make_cfg({"safety.plc_loss_action": "continue"})
    with caplog.at_level("WARNING", logger="gateway.daemon"):
        run = scenario(
            cfg,
            setup=_plc_commands_stop,
            end_s=T_CLEAR + 2.0,
            standard=False,
            actions=[
                (T_STOP, lambda c, b: c.panel.set_mode(PlcMode.STOP)),
                (T_AUTO, lambda c, b: c.panel.set_mode(PlcMode.AUTO)),
            ],
        )
    lost = [r for r in run.reports if T_FAULT + cfg.safety.plc_stale_s + 0.1 < r.time_s < T_CLEAR]
    assert lost and all(r.state == State.AUTO for r in lost)  # it continues, as configured
    assert all(r.alarms & Alarm.PLC_LOST for r in lost)
    raised = [e for e in run.events if e.kind == EventKind.ALARM and e.alarm == Alarm.PLC_LOST]
    assert len(raised) == 1
    assert any(e.kind == EventKind.ALARM_CLEARED for e in run.events)
    assert any("ALARM PLC_LOST" in rec.getMessage() for rec in caplog.records)


def test_real_recorder_failure_reaches_events_log_and_alarm_bits(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The real Recorder inside the daemon, its disk full after 20 kB: the write error is one
    /gateway/events alarm, a log line and the RECORDING_DEGRADED bit (Recorder.failed reads
    state, it never consumes the events of poll())."""
    from drivers.valve import ValveStatus
    from gateway.recording import Recorder, RecordingSettings
    from gateway.recording.schemas import register_standard_topics
    from tests.recording.test_failures import Opener

    settings = RecordingSettings(
        directory=tmp_path,
        fsync=False,
        writer="thread",
        chunk_size_bytes=4096,
        recover_on_start=False,
    )
    rec = Recorder(settings, opener=Opener([20_000]))
    register_standard_topics(
        rec,
        {
            "encoder": EncoderReading,
            "loadcell": LoadCellReading,
            "valve": ValveStatus,
            "plc": PlcCommand,
            "heartbeat": Heartbeat,
        },
    )
    events: list[SafetyEvent] = []
    reports: list[TickReport] = []
    cfg = make_cfg()
    with (
        caplog.at_level("WARNING", logger="gateway.daemon"),
        cosim(cfg, recorder=rec, on_event=events.append, on_tick=reports.append) as cs,
    ):
        rec.start()
        try:
            for _ in range(40):  # let the writer thread reach the full disk (wall time)
                cs.run_for(cs.clock.now_ns() * 1e-9 + 0.5)
                if any(e.kind == EventKind.ALARM for e in events):
                    break
                time.sleep(0.05)
        finally:
            rec.stop()
    alarms = [e for e in events if e.kind == EventKind.ALARM and "write_error" in e.detail]
    assert alarms, [e.detail for e in events]
    assert any("recorder write_error" in r.getMessage() for r in caplog.records)
    assert reports[-1].alarms & Alarm.RECORDING_DEGRADED


def test_valve_amplifier_checks_the_command_counter() -> None:
    """A replayed gateway frame (duplicate counter) and a foreign master are E2E errors at
    the simulated amplifier, which latches a fault past its tolerance."""
    seen: dict[str, CoSim] = {}
    run = scenario(
        make_cfg(),
        faults=[CommandInjection(T_FAULT, T_CLEAR, kind="duplicate")],
        setup=lambda cs, b: seen.setdefault("cs", cs),
    )
    counters = seen["cs"].devices.counters
    assert counters.e2e_errors >= 3 and counters.e2e_faults >= 1
    assert any(e.code == TripCode.VALVE_FAULT for e in run.events if e.kind == EventKind.TRIP)
    # before the injection, every gateway frame passed the check
    assert run.state_at(T_FAULT - 0.5) == State.AUTO


def test_supervisor_alarms_when_the_belt_delay_leaves_the_adaptation_range() -> None:
    """Belt delay 14 s against 7.8 s nominal (the issue's worst case): no trip, but named alarm
    bits and events tell the operator that control is poor."""
    cfg = make_cfg(
        {
            "sim.belt.delay_s": 14.0,
            "sim.belt.max_delay_s": 20.0,
            "sim.geometry.initial_angle_deg": 30.0,
        }
    )
    run = scenario(
        cfg,
        end_s=100.0,
        standard=False,
        actions=[
            (T_STOP, lambda c, b: c.panel.set_mode(PlcMode.STOP)),
            (T_AUTO, lambda c, b: c.panel.set_mode(PlcMode.AUTO)),
        ],
    )
    raised = [e for e in run.events if e.kind == EventKind.ALARM]
    assert Alarm.ADAPTATION_PINNED in {e.alarm for e in raised}
    pinned = next(e for e in raised if e.alarm == Alarm.ADAPTATION_PINNED)
    assert "delay estimate" in pinned.detail
    assert not [e for e in run.events if e.kind == EventKind.TRIP]
    assert run.reports[-1].state == State.AUTO and run.reports[-1].alarms & Alarm.ADAPTATION_PINNED


def test_missing_bus_with_recording_leaves_no_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The recorder starts before the bus opens (so no frame queues on an open socket while
    # the writer process starts); a bus that does not open leaves no empty recording.
    rec = tmp_path / "rec"
    cfg = tmp_path / "gw.yaml"
    dbc = Path(__file__).resolve().parents[1] / "config" / "reclaimer.dbc"
    cfg.write_text(f"dbc:\n  path: {dbc}\nrecording:\n  directory: {rec}\n")
    # "lo" exists (so the pre-flight check passes) but is no CAN interface: the open fails
    argv = ["run", "--config", str(cfg), "--interface", "socketcan", "--channel", "lo"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("bus: ") and "Traceback" not in err, err
    assert rec.is_dir() and list(rec.iterdir()) == []
