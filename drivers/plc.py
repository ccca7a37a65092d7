"""PLC / operator-panel link: the PLC's command frame in, the gateway's status frames out."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import can
import cantools.database

from drivers.common import FrameCodec, Invalid
from drivers.errors import DriverError

COMMAND_MESSAGE = "PLC_COMMAND"
STATUS_MESSAGE = "GATEWAY_STATUS"
STATUS2_MESSAGE = "GATEWAY_STATUS2"


class PlcMode(IntEnum):
    """Mode the PLC requests."""

    STOP = 0
    AUTO = 1
    MANUAL = 2


@dataclass(frozen=True, slots=True)
class PlcCommand:
    """The PLC's command to the gateway.

    Attributes:
        timestamp_s: frame timestamp, in s.
        mode: requested mode.
        setpoint_t_h: reclaim-rate set-point, in t/h.
        manual_current_ma: valve current for MANUAL mode, in mA.
        fault_reset: reset latched trips whose cause is gone.
        emergency_stop: emergency stop requested.
        counter: E2E alive counter, 0..15 (see :mod:`drivers.e2e`); the sender increments it
            with every frame, the CRC is computed by the codec.
    """

    timestamp_s: float
    mode: PlcMode
    setpoint_t_h: float
    manual_current_ma: float = 0.0
    fault_reset: bool = False
    emergency_stop: bool = False
    counter: int = 0


@dataclass(frozen=True, slots=True)
class GatewayStatus:
    """The gateway's status frame (TPDO1) to the PLC.

    Attributes:
        timestamp_s: send time, in s.
        state: gateway state code (gateway.safety.State value).
        trip_code: active trip code, 0 for none (gateway.safety.TripCode value).
        setpoint_t_h: active set-point, in t/h.
        measured_t_h: measured (delayed) rate, in t/h.
        predicted_t_h: predicted undelayed rate, in t/h.
    """

    timestamp_s: float
    state: int
    trip_code: int
    setpoint_t_h: float
    measured_t_h: float
    predicted_t_h: float


@dataclass(frozen=True, slots=True)
class GatewayStatus2:
    """The gateway's second status frame (TPDO2).

    Attributes:
        timestamp_s: send time, in s.
        commanded_current_ma: valve current commanded this tick, in mA.
        alarms: alarm bit field (see the DBC comment).
        overrun_count: loop overruns since start, modulo 65536.
        tick_counter: loop tick counter, modulo 65536.
    """

    timestamp_s: float
    commanded_current_ma: float
    alarms: int
    overrun_count: int
    tick_counter: int


class PlcCommandCodec:
    """Pure codec of the PLC's command frame."""

    def __init__(self, db: cantools.database.can.Database, node_id: int) -> None:
        self._frame = FrameCodec(db, COMMAND_MESSAGE, node_id, e2e_protected=True)
        self._frame.require_signals(
            "ModeRequest",
            "FaultReset",
            "EmergencyStop",
            "RateSetpoint",
            "ManualCurrent",
            "AliveCounter",
            "Crc",
        )
        self.frame_id = self._frame.frame_id
        ids = self._frame.data_id_list
        if ids is None:  # e2e_protected sets it or raises
            raise DriverError(f"DBC message {COMMAND_MESSAGE} has no E2E DataIDList")
        self.data_id_list: bytes = ids
        """The message's E2E Profile 2 DataIDList (16 bytes, from the DBC)."""

    def decode(self, msg: can.Message) -> PlcCommand | Invalid:
        """Decode a PLC command frame (a wrong E2E CRC makes it Invalid); never raises."""
        v = self._frame.decode_values(msg)
        if isinstance(v, Invalid):
            return v
        return PlcCommand(
            timestamp_s=float(msg.timestamp),
            mode=PlcMode(int(v["ModeRequest"])),
            setpoint_t_h=v["RateSetpoint"],
            manual_current_ma=v["ManualCurrent"],
            fault_reset=bool(v["FaultReset"]),
            emergency_stop=bool(v["EmergencyStop"]),
            counter=int(v["AliveCounter"]),
        )

    def raw_stop_bits(self, msg: can.Message) -> tuple[bool, bool]:
        """(EmergencyStop set, ModeRequest STOP) read from the raw bits of any frame on this id,
        whether or not it decodes (for fail-safe handling of corrupt or forged frames)."""
        if msg.arbitration_id != self.frame_id or msg.is_extended_id or msg.is_remote_frame:
            return False, False
        data = bytes(msg.data)
        sig = {s.name: s for s in self._frame.message.signals}
        estop, mode = sig["EmergencyStop"], sig["ModeRequest"]
        if len(data) * 8 < max(estop.start + 1, mode.start + mode.length):
            return False, False
        bits = int.from_bytes(data, "little")
        estop_set = bool((bits >> estop.start) & 1)
        mode_raw = (bits >> mode.start) & ((1 << mode.length) - 1)
        return estop_set, mode_raw == int(PlcMode.STOP)

    def encode(self, command: PlcCommand) -> can.Message:
        """Encode a PLC command with its counter and E2E CRC. Raises DriverError out of range."""
        return self._frame.encode_values(
            {
                "ModeRequest": int(command.mode),
                "FaultReset": command.fault_reset,
                "EmergencyStop": command.emergency_stop,
                "RateSetpoint": command.setpoint_t_h,
                "ManualCurrent": command.manual_current_ma,
                "AliveCounter": command.counter,
                "Crc": 0,
            },
            command.timestamp_s,
        )


