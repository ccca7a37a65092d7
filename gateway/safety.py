"""Safety: an Enum-keyed state machine and its interlocks, evaluated every tick, never blocking.

States: INIT -> STANDBY -> AUTO / MANUAL -> TRIPPED -> STANDBY (after a reset), plus ESTOP.
Only AUTO and MANUAL command the valve; every other state reads but sends the safe command
(zero current, then disable).

Each interlock has its own :class:`TripCode` and a threshold in ``safety:`` of the config. A
trip takes effect in the tick that detects it, latches, and clears only on an explicit reset
(the PLC's fault-reset bit, rising edge) once its cause is gone. A reset stays pending for
:data:`RESET_WINDOW_S` so that causes which the reset itself clears (a valve amplifier told to
reset its fault) do not need a second press. Every trip, reset, refused
reset and state change is a :class:`SafetyEvent` with its cause and values.

Mode requests from the PLC are acted on when they change (edges): after start-up and after a
reset the PLC must request STOP before AUTO or MANUAL is entered, so a gateway never starts
moving the boom on its own. The mode, set-point and manual current come from the receiver's
*confirmed* command (:mod:`gateway.plc_confirm`): no single frame moves the machine out of
STOP or between AUTO and MANUAL, while a STOP or e-stop in any one frame acts at once and
holds for ``safety.stop_hold_s``. A second sender that takes the PLC's alive counter over
trips FOREIGN_PLC on the real PLC's next frame.

:func:`step` is pure: ``step(state, inputs) -> (state, output)``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace
from enum import Enum, IntEnum, IntFlag
from typing import TYPE_CHECKING, Any

from drivers.contracts import EventKind, Node
from drivers.heartbeat import NmtState
from drivers.plc import PlcMode
from gateway.config import PlcLossAction
from gateway.control.model import DiscreteBoomModel, NominalModel
from gateway.inputs import HEARTBEAT_NODES

if TYPE_CHECKING:
    from gateway.config import GatewayConfig, SafetyConfig
    from gateway.inputs import BusHealth, PlcTraffic, Slot, Snapshot


class State(IntEnum):
    """Gateway state; the values are the DBC's GATEWAY_STATUS.State."""

    INIT = 0
    STANDBY = 1
    AUTO = 2
    MANUAL = 3
    TRIPPED = 4
    ESTOP = 5


COMMANDING = frozenset({State.AUTO, State.MANUAL})
"""The only states that send a non-safe valve command."""


class TripCode(IntEnum):
    """Why the gateway tripped; the values are the DBC's GATEWAY_STATUS.TripCode."""

    NONE = 0
    ENCODER_STALE = 1
    LOADCELL_STALE = 2
    VALVE_STALE = 3
    PLC_STALE = 4
    HEARTBEAT_ENCODER = 5
    HEARTBEAT_LOADCELL = 6
    HEARTBEAT_VALVE = 7
    HEARTBEAT_PLC = 8
    ENCODER_INVALID = 9
    LOADCELL_INVALID = 10
    ENCODER_FROZEN = 11
    SOFT_LIMIT = 12
    OVERSPEED = 13
    LOADCELL_OVERLOAD = 14
    LOADCELL_FAULT = 15
    VALVE_FAULT = 16
    VALVE_FOLLOWING = 17
    EMERGENCY_STOP = 18
    OVERRUN_STREAK = 19
    FOREIGN_MASTER = 20
    BUS_ERROR = 21
    RECEIVE_FAILURE = 22
    SEND_FAILURE = 23
    RECORDING_FAILURE = 24
    FOREIGN_PLC = 25
    ENCODER_IMPLAUSIBLE = 26
    MOTION_FOLLOWING = 27
    VALVE_REBOOT = 28
    CONTROL_PERFORMANCE = 29


class Alarm(IntFlag):
    """The alarm bits of GATEWAY_STATUS2.Alarms: conditions shown to the operator, not trips."""

    RECORDING_DEGRADED = 1 << 0
    RECORDER_OVERFLOW = 1 << 1
    RX_OVERFLOW = 1 << 2
    LOOP_OVERRUN = 1 << 3
    SEND_FAILURE = 1 << 4
    PLC_LOST = 1 << 5
    """The PLC is lost and ``safety.plc_loss_action`` is ``continue``."""
    SETPOINT_CLAMPED = 1 << 6
    """The PLC's set-point is above ``safety.loadcell_max_t_h`` and is clamped to it."""
    TRACKING_ERROR = 1 << 7
    """Sustained tracking error (control-performance supervisor)."""
    OSCILLATION = 1 << 8
    """Sustained oscillation of the tracking error (control-performance supervisor)."""
    ADAPTATION_PINNED = 1 << 9
    """An adaptation estimate sits at its range limit (control-performance supervisor)."""
    BELT_SPEED_FALLBACK = 1 << 10
    """The predictor's distance-based delay line has no valid belt speed (time-based fallback)."""
    CAN_ERROR_PASSIVE = 1 << 11
    """The gateway's CAN controller is error-passive (TEC or REC >= 128) or bus-off."""


NO_ALARM = Alarm(0)


PLC_LOSS = frozenset({TripCode.PLC_STALE, TripCode.HEARTBEAT_PLC})
"""Causes handled by ``safety.plc_loss_action`` rather than always tripping."""


