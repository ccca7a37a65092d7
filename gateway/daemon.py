"""The gateway itself: receive -> safety -> control -> send, once per tick of the loop.

:class:`Gateway` wires the pieces together around :class:`~gateway.loop.Loop`:

- **read**: one consistent :class:`~gateway.inputs.Snapshot` of the receive slots (filled by
  a :class:`~gateway.receiver.ReceiveThread` in real time, or drained synchronously in
  simulated time);
- **update**: :func:`gateway.safety.step` decides the state; only AUTO and MANUAL let the
  :class:`~gateway.control.reclaim.ReclaimController` command the valve, every other state
  computes the safe command (zero current, then disable);
- **write**: the valve command goes out once per tick, the status frames at 10 Hz and the
  heartbeat at 5 Hz, the diagnostic frame (GATEWAY_DIAG) once a second; a send failure
  (ENOBUFS, python-can #2004) is counted, never raised.

A link fault (ENETDOWN, ENOBUFS, ENODEV on send or receive) trips, and the bus is reopened
with bounded backoff (:mod:`gateway.buslink`); the CAN controller's error frames are decoded
into :attr:`~gateway.inputs.BusHealth.can_errors` (:mod:`gateway.can_errors`): bus-off trips,
error-passive raises ``Alarm.CAN_ERROR_PASSIVE``. The bus load (:mod:`gateway.busload`) and
all of these are recorded on ``/gateway/receive``.

Every exit path -- a normal stop, SIGTERM/SIGINT, an exception, ``finally`` -- puts the valve
in its safe state first (:meth:`Gateway.safe_stop`), then sends a final status.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import can

from drivers.codecs import Codecs, build_codecs
from drivers.common import Invalid
from drivers.contracts import Device, Direction, EventKind
from drivers.diag import DiagCounters, DiagPage
from drivers.e2e import next_counter
from drivers.heartbeat import Heartbeat, NmtState
from drivers.plc import GatewayStatus, GatewayStatus2
from drivers.valve import ValveCommand, safe_command
from gateway.buslink import Backoff, BusLink, link_errno, sysfs_link_up
from gateway.busload import rates
from gateway.can_errors import ErrorState
from gateway.config import GatewayConfig, SupervisorAction, WriteErrorAction
from gateway.control.reclaim import (
    Mode,
    ReclaimController,
    ReclaimInputs,
    ReclaimOutputs,
    ReclaimParams,
)
from gateway.control.smith import GAIN_ADAPT_LIMITS
from gateway.diagnostics import DiagAccumulator
from gateway.errors import GatewayError, SafetyError
from gateway.inputs import HEARTBEAT_NODES, Snapshot
from gateway.loop import Clock, Loop, MonotonicClock, Tick, TickCallbacks, TickStats
from gateway.plc_auth import plc_auth_settings
from gateway.plc_confirm import ConfirmPolicy
from gateway.receiver import Receiver, ReceiveThread
from gateway.safety import (
    COMMANDING,
    Alarm,
    Limits,
    SafetyEvent,
    SafetyInputs,
    SafetyOutput,
    SafetyState,
    State,
    TripCode,
)
from gateway.safety import step as safety_step
from gateway.supervisor import SupervisorInputs, SupervisorState
from gateway.supervisor import step as supervisor_step

log = logging.getLogger(__name__)

STATUS_RATE_HZ = 10.0
HEARTBEAT_RATE_HZ = 5.0
DIAG_RATE_HZ = 1.0
DIAG_PAGES = len(DiagPage)
"""GATEWAY_DIAG's pages (:class:`drivers.diag.DiagPage`), one per tick."""

ALARM_RECORDING_DEGRADED = Alarm.RECORDING_DEGRADED
ALARM_RECORDER_OVERFLOW = Alarm.RECORDER_OVERFLOW
ALARM_RX_OVERFLOW = Alarm.RX_OVERFLOW
ALARM_LOOP_OVERRUN = Alarm.LOOP_OVERRUN
ALARM_SEND_FAILURE = Alarm.SEND_FAILURE
ALARM_BELT_SPEED_FALLBACK = Alarm.BELT_SPEED_FALLBACK

# Receive-path devices -> the recorder's /devices topics.
_DEVICE_TOPICS: dict[Device, str] = {
    Device.ENCODER: "/devices/encoder",
    Device.LOADCELL: "/devices/loadcell",
    Device.VALVE: "/devices/valve",
    Device.PLC: "/devices/plc",
    **{Device.heartbeat(n): "/devices/heartbeat" for n in HEARTBEAT_NODES},
}