class GatewayStatusCodec:
    """Pure codec of the gateway's two status frames (TPDO1 and TPDO2)."""

    def __init__(self, db: cantools.database.can.Database, node_id: int) -> None:
        self._frame = FrameCodec(db, STATUS_MESSAGE, node_id)
        self._frame.require_signals(
            "State", "TripCode", "Setpoint", "MeasuredRate", "PredictedRate"
        )
        self._frame2 = FrameCodec(db, STATUS2_MESSAGE, node_id)
        self._frame2.require_signals("CommandedCurrent", "Alarms", "OverrunCount", "TickCounter")
        self.frame_id = self._frame.frame_id
        self.frame_id2 = self._frame2.frame_id

    def decode(self, msg: can.Message) -> GatewayStatus | GatewayStatus2 | Invalid:
        """Decode either status frame (by id); never raises."""
        if msg.arbitration_id == self.frame_id2 and not msg.is_extended_id:
            v = self._frame2.decode_values(msg)
            if isinstance(v, Invalid):
                return v
            return GatewayStatus2(
                timestamp_s=float(msg.timestamp),
                commanded_current_ma=v["CommandedCurrent"],
                alarms=int(v["Alarms"]),
                overrun_count=int(v["OverrunCount"]),
                tick_counter=int(v["TickCounter"]),
            )
        v = self._frame.decode_values(msg)
        if isinstance(v, Invalid):
            return v
        return GatewayStatus(
            timestamp_s=float(msg.timestamp),
            state=int(v["State"]),
            trip_code=int(v["TripCode"]),
            setpoint_t_h=v["Setpoint"],
            measured_t_h=v["MeasuredRate"],
            predicted_t_h=v["PredictedRate"],
        )

    def encode(self, status: GatewayStatus | GatewayStatus2) -> can.Message:
        """Encode either status frame. Raises DriverError out of range."""
        if isinstance(status, GatewayStatus2):
            return self._frame2.encode_values(
                {
                    "CommandedCurrent": status.commanded_current_ma,
                    "Alarms": status.alarms & 0xFFFF,
                    "OverrunCount": status.overrun_count & 0xFFFF,
                    "TickCounter": status.tick_counter & 0xFFFF,
                },
                status.timestamp_s,
            )
        return self._frame.encode_values(
            {
                "State": status.state,
                "TripCode": status.trip_code,
                "Setpoint": status.setpoint_t_h,
                "MeasuredRate": status.measured_t_h,
                "PredictedRate": status.predicted_t_h,
            },
            status.timestamp_s,
        )
