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
        *(
            Field(f"can_{name}", "uint64", f"CAN error frames: {text}, total")
            for name, text in (
                ("tx_timeout", "TX timeout (CAN_ERR_TX_TIMEOUT)"),
                ("lost_arbitration", "lost arbitration (CAN_ERR_LOSTARB)"),
                ("protocol", "protocol violation (CAN_ERR_PROT)"),
                ("transceiver", "transceiver (CAN_ERR_TRX)"),
                ("no_ack", "no ACK (CAN_ERR_ACK)"),
                ("bus_off", "bus-off (CAN_ERR_BUSOFF)"),
                ("bus_error", "bus error (CAN_ERR_BUSERROR)"),
                ("restarted", "controller restarted (CAN_ERR_RESTARTED)"),
                ("rx_overflow", "controller RX overflow (CAN_ERR_CRTL_RX_OVERFLOW)"),
                ("tx_overflow", "controller TX overflow (CAN_ERR_CRTL_TX_OVERFLOW)"),
                ("rx_warning", "RX error warning (CAN_ERR_CRTL_RX_WARNING)"),
                ("tx_warning", "TX error warning (CAN_ERR_CRTL_TX_WARNING)"),
                ("rx_passive", "RX error-passive (CAN_ERR_CRTL_RX_PASSIVE)"),
                ("tx_passive", "TX error-passive (CAN_ERR_CRTL_TX_PASSIVE)"),
                ("back_to_active", "back to error-active (CAN_ERR_CRTL_ACTIVE)"),
                ("bus_errors", "of a bus-error class (the rate safety.bus_errors_trip judges)"),
            )
        ),
        Field("can_state", "string", "CAN controller state: ACTIVE, WARNING, PASSIVE, BUS_OFF"),
        Field("can_tec", "int32", "latest TX error counter an error frame carried, -1 unknown"),
        Field("can_rec", "int32", "latest RX error counter an error frame carried, -1 unknown"),
        Field("can_last", "string", "the latest error frame, decoded"),
        Field("link_down", "string", "why the link is down while being reopened, '' when up"),
        Field("link_faults", "uint64", "link faults (ENETDOWN, ENOBUFS, ENODEV), total"),
        Field("reopens", "uint64", "times the bus was reopened after a link fault, total"),
        Field("load_window_s", "float64", "interval of the load figures below [s]"),
        Field("load_bits_s", "float64", "bus load, frames received + sent, stuffed [bit/s]"),
        Field("load_worst_bits_s", "float64", "the same with worst-case stuffing [bit/s]"),
        Field("load", "float64", "load_bits_s over bus.bitrate_bit_s [1]"),
        Field("load_worst", "float64", "load_worst_bits_s over bus.bitrate_bit_s [1]"),
        Field("load_ids", "uint32[]", "CAN ids of the per-id loads (29-bit ids + 0x80000000)"),
        Field("load_id_bits_s", "float64[]", "bus load per id, stuffed [bit/s]"),
        Field("load_id_worst_bits_s", "float64[]", "bus load per id, worst-case stuffing [bit/s]"),
        Field("load_bits_total", "uint64", "bits counted on the bus, total"),
        Field("plc_e2e_errors", "uint64", "PLC command frames failing the E2E check, total"),
        Field(
            "plc_takeovers", "uint64", "PLC frames showing a second sender took the counter over"
        ),
        Field(
            "plc_confirm_restarts",
            "uint64",
            "PLC requests abandoned before N agreeing frames confirmed them, total",
        ),
        Field("plc_auth_ok", "uint64", "PLC commands trusted by their PLC_AUTH (secoc), total"),
        Field(
            "plc_auth_failures",
            "uint64",
            "PLC commands not trusted: no PLC_AUTH in time, a bad MAC or stale freshness, total",
        ),
        Field("plc_last_auth_failure", "string", "the latest of those, in words"),
    ],
    doc="The receive path's counters, CAN controller errors, link state, bus load and the "
    "PLC command's E2E, takeover and confirmation counters, "
    "recorded at most at 1 Hz while they change and at stop.",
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