class SinkEvent(Protocol):
    """Something the recorder reports (overflow, write error, writer died, rejected)."""

    @property
    def kind(self) -> str: ...

    @property
    def message(self) -> str: ...


class FrameSink(Protocol):
    """Where frames, readings, ticks and events go (the MCAP recorder, see
    :class:`gateway.recording.recorder.Recorder`). No method may block."""

    def record_frame(self, msg: can.Message, direction: Direction, channel: str) -> None:
        """One CAN frame, as received (Direction.RX) or sent (Direction.TX)."""

    def record(self, topic: str, value: Any, log_time_ns: int | None = None) -> None:
        """One message on ``topic`` (e.g. /gateway/control) at ``log_time_ns`` (ns)."""

    def flush(self) -> None:
        """Hand the calling thread's batch to the writer."""

    def poll(self) -> Sequence[SinkEvent]:
        """New overflow, write-error, writer-death and reject events (cheap, per tick)."""

    @property
    def failed(self) -> bool:
        """Writing has failed (disk full, I/O error), as of the last poll(); reading it
        changes nothing."""

    @property
    def dropped(self) -> int:
        """Records dropped because the queue was full."""


@dataclass(frozen=True, slots=True)
class TickReport:
    """What one tick did, for the recorder (/gateway/control), the status line and tests.

    Units: time in s, rates in t/h, current in mA, timing in ns.
    """

    time_s: float
    tick: int
    state: State
    trip_code: int
    setpoint_t_h: float
    measured_t_h: float
    predicted_t_h: float
    predicted_delayed_t_h: float
    command_ma: float
    enable: bool
    angle_deg: float
    speed_deg_s: float
    lateness_ns: int
    compute_ns: int
    alarms: int
    phase: str = ""
    rx_overflows: int = 0
    rx_backlog: int = 0
    rx_late: int = 0

    def as_record(self) -> dict[str, Any]:
        """A plain dict for the recorder."""
        return {
            "time_s": self.time_s,
            "tick": self.tick,
            "state": self.state.name,
            "trip_code": self.trip_code,
            "setpoint_t_h": self.setpoint_t_h,
            "measured_t_h": self.measured_t_h,
            "predicted_t_h": self.predicted_t_h,
            "predicted_delayed_t_h": self.predicted_delayed_t_h,
            "command_ma": self.command_ma,
            "enable": self.enable,
            "angle_deg": self.angle_deg,
            "speed_deg_s": self.speed_deg_s,
            "lateness_ns": self.lateness_ns,
            "compute_ns": self.compute_ns,
            "alarms": self.alarms,
            "phase": self.phase,
        }


@dataclass
class GatewayCounters:
    """Counters since start."""

    ticks: int = 0
    sent: int = 0
    send_failures: int = 0
    trips: int = 0
    resets: int = 0
    unsafe_command_guard: int = 0
    recorder_alarms: int = 0
    alarm_events: int = 0
    events: deque[SafetyEvent] = field(default_factory=lambda: deque(maxlen=1000))


