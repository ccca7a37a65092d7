"""Sensor models: the slew encoder and the belt-scale load cell.

* Encoder: position and speed taken from the true state and quantised to whole counts
  (``counts_per_turn``), as the CANopen encoder transmits them.
* Load cell: the rate arriving at the scale goes through the transmitter's first-order filter
  (advanced every physics step); each sample adds white noise and a zero offset, is quantised
  to the output resolution and saturates at the measurement range (setting Overload).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gateway.sim.config import EncoderConfig, LoadCellConfig

RAD_TO_DEG = 180.0 / math.pi


@dataclass(frozen=True, slots=True)
class EncoderSample:
    """One encoder measurement.

    Attributes:
        timestamp_s: simulated time of the sample, s.
        position_counts: quantised position, counts.
        speed_counts_s: quantised speed, counts/s.
        angle_deg: the position in deg (position_counts * 360 / counts_per_turn).
        speed_deg_s: the speed in deg/s.
    """

    timestamp_s: float
    position_counts: int
    speed_counts_s: int
    angle_deg: float
    speed_deg_s: float


@dataclass(frozen=True, slots=True)
class LoadCellSample:
    """One load-cell measurement.

    Attributes:
        timestamp_s: simulated time of the sample, s.
        mass_flow_t_h: measured rate, t/h.
        belt_load_kg_m: belt load (rate / belt speed), kg/m.
        overload: the measurement saturated at the range.
        sensor_fault: sensor fault flag (set by fault injection).
        calibrating: calibration flag (always False here).
        belt_speed_m_s: belt speed the integrator measures, m/s (NaN: none).
        speed_fault: speed-sensor fault flag (set by fault injection).
    """

    timestamp_s: float
    mass_flow_t_h: float
    belt_load_kg_m: float
    overload: bool = False
    sensor_fault: bool = False
    calibrating: bool = False
    belt_speed_m_s: float = math.nan
    speed_fault: bool = False


class Encoder:
    """Quantising slew encoder.

    Args:
        cfg: the encoder section.
    """

    def __init__(self, cfg: EncoderConfig) -> None:
        self.counts_per_turn = cfg.counts_per_turn
        self._counts_per_rad = cfg.counts_per_turn / (2.0 * math.pi)
        self._deg_per_count = 360.0 / cfg.counts_per_turn

    def sample(self, t_s: float, theta_rad: float, omega_rad_s: float) -> EncoderSample:
        """Measure the true angle ``theta_rad`` (rad) and speed ``omega_rad_s`` (rad/s)."""
        pos = math.floor(theta_rad * self._counts_per_rad + 0.5)
        spd = math.floor(omega_rad_s * self._counts_per_rad + 0.5)
        return EncoderSample(
            timestamp_s=t_s,
            position_counts=pos,
            speed_counts_s=spd,
            angle_deg=pos * self._deg_per_count,
            speed_deg_s=spd * self._deg_per_count,
        )


class LoadCell:
    """Belt-scale transmitter: filter, noise, offset, quantisation, range.

    Args:
        cfg: the load-cell section.
        step_s: physics step at which :meth:`advance` is called, s.
        belt_speed_m_s: nominal belt speed for the belt load, m/s (a sample may give the
            speed of its moment).
    """

    def __init__(self, cfg: LoadCellConfig, step_s: float, belt_speed_m_s: float) -> None:
        self.cfg = cfg
        tau = cfg.filter_time_constant_s
        self._alpha = 1.0 - math.exp(-step_s / tau) if tau > 0.0 else 1.0
        self._kg_m_per_t_h = 1000.0 / 3600.0 / belt_speed_m_s
        self.filtered_t_h = 0.0
        """Transmitter filter output before noise and quantisation, t/h."""

    def advance(self, rate_at_scale_t_h: float) -> None:
        """Advance the transmitter filter one physics step with the rate at the scale (t/h)."""
        self.filtered_t_h += self._alpha * (rate_at_scale_t_h - self.filtered_t_h)

    def sample(
        self,
        t_s: float,
        rng: np.random.Generator,
        extra_noise_std_t_h: float = 0.0,
        belt_speed_m_s: float | None = None,
    ) -> LoadCellSample:
        """One output sample at time ``t_s`` (s); noise drawn from ``rng`` (std in t/h).

        ``belt_speed_m_s`` (m/s) is the belt speed now (default: the nominal one); the belt
        load is rate / speed and the speed is reported with the sample."""
        c = self.cfg
        value = self.filtered_t_h + c.zero_offset_t_h
        std = math.hypot(c.noise_std_t_h, extra_noise_std_t_h)
        if std > 0.0:
            value += float(rng.normal(0.0, std))
        if c.quantum_t_h > 0.0:
            value = math.floor(value / c.quantum_t_h + 0.5) * c.quantum_t_h
        overload = value > c.range_max_t_h
        if overload:
            value = c.range_max_t_h
        if belt_speed_m_s is None:
            kg_m_per_t_h, speed = self._kg_m_per_t_h, 1000.0 / 3600.0 / self._kg_m_per_t_h
        else:
            speed = belt_speed_m_s
            kg_m_per_t_h = 1000.0 / 3600.0 / speed if speed > 0.0 else 0.0
        return LoadCellSample(
            timestamp_s=t_s,
            mass_flow_t_h=value,
            belt_load_kg_m=min(max(value, 0.0) * kg_m_per_t_h, 6000.0),
            overload=overload,
            belt_speed_m_s=speed,
        )