class Trigger(Enum):
    """What moves the state machine."""

    READY = "ready"
    REQ_STOP = "req_stop"
    REQ_AUTO = "req_auto"
    REQ_MANUAL = "req_manual"
    TRIP = "trip"
    ESTOP = "estop"
    RESET = "reset"
    PLC_LOST = "plc_lost"


_ALL = tuple(State)
TRANSITIONS: dict[tuple[State, Trigger], State] = {
    (State.INIT, Trigger.READY): State.STANDBY,
    (State.STANDBY, Trigger.REQ_AUTO): State.AUTO,
    (State.STANDBY, Trigger.REQ_MANUAL): State.MANUAL,
    (State.AUTO, Trigger.REQ_STOP): State.STANDBY,
    (State.AUTO, Trigger.REQ_MANUAL): State.MANUAL,
    (State.MANUAL, Trigger.REQ_STOP): State.STANDBY,
    (State.MANUAL, Trigger.REQ_AUTO): State.AUTO,
    (State.AUTO, Trigger.PLC_LOST): State.STANDBY,
    (State.MANUAL, Trigger.PLC_LOST): State.STANDBY,
    (State.TRIPPED, Trigger.RESET): State.STANDBY,
    (State.ESTOP, Trigger.RESET): State.STANDBY,
    **{(s, Trigger.TRIP): State.TRIPPED for s in _ALL if s not in (State.ESTOP, State.INIT)},
    **{(s, Trigger.ESTOP): State.ESTOP for s in _ALL},
}
"""The whole state machine: (state, trigger) -> next state. Pairs not listed are ignored."""


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """A trip, reset, refused reset or state change.

    Attributes:
        time_s: loop clock, in s.
        kind: what happened.
        code: the trip code concerned (NONE for plain transitions and alarms).
        from_state, to_state: the state before and after.
        detail: the cause in words, with its values.
    """

    time_s: float
    kind: EventKind
    code: TripCode
    from_state: State
    to_state: State
    detail: str
    alarm: Alarm = NO_ALARM
    """The alarm bit raised or cleared (ALARM / ALARM_CLEARED events)."""


@dataclass(frozen=True, slots=True)
class SafetyInputs:
    """What safety looks at in one tick, besides the snapshot.

    Attributes:
        snapshot: the tick's consistent view of the receive slots.
        commanded_current_ma: the valve current sent in the previous tick, in mA.
        commanded_enable: whether the previous tick's command enabled the valve.
        overrun_streak: consecutive loop overruns up to this tick.
        send_failure_streak: consecutive ticks whose command could not be sent.
        recording_failed: the recorder failed and ``on_write_error`` is ``trip``.
        reset_request: an explicit reset from outside the PLC (daemon API, tests).
        control_alarms: alarm bits of the control-performance supervisor this tick.
        control_trip: why control performance trips (supervisor configured to trip), or None.
    """

    snapshot: Snapshot
    commanded_current_ma: float = 0.0
    commanded_enable: bool = False
    overrun_streak: int = 0
    send_failure_streak: int = 0
    recording_failed: bool = False
    reset_request: bool = False
    control_alarms: Alarm = NO_ALARM
    control_trip: str | None = None


@dataclass(frozen=True, slots=True)
class SafetyState:
    """Everything safety remembers between ticks.

    Attributes:
        state: the current state.
        latched: latched trip codes with the detail of their first detection.
        armed: the PLC has requested STOP since the last start-up or reset.
        last_mode: the PLC's previous mode request (for edges).
        last_reset_bit: the PLC's previous fault-reset bit (for edges).
        encoder_angle_deg / encoder_changed_s: last encoder angle and when it last changed.
        following_since_s: since when the valve has not followed its set-point, or None.
        foreign_seen / error_frames_seen: receive counters already accounted for.
        bus_off_seen / link_faults_seen: bus-off error frames and link faults accounted for.
        bus_error_history: (time s, CAN bus-error frames) per tick over
            ``safety.bus_error_window_s``.
        safe_ticks: ticks spent in a non-commanding state (zero current first, then disable).
        reset_until_s: a reset request stays pending until then (s) while its causes clear,
            e.g. while the valve amplifier resets its own fault; None when none is pending.
        estop_seen / stop_seen / valve_nmt_seen / encoder_count_seen: PLC-traffic, NMT and
            encoder-frame counters already accounted for.
        plc_history: (time s, PLC E2E errors) per tick over ``safety.e2e_error_window_s``
            (the frame rate is counted by the receiver, on kernel stamps).
        takeover_seen: PLC counter takeovers (``PlcTraffic.takeovers``) already accounted for.
        encoder_prev_rx_s: receive time (s) of the encoder frame the previous tick saw.
        encoder_history: (rx s, angle deg, speed deg/s) per new encoder frame over the window.
        boom_x: state of the nominal boom model driven by the commanded current.
        motion_since_s: since when the measured motion has not followed the model, or None.
        alarms: the alarm bits raised by safety in the previous tick (for edge events).
    """

    state: State = State.INIT
    latched: tuple[tuple[TripCode, str], ...] = ()
    armed: bool = False
    last_mode: PlcMode | None = None
    last_reset_bit: bool = False
    encoder_angle_deg: float | None = None
    encoder_changed_s: float = 0.0
    following_since_s: float | None = None
    foreign_seen: int = 0
    error_frames_seen: int = 0
    bus_off_seen: int = 0
    link_faults_seen: int = 0
    bus_error_history: tuple[tuple[float, int], ...] = ()
    safe_ticks: int = 0
    reset_until_s: float | None = None
    estop_seen: int = 0
    stop_seen: int = 0
    valve_nmt_seen: int = 0
    encoder_count_seen: int = 0
    plc_history: tuple[tuple[float, int], ...] = ()
    takeover_seen: int = 0
    encoder_prev_rx_s: float | None = None
    encoder_history: tuple[tuple[float, float, float], ...] = ()
    boom_x: tuple[float, ...] = ()
    motion_since_s: float | None = None
    alarms: Alarm = NO_ALARM

    @property
    def latched_codes(self) -> frozenset[TripCode]:
        """The latched trip codes."""
        return frozenset(code for code, _ in self.latched)

    @property
    def trip_code(self) -> TripCode:
        """The first latched trip (what the status frame reports), NONE if none."""
        return self.latched[0][0] if self.latched else TripCode.NONE


