"""The safety state machine and its interlocks, unit by unit, in simulated time."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest

from drivers.common import Invalid
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from drivers.plc import PlcCommand, PlcMode
from drivers.valve import ValveStatus
from gateway.config import GatewayConfig
from gateway.inputs import BusHealth, PlcTraffic, Slot, Snapshot
from gateway.safety import (
    COMMANDING,
    TRANSITIONS,
    Limits,
    SafetyInputs,
    SafetyOutput,
    SafetyState,
    State,
    Trigger,
    TripCode,
    step,
)

CFG = GatewayConfig()
LIM = Limits.from_config(CFG)
NODE_IDS = CFG.nodes.by_name()


class World:
    """Fresh, healthy devices at time ``now``; attributes tweak what the next tick sees."""

    def __init__(self) -> None:
        self.now = 0.0
        self.angle = 0.0
        self.speed = 0.3
        self.rate = 2000.0
        self.mode = PlcMode.STOP
        self.reset = False
        self.estop = False
        self.valve_current = 0.0
        self.valve_fault = False
        self.valve_enabled = True
        self.overload = False
        self.health = BusHealth()
        self.silent: set[str] = set()
        self.encoder_invalid = 0
        self.confirmed: PlcCommand | None = None
        """The receiver's confirmed command, if it differs from the latest frame's."""
        self.traffic: dict[str, Any] = {}
        """Further PlcTraffic fields (takeovers, last_stop_rx_s, ...)."""

    def snapshot(self) -> Snapshot:
        t = self.now

        def slot(name: str, value: Any) -> Slot[Any]:
            return Slot() if name in self.silent else Slot(value=value, rx_s=t, count=1)

        enc = slot("encoder", EncoderReading(t, self.angle, self.speed))
        if self.encoder_invalid:
            enc = replace(
                enc,
                invalid=Invalid(t, 0x190, "DLC 3, expected 8"),
                invalid_streak=self.encoder_invalid,
            )
        command = PlcCommand(t, self.mode, 2000.0, 0.0, self.reset, self.estop)
        hbs = {
            n: slot(f"hb.{n}", Heartbeat(t, NODE_IDS[n], NmtState.OPERATIONAL))
            for n in ("encoder", "loadcell", "valve", "plc")
        }
        return Snapshot(
            now_s=t,
            encoder=enc,
            loadcell=slot("loadcell", LoadCellReading(t, self.rate, 100.0, self.overload)),
            valve=slot(
                "valve",
                ValveStatus(t, True, self.valve_enabled, self.valve_fault, self.valve_current),
            ),
            plc=slot("plc", command),
            heartbeats=hbs,
            health=self.health,
            # the receiver's confirmation has agreed on the command (gateway.plc_confirm)
            plc_traffic=PlcTraffic(
                confirmed=self.confirmed or (None if "plc" in self.silent else command),
                **self.traffic,
            ),
        )


class Runner:
    def __init__(self, lim: Limits = LIM) -> None:
        self.world = World()
        self.state = SafetyState()
        self.lim = lim
        self.cmd = 0.0
        self.out: SafetyOutput | None = None
        self.events: list[Any] = []

    def tick(self, dt: float = 0.02, **inputs: Any) -> SafetyOutput:
        self.world.now += dt
        inp = SafetyInputs(
            snapshot=self.world.snapshot(),
            commanded_current_ma=self.cmd if self.state.state in COMMANDING else 0.0,
            commanded_enable=self.state.state in COMMANDING,
            **inputs,
        )
        self.state, out = step(self.state, inp, self.lim)
        self.events.extend(out.events)
        self.out = out
        if out.state in COMMANDING:
            self.world.valve_current = self.cmd
        return out

    def to_auto(self) -> None:
        assert self.tick().state == State.STANDBY
        self.world.mode = PlcMode.STOP
        self.tick()
        self.world.mode = PlcMode.AUTO
        assert self.tick().state == State.AUTO


def test_table_is_keyed_by_enums() -> None:
    assert all(isinstance(s, State) and isinstance(t, Trigger) for s, t in TRANSITIONS)
    assert all(isinstance(v, State) for v in TRANSITIONS.values())
    # nothing leaves ESTOP or TRIPPED except a reset, and only to STANDBY
    for (s, t), target in TRANSITIONS.items():
        if s in (State.ESTOP, State.TRIPPED) and t not in (Trigger.ESTOP, Trigger.TRIP):
            assert t == Trigger.RESET and target == State.STANDBY


def test_init_waits_for_every_device() -> None:
    r = Runner()
    r.world.silent = {"hb.valve"}
    for _ in range(100):
        assert r.tick().state == State.INIT
        assert not r.out.commanding  # type: ignore[union-attr]
    r.world.silent = set()
    assert r.tick().state == State.STANDBY


def test_auto_needs_stop_edge_first() -> None:
    r = Runner()
    r.world.mode = PlcMode.AUTO
    assert r.tick().state == State.STANDBY
    for _ in range(10):
        assert r.tick().state == State.STANDBY  # PLC asked AUTO before we were armed
    r.world.mode = PlcMode.STOP
    r.tick()
    r.world.mode = PlcMode.AUTO
    out = r.tick()
    assert out.state == State.AUTO and out.commanding
    r.world.mode = PlcMode.MANUAL
    assert r.tick().state == State.MANUAL
    r.world.mode = PlcMode.STOP
    assert r.tick().state == State.STANDBY


@pytest.mark.parametrize(
    ("code", "make_fault"),
    [
        (TripCode.ENCODER_STALE, lambda w: w.silent.add("encoder")),
        (TripCode.LOADCELL_STALE, lambda w: w.silent.add("loadcell")),
        (TripCode.VALVE_STALE, lambda w: w.silent.add("valve")),
        (TripCode.HEARTBEAT_VALVE, lambda w: w.silent.add("hb.valve")),
        (TripCode.HEARTBEAT_ENCODER, lambda w: w.silent.add("hb.encoder")),
        (TripCode.ENCODER_INVALID, lambda w: setattr(w, "encoder_invalid", 3)),
        (TripCode.ENCODER_INVALID, lambda w: setattr(w, "angle", 90.0)),
        (TripCode.LOADCELL_INVALID, lambda w: setattr(w, "rate", 9000.0)),
        (TripCode.OVERSPEED, lambda w: setattr(w, "speed", 2.0)),
        (TripCode.LOADCELL_OVERLOAD, lambda w: setattr(w, "overload", True)),
        (TripCode.VALVE_FAULT, lambda w: setattr(w, "valve_fault", True)),
        (TripCode.FOREIGN_MASTER, lambda w: setattr(w, "health", BusHealth(foreign_commands=1))),
        (TripCode.BUS_ERROR, lambda w: setattr(w, "health", BusHealth(bus_off=True))),
        (
            TripCode.RECEIVE_FAILURE,
            lambda w: setattr(w, "health", BusHealth(receiver_failure="OSError: ENETDOWN")),
        ),
    ],
)
def test_each_interlock_trips_latches_and_resets(code: TripCode, make_fault: Any) -> None:
    r = Runner()
    r.cmd = 2.0
    r.to_auto()
    healthy = vars(r.world).copy()
    healthy["silent"] = set()
    make_fault(r.world)
    worst_dt = max(
        CFG.safety.encoder_stale_s,
        CFG.safety.loadcell_stale_s,
        CFG.safety.valve_stale_s,
        CFG.safety.heartbeat_timeout_s,
    )
    ticks = 0
    while r.tick().state != State.TRIPPED:
        ticks += 1
        assert ticks * 0.02 <= worst_dt + 0.02, "did not trip within detection time + one tick"
    out = r.out
    assert out is not None and not out.commanding
    assert code in r.state.latched_codes
    trip_events = [e for e in out.events if e.kind == "trip"]
    assert trip_events and trip_events[0].to_state == State.TRIPPED and trip_events[0].detail
    # latched: the fault going away alone does not recover
    r.world.__dict__.update(healthy)
    for _ in range(5):
        assert r.tick().state == State.TRIPPED
    # reset (rising edge) recovers to STANDBY, never straight to AUTO
    r.world.reset = True
    assert r.tick().state == State.STANDBY
    assert any(e.kind == "reset" for e in r.out.events)  # type: ignore[union-attr]
    r.world.reset = False
    assert r.tick().state == State.STANDBY


def test_reset_refused_while_cause_present() -> None:
    r = Runner()
    r.to_auto()
    r.world.valve_fault = True
    assert r.tick().state == State.TRIPPED
    r.world.reset = True
    out = r.tick()
    assert out.state == State.TRIPPED
    refused = [e for e in out.events if e.kind == "reset_refused"]
    assert refused and "VALVE_FAULT" in refused[0].detail
    for _ in range(100):  # the pending reset never clears a trip whose cause stays
        assert r.tick().state == State.TRIPPED
    assert len([e for e in r.events if e.kind == "trip"]) == 1  # one event per trip


def test_pending_reset_clears_once_cause_goes() -> None:
    """One press suffices when the reset itself clears the cause (amplifier fault reset)."""
    r = Runner()
    r.to_auto()
    r.world.valve_fault = True
    r.tick()
    r.world.reset = True
    out = r.tick()
    assert out.state == State.TRIPPED and out.reset_pending
    r.world.reset = False
    r.tick()
    r.world.valve_fault = False  # the amplifier has reset its fault
    assert r.tick().state == State.STANDBY


def test_estop_latches_until_released_and_reset() -> None:
    r = Runner()
    r.to_auto()
    r.world.estop = True
    out = r.tick()
    assert out.state == State.ESTOP and not out.commanding
    r.world.reset = True
    assert r.tick().state == State.ESTOP  # still pressed
    r.world.reset = False
    r.world.estop = False
    r.tick()
    r.world.reset = True
    assert r.tick().state == State.STANDBY


def test_safe_command_is_zero_then_disable() -> None:
    r = Runner()
    r.cmd = 3.0
    r.to_auto()
    r.world.valve_fault = True
    first = r.tick()
    assert first.state == State.TRIPPED and first.enable_valve  # zero current, still enabled
    second = r.tick()
    assert not second.enable_valve  # then disabled


def test_frozen_encoder() -> None:
    r = Runner()
    r.cmd = 3.0
    r.to_auto()
    r.world.speed = 0.0  # angle never changes while 3 mA is commanded
    n = 0
    while r.tick().state == State.AUTO:
        n += 1
        assert n * 0.02 < CFG.safety.encoder_frozen_s + 0.05
    assert TripCode.ENCODER_FROZEN in r.state.latched_codes


def test_valve_not_following() -> None:
    r = Runner()
    r.cmd = 3.0
    r.to_auto()
    n = 0
    while True:
        r.world.valve_current = 0.5  # stuck amplifier
        if r.tick().state != State.AUTO:
            break
        n += 1
        assert n * 0.02 < CFG.safety.valve_following_s + 0.05
    assert TripCode.VALVE_FOLLOWING in r.state.latched_codes


def test_soft_limit_only_outward() -> None:
    r = Runner()
    r.cmd = -1.0
    r.to_auto()
    r.world.angle = CFG.safety.soft_limit_max_deg + 0.5
    r.world.speed = -0.2  # beyond the limit but moving back inward: allowed
    assert r.tick().state == State.AUTO
    r.world.speed = 0.2
    assert r.tick().state == State.TRIPPED
    assert TripCode.SOFT_LIMIT in r.state.latched_codes


def test_overrun_and_send_failure_streaks() -> None:
    r = Runner()
    r.to_auto()
    assert r.tick(overrun_streak=CFG.safety.overrun_streak_ticks - 1).state == State.AUTO
    assert r.tick(overrun_streak=CFG.safety.overrun_streak_ticks).state == State.TRIPPED
    r2 = Runner()
    r2.to_auto()
    assert r2.tick(send_failure_streak=LIM.send_failure_streak).state == State.TRIPPED
    assert TripCode.SEND_FAILURE in r2.state.latched_codes


@pytest.mark.parametrize(
    ("action", "expected"),
    [("trip", State.TRIPPED), ("standby", State.STANDBY), ("continue", State.AUTO)],
)
def test_plc_loss_action(action: str, expected: State) -> None:
    cfg = GatewayConfig.model_validate({"safety": {"plc_loss_action": action}})
    r = Runner(Limits.from_config(cfg))
    r.to_auto()
    r.world.silent = {"hb.plc"}
    for _ in range(int(CFG.safety.heartbeat_timeout_s / 0.02) + 2):
        r.tick()
    assert r.state.state == expected
    if action == "continue":
        assert r.out is not None and r.out.alarms


def test_trip_code_reported_is_first() -> None:
    r = Runner()
    r.to_auto()
    r.world.valve_fault = True
    r.tick()
    r.world.overload = True
    r.tick()
    assert r.state.trip_code == TripCode.VALVE_FAULT
    assert r.state.latched_codes == {TripCode.VALVE_FAULT, TripCode.LOADCELL_OVERLOAD}


class EncoderWorld(World):
    """World whose encoder sends at 100 Hz (phase ``frame_phase_s``), each frame stamped with
    its own receive time, moving at ``speed`` until ``freeze_s`` and frozen after it."""

    def __init__(self, freeze_s: float, frame_phase_s: float, dither: bool = False) -> None:
        super().__init__()
        self.freeze_s = freeze_s
        self.frame_phase_s = frame_phase_s
        self.dither = dither
        self.speed = 0.22

    def snapshot(self) -> Snapshot:
        snap = super().snapshot()
        k = int((self.now - self.frame_phase_s) / 0.01 + 1e-9)
        t_frame = self.frame_phase_s + k * 0.01
        frozen = t_frame >= self.freeze_s
        angle = self.speed * min(t_frame, self.freeze_s)
        if frozen and self.dither and (k // 2) % 2:  # seen alternating by the 50 Hz tick
            angle += 360.0 / CFG.plant.encoder_counts_per_turn
        speed = 0.0 if frozen else self.speed
        enc = Slot(EncoderReading(t_frame, angle, speed), rx_s=t_frame, count=k + 1)
        return replace(snap, encoder=enc)


@pytest.mark.parametrize("dither", [False, True])
def test_frozen_encoder_bound_holds_at_every_phase(dither: bool) -> None:
    """Over 40 phases of freeze onset and encoder frames against the 50 Hz tick, the trip comes
    within encoder_frozen_s + one frame period (the detection time) + one tick of the onset,
    also for a frozen encoder dithering +-1 count. Before the fix, the change was dated at the
    tick that saw it, and up to one frame period was lost."""
    s = CFG.safety
    late: list[float] = []
    for i in range(40):
        onset = 3.0 + i * 0.00049
        r = Runner()
        r.world = EncoderWorld(onset, frame_phase_s=(i * 0.0037) % 0.01, dither=dither)
        r.cmd = 1.5
        r.to_auto()
        while r.tick().state == State.AUTO:
            assert r.world.now < onset + 3.0
        assert TripCode.ENCODER_FROZEN in r.state.latched_codes
        late.append(r.world.now - onset - (s.encoder_frozen_s + 0.01 + 0.02))
    assert max(late) <= 1e-9, f"{sum(x > 1e-9 for x in late)} of 40 late by up to {max(late):.4f} s"
    # Early by at most the time the boom needs to cross the dead band, plus a frame and a tick.
    assert min(late) > -(s.encoder_frozen_deadband_deg / 0.22 + 0.01 + 0.02 + 0.03)


# -- the PLC command: confirmed, held, taken over (gateway.plc_confirm) ---------------------


def test_mode_set_point_and_current_come_from_the_confirmed_command() -> None:
    """The latest frame says MANUAL at 10 mA (one forged frame); the confirmed command is
    still STOP: the gateway stays in STANDBY, and acts on the confirmed values."""
    r = Runner()
    assert r.tick().state == State.STANDBY
    r.tick()  # STOP: armed
    r.world.mode = PlcMode.MANUAL
    r.world.confirmed = PlcCommand(r.world.now, PlcMode.STOP, 1500.0, 0.0)
    for _ in range(10):
        out = r.tick()
        assert out.state == State.STANDBY and not out.commanding
        assert out.setpoint_t_h == 1500.0 and out.manual_current_ma == 0.0
    r.world.confirmed = PlcCommand(r.world.now, PlcMode.MANUAL, 1500.0, 2.0)
    out = r.tick()
    assert out.state == State.MANUAL and out.manual_current_ma == 2.0


def test_stop_or_estop_within_stop_hold_holds() -> None:
    r = Runner()
    hold = LIM.cfg.stop_hold_s
    assert r.tick().state == State.STANDBY
    r.tick()
    r.world.mode = PlcMode.AUTO
    stop_at = r.world.now  # the last STOP frame
    r.world.traffic = {"last_stop_rx_s": stop_at}
    while r.world.now + 0.02 < stop_at + hold - 1e-9:
        out = r.tick()
        assert out.state == State.STANDBY, f"left STOP {r.world.now - stop_at:.3f} s after it"
        assert any("held in STOP" in e.detail for e in out.events) or not out.events
    assert r.tick().state == State.AUTO  # the hold is over
    # an e-stop frame within the hold (here longer than estop_release_s) holds too
    cfg = GatewayConfig.model_validate({"safety": {"stop_hold_s": 1.0}})
    r2 = Runner(Limits.from_config(cfg))
    assert r2.tick().state == State.STANDBY
    r2.tick()
    r2.world.mode = PlcMode.AUTO
    r2.world.traffic = {"last_estop_rx_s": r2.world.now - 0.5}
    out = r2.tick()
    assert out.state == State.STANDBY and TripCode.EMERGENCY_STOP not in r2.state.latched_codes
    r2.world.now += 0.5
    assert r2.tick().state == State.AUTO


def test_counter_takeover_trips_foreign_plc_at_once() -> None:
    r = Runner()
    r.to_auto()
    r.world.traffic = {"takeovers": 1, "last_takeover": "counter 5 repeated with different data"}
    out = r.tick()
    assert out.state == State.TRIPPED and out.trip_code == TripCode.FOREIGN_PLC
    trip = [e for e in out.events if e.code == TripCode.FOREIGN_PLC]
    assert trip and "takeover" in trip[0].detail and "repeated" in trip[0].detail
    out = r.tick()  # counted once: no second event, still latched
    assert out.state == State.TRIPPED and not [e for e in out.events if e.kind == "trip"]
