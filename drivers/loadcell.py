"""Belt-scale load-cell transmitter codec (CiA 404 style TPDO1)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import can
import cantools.database

from drivers.common import FrameCodec, Invalid

MESSAGE = "LOADCELL_TPDO1"


@dataclass(frozen=True, slots=True)
class LoadCellReading:
    """One belt-scale sample.

    Attributes:
        timestamp_s: frame timestamp, in s.
        mass_flow_t_h: reclaiming rate measured at the load cell, in t/h.
        belt_load_kg_m: belt load, in kg/m.
        overload: the load cell is saturated.
        sensor_fault: sensor or excitation fault.
        calibrating: tare/span calibration in progress.
        belt_speed_m_s: belt speed at the scale, in m/s, as the belt-scale integrator
            measures it (it integrates rate = load x speed); NaN = not reported.
        speed_fault: the integrator flags its speed sensor as failed (speed not valid).
    """

    timestamp_s: float
    mass_flow_t_h: float
    belt_load_kg_m: float
    overload: bool = False
    sensor_fault: bool = False
    calibrating: bool = False
    belt_speed_m_s: float = math.nan
    speed_fault: bool = False

    @property
    def speed_valid(self) -> bool:
        """The belt speed is reported, finite, >= 0 and not flagged faulty."""
        v = self.belt_speed_m_s
        return not self.speed_fault and math.isfinite(v) and v >= 0.0


class LoadCellCodec:
    """Pure codec of the belt-scale transmitter's TPDO1."""

    def __init__(self, db: cantools.database.can.Database, node_id: int) -> None:
        self._frame = FrameCodec(db, MESSAGE, node_id)
        self._frame.require_signals(
            "MassFlow",
            "BeltLoad",
            "Overload",
            "SensorFault",
            "Calibrating",
            "SpeedFault",
            "BeltSpeed",
        )
        self.frame_id = self._frame.frame_id

    def decode(self, msg: can.Message) -> LoadCellReading | Invalid:
        """Decode a TPDO1 frame; never raises."""
        v = self._frame.decode_values(msg)
        if isinstance(v, Invalid):
            return v
        return LoadCellReading(
            timestamp_s=float(msg.timestamp),
            mass_flow_t_h=v["MassFlow"],
            belt_load_kg_m=v["BeltLoad"],
            overload=bool(v["Overload"]),
            sensor_fault=bool(v["SensorFault"]),
            calibrating=bool(v["Calibrating"]),
            belt_speed_m_s=v["BeltSpeed"],
            speed_fault=bool(v["SpeedFault"]),
        )

    def encode(self, reading: LoadCellReading) -> can.Message:
        """Encode a reading. Raises DriverError out of range.

        A speed that is not reported (NaN) goes out as 0 m/s with SpeedFault set.
        """
        speed = reading.belt_speed_m_s
        reported = math.isfinite(speed)
        return self._frame.encode_values(
            {
                "MassFlow": reading.mass_flow_t_h,
                "BeltLoad": reading.belt_load_kg_m,
                "Overload": reading.overload,
                "SensorFault": reading.sensor_fault,
                "Calibrating": reading.calibrating,
                "SpeedFault": reading.speed_fault or not reported,
                "BeltSpeed": speed if reported else 0.0,
            },
            reading.timestamp_s,
        )