@dataclass(frozen=True, slots=True)
class SafetyOutput:
    """What the rest of the tick may do.

    Attributes:
        state: the state after this tick.
        commanding: the valve may receive a non-safe command this tick.
        enable_valve: in the safe state, whether the valve stays enabled this tick (the first
            safe tick sends zero current while still enabled, later ones disable it).
        trip_code: the active trip, NONE if none.
        events: what happened this tick.
        alarms: alarm bits of non-tripping conditions (PLC lost with action 'continue', a
            clamped set-point, the control supervisor's); their details are in ``events``.
        setpoint_t_h: the PLC's confirmed rate set-point (clamped to
            ``safety.loadcell_max_t_h``), if a command has been confirmed, in t/h.
        manual_current_ma: the PLC's confirmed manual current, if any, in mA.
        reset_pending: a reset is pending: the valve amplifier may be told to reset its fault.
    """

    state: State
    commanding: bool
    enable_valve: bool
    trip_code: TripCode
    events: tuple[SafetyEvent, ...] = ()
    alarms: Alarm = NO_ALARM
    setpoint_t_h: float | None = None
    manual_current_ma: float | None = None
    reset_pending: bool = False


#: How long one reset request stays pending while its causes clear, in s.
RESET_WINDOW_S = 1.0


@dataclass(frozen=True, slots=True)
class Limits:
    """The thresholds safety needs, gathered from the config once."""

    cfg: SafetyConfig
    arc_min_deg: float
    arc_max_deg: float
    invalid_streak: int = 3
    send_failure_streak: int = 5
    heartbeat_nodes: tuple[Node, ...] = HEARTBEAT_NODES
    boom: DiscreteBoomModel | None = field(default=None, compare=False)
    """The nominal boom model at the loop rate (motion-following check); None disables it."""

    @classmethod
    def from_config(cls, cfg: GatewayConfig) -> Limits:
        """Limits for a whole gateway config."""
        return cls(
            cfg=cfg.safety,
            arc_min_deg=cfg.plant.arc_min_deg,
            arc_max_deg=cfg.plant.arc_max_deg,
            invalid_streak=cfg.safety.invalid_frames_trip,
            send_failure_streak=cfg.safety.send_failure_streak_ticks,
            boom=NominalModel.from_config(cfg).discretise(cfg.loop.rate_hz),
        )


_HEARTBEAT_CODE: dict[Node, TripCode] = {
    Node.ENCODER: TripCode.HEARTBEAT_ENCODER,
    Node.LOADCELL: TripCode.HEARTBEAT_LOADCELL,
    Node.VALVE: TripCode.HEARTBEAT_VALVE,
    Node.PLC: TripCode.HEARTBEAT_PLC,
}


