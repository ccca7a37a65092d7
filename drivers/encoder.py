"""Slew encoder codec (CiA 406 style TPDO1: position int32 counts, speed int32 counts/s)."""

from __future__ import annotations

from dataclasses import dataclass

import can
import cantools.database

from drivers.common import FrameCodec, Invalid

MESSAGE = "ENCODER_TPDO1"


@dataclass(frozen=True, slots=True)
class EncoderReading:
    """One encoder sample.

    Attributes:
        timestamp_s: frame timestamp, in s.
        angle_deg: boom slew angle, in deg (0 on the pile axis).
        speed_deg_s: slew speed, in deg/s (signed).
    """

    timestamp_s: float
    angle_deg: float
    speed_deg_s: float


class EncoderCodec:
    """Pure codec of the slew encoder's TPDO1.

    Args:
        db: the DBC database.
        node_id: the encoder's CANopen node id.
        counts_per_turn: encoder resolution, counts per revolution.
    """

    def __init__(
        self, db: cantools.database.can.Database, node_id: int, counts_per_turn: int
    ) -> None:
        self._frame = FrameCodec(db, MESSAGE, node_id)
        self._frame.require_signals("Position", "Speed")
        self.frame_id = self._frame.frame_id
        self.counts_per_turn = counts_per_turn
        self._deg_per_count = 360.0 / counts_per_turn

    def decode(self, msg: can.Message) -> EncoderReading | Invalid:
        """Decode a TPDO1 frame; never raises."""
        v = self._frame.decode_values(msg)
        if isinstance(v, Invalid):
            return v
        return EncoderReading(
            timestamp_s=float(msg.timestamp),
            angle_deg=v["Position"] * self._deg_per_count,
            speed_deg_s=v["Speed"] * self._deg_per_count,
        )

    def encode(self, reading: EncoderReading) -> can.Message:
        """Encode a reading (quantised to whole counts). Raises DriverError out of range."""
        return self._frame.encode_values(
            {
                "Position": round(reading.angle_deg / self._deg_per_count),
                "Speed": round(reading.speed_deg_s / self._deg_per_count),
            },
            reading.timestamp_s,
        )