class Gateway:
    """The daemon's core: one tick of read -> update -> write at ``cfg.loop.rate_hz``.

    Args:
        cfg: the validated configuration.
        bus: an open python-can bus (the caller owns and shuts it down).
        clock: the loop clock (MonotonicClock in real time, a SimClock in tests).
        threaded_rx: receive with a thread (real time) or drain the bus at each tick's read
            (simulated time).
        recorder: optional frame/tick/event sink (never blocks).
        on_tick: called with each :class:`TickReport` (status line, tests).
        on_event: called with each :class:`SafetyEvent`.
        codecs: prebuilt codecs (default: built from the config's DBC).
    """

    def __init__(
        self,
        cfg: GatewayConfig,
        bus: can.BusABC,
        *,
        clock: Clock | None = None,
        threaded_rx: bool = True,
        recorder: FrameSink | None = None,
        on_tick: Callable[[TickReport], None] | None = None,
        on_event: Callable[[SafetyEvent], None] | None = None,
        codecs: Codecs | None = None,
        stop_event: threading.Event | None = None,
        reopen: Callable[[], can.BusABC] | None = None,
    ) -> None:
        self.cfg = cfg
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.codecs = codecs if codecs is not None else build_codecs(cfg)
        self.recorder = recorder
        set_log_clock = getattr(recorder, "set_log_clock", None)
        if set_log_clock is not None:
            # The recorder dates the log times this gateway gives it by its clock.
            set_log_clock(self.clock.now_ns)
        self.on_tick = on_tick
        self.on_event = on_event
        self.threaded_rx = threaded_rx
        self.channel = str(cfg.bus.channel)
        sc = cfg.safety
        late_after: dict[Device, float] = {
            Device.ENCODER: sc.encoder_stale_s,
            Device.LOADCELL: sc.loadcell_stale_s,
            Device.VALVE: sc.valve_stale_s,
            Device.PLC: sc.plc_stale_s,
            **{Device.heartbeat(n): sc.heartbeat_timeout_s for n in HEARTBEAT_NODES},
        }
        self.receiver = Receiver(
            self.codecs,
            self._now_s,
            self._record_rx if recorder is not None else None,
            e2e_max_delta=cfg.safety.e2e_max_delta_counter,
            late_after_s=late_after,
            plc_rate_window_s=cfg.safety.plc_rate_window_s,
            plc_confirm=ConfirmPolicy.from_safety(cfg.safety),
            plc_auth=plc_auth_settings(cfg),
        )
        from gateway import socketcan_rx

        self.link = BusLink(
            bus,
            backoff=Backoff(cfg.bus.reopen_backoff_initial_s, cfg.bus.reopen_backoff_max_s),
            clock=self._now_s,
            opener=reopen,
            link_up=(
                sysfs_link_up(str(getattr(bus, "channel", cfg.bus.channel)))
                if socketcan_rx.raw_socket_of(bus) is not None
                else None
            ),
            on_change=self.receiver.set_link,
        )
        """The bus and its link faults: a reopen replaces :attr:`bus` (see gateway.buslink)."""
        self._can_state = ErrorState.ACTIVE
        self._load_before = self.receiver.load.totals(self._now_s())
        self._rx_overflows_reported = 0
        self._rx_overflow_next_s = -math.inf
        self._receive_key: tuple[object, ...] = ()
        self._receive_next_s = -math.inf
        self.limits = Limits.from_config(cfg)
        self.safety = SafetyState()
        self.supervisor = SupervisorState()
        self.controller = ReclaimController(ReclaimParams.from_config(cfg))
        self.control_state = self.controller.initial_state()
        self.counters = GatewayCounters()
        self.rx_thread: ReceiveThread | None = None
        rate = cfg.loop.rate_hz
        self._status_every = max(1, round(rate / STATUS_RATE_HZ))
        self._heartbeat_every = max(1, round(rate / HEARTBEAT_RATE_HZ))
        # GATEWAY_DIAG: four pages on four consecutive ticks, once a second.
        self._diag_every = max(DIAG_PAGES, round(rate / DIAG_RATE_HZ))
        self.diag = DiagAccumulator()
        self._current_limit = cfg.controller.current_limit_ma
        self.snapshot = Snapshot(now_s=self._now_s())
        self.safety_out = SafetyOutput(State.INIT, False, False, self.safety.trip_code)
        self.control_out: ReclaimOutputs | None = None
        self.command: ValveCommand = safe_command()
        self.last_sent: ValveCommand = safe_command()
        self.send_failure_streak = 0
        self.valve_counter = 0
        """E2E alive counter of the next valve command frame (0..15)."""
        self.last_report: TickReport | None = None
        self._safe_stopped = False
        self.loop = Loop(
            round(1e9 / rate),
            TickCallbacks(self.read, self.update, self.write),
            clock=self.clock,
            on_tick=self._after_tick,
            on_exit=self._on_exit,
            stop_event=stop_event,
        )

    # -- clock ------------------------------------------------------------------------------

    def _now_s(self) -> float:
        return self.clock.now_ns() * 1e-9

    @property
    def bus(self) -> can.BusABC:
        """The bus in use (the one given, or the one a reopen after a link fault opened)."""
        return self.link.bus

    # -- the three phases -----------------------------------------------------------------

    def read(self, tick: Tick) -> None:
        """Take this tick's snapshot (draining the bus first in simulated time)."""
        self.link.poll()  # reopen after a link fault, once its backoff is over
        if not self.threaded_rx:
            for old in self.link.take_retired():
                old.shutdown()
            try:
                if self.link.down is None:
                    self.receiver.drain(self.bus)
            except (can.CanError, OSError) as e:
                if link_errno(e) is not None:
                    self.link.fault(e, "receive")
                else:
                    self.receiver.mark_failed(f"{type(e).__name__}: {e}")
        self.snapshot = self.receiver.snapshot()

    def update(self, tick: Tick) -> None:
        """Safety decides the state; the controller computes the command if allowed."""
        snap = self.snapshot
        rec = self.recorder
        if rec is not None:
            # The one poll() per tick: every recorder event is logged, recorded and alarmed.
            for rec_event in rec.poll():
                self._recorder_alarm(rec_event.kind, rec_event.message)
        recording_failed = (
            rec is not None
            and rec.failed
            and self.cfg.recording.on_write_error == WriteErrorAction.TRIP
        )
        control_alarms, control_trip = self._supervise()
        last = self.loop.last
        self.safety, out = safety_step(
            self.safety,
            SafetyInputs(
                snapshot=snap,
                commanded_current_ma=self.last_sent.current_ma,
                commanded_enable=self.last_sent.enable,
                overrun_streak=0 if last is None else last.overrun_streak,
                send_failure_streak=self.send_failure_streak,
                recording_failed=recording_failed,
                control_alarms=control_alarms,
                control_trip=control_trip,
            ),
            self.limits,
        )
        self.safety_out = out
        for event in out.events:
            self._handle_event(event)

        enc = snap.encoder.value
        lc = snap.loadcell.value
        if out.commanding and out.state == State.AUTO:
            mode = Mode.AUTO
        elif out.commanding and out.state == State.MANUAL:
            mode = Mode.MANUAL
        else:
            mode = Mode.SAFE
        setpoint = (
            out.setpoint_t_h if out.setpoint_t_h is not None else self.cfg.controller.setpoint_t_h
        )
        self.control_state, cout = self.controller.step(
            self.control_state,
            ReclaimInputs(
                mode=mode,
                setpoint_t_h=setpoint,
                measured_rate_t_h=lc.mass_flow_t_h if lc is not None else 0.0,
                angle_deg=enc.angle_deg if enc is not None else 0.0,
                speed_deg_s=enc.speed_deg_s if enc is not None else 0.0,
                manual_current_ma=out.manual_current_ma or 0.0,
                belt_speed_m_s=(lc.belt_speed_m_s if lc is not None and lc.speed_valid else None),
                belt_load_kg_m=lc.belt_load_kg_m if lc is not None else None,
                conservative=self.supervisor.fallback,
            ),
        )
        self._belt_speed_event(cout)
        self.control_out = cout
        current = cout.current_ma if out.commanding else 0.0
        if not (math.isfinite(current) and abs(current) <= self._current_limit + 1e-9):
            # Defence in depth: the controller limits the current; this never lets a bad one out.
            self.counters.unsafe_command_guard += 1
            log.error("controller produced %r mA; sending 0", current)
            current = 0.0
        valve = snap.valve.value
        fault_reset = not out.commanding and out.reset_pending and valve is not None and valve.fault
        self.command = ValveCommand(
            timestamp_s=snap.now_s,
            enable=out.enable_valve,
            fault_reset=bool(fault_reset),
            current_ma=current,
        )

    def _supervise(self) -> tuple[Alarm, str | None]:
        """The control-performance supervisor on the previous tick's control outputs."""
        c = self.control_out
        if c is None:
            return Alarm(0), None
        p = self.controller.params.smith
        nominal = p.delay.delay_s
        span = p.delay_adaptation_range_s
        sm = self.control_state.smith
        delay_estimate = sm.delay_estimate_s
        if sm.belt_length_estimate_m is not None and not c.smith.belt_speed_fallback:
            # Distance-based: the delay read is the belt's age (it follows the speed); the
            # adapted quantity is the belt length, judged as a delay at the nominal speed.
            delay_estimate = sm.belt_length_estimate_m / p.nominal_belt_speed_m_s
        self.supervisor, bits, changes = supervisor_step(
            self.supervisor,
            SupervisorInputs(
                time_s=self.snapshot.now_s,
                auto=self.safety.state == State.AUTO,
                setpoint_t_h=c.smith.pid.setpoint_ramped_t_h,
                measured_t_h=self._measured(),
                delay_estimate_s=delay_estimate if span > 0.0 else None,
                delay_range_s=(max(nominal - span, 0.0), nominal + span),
                gain_estimate=sm.gain_estimate,
                gain_range=GAIN_ADAPT_LIMITS if p.adaptation_rate > 0.0 else None,
            ),
            self.cfg.supervisor,
        )
        state = self.safety.state
        for ch in changes:
            kind = EventKind.ALARM if ch.raised else EventKind.ALARM_CLEARED
            self._handle_event(
                SafetyEvent(
                    self.snapshot.now_s, kind, TripCode.NONE, state, state, ch.detail, ch.alarm
                )
            )
        trip = None
        if bits and self.cfg.supervisor.effective_action is SupervisorAction.TRIP:
            trip = "control performance: " + ", ".join(b.name or "" for b in Alarm if b & bits)
        return bits, trip

    def _belt_speed_event(self, cout: ReclaimOutputs) -> None:
        """BELT_SPEED_FALLBACK as an event when a plausibility check latches or releases it."""
        was = self.control_out.smith.belt_speed_fault if self.control_out is not None else ""
        now = cout.smith.belt_speed_fault
        if now == was:
            return
        state = self.safety.state
        lc = self.snapshot.loadcell.value
        v = lc.belt_speed_m_s if lc is not None else math.nan
        detail = (
            f"belt speed {v:.3f} m/s implausible ({now} check): time-based delay line"
            if now
            else "belt speed plausible again: distance-based delay line"
        )
        self._handle_event(
            SafetyEvent(
                self.snapshot.now_s,
                EventKind.ALARM if now else EventKind.ALARM_CLEARED,
                TripCode.NONE,
                state,
                state,
                detail,
                Alarm.BELT_SPEED_FALLBACK,
            )
        )

    def write(self, tick: Tick) -> None:
        """Send the valve command (every tick), status (10 Hz) and heartbeat (5 Hz)."""
        if self._send_valve(self.command):
            self.send_failure_streak = 0
        elif self.link.down is None:  # while the link is down, its own trip holds
            self.send_failure_streak += 1
        if tick.index % self._status_every == 0:
            self._send_status()
        if tick.index % self._heartbeat_every == 0:
            self._send(
                self.codecs.heartbeat["gateway"].encode(
                    Heartbeat(self.snapshot.now_s, self.cfg.nodes.gateway_id, self._nmt_state())
                )
            )
        page = tick.index % self._diag_every
        if page < DIAG_PAGES:
            self._send_diag(page)

    # -- helpers ----------------------------------------------------------------------------

    def _nmt_state(self) -> NmtState:
        if self.safety.state in (State.AUTO, State.MANUAL):
            return NmtState.OPERATIONAL
        if self.safety.state == State.INIT:
            return NmtState.PRE_OPERATIONAL
        return NmtState.STOPPED if self.safety.state == State.ESTOP else NmtState.PRE_OPERATIONAL

    def _send_valve(self, command: ValveCommand) -> bool:
        """Send one valve command with the next E2E alive counter; True if it went out."""
        cmd = replace(command, counter=self.valve_counter)
        if not self._send(self.codecs.valve_command.encode(cmd)):
            return False
        self.valve_counter = next_counter(self.valve_counter)
        self.last_sent = cmd
        return True

    def _send(self, msg: can.Message) -> bool:
        # While the link is down (being reopened) sends are still tried: the safe command
        # gets out if the link carries anything at all.
        try:
            self.bus.send(msg, timeout=0.0)
        except (can.CanError, OSError) as e:  # ENOBUFS: the TX queue is full (python-can #2004)
            self.counters.send_failures += 1
            if link_errno(e) is not None:  # ENETDOWN, ENOBUFS, ENODEV: a link fault, trips
                self.link.fault(e, "send")
            if (
                self.counters.send_failures in (1, 10, 100)
                or self.counters.send_failures % 1000 == 0
            ):
                log.warning("CAN send failed (%d so far): %s", self.counters.send_failures, e)
            return False
        self.counters.sent += 1
        self.receiver.count_sent(msg)
        if self.recorder is not None:
            msg.timestamp = self._now_s()
            self.recorder.record_frame(msg, Direction.TX, self.channel)
        return True

    def _record_rx(self, msg: can.Message, device: Device, reading: object) -> None:
        rec = self.recorder
        assert rec is not None
        rec.record_frame(msg, Direction.RX, self.channel)
        topic = _DEVICE_TOPICS.get(device)
        if topic is not None and not isinstance(reading, Invalid) and reading is not None:
            rec.record(topic, reading, round(float(msg.timestamp) * 1e9))

    def alarms(self) -> int:
        """The alarm bit field of the status frame (:class:`~gateway.safety.Alarm`)."""
        bits = Alarm(self.safety_out.alarms)
        rec = self.recorder
        if rec is not None and rec.failed:
            bits |= ALARM_RECORDING_DEGRADED
        if rec is not None and rec.dropped > 0:
            bits |= ALARM_RECORDER_OVERFLOW
        health = self.snapshot.health
        if health.rx_overflows > 0 or health.can_errors.rx_overflow > 0:
            bits |= ALARM_RX_OVERFLOW
        if health.can_errors.state >= ErrorState.PASSIVE:
            bits |= Alarm.CAN_ERROR_PASSIVE
        if self.loop.last is not None and self.loop.last.overrun:
            bits |= ALARM_LOOP_OVERRUN
        if self.send_failure_streak > 0:
            bits |= ALARM_SEND_FAILURE
        c = self.control_out
        if c is not None and c.smith.belt_speed_fallback:
            bits |= ALARM_BELT_SPEED_FALLBACK
        return int(bits)

    def _predicted(self) -> tuple[float, float]:
        c = self.control_out
        if c is None:
            return 0.0, 0.0
        return c.smith.predicted_rate_t_h, c.smith.predicted_delayed_t_h

    def _setpoint(self) -> float:
        c = self.control_out
        if c is None:
            return 0.0
        return (
            c.smith.pid.setpoint_ramped_t_h
            if self.safety.state == State.AUTO
            else (self.safety_out.setpoint_t_h or 0.0)
        )

    def _measured(self) -> float:
        lc = self.snapshot.loadcell.value
        return lc.mass_flow_t_h if lc is not None else 0.0

    def _send_status(self) -> None:
        predicted, _ = self._predicted()
        now = self.snapshot.now_s
        status = GatewayStatus(
            timestamp_s=now,
            state=int(self.safety.state),
            trip_code=int(self.safety.trip_code),
            setpoint_t_h=_clamp(self._setpoint(), 0.0, 12000.0),
            measured_t_h=_clamp(self._measured(), -16000.0, 16000.0),
            predicted_t_h=_clamp(predicted, -16000.0, 16000.0),
        )
        self._send(self.codecs.gateway_status.encode(status))
        overruns = self.loop.stats.overruns
        self._send(
            self.codecs.gateway_status.encode(
                GatewayStatus2(
                    timestamp_s=now,
                    commanded_current_ma=self.last_sent.current_ma,
                    alarms=self.alarms(),
                    overrun_count=overruns,
                    tick_counter=self.counters.ticks,
                )
            )
        )

    def _send_diag(self, page: int) -> None:
        """One page of GATEWAY_DIAG (:class:`drivers.diag.DiagPage`: timing, histogram,
        counters, lateness sum)."""
        now = self.snapshot.now_s
        if page == DiagPage.TIMING:
            diag = self.codecs.gateway_diag.encode(self.diag.timing(now))
        elif page == DiagPage.HISTOGRAM:
            diag = self.codecs.gateway_diag.encode(self.diag.histogram(now))
        elif page == DiagPage.LATENESS_SUM:
            diag = self.codecs.gateway_diag.encode(self.diag.lateness_sum(now))
        else:
            rec = self.recorder
            health = self.snapshot.health
            diag = self.codecs.gateway_diag.encode(
                DiagCounters(
                    timestamp_s=now,
                    rx_drops=health.rx_overflows,
                    recorder_drops=rec.dropped if rec is not None else 0,
                    trips=self.counters.trips,
                    alarm_events=self.counters.alarm_events,
                    recorder_degraded=rec is not None and rec.failed,
                    receive_failed=health.receiver_failure is not None,
                )
            )
        self._send(diag)

    def _recorder_alarm(self, kind: str, message: str) -> None:
        """A recorder problem: logged, counted, recorded as an alarm event (never silent)."""
        self.counters.recorder_alarms += 1
        state = self.safety.state
        bit = Alarm.RECORDER_OVERFLOW if kind == "queue_overflow" else Alarm.RECORDING_DEGRADED
        self._handle_event(
            SafetyEvent(
                self.snapshot.now_s,
                EventKind.ALARM,
                TripCode.NONE,
                state,
                state,
                f"recorder {kind}: {message}",
                bit,
            )
        )

    def _record_receive_health(self, force: bool = False) -> None:
        """/gateway/receive: the receive counters when one changed (at most 1 Hz), or now."""
        rec = self.recorder
        if rec is None:
            return
        h = self.snapshot.health
        key: tuple[object, ...] = (h.frames > 0, h.rx_overflows, h.backlog, h.late)
        key += (h.unknown, h.foreign_commands, h.error_frames, h.reordered)
        key += (h.can_errors, h.link_down, h.link_faults, h.reopens, h.frames)  # load: 1 Hz
        t = self.snapshot.plc_traffic
        key += (t.e2e_errors, t.takeovers, t.confirm_restarts, t.auth_ok, t.auth_failures)
        now = self.snapshot.now_s
        if not force and (key == self._receive_key or now < self._receive_next_s):
            return
        self._receive_key = key
        self._receive_next_s = now + 1.0
        from drivers.bus import receive_buffer_size
        from gateway.recording.schemas import RECEIVE_TOPIC

        size = receive_buffer_size(self.bus)
        load_now = self.receiver.load.totals(now)
        load = rates(self._load_before, load_now, self.cfg.bus.bitrate_bit_s)
        self._load_before = load_now
        rec.record(
            RECEIVE_TOPIC,
            {
                "time_s": now,
                "frames": h.frames,
                "rx_overflows": h.rx_overflows,
                "backlog": h.backlog,
                "late": h.late,
                "unknown": h.unknown,
                "foreign_commands": h.foreign_commands,
                "error_frames": h.error_frames,
                "receive_buffer_bytes": -1 if size is None else size,
                "reordered": h.reordered,
                **{f"can_{k}": v for k, v in h.can_errors.as_record().items()},
                "link_down": h.link_down or "",
                "link_faults": h.link_faults,
                "reopens": h.reopens,
                "load_window_s": load.window_s,
                "load_bits_s": load.bits_s,
                "load_worst_bits_s": load.worst_bits_s,
                "load": load.load,
                "load_worst": load.worst_load,
                "load_ids": [r[0] for r in load.by_id],
                "load_id_bits_s": [r[2] for r in load.by_id],
                "load_id_worst_bits_s": [r[3] for r in load.by_id],
                "load_bits_total": load_now.bits,
                "plc_e2e_errors": t.e2e_errors,
                "plc_takeovers": t.takeovers,
                "plc_confirm_restarts": t.confirm_restarts,
                "plc_auth_ok": t.auth_ok,
                "plc_auth_failures": t.auth_failures,
                "plc_last_auth_failure": t.last_auth_failure or "",
            },
            self.clock.now_ns(),
        )

    def _report_can_state(self) -> None:
        """The controller's state changes (error frames): logged and recorded as the
        CAN_ERROR_PASSIVE alarm's raise and clear events."""
        ce = self.snapshot.health.can_errors
        before, self._can_state = self._can_state, ce.state
        was = before >= ErrorState.PASSIVE
        now_passive = ce.state >= ErrorState.PASSIVE
        if was == now_passive:
            return
        state = self.safety.state
        tec = "" if ce.tec is None else f", TEC {ce.tec} REC {ce.rec}"
        self._handle_event(
            SafetyEvent(
                self.snapshot.now_s,
                EventKind.ALARM if now_passive else EventKind.ALARM_CLEARED,
                TripCode.NONE,
                state,
                state,
                f"CAN controller {before.name} -> {ce.state.name}{tec}: {ce.last}",
                Alarm.CAN_ERROR_PASSIVE,
            )
        )

    def _report_rx_overflows(self) -> None:
        """Kernel drops (SO_RXQ_OVFL): logged and recorded as an alarm event, at most once a
        second with the count since the last report (the total is in every tick record)."""
        total = self.snapshot.health.rx_overflows
        now = self.snapshot.now_s
        if total <= self._rx_overflows_reported or now < self._rx_overflow_next_s:
            return
        new = total - self._rx_overflows_reported
        self._rx_overflows_reported = total
        self._rx_overflow_next_s = now + 1.0
        message = (
            f"the kernel dropped {new} received frame(s) ({total} in all, SO_RXQ_OVFL): the "
            "socket's receive buffer was full (see bus.receive_buffer_bytes, net.core.rmem_max)"
        )
        log.warning("CAN receive: %s", message)
        state = self.safety.state
        self._handle_event(
            SafetyEvent(
                now,
                EventKind.ALARM,
                TripCode.NONE,
                state,
                state,
                f"rx overflow: {message}",
                Alarm.RX_OVERFLOW,
            )
        )

    def _handle_event(self, event: SafetyEvent) -> None:
        self.counters.events.append(event)
        if event.kind == EventKind.ALARM:
            self.counters.alarm_events += 1
        if event.kind == EventKind.TRIP:
            self.counters.trips += 1
            log.warning("TRIP %s: %s", event.code.name, event.detail)
        elif event.kind == EventKind.RESET:
            self.counters.resets += 1
            log.info("reset: %s", event.detail)
        elif event.kind == EventKind.ALARM:
            log.warning("ALARM %s: %s", event.alarm.name, event.detail)
        else:
            log.info(
                "%s %s -> %s: %s",
                event.kind,
                event.from_state.name,
                event.to_state.name,
                event.detail,
            )
        if self.recorder is not None:
            self.recorder.record("/gateway/events", event_record(event), self.clock.now_ns())
        if self.on_event is not None:
            self.on_event(event)

    def _after_tick(self, stats: TickStats) -> None:
        self.counters.ticks += 1
        self.diag.tick(stats.lateness_ns, stats.overrun)
        predicted, delayed = self._predicted()
        enc = self.snapshot.encoder.value
        report = TickReport(
            time_s=self.snapshot.now_s,
            tick=stats.index,
            state=self.safety.state,
            trip_code=int(self.safety.trip_code),
            setpoint_t_h=self._setpoint(),
            measured_t_h=self._measured(),
            predicted_t_h=predicted,
            predicted_delayed_t_h=delayed,
            command_ma=self.last_sent.current_ma,
            enable=self.last_sent.enable,
            angle_deg=enc.angle_deg if enc is not None else math.nan,
            speed_deg_s=enc.speed_deg_s if enc is not None else math.nan,
            lateness_ns=stats.lateness_ns,
            compute_ns=stats.compute_ns,
            alarms=self.alarms(),
            phase=self.control_out.phase.name if self.control_out is not None else "",
            rx_overflows=self.snapshot.health.rx_overflows,
            rx_backlog=self.snapshot.health.backlog,
            rx_late=self.snapshot.health.late,
        )
        self.last_report = report
        self._report_rx_overflows()
        self._report_can_state()
        self._record_receive_health()
        if self.recorder is not None:
            self.recorder.record("/gateway/control", report.as_record(), stats.wake_ns)
        if self.on_tick is not None:
            self.on_tick(report)

    # -- lifecycle --------------------------------------------------------------------------

    def safe_stop(self, reason: str = "stop") -> None:
        """Put the valve in its safe state (zero current, disabled) and send a final status.

        Safe to call more than once and from any exit path; it never raises for a bus error
        (it logs it): the valve amplifier's own watchdog is the last line of defence.
        """
        cmd = safe_command(self._now_s())
        self.command = cmd
        if not self._send_valve(cmd):
            log.error("could not send the safe valve command at %s", reason)
        # The final status says the state the gateway leaves in: never AUTO or MANUAL.
        leaving = self.safety.state
        if leaving in COMMANDING:
            self.safety = replace(self.safety, state=State.STANDBY)
            self._handle_event(
                SafetyEvent(
                    self._now_s(),
                    EventKind.TRANSITION,
                    TripCode.NONE,
                    leaving,
                    State.STANDBY,
                    f"gateway stopping ({reason}): valve in its safe state",
                )
            )
        try:
            self._send_status()
        except GatewayError as e:
            log.error("could not send the final status: %s", e)
        self._safe_stopped = True
        self.snapshot = self.receiver.snapshot()
        self._record_receive_health(force=True)

    def _on_exit(self, error: BaseException | None) -> None:
        if error is not None and not isinstance(error, KeyboardInterrupt):
            log.error("control loop ended by %s: %s", type(error).__name__, error)
        self.safe_stop("exception" if error is not None else "stop")

    def start_receiver(self) -> None:
        """Start the receive thread (real-time mode)."""
        if self.threaded_rx and self.rx_thread is None:
            idle = self.recorder.flush if self.recorder is not None else None
            self.rx_thread = ReceiveThread(self.bus, self.receiver, on_idle=idle, link=self.link)
            self.rx_thread.start()

    def stop_receiver(self) -> None:
        """Stop the receive thread, if any."""
        if self.rx_thread is not None:
            self.rx_thread.stop()
            self.rx_thread.join(timeout=2.0)
            if self.rx_thread.is_alive():
                log.error("receive thread did not stop within 2 s")
            self.rx_thread = None

    def run(self, max_ticks: int | None = None) -> None:
        """Run the loop until stopped (or ``max_ticks``); the valve ends in its safe state."""
        self.start_receiver()
        try:
            self.loop.run(max_ticks=max_ticks)
        finally:
            try:
                if not self._safe_stopped:
                    self.safe_stop("finally")
            finally:
                self.stop_receiver()
                self.link.close()
        if not self._safe_stopped:  # pragma: no cover - safe_stop always sets it
            raise SafetyError("the valve was not put in its safe state")

    def request_stop(self) -> None:
        """Ask the loop to stop at its next tick (thread- and signal-safe)."""
        self.loop.request_stop()


def event_record(event: SafetyEvent) -> dict[str, Any]:
    """A safety event as the recorder's /gateway/events message (time in s)."""
    return {
        "time_s": event.time_s,
        "kind": str(event.kind),
        "code": event.code.name,
        "code_value": int(event.code),
        "from_state": event.from_state.name,
        "to_state": event.to_state.name,
        "detail": event.detail,
    }


def _clamp(x: float, lo: float, hi: float) -> float:
    if not math.isfinite(x):
        return 0.0
    return max(lo, min(hi, x))