def _causes(
    st: SafetyState, inp: SafetyInputs, lim: Limits
) -> tuple[dict[TripCode, str], SafetyState]:
    """Every interlock whose cause is present now, with its detail, and the updated memory."""
    s = lim.cfg
    snap = inp.snapshot
    now = snap.now_s
    out: dict[TripCode, str] = {}

    def stale(code: TripCode, name: str, slot: Slot[Any] | None, limit: float) -> None:
        # Ages are on kernel receive stamps; a gap between two frames read in one tick counts.
        age = float("inf") if slot is None else slot.age_s(now)
        gap = 0.0 if slot is None else slot.max_gap_s
        if age > limit:
            shown = "never received" if math.isinf(age) else f"{age:.3f} s old"
            out[code] = f"{name} {shown} (limit {limit:g} s)"
        elif gap > limit:
            out[code] = f"{name}: {gap:.3f} s gap between frames (limit {limit:g} s)"

    stale(TripCode.ENCODER_STALE, "encoder", snap.encoder, s.encoder_stale_s)
    stale(TripCode.LOADCELL_STALE, "load cell", snap.loadcell, s.loadcell_stale_s)
    stale(TripCode.VALVE_STALE, "valve status", snap.valve, s.valve_stale_s)
    stale(TripCode.PLC_STALE, "PLC command", snap.plc, s.plc_stale_s)
    for node in lim.heartbeat_nodes:
        stale(
            _HEARTBEAT_CODE[node],
            f"{node} heartbeat",
            snap.heartbeats.get(node),
            s.heartbeat_timeout_s,
        )

    # Invalid frames: a streak of them, or a valid value that cannot be physical.
    enc, lc = snap.encoder, snap.loadcell
    if enc.invalid_streak >= lim.invalid_streak and enc.invalid is not None:
        out[TripCode.ENCODER_INVALID] = (
            f"{enc.invalid_streak} invalid encoder frames: {enc.invalid.reason}"
        )
    margin = 5.0
    if enc.value is not None and not (
        lim.arc_min_deg - margin <= enc.value.angle_deg <= lim.arc_max_deg + margin
    ):
        out[TripCode.ENCODER_INVALID] = (
            f"encoder angle {enc.value.angle_deg:.3f} deg outside the mechanical arc "
            f"[{lim.arc_min_deg:g}, {lim.arc_max_deg:g}] +- {margin:g} deg"
        )
    if lc.invalid_streak >= lim.invalid_streak and lc.invalid is not None:
        out[TripCode.LOADCELL_INVALID] = (
            f"{lc.invalid_streak} invalid load-cell frames: {lc.invalid.reason}"
        )
    if lc.value is not None:
        q = lc.value.mass_flow_t_h
        if not (s.loadcell_min_t_h <= q <= s.loadcell_max_t_h):
            out[TripCode.LOADCELL_INVALID] = (
                f"measured rate {q:.1f} t/h outside [{s.loadcell_min_t_h:g}, "
                f"{s.loadcell_max_t_h:g}] t/h"
            )
        if lc.value.overload:
            out[TripCode.LOADCELL_OVERLOAD] = f"load cell reports overload at {q:.1f} t/h"
        if lc.value.sensor_fault or lc.value.calibrating:
            what = "sensor fault" if lc.value.sensor_fault else "calibration in progress"
            out[TripCode.LOADCELL_FAULT] = f"load cell reports {what}"

    # Motion: soft limits (only when moving outward), overspeed, frozen encoder.
    if enc.value is not None:
        theta, omega = enc.value.angle_deg, enc.value.speed_deg_s
        cmd = inp.commanded_current_ma
        outward_hi = omega > 0.01 or cmd > 0.0
        outward_lo = omega < -0.01 or cmd < 0.0
        if theta > s.soft_limit_max_deg and outward_hi:
            out[TripCode.SOFT_LIMIT] = (
                f"angle {theta:.3f} deg beyond soft limit {s.soft_limit_max_deg:g} deg, moving "
                f"outward ({omega:.3f} deg/s, {cmd:.3f} mA)"
            )
        if theta < s.soft_limit_min_deg and outward_lo:
            out[TripCode.SOFT_LIMIT] = (
                f"angle {theta:.3f} deg beyond soft limit {s.soft_limit_min_deg:g} deg, moving "
                f"outward ({omega:.3f} deg/s, {cmd:.3f} mA)"
            )
        if abs(omega) > s.overspeed_deg_s:
            out[TripCode.OVERSPEED] = (
                f"slew speed {omega:.3f} deg/s beyond {s.overspeed_deg_s:g} deg/s"
            )
        # Frozen: no motion beyond the dead band (a dithering +-1 count is no motion). The
        # change is dated at the previous tick's frame, the last one known to carry the old
        # value, so the trip never comes later than encoder_frozen_s + one tick after the
        # encoder stopped (the tick that saw the change may have seen several frames).
        ref = st.encoder_angle_deg
        if ref is None or abs(theta - ref) > s.encoder_frozen_deadband_deg:
            since = st.encoder_prev_rx_s if st.encoder_prev_rx_s is not None else now
            st = replace(st, encoder_angle_deg=theta, encoder_changed_s=since)
        elif (
            st.state in COMMANDING
            and abs(cmd) > s.encoder_frozen_current_ma
            and now - st.encoder_changed_s >= s.encoder_frozen_s
        ):
            out[TripCode.ENCODER_FROZEN] = (
                f"encoder within {s.encoder_frozen_deadband_deg:g} deg of {ref:.4f} deg for "
                f"{now - st.encoder_changed_s:.3f} s while {cmd:.3f} mA is commanded"
            )
        if abs(cmd) <= s.encoder_frozen_current_ma or st.state not in COMMANDING:
            st = replace(st, encoder_changed_s=now)
        st = _encoder_plausibility(st, enc.count, enc.rx_s, theta, omega, now, s, out)
    st = replace(st, encoder_prev_rx_s=enc.rx_s)
    st = _motion_following(st, inp, lim, now, out)

    # Valve amplifier: its own fault, or not following the set-point while we command.
    valve = snap.valve.value
    if valve is not None:
        if valve.fault:
            out[TripCode.VALVE_FAULT] = "valve amplifier reports a fault"
        error = abs(inp.commanded_current_ma - valve.current_ma) if inp.commanded_enable else 0.0
        not_enabled = inp.commanded_enable and not valve.enabled
        if error > s.valve_following_error_ma or not_enabled:
            since = st.following_since_s if st.following_since_s is not None else now
            st = replace(st, following_since_s=since)
            if now - since >= s.valve_following_s:
                why = (
                    "does not report enabled"
                    if not_enabled
                    else f"follows {valve.current_ma:.3f} mA for {inp.commanded_current_ma:.3f} mA"
                )
                out[TripCode.VALVE_FOLLOWING] = f"valve {why} for {now - since:.2f} s"
        else:
            st = replace(st, following_since_s=None)

    # E-stop: the bit in ANY frame since the last tick, or seen within estop_release_s, or in
    # the latest trusted frame. A later frame never hides it.
    plc = snap.plc.value
    traffic = snap.plc_traffic
    recent = traffic.last_estop_rx_s is not None and now - traffic.last_estop_rx_s < (
        s.estop_release_s
    )
    if traffic.estop_frames > st.estop_seen or recent or (plc is not None and plc.emergency_stop):
        n = traffic.estop_frames - st.estop_seen
        out[TripCode.EMERGENCY_STOP] = (
            f"emergency stop from the PLC ({n} e-stop frame(s) since the last tick)"
        )
    st = replace(st, estop_seen=traffic.estop_frames)
    st = _plc_link(st, snap, now, s, out)

    # Valve amplifier lost its state (rebooted or stopped): re-enable only through a reset.
    lost = snap.nmt_lost.get(Node.VALVE, 0)
    hb = snap.heartbeats.get(Node.VALVE)
    hb_state = hb.value.state if hb is not None and hb.value is not None else None
    if lost > st.valve_nmt_seen or hb_state in (NmtState.BOOTUP, NmtState.STOPPED):
        shown = hb_state.name if hb_state is not None else "BOOTUP"
        out[TripCode.VALVE_REBOOT] = (
            f"valve amplifier reported NMT {shown} ({lost - st.valve_nmt_seen} new): it lost its "
            "state"
        )
    st = replace(st, valve_nmt_seen=lost)

    if inp.overrun_streak >= s.overrun_streak_ticks:
        out[TripCode.OVERRUN_STREAK] = (
            f"{inp.overrun_streak} consecutive loop overruns (limit {s.overrun_streak_ticks})"
        )
    health = snap.health
    if health.foreign_commands > st.foreign_seen:
        out[TripCode.FOREIGN_MASTER] = (
            f"{health.foreign_commands - st.foreign_seen} frame(s) from another master on the "
            "gateway's valve-command COB-ID"
        )
    st = _bus(st, health, now, s, out)
    st = replace(st, foreign_seen=health.foreign_commands, error_frames_seen=health.error_frames)
    if health.receiver_failure is not None:
        out[TripCode.RECEIVE_FAILURE] = f"receive path failed: {health.receiver_failure}"
    if inp.send_failure_streak >= lim.send_failure_streak:
        out[TripCode.SEND_FAILURE] = (
            f"valve command not sent for {inp.send_failure_streak} consecutive ticks"
        )
    if inp.recording_failed:
        out[TripCode.RECORDING_FAILURE] = "recording failed and on_write_error is 'trip'"
    if inp.control_trip is not None:
        out[TripCode.CONTROL_PERFORMANCE] = inp.control_trip
    return out, st


