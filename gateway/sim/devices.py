"""The simulated plant as CAN devices, through the same codecs the gateway uses.

:class:`SimDevices` turns a :class:`~gateway.sim.plant.SimulatedReclaimer` into the nodes on
the bus: the encoder TPDO1 (100 Hz), the load-cell TPDO1 (20 Hz), the valve amplifier's status
TPDO1 (50 Hz) and their heartbeats (5 Hz), all encoded with :mod:`drivers` codecs; it consumes
the valve RPDO1 (0x200 + valve id) and feeds it to the amplifier. A small simulated PLC /
operator panel (:class:`SimPanel`, not part of the plant) sends the PLC command frame and the
PLC heartbeat so that a demo has a set-point source.

Time is simulated: every periodic stream is due at ``k / rate`` (integer k, no drift), and
:meth:`SimDevices.poll` advances the plant to each due instant before sampling it, so frames
carry their exact simulated timestamps (``msg.timestamp``). Received frames are applied at the
time of the poll that drains them. Bus faults of the :class:`~gateway.sim.faults.FaultSchedule`
(dropouts, heartbeat loss, flood, duplicate/foreign command frames) act here.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from drivers.codecs import Codecs
from drivers.common import Invalid
from drivers.e2e import E2EState, check, next_counter
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from drivers.plc import PlcCommand, PlcMode
from drivers.secoc import FRESHNESS_MAX, SecOcKey
from drivers.valve import ValveCommand, ValveStatus
from gateway.errors import DriverError
from gateway.sim.config import DeviceRatesConfig, PanelConfig, PanelMode
from gateway.sim.faults import BusFlood, CommandInjection, FaultSchedule, HeartbeatLoss, Node

if TYPE_CHECKING:  # the plant (numpy) only for annotations: `panel` imports SimPanel from here
    from gateway.sim.plant import SimulatedReclaimer

RESET_HOLD_FRAMES = 5
"""Command frames the simulated panel holds FaultReset in per reset request (0.5 s at 10 Hz)."""

_PANEL_MODES = {
    PanelMode.STOP: PlcMode.STOP,
    PanelMode.AUTO: PlcMode.AUTO,
    PanelMode.MANUAL: PlcMode.MANUAL,
}


class SimPanel:
    """Simulated PLC / operator panel: mode, set-point (with a schedule), resets, e-stop.

    Args:
        cfg: the panel section.
        key: the SecOC key (``plc.authentication: secoc``): :meth:`frames` then follows every
            command frame with its PLC_AUTH (:mod:`drivers.secoc`); None: E2E only.
        freshness: the SecOC freshness value of the first command frame (a counter, +1 per
            frame; a real PLC keeps it across restarts).
    """

    def __init__(
        self, cfg: PanelConfig, *, key: SecOcKey | None = None, freshness: int = 1
    ) -> None:
        self.mode: PlcMode = _PANEL_MODES[cfg.mode]
        self.setpoint_t_h = cfg.setpoint_t_h
        self.manual_current_ma = cfg.manual_current_ma
        self.emergency_stop = False
        self.counter = 0
        """E2E alive counter of the next command frame (0..15)."""
        self._fault_reset_frames = 0
        self._schedule = list(cfg.setpoint_schedule)
        self._key = key
        self.freshness = freshness
        """SecOC freshness value of the next command frame (with a key)."""

    @property
    def signs(self) -> bool:
        """Whether the panel sends a PLC_AUTH after every command frame."""
        return self._key is not None

    def frames(self, t_s: float, codecs: Codecs) -> list[can.Message]:
        """The frames of one command at simulated time ``t_s`` (s): PLC_COMMAND, and its
        PLC_AUTH right after it when the panel signs. Raises DriverError if a value cannot
        be encoded (nothing is consumed from the freshness then)."""
        msg = codecs.plc_command.encode(self.command(t_s))
        if self._key is None:
            return [msg]
        if self.freshness > FRESHNESS_MAX:
            raise DriverError("SecOC freshness exhausted (2^32 frames): a new key is needed")
        auth = codecs.plc_auth.sign(self._key, msg, self.freshness)
        self.freshness += 1
        return [msg, auth]

    def set_mode(self, mode: PlcMode) -> None:
        """Request a mode."""
        self.mode = mode

    def set_setpoint(self, setpoint_t_h: float) -> None:
        """Request a rate set-point, t/h."""
        self.setpoint_t_h = setpoint_t_h

    def set_manual_current(self, current_ma: float) -> None:
        """Request a valve current for manual mode, mA."""
        self.manual_current_ma = current_ma

    def set_emergency_stop(self, active: bool) -> None:
        """Press (True) or release (False) the emergency stop."""
        self.emergency_stop = active

    def request_fault_reset(self) -> None:
        """Send FaultReset in the next :data:`RESET_HOLD_FRAMES` command frames: a button held
        for 0.5 s at 10 Hz, as the gateway confirms the bit over ``safety.plc_confirm_frames``
        consecutive frames."""
        self._fault_reset_frames = RESET_HOLD_FRAMES

    def command(self, t_s: float) -> PlcCommand:
        """The command frame content at simulated time ``t_s`` (s); counts a pending reset's
        frames down and advances the E2E alive counter (one call per frame sent)."""
        while self._schedule and self._schedule[0][0] <= t_s:
            self.setpoint_t_h = self._schedule.pop(0)[1]
        reset = self._fault_reset_frames > 0
        self._fault_reset_frames = max(0, self._fault_reset_frames - 1)
        counter, self.counter = self.counter, next_counter(self.counter)
        return PlcCommand(
            timestamp_s=t_s,
            mode=self.mode,
            setpoint_t_h=self.setpoint_t_h,
            manual_current_ma=self.manual_current_ma,
            fault_reset=reset,
            emergency_stop=self.emergency_stop,
            counter=counter,
        )


@dataclass
class _Stream:
    """A periodic transmitter: due at start_s + k * period_s for k = 0, 1, ... until end_s."""

    name: str
    period_s: float
    make: Callable[[float], list[can.Message]]
    start_s: float = 0.0
    end_s: float | None = None
    k: int = 0

    @property
    def due_s(self) -> float:
        return self.start_s + self.k * self.period_s

    @property
    def finished(self) -> bool:
        return self.end_s is not None and self.due_s >= self.end_s


@dataclass
class DeviceCounters:
    """What the device layer did (for tests and the real-time runner's summary).

    Attributes:
        sent: frames sent per stream name.
        commands: valve command frames received and applied.
        invalid: received frames on the command id that did not decode (wrong CRC included).
        e2e_errors: command frames failing the amplifier's E2E check (CRC or counter).
        e2e_faults: amplifier faults latched because of E2E errors.
        ignored: received frames on other ids.
        injected: injected command frames applied locally.
        encode_errors: frames not sent because a (faulted) value could not be encoded.
        send_errors: frames the bus refused (python-can CanError).
        skipped: due frames never produced because the real-time runner polled too late for
            them (a real device samples and sends now; it has no backlog to send).
    """

    sent: dict[str, int] = field(default_factory=dict)
    commands: int = 0
    invalid: int = 0
    e2e_errors: int = 0
    e2e_faults: int = 0
    ignored: int = 0
    injected: int = 0
    encode_errors: int = 0
    send_errors: int = 0
    skipped: int = 0


class SimDevices:
    """The simulated nodes on the bus.

    Args:
        plant: the plant (its ``faults`` schedule is used for the bus faults).
        codecs: codecs built from the gateway's config (``drivers.codecs.build_codecs(cfg)``).
        rates: transmit rates (default: ``plant.cfg.devices``).
        panel: panel parameters (default: ``plant.cfg.panel``); its ``enabled`` decides
            whether the PLC command frame and heartbeat are sent.
        start_s: simulated time of the first frame of every stream, s (default: plant time).
        plc_key: the SecOC key when the config uses ``plc.authentication: secoc``: the panel
            signs every command (a PLC_AUTH frame right after it); None: E2E only.
    """

    def __init__(
        self,
        plant: SimulatedReclaimer,
        codecs: Codecs,
        *,
        rates: DeviceRatesConfig | None = None,
        panel: PanelConfig | None = None,
        start_s: float | None = None,
        plc_key: SecOcKey | None = None,
    ) -> None:
        self.plant = plant
        self.codecs = codecs
        self.faults: FaultSchedule = plant.faults
        self.rates = rates if rates is not None else plant.cfg.devices
        panel_cfg = panel if panel is not None else plant.cfg.panel
        self.panel: SimPanel | None = (
            SimPanel(panel_cfg, key=plc_key) if panel_cfg.enabled else None
        )
        self.counters = DeviceCounters()
        self.last_gateway_command: can.Message | None = None
        """The last frame received on the valve command id (replayed by duplicate faults)."""
        t0 = plant.t_s if start_s is None else start_s
        self._t0 = t0
        r = self.rates
        self._streams: list[_Stream] = [
            _Stream("encoder", 1.0 / r.encoder_rate_hz, self._encoder_frame, t0),
            _Stream("loadcell", 1.0 / r.loadcell_rate_hz, self._loadcell_frame, t0),
            _Stream("valve", 1.0 / r.valve_status_rate_hz, self._valve_frame, t0),
        ]
        nodes: list[Node] = ["encoder", "loadcell", "valve"]
        if self.panel is not None:
            self._streams.append(
                _Stream("plc", 1.0 / panel_cfg.command_rate_hz, self._plc_frame, t0)
            )
            nodes.append("plc")
        for node in nodes:
            self._streams.append(
                _Stream(
                    f"heartbeat.{node}",
                    1.0 / r.heartbeat_rate_hz,
                    self._heartbeat_maker(node),
                    t0,
                )
            )
        self._fault_streams: dict[int, _Stream] = {}
        self._faults_version = -1
        self._command_id = codecs.valve_command.frame_id
        self._e2e = E2EState()
        self._e2e_error_times: list[float] = []

    # -- public -------------------------------------------------------------------------------

    @property
    def command_id(self) -> int:
        """The id of the valve RPDO1 the amplifier listens to (0x200 + valve id)."""
        return self._command_id

    def next_due_s(self) -> float:
        """Simulated time of the next frame due, s."""
        return min(s.due_s for s in self._active_streams())

    def emit_until(self, now_s: float, late_s: float | None = None) -> list[can.Message]:
        """Advance the plant to ``now_s`` (s) and return every frame due on the way, in order.

        Each frame is produced with the plant advanced to its due instant and carries that
        instant as ``timestamp``.

        Args:
            now_s: simulated time to advance to, s.
            late_s: in real time, a frame due more than this long before ``now_s`` (s) is
                skipped and counted in ``counters.skipped``, not produced: sent now, it would
                reach the bus stamped ``now_s`` with the state of its older due instant (a
                burst of them would compress their spacing and contradict the plant's own
                motion). None (simulated time): every due frame is produced.
        """
        out: list[can.Message] = []
        eps = 1e-9
        while True:
            streams = self._active_streams()
            if not streams:
                break
            stream = min(streams, key=lambda s: s.due_s)
            t = stream.due_s
            if t > now_s + eps:
                break
            stream.k += 1
            if late_s is not None and t < now_s - late_s:
                self.counters.skipped += 1
                continue
            self.plant.advance_to(t)
            frames = stream.make(t)
            if frames:
                self.counters.sent[stream.name] = self.counters.sent.get(stream.name, 0) + len(
                    frames
                )
                out.extend(frames)
        self.plant.advance_to(now_s)
        return out

    def receive(self, msg: can.Message) -> None:
        """Handle one received frame at the plant's current time."""
        if msg.is_extended_id or msg.arbitration_id != self._command_id:
            self.counters.ignored += 1
            return
        self.last_gateway_command = msg
        self._apply_command(msg)

    def poll(self, bus: can.BusABC, now_s: float, late_s: float | None = None) -> int:
        """Send every frame due up to ``now_s`` (s), then drain and apply received frames.

        Returns the number of frames sent. A frame the bus refuses is counted in
        ``counters.send_errors``, not raised. ``late_s`` (s): see :meth:`emit_until`.
        """
        sent = 0
        for msg in self.emit_until(now_s, late_s):
            try:
                bus.send(msg)
                sent += 1
            except can.CanError:
                self.counters.send_errors += 1
        while True:
            rx = bus.recv(timeout=0.0)
            if rx is None:
                break
            self.receive(rx)
        return sent

    def run_until(self, bus: can.BusABC, t_s: float) -> None:
        """Poll at every due instant up to ``t_s`` (s), draining received frames each time."""
        while True:
            nxt = self.next_due_s()
            if nxt > t_s:
                break
            self.poll(bus, nxt)
        self.poll(bus, t_s)

    # -- streams ------------------------------------------------------------------------------

    def _active_streams(self) -> list[_Stream]:
        if self._faults_version != self.faults.version:
            self._faults_version = self.faults.version
            self._sync_fault_streams()
        streams = [s for s in self._streams if not s.finished]
        streams.extend(s for s in self._fault_streams.values() if not s.finished)
        return streams

    def _sync_fault_streams(self) -> None:
        for flood in self.faults.of_type(BusFlood):
            if id(flood) not in self._fault_streams:
                self._fault_streams[id(flood)] = _Stream(
                    "flood",
                    1.0 / flood.rate_hz,
                    self._flood_maker(flood),
                    flood.start_s,
                    flood.end_s,
                )
        for inj in self.faults.of_type(CommandInjection):
            if id(inj) not in self._fault_streams:
                self._fault_streams[id(inj)] = _Stream(
                    f"injection.{inj.kind}",
                    1.0 / inj.rate_hz,
                    self._injection_maker(inj),
                    inj.start_s,
                    inj.end_s,
                )
        # a fault stream added after its start begins at the first due instant from now on
        now = self.plant.t_s
        for s in self._fault_streams.values():
            if s.k == 0 and s.start_s < now:
                s.k = math.ceil((now - s.start_s) / s.period_s - 1e-9)

    def _encode(self, make: Callable[[], can.Message]) -> list[can.Message]:
        try:
            return [make()]
        except DriverError:
            self.counters.encode_errors += 1
            return []

    def _encoder_frame(self, t: float) -> list[can.Message]:
        sample = self.plant.read_encoder()
        if sample is None:
            return []
        reading = EncoderReading(
            timestamp_s=t, angle_deg=sample.angle_deg, speed_deg_s=sample.speed_deg_s
        )
        return self._encode(lambda: self.codecs.encoder.encode(reading))

    def _loadcell_frame(self, t: float) -> list[can.Message]:
        sample = self.plant.read_loadcell()
        if sample is None:
            return []
        reading = LoadCellReading(
            timestamp_s=t,
            mass_flow_t_h=sample.mass_flow_t_h,
            belt_load_kg_m=sample.belt_load_kg_m,
            overload=sample.overload,
            sensor_fault=sample.sensor_fault,
            calibrating=sample.calibrating,
            belt_speed_m_s=sample.belt_speed_m_s,
            speed_fault=sample.speed_fault,
        )
        return self._encode(lambda: self.codecs.loadcell.encode(reading))

    def _valve_frame(self, t: float) -> list[can.Message]:
        status = self.plant.read_valve_status()
        if status is None:
            return []
        reading = ValveStatus(
            timestamp_s=t,
            ready=status.ready,
            enabled=status.enabled,
            fault=status.fault,
            current_ma=round(status.current_ma, 3),
        )
        return self._encode(lambda: self.codecs.valve_status.encode(reading))

    def _plc_frame(self, t: float) -> list[can.Message]:
        assert self.panel is not None
        panel = self.panel
        try:
            return panel.frames(t, self.codecs)
        except DriverError:
            self.counters.encode_errors += 1
            return []

    def _heartbeat_maker(self, node: Node) -> Callable[[float], list[can.Message]]:
        codec = self.codecs.heartbeat[node]
        first = [self.rates.send_bootup]

        def make(t: float) -> list[can.Message]:
            if self.faults.device_active(HeartbeatLoss, node, t):
                return []
            state = NmtState.BOOTUP if first[0] else NmtState.OPERATIONAL
            first[0] = False
            hb = Heartbeat(timestamp_s=t, node_id=codec.node_id, state=state)
            return self._encode(lambda: codec.encode(hb))

        return make

    def _flood_maker(self, flood: BusFlood) -> Callable[[float], list[can.Message]]:
        payload = bytes(range(flood.dlc))

        def make(t: float) -> list[can.Message]:
            return [
                can.Message(
                    timestamp=t,
                    arbitration_id=flood.arbitration_id,
                    is_extended_id=False,
                    dlc=flood.dlc,
                    data=payload,
                )
            ]

        return make

    def _injection_maker(self, inj: CommandInjection) -> Callable[[float], list[can.Message]]:
        def make(t: float) -> list[can.Message]:
            if inj.kind == "duplicate":
                last = self.last_gateway_command
                if last is None:
                    return []
                msg = can.Message(
                    timestamp=t,
                    arbitration_id=last.arbitration_id,
                    is_extended_id=False,
                    dlc=last.dlc,
                    data=bytes(last.data),
                )
            else:
                cmd = ValveCommand(
                    timestamp_s=t, enable=inj.enable, fault_reset=False, current_ma=inj.current_ma
                )
                frames = self._encode(lambda: self.codecs.valve_command.encode(cmd))
                if not frames:
                    return []
                msg = frames[0]
            self.counters.injected += 1
            self._apply_command(msg)  # the amplifier hears the foreign master too
            return [msg]

        return make

    def _apply_command(self, msg: can.Message) -> None:
        """The amplifier's CAN interface: the E2E check (CRC in the codec, alive counter
        here), then the command. A frame failing the check is not applied; past the
        tolerance the amplifier latches a fault (null current until FaultReset)."""
        cfg = self.plant.cfg.valve_amp
        cmd = self.codecs.valve_command.decode(msg)
        if isinstance(cmd, Invalid):
            self.counters.invalid += 1
            self._e2e_error(f"invalid command frame: {cmd.reason}")
            return
        self._e2e, status = check(self._e2e, cmd.counter, cfg.e2e_max_delta_counter)
        if status.is_error:
            self._e2e_error(f"command counter {cmd.counter}: {status.value}")
            return
        self.counters.commands += 1
        self.plant.command_valve(cmd.enable, cmd.fault_reset, cmd.current_ma)

    def _e2e_error(self, why: str) -> None:
        cfg = self.plant.cfg.valve_amp
        now = self.plant.t_s
        self.counters.e2e_errors += 1
        times = [t for t in self._e2e_error_times if t > now - cfg.e2e_error_window_s]
        times.append(now)
        self._e2e_error_times = times
        if len(times) >= cfg.e2e_errors_fault:
            self.counters.e2e_faults += 1
            self.plant.amp.inject_fault(f"E2E: {why}")
            self._e2e_error_times = []
