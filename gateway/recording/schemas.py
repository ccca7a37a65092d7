"""The gateway's standard recorded topics and their schemas.

- ``/gateway/control`` (:data:`CONTROL_TICK_SCHEMA`): one message per loop tick, the keys of
  ``gateway.daemon.TickReport.as_record()``;
- ``/gateway/events`` (:data:`SAFETY_EVENT_SCHEMA`): safety events (trips, resets, state
  changes), the keys the daemon records;
- ``/devices/<name>``: decoded device readings, schemas derived from the drivers' Reading
  dataclasses with :func:`gateway.recording.schema_from_dataclass`
  (:func:`register_standard_topics` does it for the ones given).

The daemon passes plain dicts or objects with these attribute names. Units are in the names
and the field comments (they are in the message definitions Foxglove shows).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Final

from gateway.recording.schema import Field, MessageSchema

if TYPE_CHECKING:
    from gateway.recording.recorder import Recorder

__all__ = [
    "CONTROL_TICK_SCHEMA",
    "CONTROL_TOPIC",
    "EVENTS_TOPIC",
    "RECEIVE_HEALTH_SCHEMA",
    "RECEIVE_TOPIC",
    "SAFETY_EVENT_SCHEMA",
    "device_topic",
    "register_standard_topics",
]

CONTROL_TOPIC: Final = "/gateway/control"
EVENTS_TOPIC: Final = "/gateway/events"

CONTROL_TICK_SCHEMA: Final = MessageSchema(
    "reclaimer_msgs/msg/ControlTick",
    [
        Field("time_s", "float64", "gateway clock at the tick [s]"),
        Field("tick", "uint64", "loop tick index"),
        Field("state", "string", "safety state (INIT, STANDBY, AUTO, MANUAL, TRIPPED, ESTOP)"),
        Field("trip_code", "int32", "latched trip code, 0 for none (gateway.safety.TripCode)"),
        Field("setpoint_t_h", "float64", "reclaiming-rate set-point after the ramp [t/h]"),
        Field("measured_t_h", "float64", "measured rate from the load cell [t/h]"),
        Field("predicted_t_h", "float64", "Smith predictor model rate, undelayed [t/h]"),
        Field("predicted_delayed_t_h", "float64", "model rate delayed by delay_s [t/h]"),
        Field("command_ma", "float64", "valve current command sent this tick [mA]"),
        Field("enable", "bool", "valve output stage enable sent this tick"),
        Field("angle_deg", "float64", "slew angle, NaN if unknown [deg]"),
        Field("speed_deg_s", "float64", "slew speed, NaN if unknown [deg/s]"),
        Field("lateness_ns", "int64", "wake-up lateness after the deadline [ns]"),
        Field("compute_ns", "int64", "read-update-write compute time of the tick [ns]"),
        Field("alarms", "uint32", "alarm bit field of the status frame"),
        Field("phase", "string", "sequencer phase (SLEW, DECEL, HOLD)"),
    ],
    doc="One gateway control-loop tick: set-point, measurement, prediction, command, timing.",
)

SAFETY_EVENT_SCHEMA: Final = MessageSchema(
    "reclaimer_msgs/msg/SafetyEvent",
    [
        Field("time_s", "float64", "gateway clock at the event [s]"),
        Field("kind", "string", "trip | reset | reset_refused | transition | plc_lost | alarm"),
        Field("code", "string", "trip code name, e.g. ENCODER_STALE"),
        Field("code_value", "int32", "trip code value"),
        Field("from_state", "string", "state before the event"),
        Field("to_state", "string", "state after the event"),
        Field("detail", "string", "the cause and its values, human readable"),
    ],
    doc="A safety event: every trip and reset with its cause and values.",
)


RECEIVE_TOPIC: Final = "/gateway/receive"

RECEIVE_HEALTH_SCHEMA: Final = MessageSchema(
    "reclaimer_msgs/msg/ReceiveHealth",
    [
        Field("time_s", "float64", "gateway clock [s]"),
        Field("frames", "uint64", "frames received, total"),
        Field("rx_overflows", "uint64", "frames the kernel dropped (SO_RXQ_OVFL), total"),
        Field("backlog", "uint64", "start-up backlog frames drained, not acted on, total"),
        Field("late", "uint64", "frames older than their staleness limit when read, total"),
        Field("unknown", "uint64", "frames with unknown ids, total"),
        Field("foreign_commands", "uint64", "frames on the gateway's own command id, total"),
        Field("error_frames", "uint64", "CAN error frames, total"),
        Field("receive_buffer_bytes", "int64", "SO_RCVBUF granted by the kernel, -1 unknown [B]"),
        Field("reordered", "uint64", "readings stamped before their slot's, not applied, total"),
    ],
    doc="The receive path's counters, recorded when one changes (at most 1 Hz) and at stop.",
)


def device_topic(name: str) -> str:
    """``/devices/<name>`` for a device name such as ``encoder``."""
    return f"/devices/{name}"


def register_standard_topics(
    recorder: Recorder, device_readings: Mapping[str, type] | None = None
) -> None:
    """Register ``/gateway/control``, ``/gateway/events`` and ``/devices/<name>`` topics.

    ``device_readings`` maps a device name to its Reading dataclass (e.g.
    ``{"encoder": EncoderReading}``); each becomes ``reclaimer_msgs/msg/<ClassName>``.
    """
    recorder.register(CONTROL_TOPIC, CONTROL_TICK_SCHEMA)
    recorder.register(EVENTS_TOPIC, SAFETY_EVENT_SCHEMA)
    recorder.register(RECEIVE_TOPIC, RECEIVE_HEALTH_SCHEMA)
    for name, cls in (device_readings or {}).items():
        recorder.register_dataclass(device_topic(name), cls)