def _since(history: tuple[tuple[float, int], ...], now: float, window_s: float) -> int:
    """The E2E error count at the start of the window ending ``now``: that of the latest
    sample at least ``window_s`` old, else of the first sample."""
    ref: tuple[float, int] | None = None
    for h in history:
        if h[0] <= now - window_s + 1e-9:
            ref = h
        else:
            break
    if ref is None:
        ref = history[0] if history else None
    return ref[1] if ref is not None else 0


def plc_link_errors(st: SafetyState, now: float, cfg: SafetyConfig) -> int:
    """E2E errors on the PLC command within ``cfg.e2e_error_window_s`` up to ``now``, as of
    the history recorded (the current tick included once :func:`_causes` has run)."""
    if not st.plc_history:
        return 0
    return st.plc_history[-1][1] - _since(st.plc_history, now, cfg.e2e_error_window_s)


def _plc_link(
    st: SafetyState, snap: Snapshot, now: float, s: SafetyConfig, out: dict[TripCode, str]
) -> SafetyState:
    """Two senders on the PLC id: a frame rate well above the configured one, or E2E errors
    (CRC, repeated or skipped counter) past the tolerance within their window.

    The rate is counted on the frames' receive times (kernel stamps), not per tick: frames
    that waited in the socket's queue and are read in one burst keep their true spacing."""
    t = snap.plc_traffic
    history = (*st.plc_history, (now, t.e2e_errors))
    frames = t.window_frames_peak
    if frames > s.plc_max_rate_hz * s.plc_rate_window_s:
        out[TripCode.FOREIGN_PLC] = (
            f"{frames} PLC command frames within {s.plc_rate_window_s:g} s (limit "
            f"{s.plc_max_rate_hz:g} Hz): a second sender on the PLC id"
        )
    errors = t.e2e_errors - _since(history, now, s.e2e_error_window_s)
    if errors >= s.e2e_errors_trip:
        out[TripCode.FOREIGN_PLC] = (
            f"{errors} E2E error(s) on the PLC command within {s.e2e_error_window_s:g} s "
            f"(limit {s.e2e_errors_trip}), last: {t.last_e2e_error}"
        )
    if t.takeovers > st.takeover_seen:  # one is proof of a second sender: no tolerance
        out[TripCode.FOREIGN_PLC] = (
            f"{t.takeovers - st.takeover_seen} PLC counter takeover(s): {t.last_takeover}"
        )
    st = replace(st, takeover_seen=t.takeovers)
    # Keep the window plus the one sample just older than it (the reference).
    old = [i for i, h in enumerate(history) if h[0] <= now - s.e2e_error_window_s + 1e-9]
    if old:
        history = history[old[-1] :]
    return replace(st, plc_history=history)


