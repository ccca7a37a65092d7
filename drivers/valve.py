"""Servo-valve amplifier codecs (CiA 408 style): RPDO1 command in, TPDO1 status out."""

from __future__ import annotations

from dataclasses import dataclass

import can
import cantools.database

from drivers.common import FrameCodec, Invalid
from drivers.errors import DriverError

COMMAND_MESSAGE = "VALVE_RPDO1"
STATUS_MESSAGE = "VALVE_TPDO1"


@dataclass(frozen=True, slots=True)
class ValveCommand:
    """The gateway's command to the amplifier.

    Attributes:
        timestamp_s: send time, in s.
        enable: control word bit 0, output stage enabled.
        fault_reset: control word bit 7, reset a latched fault.
        current_ma: coil current set-point, in mA (signed).
        counter: E2E alive counter, 0..15 (see :mod:`drivers.e2e`); the gateway increments it
            with every frame it sends, the CRC is computed by the codec.
    """

    timestamp_s: float
    enable: bool
    fault_reset: bool
    current_ma: float
    counter: int = 0


def safe_command(timestamp_s: float = 0.0) -> ValveCommand:
    """The valve's safe state: zero current, output disabled."""
    return ValveCommand(timestamp_s=timestamp_s, enable=False, fault_reset=False, current_ma=0.0)


@dataclass(frozen=True, slots=True)
class ValveStatus:
    """The amplifier's status.

    Attributes:
        timestamp_s: frame timestamp, in s.
        ready: powered and without fault.
        enabled: output stage enabled and following the set-point.
        fault: a fault is latched.
        current_ma: measured coil current, in mA.
    """

    timestamp_s: float
    ready: bool
    enabled: bool
    fault: bool
    current_ma: float


class ValveCommandCodec:
    """Pure codec of the amplifier's RPDO1 (sent by the gateway, consumed by the amplifier)."""

    def __init__(self, db: cantools.database.can.Database, node_id: int) -> None:
        self._frame = FrameCodec(db, COMMAND_MESSAGE, node_id, e2e_protected=True)
        self._frame.require_signals(
            "Enable", "FaultReset", "CurrentSetpoint", "AliveCounter", "Crc"
        )
        self.frame_id = self._frame.frame_id
        ids = self._frame.data_id_list
        if ids is None:  # e2e_protected sets it or raises
            raise DriverError(f"DBC message {COMMAND_MESSAGE} has no E2E DataIDList")
        self.data_id_list: bytes = ids
        """The message's E2E Profile 2 DataIDList (16 bytes, from the DBC)."""

    def decode(self, msg: can.Message) -> ValveCommand | Invalid:
        """Decode an RPDO1 frame (a wrong E2E CRC makes it Invalid); never raises."""
        v = self._frame.decode_values(msg)
        if isinstance(v, Invalid):
            return v
        return ValveCommand(
            timestamp_s=float(msg.timestamp),
            enable=bool(v["Enable"]),
            fault_reset=bool(v["FaultReset"]),
            current_ma=v["CurrentSetpoint"],
            counter=int(v["AliveCounter"]),
        )

    def encode(self, command: ValveCommand) -> can.Message:
        """Encode a command. Raises DriverError if the current is outside -32..32 mA."""
        return self._frame.encode_values(
            {
                "Enable": command.enable,
                "FaultReset": command.fault_reset,
                "CurrentSetpoint": command.current_ma,
                "AliveCounter": command.counter,
                "Crc": 0,
            },
            command.timestamp_s,
        )


class ValveStatusCodec:
    """Pure codec of the amplifier's TPDO1."""

    def __init__(self, db: cantools.database.can.Database, node_id: int) -> None:
        self._frame = FrameCodec(db, STATUS_MESSAGE, node_id)
        self._frame.require_signals("Ready", "Enabled", "Fault", "ActualCurrent")
        self.frame_id = self._frame.frame_id

    def decode(self, msg: can.Message) -> ValveStatus | Invalid:
        """Decode a TPDO1 frame; never raises."""
        v = self._frame.decode_values(msg)
        if isinstance(v, Invalid):
            return v
        return ValveStatus(
            timestamp_s=float(msg.timestamp),
            ready=bool(v["Ready"]),
            enabled=bool(v["Enabled"]),
            fault=bool(v["Fault"]),
            current_ma=v["ActualCurrent"],
        )

    def encode(self, status: ValveStatus) -> can.Message:
        """Encode a status. Raises DriverError out of range."""
        return self._frame.encode_values(
            {
                "Ready": status.ready,
                "Enabled": status.enabled,
                "Fault": status.fault,
                "ActualCurrent": status.current_ma,
            },
            status.timestamp_s,
        )
