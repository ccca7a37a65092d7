"""The contracts between modules, as types: devices, nodes, event kinds, frame directions.

Owned by ``drivers/`` (which imports nothing of ``gateway/``) so that the receive path, safety,
the recorder, the simulator and the tools all name the same thing the same way. The string
enums compare equal to their value (``Device.ENCODER == "encoder"``), which is also what the
recordings store, but code matches members, never strings.
"""

from __future__ import annotations

from enum import IntEnum, StrEnum


class Node(StrEnum):
    """A CANopen node on the reclaimer bus."""

    GATEWAY = "gateway"
    ENCODER = "encoder"
    LOADCELL = "loadcell"
    VALVE = "valve"
    PLC = "plc"


class Device(StrEnum):
    """What a received frame is, by its id (see :meth:`drivers.codecs.Codecs.decode`)."""

    ENCODER = "encoder"
    LOADCELL = "loadcell"
    VALVE = "valve"
    """The valve amplifier's status (TPDO1)."""
    VALVE_COMMAND = "valve_command"
    """The gateway's own valve command id: received, it is another master's frame."""
    PLC = "plc"
    PLC_AUTH = "plc_auth"
    """The PLC command's authenticator (PLC_AUTH, only with ``plc.authentication: secoc``)."""
    GATEWAY_STATUS = "gateway_status"
    GATEWAY_DIAG = "gateway_diag"
    """The gateway's 1 Hz diagnostic frame (GATEWAY_DIAG)."""
    HEARTBEAT_GATEWAY = "heartbeat.gateway"
    HEARTBEAT_ENCODER = "heartbeat.encoder"
    HEARTBEAT_LOADCELL = "heartbeat.loadcell"
    HEARTBEAT_VALVE = "heartbeat.valve"
    HEARTBEAT_PLC = "heartbeat.plc"
    ERROR = "error"
    """A CAN error frame."""
    UNKNOWN = "unknown"

    @staticmethod
    def heartbeat(node: Node) -> Device:
        """The heartbeat device of ``node``."""
        return Device(f"heartbeat.{node.value}")

    @property
    def heartbeat_node(self) -> Node | None:
        """The node whose heartbeat this is, None for other devices."""
        prefix = "heartbeat."
        return Node(self.value[len(prefix) :]) if self.value.startswith(prefix) else None


class EventKind(StrEnum):
    """What a safety / gateway event is."""

    TRIP = "trip"
    RESET = "reset"
    RESET_REFUSED = "reset_refused"
    TRANSITION = "transition"
    PLC_LOST = "plc_lost"
    ALARM = "alarm"
    """A non-tripping condition was raised (its alarm bit set)."""
    ALARM_CLEARED = "alarm_cleared"
    """A non-tripping condition went away (its alarm bit cleared)."""


class Direction(IntEnum):
    """Which way a frame went, seen from the gateway."""

    RX = 0
    TX = 1