def _bus(
    st: SafetyState, health: BusHealth, now: float, s: SafetyConfig, out: dict[TripCode, str]
) -> SafetyState:
    """The CAN controller and the link (:mod:`gateway.can_errors`, :mod:`gateway.buslink`).

    Bus-off trips BUS_ERROR and stays a cause until the controller has restarted
    (``restart-ms``: CAN_ERR_RESTARTED). A sustained bus-error rate trips BUS_ERROR. A single
    error frame does not: CAN retransmits a corrupted frame by itself, lost arbitration is
    normal operation, and error-passive is an alarm (the daemon raises it). A link fault
    trips SEND_FAILURE or RECEIVE_FAILURE (where it was seen first) and stays a cause until
    the bus is reopened."""
    ce = health.can_errors
    if health.bus_off:
        out[TripCode.BUS_ERROR] = (
            f"CAN controller bus-off ({ce.bus_off} in all): waiting for its restart "
            "(restart-ms), then a reset"
        )
    elif ce.bus_off > st.bus_off_seen:
        out[TripCode.BUS_ERROR] = f"CAN controller went bus-off and restarted ({ce.bus_off} in all)"
    history = (*st.bus_error_history, (now, ce.bus_errors))
    errors = ce.bus_errors - _since(history, now, s.bus_error_window_s)
    if errors >= s.bus_errors_trip:
        out[TripCode.BUS_ERROR] = (
            f"{errors} CAN bus-error frames within {s.bus_error_window_s:g} s (limit "
            f"{s.bus_errors_trip}), last: {ce.last}"
        )
    old = [i for i, h in enumerate(history) if h[0] <= now - s.bus_error_window_s + 1e-9]
    if old:
        history = history[old[-1] :]
    down = health.link_down
    if down is not None or health.link_faults > st.link_faults_seen:
        where = down or "a link fault, already reopened"
        code = TripCode.SEND_FAILURE if where.startswith("send") else TripCode.RECEIVE_FAILURE
        out[code] = f"CAN link down ({where}): reopening with backoff" if down else where
    return replace(
        st,
        bus_off_seen=ce.bus_off,
        link_faults_seen=health.link_faults,
        bus_error_history=history,
    )


def _encoder_plausibility(
    st: SafetyState,
    count: int,
    rx_s: float | None,
    theta: float,
    omega: float,
    now: float,
    s: SafetyConfig,
    out: dict[TripCode, str],
) -> SafetyState:
    """The angle change over the window agrees with the integral of the reported speed
    (replayed, looped or forged encoder frames do not)."""
    if rx_s is None:
        return st
    history = st.encoder_history
    if count != st.encoder_count_seen:
        history = (*history, (rx_s, theta, omega))
    history = tuple(h for h in history if h[0] >= now - s.encoder_plausibility_window_s - 1e-9)
    st = replace(st, encoder_history=history, encoder_count_seen=count)
    if len(history) < 2:
        return st
    integral = sum(0.5 * (a[2] + b[2]) * (b[0] - a[0]) for a, b in itertools.pairwise(history))
    moved = history[-1][1] - history[0][1]
    if abs(moved - integral) > s.encoder_plausibility_deg:
        out[TripCode.ENCODER_IMPLAUSIBLE] = (
            f"encoder moved {moved:+.4f} deg in {history[-1][0] - history[0][0]:.3f} s but its "
            f"speed integrates to {integral:+.4f} deg (limit {s.encoder_plausibility_deg:g} deg)"
        )
    return st


def _motion_following(
    st: SafetyState, inp: SafetyInputs, lim: Limits, now: float, out: dict[TripCode, str]
) -> SafetyState:
    """The commanded current, through the nominal boom model, predicts a slew speed; a
    sustained mismatch with the measured speed is a following error of valve plus boom."""
    model = lim.boom
    s = lim.cfg
    enc = inp.snapshot.encoder.value
    if model is None:
        return st
    x = st.boom_x if len(st.boom_x) == model.order else tuple(0.0 for _ in range(model.order))
    u = inp.commanded_current_ma if inp.commanded_enable else 0.0
    x = model.advance(x, u)
    predicted = model.output(x)
    st = replace(st, boom_x=x)
    if enc is None or st.state not in COMMANDING or not inp.commanded_enable:
        return replace(st, motion_since_s=None)
    error = abs(enc.speed_deg_s - predicted)
    tolerance = s.motion_following_deg_s + s.motion_following_rel * abs(predicted)
    if error <= tolerance:
        return replace(st, motion_since_s=None)
    since = st.motion_since_s if st.motion_since_s is not None else now
    if now - since >= s.motion_following_s:
        out[TripCode.MOTION_FOLLOWING] = (
            f"slew speed {enc.speed_deg_s:+.3f} deg/s against {predicted:+.3f} deg/s predicted "
            f"from {u:.3f} mA for {now - since:.2f} s (tolerance {tolerance:.3f} deg/s)"
        )
    return replace(st, motion_since_s=since)


