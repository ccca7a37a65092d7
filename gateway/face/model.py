"""What the face knows: the latest reading of every source on the bus, how old it is, counters
unwrapped into totals, and the trips and resets seen in the gateway's status frames.

A *source* is one kind of frame (``encoder``, ``gateway_status``, ``diag_timing``, ...). Every
value the face serves comes from exactly one source, through a :class:`VarSpec` that names its
unit, range and description; OPC UA and Prometheus are built from the same table. Ages are on
``time.monotonic`` at receipt, so a frame whose sender lies about its timestamp cannot make a
value look fresh.

:class:`FaceState` is written by the CAN listener thread and read by the servers; a lock keeps
each view consistent. It never sends anything.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum, IntEnum
from typing import Any, NamedTuple

import can

from drivers.codecs import Codecs
from drivers.common import Invalid
from drivers.diag import (
    ALARMS_MODULUS,
    HISTOGRAM_MODULUS,
    LATENESS_BUCKETS_MS,
    LATENESS_SUM_MODULUS,
    RECORDER_DROPS_MODULUS,
    RX_DROPS_MODULUS,
    TRIPS_MODULUS,
    DiagCounters,
    DiagHistogram,
    DiagLatenessSum,
    DiagTiming,
)
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from drivers.plc import GatewayStatus, GatewayStatus2, PlcCommand, PlcMode
from drivers.valve import ValveCommand, ValveStatus
from gateway import can_errors
from gateway.busload import LoadCounter, LoadTotals
from gateway.can_errors import CanErrorCounts
from gateway.config import GatewayConfig
from gateway.control.smith import BELT_SPEED_MAX_FACTOR
from gateway.errors import DriverError
from gateway.safety import State, TripCode

HEARTBEAT_SOURCES = ("gateway", "encoder", "loadcell", "valve", "plc")
"""Nodes whose heartbeat the face shows."""

STATUS2_MODULUS = 1 << 16

LATENESS_SUM_MAX_US_PER_S = 1.5e6
"""Fastest plausible growth of the lateness sum, us per s: a tick is late by at most about a
period (the loop skips missed deadlines), so the sum grows by at most about 1 s a second; a
larger step means the gateway restarted."""


class Quality(Enum):
    """How current a value is."""

    GOOD = "good"
    UNCERTAIN = "uncertain"  # older than face.stale_after_s: last usable value
    BAD = "bad"  # older than face.no_communication_after_s, or never received


class Kind(Enum):
    """The data type of a served value."""

    DOUBLE = "double"
    BOOL = "bool"
    UINT = "uint"
    ENUM = "enum"


@dataclass(frozen=True)
class Unit:
    """An engineering unit: UNECE Rec 20 common code, display name and description, and how
    Prometheus names it.

    OPC UA serves the value in this unit (with EUInformation). Prometheus names the metric
    after ``metric`` and serves ``value * metric_scale``: a base unit where the Prometheus
    naming guide has one (seconds, amperes, meters), else this unit spelt out (tonnes per hour,
    degrees), so the name always says the unit of the number.
    """

    code: str
    display: str
    description: str
    metric: str = ""
    """Prometheus unit suffix, plural, snake case ("" for a plain count)."""
    metric_scale: float = 1.0
    """The value in the Prometheus unit per 1 of this unit (mA -> A: 1e-3)."""

    @property
    def unit_id(self) -> int:
        """The OPC UA EUInformation.UnitId of the code (Part 8: bytes of the code, big end)."""
        uid = 0
        for ch in self.code:
            uid = (uid << 8) | ord(ch)
        return uid

    @property
    def metric_words(self) -> str:
        """The Prometheus unit in words ("tonnes per hour"), "" for a plain count."""
        return self.metric.replace("_", " ")


DEG = Unit("DD", "°", "degree (angle)", "degrees")
DEG_S = Unit("E96", "°/s", "degree per second", "degrees_per_second")
T_H = Unit("E18", "t/h", "tonne per hour", "tonnes_per_hour")
KG_M = Unit("KL", "kg/m", "kilogram per metre", "kilograms_per_meter")
M_S = Unit("MTS", "m/s", "metre per second", "meters_per_second")
MA = Unit("4K", "mA", "milliampere", "amperes", 1e-3)
MS = Unit("C26", "ms", "millisecond", "seconds", 1e-3)
ONE = Unit("C62", "1", "count (dimensionless)")

METRIC_PREFIX = "reclaimer"
"""Every metric of the face starts with this (the application prefix)."""


@dataclass(frozen=True)
class VarSpec:
    """One served value.

    Attributes:
        device: the object it belongs to (gateway, encoder, loadcell, valve, plc).
        key: snake-case name without its unit (Prometheus: ``reclaimer_<device>_<key>``, then
            the unit's suffix, see :attr:`metric_name`; counters also key the face's totals).
        browse: OPC UA browse name.
        source: the frame source it is read from.
        get: reading -> value (float, bool, int or an IntEnum member), in ``unit``.
        kind: data type.
        text: what it is, in words, without the unit (the unit is added for each side).
        unit: engineering unit (analog values only).
        lo, hi: engineering range (EURange; analog values only), in ``unit``.
        enum: the IntEnum of an enumeration.
        counter: Prometheus exposes it as a counter (a total since the face started).
        range_from: where ``lo``/``hi`` come from (the config keys, or the DBC signal).
    """

    device: str
    key: str
    browse: str
    source: str
    get: Callable[[Any], Any]
    kind: Kind
    text: str
    unit: Unit | None = None
    lo: float | None = None
    hi: float | None = None
    enum: type[IntEnum] | None = None
    counter: bool = False
    range_from: str = ""

    @property
    def analog(self) -> bool:
        """A double with a unit (OPC UA: EngineeringUnits and EURange)."""
        return self.kind is Kind.DOUBLE and self.unit is not None

    @property
    def description(self) -> str:
        """The OPC UA Description: the text, with the unit of an analog value."""
        if self.analog:
            assert self.unit is not None
            return f"{self.text}, {self.unit.display}"
        return self.text

    @property
    def metric_name(self) -> str:
        """The Prometheus metric name (a counter's samples add ``_total``)."""
        suffix = f"_{self.unit.metric}" if self.analog and self.unit and self.unit.metric else ""
        return f"{METRIC_PREFIX}_{self.device}_{self.key}{suffix}"

    @property
    def metric_help(self) -> str:
        """The Prometheus HELP text: the text and the unit of the metric's value."""
        text = self.text
        if self.analog and self.unit is not None:
            text += f", in {self.unit.metric_words}"
        if self.kind is Kind.BOOL:
            text += " (1 = true, 0 = false)"
        elif self.kind is Kind.ENUM and self.enum is not None:
            text += " (" + ", ".join(f"{int(m)} {m.name}" for m in self.enum) + ")"
        return text

    def metric_value(self, raw: Any) -> float:
        """A value as ``get`` returns it -> the number Prometheus serves (in the metric's unit)."""
        value = float(int(raw)) if isinstance(raw, IntEnum) else float(raw)
        if self.analog and self.unit is not None:
            value *= self.unit.metric_scale
        return value


def _signal_range(codecs: Codecs, message: str, signal: str) -> tuple[float, float]:
    sig = codecs.db.get_message_by_name(message).get_signal_by_name(signal)
    if sig.minimum is None or sig.maximum is None:
        raise DriverError(f"DBC signal {message}.{signal} has no range")
    return float(sig.minimum), float(sig.maximum)


class EuRange(NamedTuple):
    """An OPC UA EURange: the range of a value in normal operation, in the value's unit."""

    lo: float
    hi: float
    source: str
    """Where it comes from (config keys, or the DBC signal)."""


def eu_ranges(cfg: GatewayConfig, codecs: Codecs) -> dict[str, EuRange]:
    """The physical EURange of every ranged value (``"<device>.<BrowseName>"`` -> range).

    OPC UA Part 8 defines EURange as the range a value takes in normal operation (a client
    scales its bar graph by it); a value may leave it, and then something is wrong. So the
    ranges are the plant's and the configuration's limits, not the DBC signals' raw ranges
    (``ENCODER_TPDO1.Speed`` spans +-23040 deg/s where the overspeed trip is 1.5 deg/s):

    * ``encoder.SlewAngle``: ``plant.arc_min_deg`` .. ``plant.arc_max_deg``, deg - the hard
      mechanical stops.
    * ``encoder.SlewSpeed``: -``safety.overspeed_deg_s`` .. +``safety.overspeed_deg_s``, deg/s -
      faster trips OVERSPEED.
    * ``loadcell.MassFlow``, ``gateway.MeasuredRate``, ``gateway.PredictedRate``:
      ``safety.loadcell_min_t_h`` .. ``safety.loadcell_max_t_h``, t/h - outside, the measured
      rate is out of range.
    * ``gateway.Setpoint``, ``plc.RateSetpoint``: 0 .. ``safety.loadcell_max_t_h``, t/h - the
      gateway clamps a higher PLC set-point to it (alarm SETPOINT_CLAMPED).
    * ``loadcell.BeltLoad``: 0 .. ``safety.loadcell_max_t_h`` / (3.6 x
      ``plant.belt_speed_min_m_s``), kg/m - the load that carries the highest in-range rate on
      the slowest plausible belt (rate in t/h = 3.6 x load in kg/m x speed in m/s).
    * ``loadcell.BeltSpeed``: 0 .. 4 x ``plant.belt_speed_m_s``, m/s - faster is implausible
      (:data:`gateway.control.smith.BELT_SPEED_MAX_FACTOR`); with ``plant.belt_speed_m_s`` 0
      (the belt speed unused) the DBC signal's range.
    * ``gateway.CommandedCurrent``, ``valve.ActualCurrent``, ``valve.CurrentSetpoint``,
      ``plc.ManualCurrent``: -``controller.current_limit_ma`` .. +``controller.current_limit_ma``,
      mA - the valve command's magnitude limit (a manual request beyond it is clamped).
    * ``gateway.LoopLatenessP50``, ``gateway.LoopLatenessP99``: 0 .. one loop period
      (1000 / ``loop.rate_hz``), ms - a wake-up later than that misses a tick.
    * ``gateway.LoopOverrunsLastSecond``, ``gateway.LoopTicksLastSecond``: 0 .. the ticks in one
      diagnostic window (``loop.rate_hz`` x GATEWAY_DIAG's cycle time, 1 s).

    Raises:
        DriverError: a DBC signal the fallback needs has no range.
    """
    s, p, c = cfg.safety, cfg.plant, cfg.controller
    i_max = c.current_limit_ma
    current = EuRange(-i_max, i_max, "-controller.current_limit_ma .. controller.current_limit_ma")
    rate = EuRange(
        s.loadcell_min_t_h, s.loadcell_max_t_h, "safety.loadcell_min_t_h .. safety.loadcell_max_t_h"
    )
    setpoint = EuRange(0.0, s.loadcell_max_t_h, "0 .. safety.loadcell_max_t_h")
    if p.belt_speed_m_s > 0.0:
        belt_v = EuRange(
            0.0,
            BELT_SPEED_MAX_FACTOR * p.belt_speed_m_s,
            f"0 .. {BELT_SPEED_MAX_FACTOR:g} x plant.belt_speed_m_s",
        )
    else:
        lo, hi = _signal_range(codecs, "LOADCELL_TPDO1", "BeltSpeed")
        belt_v = EuRange(lo, hi, "DBC LOADCELL_TPDO1.BeltSpeed (plant.belt_speed_m_s is 0)")
    period_ms = 1000.0 / cfg.loop.rate_hz
    lateness = EuRange(0.0, period_ms, "0 .. one loop period (1 / loop.rate_hz)")
    window_s = (codecs.db.get_message_by_name("GATEWAY_DIAG").cycle_time or 1000) / 1000.0
    ticks = EuRange(
        0.0,
        float(math.ceil(cfg.loop.rate_hz * window_s)),
        "0 .. loop.rate_hz x the GATEWAY_DIAG cycle time",
    )
    return {
        "encoder.SlewAngle": EuRange(
            p.arc_min_deg, p.arc_max_deg, "plant.arc_min_deg .. plant.arc_max_deg"
        ),
        "encoder.SlewSpeed": EuRange(
            -s.overspeed_deg_s,
            s.overspeed_deg_s,
            "-safety.overspeed_deg_s .. safety.overspeed_deg_s",
        ),
        "loadcell.MassFlow": rate,
        "gateway.MeasuredRate": rate,
        "gateway.PredictedRate": rate,
        "gateway.Setpoint": setpoint,
        "plc.RateSetpoint": setpoint,
        "loadcell.BeltLoad": EuRange(
            0.0,
            s.loadcell_max_t_h / (3.6 * p.belt_speed_min_m_s),
            "0 .. safety.loadcell_max_t_h / (3.6 x plant.belt_speed_min_m_s)",
        ),
        "loadcell.BeltSpeed": belt_v,
        "gateway.CommandedCurrent": current,
        "valve.ActualCurrent": current,
        "valve.CurrentSetpoint": current,
        "plc.ManualCurrent": current,
        "gateway.LoopLatenessP50": lateness,
        "gateway.LoopLatenessP99": lateness,
        "gateway.LoopOverrunsLastSecond": ticks,
        "gateway.LoopTicksLastSecond": ticks,
    }


def build_specs(cfg: GatewayConfig, codecs: Codecs) -> list[VarSpec]:
    """Every value the face serves; EURanges from :func:`eu_ranges`."""
    rng = eu_ranges(cfg, codecs)

    def d(
        device: str,
        key: str,
        browse: str,
        source: str,
        get: Callable[[Any], Any],
        unit: Unit,
        rng: EuRange,
        text: str,
    ) -> VarSpec:
        return VarSpec(
            device,
            key,
            browse,
            source,
            get,
            Kind.DOUBLE,
            text,
            unit,
            rng.lo,
            rng.hi,
            range_from=rng.source,
        )

    def b(
        device: str, key: str, browse: str, source: str, get: Callable[[Any], Any], text: str
    ) -> VarSpec:
        return VarSpec(device, key, browse, source, get, Kind.BOOL, text)

    def e(
        device: str,
        key: str,
        browse: str,
        source: str,
        get: Callable[[Any], Any],
        enum: type[IntEnum],
        text: str,
    ) -> VarSpec:
        return VarSpec(device, key, browse, source, get, Kind.ENUM, text, enum=enum)

    def u(
        device: str,
        key: str,
        browse: str,
        source: str,
        get: Callable[[Any], Any],
        text: str,
        rng: EuRange | None = None,
        counter: bool = False,
        unit: Unit = ONE,
    ) -> VarSpec:
        lo, hi = (rng.lo, rng.hi) if rng is not None else (None, None)
        return VarSpec(
            device,
            key,
            browse,
            source,
            get,
            Kind.UINT,
            text,
            unit,
            lo,
            hi,
            counter=counter,
            range_from="" if rng is None else rng.source,
        )

    specs = [
        # -- gateway: status frames
        e(
            "gateway",
            "state",
            "State",
            "gateway_status",
            lambda r: State(r.state),
            State,
            "gateway state (GATEWAY_STATUS.State)",
        ),
        e(
            "gateway",
            "trip_code",
            "TripCode",
            "gateway_status",
            lambda r: TripCode(r.trip_code),
            TripCode,
            "active (first) trip code, NONE when not tripped",
        ),
        d(
            "gateway",
            "setpoint",
            "Setpoint",
            "gateway_status",
            lambda r: r.setpoint_t_h,
            T_H,
            rng["gateway.Setpoint"],
            "active (ramped) reclaim-rate set-point",
        ),
        d(
            "gateway",
            "measured_rate",
            "MeasuredRate",
            "gateway_status",
            lambda r: r.measured_t_h,
            T_H,
            rng["gateway.MeasuredRate"],
            "measured (delayed) reclaiming rate",
        ),
        d(
            "gateway",
            "predicted_rate",
            "PredictedRate",
            "gateway_status",
            lambda r: r.predicted_t_h,
            T_H,
            rng["gateway.PredictedRate"],
            "Smith-predictor undelayed predicted rate",
        ),
        d(
            "gateway",
            "commanded_current",
            "CommandedCurrent",
            "gateway_status2",
            lambda r: r.commanded_current_ma,
            MA,
            rng["gateway.CommandedCurrent"],
            "valve current commanded",
        ),
        u(
            "gateway",
            "alarms",
            "Alarms",
            "gateway_status2",
            lambda r: r.alarms,
            "alarm bits: 0 recording degraded, 1 recorder overflow, 2 receive overflow, "
            "3 loop overrun, 4 send failure, 5 PLC lost, 6 set-point clamped, 7 tracking error, "
            "8 oscillation, 9 adaptation pinned, 10 belt-speed fallback, "
            "11 CAN controller error-passive or bus-off",
        ),
        u(
            "gateway",
            "loop_overruns",
            "LoopOverruns",
            "gateway_status2",
            lambda r: r.overrun_count,
            "loop overruns since the gateway started",
            counter=True,
        ),
        u(
            "gateway",
            "loop_ticks",
            "LoopTicks",
            "gateway_status2",
            lambda r: r.tick_counter,
            "loop ticks since the gateway started",
            counter=True,
        ),
        # -- gateway: diagnostic frame
        d(
            "gateway",
            "loop_lateness_p50",
            "LoopLatenessP50",
            "diag_timing",
            lambda r: r.lateness_p50_ms,
            MS,
            rng["gateway.LoopLatenessP50"],
            "median loop wake-up lateness over the last second",
        ),
        d(
            "gateway",
            "loop_lateness_p99",
            "LoopLatenessP99",
            "diag_timing",
            lambda r: r.lateness_p99_ms,
            MS,
            rng["gateway.LoopLatenessP99"],
            "99th-percentile loop wake-up lateness over the last second",
        ),
        u(
            "gateway",
            "loop_window_overruns",
            "LoopOverrunsLastSecond",
            "diag_timing",
            lambda r: r.window_overruns,
            "loop overruns in the last second",
            rng["gateway.LoopOverrunsLastSecond"],
        ),
        u(
            "gateway",
            "loop_window_ticks",
            "LoopTicksLastSecond",
            "diag_timing",
            lambda r: r.window_ticks,
            "loop ticks in the last second",
            rng["gateway.LoopTicksLastSecond"],
        ),
        u(
            "gateway",
            "rx_drops",
            "ReceiveDrops",
            "diag_counters",
            lambda r: r.rx_drops,
            "frames the kernel dropped on receive",
            counter=True,
        ),
        u(
            "gateway",
            "recorder_drops",
            "RecorderDrops",
            "diag_counters",
            lambda r: r.recorder_drops,
            "records the flight recorder dropped",
            counter=True,
        ),
        u("gateway", "trips", "Trips", "diag_counters", lambda r: r.trips, "trips", counter=True),
        u(
            "gateway",
            "alarm_events",
            "AlarmEvents",
            "diag_counters",
            lambda r: r.alarm_events,
            "alarm events (recorder problems)",
            counter=True,
        ),
        b(
            "gateway",
            "recorder_degraded",
            "RecorderDegraded",
            "diag_counters",
            lambda r: r.recorder_degraded,
            "the flight recorder cannot write",
        ),
        b(
            "gateway",
            "receive_failed",
            "ReceiveFailed",
            "diag_counters",
            lambda r: r.receive_failed,
            "the gateway's receive path has failed",
        ),
        e(
            "gateway",
            "nmt_state",
            "NmtState",
            "heartbeat.gateway",
            lambda r: r.state,
            NmtState,
            "CANopen NMT state from the gateway's heartbeat",
        ),
        # -- encoder
        d(
            "encoder",
            "angle",
            "SlewAngle",
            "encoder",
            lambda r: r.angle_deg,
            DEG,
            rng["encoder.SlewAngle"],
            "boom slew angle, 0 on the pile axis",
        ),
        d(
            "encoder",
            "speed",
            "SlewSpeed",
            "encoder",
            lambda r: r.speed_deg_s,
            DEG_S,
            rng["encoder.SlewSpeed"],
            "slew speed, signed",
        ),
        e(
            "encoder",
            "nmt_state",
            "NmtState",
            "heartbeat.encoder",
            lambda r: r.state,
            NmtState,
            "CANopen NMT state from the encoder's heartbeat",
        ),
        # -- load cell
        d(
            "loadcell",
            "mass_flow",
            "MassFlow",
            "loadcell",
            lambda r: r.mass_flow_t_h,
            T_H,
            rng["loadcell.MassFlow"],
            "reclaiming rate measured at the belt scale",
        ),
        d(
            "loadcell",
            "belt_load",
            "BeltLoad",
            "loadcell",
            lambda r: r.belt_load_kg_m,
            KG_M,
            rng["loadcell.BeltLoad"],
            "belt load at the scale",
        ),
        d(
            "loadcell",
            "belt_speed",
            "BeltSpeed",
            "loadcell",
            lambda r: r.belt_speed_m_s,
            M_S,
            rng["loadcell.BeltSpeed"],
            "belt speed at the scale, as the belt-scale integrator measures it",
        ),
        b(
            "loadcell",
            "speed_fault",
            "SpeedFault",
            "loadcell",
            lambda r: r.speed_fault,
            "the belt-scale integrator flags its speed sensor as failed (belt speed not valid)",
        ),
        b(
            "loadcell",
            "overload",
            "Overload",
            "loadcell",
            lambda r: r.overload,
            "load cell saturated",
        ),
        b(
            "loadcell",
            "sensor_fault",
            "SensorFault",
            "loadcell",
            lambda r: r.sensor_fault,
            "sensor or excitation fault",
        ),
        b(
            "loadcell",
            "calibrating",
            "Calibrating",
            "loadcell",
            lambda r: r.calibrating,
            "tare/span calibration in progress",
        ),
        e(
            "loadcell",
            "nmt_state",
            "NmtState",
            "heartbeat.loadcell",
            lambda r: r.state,
            NmtState,
            "CANopen NMT state from the load cell's heartbeat",
        ),
        # -- valve amplifier
        d(
            "valve",
            "actual_current",
            "ActualCurrent",
            "valve",
            lambda r: r.current_ma,
            MA,
            rng["valve.ActualCurrent"],
            "measured valve coil current",
        ),
        b("valve", "ready", "Ready", "valve", lambda r: r.ready, "amplifier ready"),
        b(
            "valve",
            "enabled",
            "Enabled",
            "valve",
            lambda r: r.enabled,
            "output stage enabled and following the set-point",
        ),
        b("valve", "fault", "Fault", "valve", lambda r: r.fault, "amplifier fault latched"),
        d(
            "valve",
            "current_setpoint",
            "CurrentSetpoint",
            "valve_command",
            lambda r: r.current_ma,
            MA,
            rng["valve.CurrentSetpoint"],
            "current set-point in the gateway's last valve command",
        ),
        b(
            "valve",
            "enable_command",
            "EnableCommand",
            "valve_command",
            lambda r: r.enable,
            "enable bit in the gateway's last valve command",
        ),
        e(
            "valve",
            "nmt_state",
            "NmtState",
            "heartbeat.valve",
            lambda r: r.state,
            NmtState,
            "CANopen NMT state from the amplifier's heartbeat",
        ),
        # -- PLC
        e(
            "plc",
            "mode_request",
            "ModeRequest",
            "plc",
            lambda r: r.mode,
            PlcMode,
            "mode the PLC requests",
        ),
        d(
            "plc",
            "rate_setpoint",
            "RateSetpoint",
            "plc",
            lambda r: r.setpoint_t_h,
            T_H,
            rng["plc.RateSetpoint"],
            "reclaim-rate set-point the PLC requests",
        ),
        d(
            "plc",
            "manual_current",
            "ManualCurrent",
            "plc",
            lambda r: r.manual_current_ma,
            MA,
            rng["plc.ManualCurrent"],
            "valve current the PLC requests in MANUAL",
        ),
        b(
            "plc",
            "emergency_stop",
            "EmergencyStop",
            "plc",
            lambda r: r.emergency_stop,
            "emergency stop requested",
        ),
        b(
            "plc",
            "fault_reset",
            "FaultReset",
            "plc",
            lambda r: r.fault_reset,
            "fault reset requested",
        ),
        e(
            "plc",
            "nmt_state",
            "NmtState",
            "heartbeat.plc",
            lambda r: r.state,
            NmtState,
            "CANopen NMT state from the PLC's heartbeat",
        ),
    ]
    return specs


DEVICES: dict[str, str] = {
    "gateway": "the reclaimer gateway (rate controller): status and diagnostics",
    "encoder": "slew absolute encoder",
    "loadcell": "belt-scale transmitter: load cell and belt-speed integrator",
    "valve": "servo-valve current amplifier",
    "plc": "PLC / operator panel",
}
"""Object per device, with its description."""


class Unwrapper:
    """A modular counter from the bus -> a total that only grows.

    ``max_rate_per_s`` bounds how fast the real counter can move: a step larger than that
    over the time since the last value means the sender restarted (its counter began again
    at 0), not that it wrapped.
    """

    def __init__(self, modulus: int, max_rate_per_s: float) -> None:
        self.modulus = modulus
        self.max_rate_per_s = max_rate_per_s
        self.total: int | None = None
        self._raw = 0
        self._t = 0.0
        self.restarts = 0

    def update(self, raw: int, t_s: float) -> int:
        """Fold in the raw value seen at ``t_s`` (monotonic s); return the total."""
        if self.total is None:
            self.total = raw
        else:
            delta = (raw - self._raw) % self.modulus
            plausible = self.max_rate_per_s * max(t_s - self._t, 0.0) + 2.0
            if delta > plausible and delta > 0:
                self.restarts += 1
                delta = raw  # counted from 0 since the restart
            self.total += delta
        self._raw, self._t = raw, t_s
        return self.total


@dataclass(frozen=True)
class FaceEvent:
    """A trip or reset seen in the gateway's status frames.

    Attributes:
        kind: "trip" or "reset".
        code: the trip code (the one tripped, or the one cleared by the reset).
        state: gateway state after the change.
        previous_state: gateway state before.
        wall_time_s: when the face saw it (time.time, s).
        message: the cause in words.
    """

    kind: str
    code: TripCode
    state: State
    previous_state: State
    wall_time_s: float
    message: str


@dataclass
class SourceSlot:
    """The latest reading of one source."""

    reading: Any = None
    rx_monotonic_s: float = -math.inf
    rx_wall_s: float = 0.0
    frames: int = 0
    invalid: int = 0
    last_invalid: str = ""


_TRIPPED = (State.TRIPPED, State.ESTOP)


@dataclass(frozen=True)
class View:
    """A consistent copy of the face's state at one instant (monotonic s)."""

    now_s: float
    slots: dict[str, SourceSlot]
    totals: dict[str, int]
    histogram: tuple[tuple[float, int], ...] | None
    histogram_count: int | None
    frames: int
    unknown: int
    invalid: int
    can_errors: CanErrorCounts = field(default_factory=CanErrorCounts)
    """The error frames the face's own socket received (the same controller's reports)."""
    load: LoadTotals = field(default_factory=LoadTotals)
    """Bits of every frame the face received (it has no id filter: the whole bus)."""
    histogram_sum_us: int | None = None
    """The lateness histogram's sum since the gateway started, us (GATEWAY_DIAG page 3)."""


@dataclass
class FaceState:
    """The face's knowledge, fed frame by frame from the bus listener thread.

    Args:
        cfg: the configuration (loop rate bounds the counters; staleness thresholds).
        codecs: the configuration's codecs.
        clock: monotonic clock in s (injectable for tests).
    """

    cfg: GatewayConfig
    codecs: Codecs
    clock: Callable[[], float] = time.monotonic
    wall_clock: Callable[[], float] = time.time
    slots: dict[str, SourceSlot] = field(default_factory=dict)
    events: deque[FaceEvent] = field(default_factory=lambda: deque(maxlen=1000))
    frames: int = 0
    unknown: int = 0
    invalid: int = 0
    can_errors: CanErrorCounts = field(default_factory=CanErrorCounts)

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self.load = LoadCounter()
        self._event_cv = threading.Condition(self._lock)
        self._events_seen = 0
        rate = self.cfg.loop.rate_hz * 1.5
        self._unwrap: dict[str, Unwrapper] = {
            "loop_overruns": Unwrapper(STATUS2_MODULUS, rate),
            "loop_ticks": Unwrapper(STATUS2_MODULUS, rate),
            "rx_drops": Unwrapper(RX_DROPS_MODULUS, 1e6),
            "recorder_drops": Unwrapper(RECORDER_DROPS_MODULUS, 1e6),
            "trips": Unwrapper(TRIPS_MODULUS, rate),
            "alarm_events": Unwrapper(ALARMS_MODULUS, rate),
        }
        self._hist = [Unwrapper(HISTOGRAM_MODULUS, rate) for _ in LATENESS_BUCKETS_MS]
        self._hist_count = Unwrapper(HISTOGRAM_MODULUS, rate)
        # The lateness sum (us) grows by at most about 1 s per s: the loop skips missed ticks.
        self._hist_sum = Unwrapper(LATENESS_SUM_MODULUS, LATENESS_SUM_MAX_US_PER_S)
        self._hist_values: tuple[int, ...] | None = None
        self._hist_total: int | None = None
        self._hist_sum_total: int | None = None
        self._gw: tuple[State, TripCode] | None = None
        self.limits = source_limits(self.cfg, self.codecs)

    # -- feeding -------------------------------------------------------------------------------

    def ingest(self, msg: can.Message) -> None:
        """One frame from the bus. Never raises on its content."""
        now = self.clock()
        wall = self.wall_clock()
        if msg.is_error_frame:
            frame = can_errors.decode_message(msg)
            with self._lock:
                self.frames += 1
                self.can_errors = can_errors.fold(self.can_errors, frame)
            return
        self.load.add(msg)
        device, reading = self.codecs.decode(msg)
        name: str = device.value
        if name == "gateway_status" and isinstance(reading, GatewayStatus2):
            name = "gateway_status2"
        elif name == "gateway_diag":
            name = {
                DiagTiming: "diag_timing",
                DiagHistogram: "diag_histogram",
                DiagCounters: "diag_counters",
                DiagLatenessSum: "diag_lateness_sum",
            }.get(type(reading), "diag_timing")
        with self._lock:
            self.frames += 1
            if name == "unknown":
                self.unknown += 1
                return
            slot = self.slots.setdefault(name, SourceSlot())
            if isinstance(reading, Invalid):
                self.invalid += 1
                slot.invalid += 1
                slot.last_invalid = reading.reason
                return
            slot.reading = reading
            slot.rx_monotonic_s = now
            slot.rx_wall_s = wall
            slot.frames += 1
            self._fold(name, reading, now, wall)

    def _fold(self, name: str, r: Any, now: float, wall: float) -> None:
        if isinstance(r, GatewayStatus2):
            self._unwrap["loop_overruns"].update(r.overrun_count, now)
            self._unwrap["loop_ticks"].update(r.tick_counter, now)
        elif isinstance(r, DiagCounters):
            self._unwrap["rx_drops"].update(r.rx_drops, now)
            self._unwrap["recorder_drops"].update(r.recorder_drops, now)
            self._unwrap["trips"].update(r.trips, now)
            self._unwrap["alarm_events"].update(r.alarm_events, now)
        elif isinstance(r, DiagHistogram):
            self._hist_values = tuple(
                u.update(v, now) for u, v in zip(self._hist, r.buckets, strict=True)
            )
            self._hist_total = self._hist_count.update(r.count, now)
        elif isinstance(r, DiagLatenessSum):
            self._hist_sum_total = self._hist_sum.update(r.sum_us, now)
        elif isinstance(r, GatewayStatus):
            self._status_events(r, wall)
        del name

    def _status_events(self, r: GatewayStatus, wall: float) -> None:
        try:
            state = State(r.state)
            code = TripCode(r.trip_code)
        except ValueError:
            return
        prev = self._gw
        self._gw = (state, code)
        if prev is None:
            if state in _TRIPPED:  # the face starts while the gateway is tripped: say so
                self._event("trip", code, state, state, wall)
            return
        pstate, pcode = prev
        tripped_now = state in _TRIPPED and (pstate not in _TRIPPED or code != pcode)
        if tripped_now and code != TripCode.NONE:
            self._event("trip", code, state, pstate, wall)
        elif tripped_now:
            self._event("trip", TripCode.EMERGENCY_STOP, state, pstate, wall)
        elif pstate in _TRIPPED and state not in _TRIPPED:
            self._event("reset", pcode, state, pstate, wall)

    def _event(self, kind: str, code: TripCode, state: State, previous: State, wall: float) -> None:
        if kind == "trip":
            message = f"gateway tripped: {code.name} ({previous.name} -> {state.name})"
        else:
            message = f"gateway reset: {code.name} cleared ({previous.name} -> {state.name})"
        self.events.append(FaceEvent(kind, code, state, previous, wall, message))
        self._events_seen += 1
        self._event_cv.notify_all()

    # -- reading -------------------------------------------------------------------------------

    def quality(self, source: str, slot: SourceSlot | None, now_s: float) -> Quality:
        """The quality of a source's value at ``now_s`` (monotonic s)."""
        if slot is None or slot.reading is None:
            return Quality.BAD
        age = now_s - slot.rx_monotonic_s
        stale_s, bad_s = self.limits[source]
        if age > bad_s:
            return Quality.BAD
        if age > stale_s:
            return Quality.UNCERTAIN
        return Quality.GOOD

    def view(self) -> View:
        """A consistent copy of everything (cheap: a few dozen small objects)."""
        now = self.clock()
        with self._lock:
            slots = {
                k: SourceSlot(
                    s.reading, s.rx_monotonic_s, s.rx_wall_s, s.frames, s.invalid, s.last_invalid
                )
                for k, s in self.slots.items()
            }
            totals = {k: u.total for k, u in self._unwrap.items() if u.total is not None}
            hist = (
                None
                if self._hist_values is None
                else tuple(zip(LATENESS_BUCKETS_MS, self._hist_values, strict=True))
            )
            return View(
                now,
                slots,
                totals,
                hist,
                self._hist_total,
                self.frames,
                self.unknown,
                self.invalid,
                self.can_errors,
                self.load.totals(now),
                self._hist_sum_total,
            )

    def events_since(self, seen: int) -> tuple[int, list[FaceEvent]]:
        """Events after the first ``seen`` ones: ``(new seen count, events)``."""
        with self._lock:
            n = self._events_seen
            fresh = min(n - seen, len(self.events))
            return n, list(self.events)[len(self.events) - fresh :] if fresh > 0 else []


SOURCE_MESSAGES: dict[str, str] = {
    "encoder": "ENCODER_TPDO1",
    "loadcell": "LOADCELL_TPDO1",
    "valve": "VALVE_TPDO1",
    "valve_command": "VALVE_RPDO1",
    "plc": "PLC_COMMAND",
    "gateway_status": "GATEWAY_STATUS",
    "gateway_status2": "GATEWAY_STATUS2",
    "diag_timing": "GATEWAY_DIAG",
    "diag_histogram": "GATEWAY_DIAG",
    "diag_counters": "GATEWAY_DIAG",
    "diag_lateness_sum": "GATEWAY_DIAG",
    **{f"heartbeat.{n}": f"{n.upper()}_HEARTBEAT" for n in HEARTBEAT_SOURCES},
}
"""The DBC message behind each source."""

STALE_PERIODS = 3.0
"""A source is stale after this many of its DBC cycle times, if that is longer than
``face.stale_after_s`` (the diagnostic frame comes once a second)."""

BAD_PERIODS = 5.0
"""... and has no communication after this many, if longer than
``face.no_communication_after_s``."""


def source_limits(cfg: GatewayConfig, codecs: Codecs) -> dict[str, tuple[float, float]]:
    """(stale after, no communication after) per source, in s: the configured thresholds,
    stretched for sources whose DBC cycle time (GenMsgCycleTime) is long."""
    out: dict[str, tuple[float, float]] = {}
    for source, message in SOURCE_MESSAGES.items():
        cycle_ms = codecs.db.get_message_by_name(message).cycle_time or 0
        period = cycle_ms / 1000.0
        if source == "valve_command":
            period = 1.0 / cfg.loop.rate_hz  # sent once per loop tick
        out[source] = (
            max(cfg.face.stale_after_s, STALE_PERIODS * period),
            max(cfg.face.no_communication_after_s, BAD_PERIODS * period),
        )
    return out


_READING_TYPES: dict[str, type] = {
    "encoder": EncoderReading,
    "loadcell": LoadCellReading,
    "valve": ValveStatus,
    "valve_command": ValveCommand,
    "plc": PlcCommand,
    "gateway_status": GatewayStatus,
    "gateway_status2": GatewayStatus2,
    "diag_timing": DiagTiming,
    "diag_histogram": DiagHistogram,
    "diag_counters": DiagCounters,
    "diag_lateness_sum": DiagLatenessSum,
    **{f"heartbeat.{n}": Heartbeat for n in HEARTBEAT_SOURCES},
}
"""The reading type each source holds."""