def _stop_hold(traffic: PlcTraffic, now: float, hold_s: float) -> str | None:
    """Why the gateway is held out of AUTO and MANUAL: a STOP or e-stop seen in a PLC frame
    within ``hold_s`` of ``now`` (s), or None."""
    for what, rx in (("STOP", traffic.last_stop_rx_s), ("e-stop", traffic.last_estop_rx_s)):
        if rx is not None and now - rx < hold_s:
            return f"PLC {what} {now - rx:.3f} s ago (stop_hold_s {hold_s:g} s): held in STOP"
    return None


# Causes that can only be judged once every device has been heard from.
_STARTUP_GRACE = frozenset(
    {
        TripCode.ENCODER_STALE,
        TripCode.LOADCELL_STALE,
        TripCode.VALVE_STALE,
        TripCode.PLC_STALE,
        TripCode.HEARTBEAT_ENCODER,
        TripCode.HEARTBEAT_LOADCELL,
        TripCode.HEARTBEAT_VALVE,
        TripCode.HEARTBEAT_PLC,
        TripCode.VALVE_REBOOT,  # a device booting while the gateway starts is normal
    }
)


def step(st: SafetyState, inp: SafetyInputs, lim: Limits) -> tuple[SafetyState, SafetyOutput]:
    """Evaluate every interlock and advance the state machine by one tick. Never blocks.

    Args:
        st: safety's memory from the previous tick.
        inp: this tick's snapshot and loop facts.
        lim: thresholds from the config.
    """
    now = inp.snapshot.now_s
    stop_seen = st.stop_seen
    causes, st = _causes(st, inp, lim)
    events: list[SafetyEvent] = []
    alarms = inp.control_alarms
    alarm_details: dict[Alarm, str] = {}
    state = st.state

    def fire(trigger: Trigger, kind: EventKind, code: TripCode, detail: str) -> None:
        nonlocal state
        target = TRANSITIONS.get((state, trigger))
        if target is None:
            return
        events.append(SafetyEvent(now, kind, code, state, target, detail))
        state = target

    plc = inp.snapshot.plc.value
    traffic = inp.snapshot.plc_traffic
    # The fault-reset bit too is the confirmed one (held over safety.plc_confirm_frames frames):
    # one forged frame cannot clear a trip.
    confirmed_reset = traffic.confirmed is not None and traffic.confirmed.fault_reset
    reset_bit = plc is not None and confirmed_reset
    pressed = inp.reset_request or (reset_bit and not st.last_reset_bit)
    reset_until = now + RESET_WINDOW_S if pressed else st.reset_until_s
    if reset_until is not None and now > reset_until:
        reset_until = None
    reset = reset_until is not None
    # Frames that failed their E2E check recently: the PLC link is not trusted for a reset
    # or for entering AUTO / MANUAL.
    link_errors = plc_link_errors(st, now, lim.cfg)

    # Latch new trips (PLC loss only when its action says trip).
    plc_action = lim.cfg.plc_loss_action
    latched = dict(st.latched)
    new_trips: list[tuple[TripCode, str]] = []
    for code, detail in causes.items():
        if state == State.INIT and code in _STARTUP_GRACE:
            continue
        if code in PLC_LOSS and plc_action != PlcLossAction.TRIP:
            continue
        if code not in latched:
            latched[code] = detail
            new_trips.append((code, detail))

    # One trip is one event: the e-stop fires once, when it is first seen (or while latched
    # the state is not yet ESTOP), never again every tick while it is held.
    if TripCode.EMERGENCY_STOP in latched and state != State.ESTOP:
        fire(
            Trigger.ESTOP,
            EventKind.TRIP,
            TripCode.EMERGENCY_STOP,
            latched[TripCode.EMERGENCY_STOP],
        )
    for code, detail in new_trips:
        if code == TripCode.EMERGENCY_STOP:
            continue
        if (state, Trigger.TRIP) in TRANSITIONS:
            fire(Trigger.TRIP, EventKind.TRIP, code, detail)
        else:  # INIT or ESTOP: no transition, but still an event with its cause
            events.append(SafetyEvent(now, EventKind.TRIP, code, state, state, detail))

    # PLC loss with a non-tripping action.
    plc_lost = [c for c in causes if c in PLC_LOSS]
    if plc_lost and plc_action != PlcLossAction.TRIP and state != State.INIT:
        detail = "; ".join(causes[c] for c in plc_lost)
        if plc_action == PlcLossAction.STANDBY:
            fire(Trigger.PLC_LOST, EventKind.PLC_LOST, plc_lost[0], detail)
        else:
            alarms |= Alarm.PLC_LOST
            alarm_details[Alarm.PLC_LOST] = f"PLC lost, continuing: {detail}"

    if reset:
        remaining = {c: d for c, d in latched.items() if c in causes}
        cleared = [c for c in latched if c not in causes]
        if latched and link_errors > 0 and not remaining:
            remaining = {
                TripCode.FOREIGN_PLC: f"{link_errors} E2E error(s) on the PLC command within "
                f"{lim.cfg.e2e_error_window_s:g} s: the PLC link is not trusted for a reset"
            }
            cleared = []
        else:
            latched = remaining
        if not remaining:
            reset_until = None
        if remaining:
            if pressed:
                events.append(
                    SafetyEvent(
                        now,
                        EventKind.RESET_REFUSED,
                        next(iter(remaining)),
                        state,
                        state,
                        "causes still present: "
                        + "; ".join(f"{c.name}: {d}" for c, d in remaining.items()),
                    )
                )
        elif state in (State.TRIPPED, State.ESTOP):
            cleared_names = ", ".join(c.name for c in cleared) or "none"
            fire(Trigger.RESET, EventKind.RESET, TripCode.NONE, f"cleared {cleared_names}")

    # INIT ends once every device has been heard from and nothing is wrong.
    blocking = [c for c in causes if not (c in PLC_LOSS and plc_action != PlcLossAction.TRIP)]
    if state == State.INIT and not latched and not blocking:
        fire(Trigger.READY, EventKind.TRANSITION, TripCode.NONE, "all devices present and healthy")

    # Mode requests, edge-triggered; AUTO/MANUAL need a STOP first after start-up or reset.
    # The mode is the receiver's confirmed one (agreed by safety.plc_confirm_frames frames in
    # sequence), never a single frame's. A STOP in any frame since the last tick wins over a
    # later frame's AUTO or MANUAL, and a STOP or e-stop within stop_hold_s holds.
    confirmed = traffic.confirmed
    mode = confirmed.mode if confirmed is not None else None
    if traffic.stop_frames > stop_seen:
        mode = PlcMode.STOP
    hold = _stop_hold(traffic, now, lim.cfg.stop_hold_s)
    armed = st.armed and state not in (State.INIT, State.TRIPPED, State.ESTOP)
    entered_standby = state == State.STANDBY and st.state != State.STANDBY
    if entered_standby:
        armed = False
    if mode is not None and state not in (State.INIT, State.TRIPPED, State.ESTOP):
        if mode == PlcMode.STOP:
            armed = True
            fire(Trigger.REQ_STOP, EventKind.TRANSITION, TripCode.NONE, "PLC requests STOP")
        elif hold is not None:  # never entered while held; left if ever in it
            fire(Trigger.REQ_STOP, EventKind.TRANSITION, TripCode.NONE, hold)
        elif (
            (mode != st.last_mode or state == State.STANDBY)
            and armed
            and not latched
            and link_errors == 0
        ):
            trig = Trigger.REQ_AUTO if mode == PlcMode.AUTO else Trigger.REQ_MANUAL
            fire(trig, EventKind.TRANSITION, TripCode.NONE, f"PLC requests {mode.name}")

    # The set-point never exceeds what the load cell may measure.
    setpoint = confirmed.setpoint_t_h if confirmed is not None else None
    if setpoint is not None and setpoint > lim.cfg.loadcell_max_t_h:
        alarms |= Alarm.SETPOINT_CLAMPED
        alarm_details[Alarm.SETPOINT_CLAMPED] = (
            f"PLC set-point {setpoint:.1f} t/h above safety.loadcell_max_t_h "
            f"{lim.cfg.loadcell_max_t_h:g} t/h: clamped"
        )
        setpoint = lim.cfg.loadcell_max_t_h

    # Alarm edges are events (raised with their detail, cleared once).
    safety_alarms = alarms & ~inp.control_alarms
    for bit in Alarm:
        if bit & safety_alarms and not bit & st.alarms:
            events.append(
                SafetyEvent(
                    now,
                    EventKind.ALARM,
                    TripCode.NONE,
                    state,
                    state,
                    alarm_details.get(bit, bit.name or ""),
                    bit,
                )
            )
        elif bit & st.alarms and not bit & safety_alarms:
            events.append(
                SafetyEvent(
                    now,
                    EventKind.ALARM_CLEARED,
                    TripCode.NONE,
                    state,
                    state,
                    f"{bit.name} cleared",
                    bit,
                )
            )

    commanding = state in COMMANDING and not latched
    safe_ticks = 0 if commanding else st.safe_ticks + 1
    new_state = replace(
        st,
        state=state,
        latched=tuple(latched.items()),
        armed=armed,
        last_mode=mode,
        last_reset_bit=reset_bit,
        safe_ticks=safe_ticks,
        reset_until_s=reset_until,
        stop_seen=traffic.stop_frames,
        alarms=safety_alarms,
    )
    return new_state, SafetyOutput(
        state=state,
        commanding=commanding,
        enable_valve=commanding or (safe_ticks <= 1 and inp.commanded_enable),
        trip_code=new_state.trip_code,
        events=tuple(events),
        alarms=alarms,
        setpoint_t_h=setpoint,
        manual_current_ma=confirmed.manual_current_ma if confirmed is not None else None,
        reset_pending=reset_until is not None,
    )
