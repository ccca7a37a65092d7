"""Parameters of the simulated reclaimer (section ``sim:`` of the config, ``GatewayConfig.sim``).

Every sub-model is frozen with ``extra="forbid"``; units are part of every field name and every
field has a description and bounds. The defaults are *the* simulated reclaimer: a 50 m boom
whose hydraulic slew drive, identified the way the paper did (15 Hz, ARX of Eq 7), gives back
the paper's Eq 28 (see :mod:`gateway.sim.hydraulics` for the derivation of the numbers).

The sim's geometry, pile and delay are the *true* plant; they default to the controller's
nominal ``plant:`` values but may differ from them on purpose (e.g. ``belt.delay_s``).
"""

from __future__ import annotations

import itertools
from enum import StrEnum
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Section(BaseModel):
    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )


class HydraulicsConfig(_Section):
    """Valve-controlled hydraulic slew drive (paper Eqs 1-3 plus the spool lag).

    Displacement, inertia and friction are referred to the boom (slew) axis, i.e. they include
    the gear ratio between the motors and the slew ring. The defaults are derived in
    :mod:`gateway.sim.hydraulics` so that the paper's identification procedure (15 Hz ARX,
    Eq 7) applied to the simulator returns Eq 28.
    """

    supply_pressure_pa: float = Field(
        20.0e6, ge=1.0e6, le=40.0e6, description="supply pressure p_s, in Pa"
    )
    valve_rated_current_ma: float = Field(
        10.0,
        gt=0.5,
        le=32.0,
        description="coil current at full spool stroke (the spool saturates beyond), in mA",
    )
    valve_flow_gain_m3_s_per_ma_sqrt_pa: float = Field(
        1.29e-6,
        gt=0.0,
        le=1.0e-3,
        description="orifice coefficient per mA of spool opening, kf, in m^3/s per mA per "
        "sqrt(Pa): Q = kf * i * sqrt(dp)",
    )
    valve_null_opening_ma: float = Field(
        0.1,
        ge=0.0,
        le=2.0,
        description="null (underlap) opening of every metering edge as an equivalent current, "
        "in mA; the source of the zero-current null leak that brakes the boom",
    )
    orifice_transition_pressure_pa: float = Field(
        2.0e5,
        gt=1.0e3,
        le=2.0e6,
        description="pressure drop below which an orifice turns laminar (smooths sqrt), in Pa",
    )
    motor_leakage_resistance_pa_s_m3: float = Field(
        6.0e10,
        ge=1.0e8,
        le=1.0e16,
        description="leakage (motor) resistance R_e of each side to drain, in Pa s/m^3",
    )
    flow_capacitance_m3_pa: float = Field(
        3.30e-11,
        gt=1.0e-15,
        le=1.0e-7,
        description="flow capacitance mu of each side (volume / bulk modulus), in m^3/Pa",
    )
    motor_displacement_m3_rad: float = Field(
        1.3,
        gt=1.0e-5,
        le=100.0,
        description="motor displacement per radian of boom slew D_m (incl. gear ratio), m^3/rad",
    )
    boom_inertia_kg_m2: float = Field(
        1.0e8, gt=1.0e3, le=1.0e11, description="boom inertia J_b about the slew axis, in kg m^2"
    )
    viscous_friction_n_m_s_rad: float = Field(
        3.15e8,
        ge=0.0,
        le=1.0e12,
        description="viscous friction B_v of slew bearing and gears, in N m s/rad",
    )
    external_load_torque_n_m: float = Field(
        0.0,
        ge=-1.0e8,
        le=1.0e8,
        description="constant external torque T_L (wind, slope); positive opposes +omega, N m",
    )
    spool_time_constant_s: float = Field(
        0.01, ge=1.0e-4, le=0.5, description="first-order lag from coil current to spool, in s"
    )


class GeometryConfig(_Section):
    """True geometry of the machine (defaults equal the controller's nominal plant)."""

    boom_length_m: float = Field(50.0, gt=5.0, le=150.0, description="boom length L, in m")
    advance_m: float = Field(
        0.5, gt=0.0, le=5.0, description="travel advance d1 at each slew reversal, in m"
    )
    arc_min_deg: float = Field(
        -60.0, ge=-170.0, le=170.0, description="hard mechanical slew stop, low side, in deg"
    )
    arc_max_deg: float = Field(
        60.0, ge=-170.0, le=170.0, description="hard mechanical slew stop, high side, in deg"
    )
    initial_angle_deg: float = Field(
        0.0, ge=-170.0, le=170.0, description="slew angle at start (at rest), in deg"
    )
    initial_travel_m: float = Field(
        0.0, ge=0.0, le=10_000.0, description="travel position along the pile at start, in m"
    )
    reversal_speed_deg_s: float = Field(
        0.02,
        gt=0.0,
        le=1.0,
        description="|slew speed| against the pass direction that counts as a reversal (the "
        "travel drive then advances by d1), in deg/s",
    )

    @model_validator(mode="after")
    def _arc(self) -> GeometryConfig:
        if self.arc_max_deg - self.arc_min_deg < 10.0:
            raise ValueError("sim.geometry.arc_max_deg: must exceed arc_min_deg by >= 10 deg")
        if not self.arc_min_deg <= self.initial_angle_deg <= self.arc_max_deg:
            raise ValueError("sim.geometry.initial_angle_deg: must lie inside the hard stops")
        if self.advance_m >= self.boom_length_m:
            raise ValueError("sim.geometry.advance_m: must be < boom_length_m")
        return self


ProfilePoint = tuple[
    Annotated[float, Field(ge=0.0, le=10_000.0)], Annotated[float, Field(gt=0.0, le=10.0)]
]
"""(travel position in m, relative factor): a breakpoint of a piecewise-linear profile."""


SpeedPoint = tuple[
    Annotated[float, Field(ge=0.0, le=1e6)], Annotated[float, Field(ge=0.05, le=4.0)]
]
"""(simulated time in s, factor of the nominal belt speed): a breakpoint of the speed schedule."""


class PileConfig(_Section):
    """The stockpile: density and bench height along the pile, cutting resistance.

    A property is ``nominal * profile(travel) * (1 + variation * field(travel, arc))`` where
    ``profile`` interpolates the breakpoints (constant 1 when empty, held beyond the ends) and
    ``field`` is a seeded smooth random field of unit variance with the given correlation
    lengths along the travel and along the slew arc (arc length L * theta).
    """

    density_t_m3: float = Field(
        2.2, gt=0.1, le=8.0, description="nominal bulk density rho of the material, in t/m^3"
    )
    density_profile: tuple[ProfilePoint, ...] = Field(
        (), max_length=256, description="breakpoints (travel m, factor) of the density profile"
    )
    density_variation_rel: float = Field(
        0.03, ge=0.0, le=0.3, description="relative std of the random density variation"
    )
    bench_height_m: float = Field(
        2.5, gt=0.0, le=20.0, description="nominal bench height h' of one cut, in m"
    )
    bench_height_profile: tuple[ProfilePoint, ...] = Field(
        (), max_length=256, description="breakpoints (travel m, factor) of the bench height"
    )
    bench_height_variation_rel: float = Field(
        0.03, ge=0.0, le=0.3, description="relative std of the random bench-height variation"
    )
    correlation_travel_m: float = Field(
        5.0, gt=0.01, le=1000.0, description="correlation length of the variation along travel, m"
    )
    correlation_arc_m: float = Field(
        15.0, gt=0.01, le=1000.0, description="correlation length of the variation along the arc, m"
    )
    random_modes: int = Field(
        16, ge=1, le=256, description="number of random Fourier modes of each random field"
    )
    cutting_resistance_pa: float = Field(
        3.0e4,
        ge=0.0,
        le=1.0e6,
        description="slewing force per m^2 of cut cross-section (h' * delta) at the wheel, in Pa",
    )
    cutting_smoothing_deg_s: float = Field(
        0.01,
        gt=1.0e-5,
        le=1.0,
        description="speed over which the Coulomb-like cutting force changes sign, in deg/s",
    )

    @model_validator(mode="after")
    def _profiles(self) -> PileConfig:
        for name in ("density_profile", "bench_height_profile"):
            xs = [pt[0] for pt in getattr(self, name)]
            if any(b <= a for a, b in itertools.pairwise(xs)):
                raise ValueError(f"sim.pile.{name}: travel positions must increase strictly")
        return self


class BeltConfig(_Section):
    """Conveyor from the bucket wheel to the belt scale."""

    delay_s: float = Field(
        7.8,
        gt=0.0,
        le=60.0,
        description="true transport delay cut -> load cell, in s (may differ from plant.delay_s)",
    )
    max_delay_s: float = Field(
        30.0,
        gt=0.0,
        le=120.0,
        description="longest delay the belt buffer holds (delay faults are limited to it), in s",
    )
    spreading_time_constant_s: float = Field(
        0.5, ge=0.0, le=10.0, description="first-order spreading lag of the material, in s"
    )
    belt_speed_m_s: float = Field(
        4.0,
        gt=0.1,
        le=15.0,
        description="nominal belt speed, in m/s; the belt length is delay_s x this speed",
    )
    speed_profile: tuple[SpeedPoint, ...] = Field(
        (),
        max_length=256,
        description="breakpoints (time s, factor of belt_speed_m_s) of the belt-speed schedule, "
        "linear between points, held before the first and after the last; two points at one "
        "time make a step (the sinter plant's demand slows or speeds the belt)",
    )
    speed_drift_rel: float = Field(
        0.0,
        ge=0.0,
        le=0.5,
        description="amplitude of a slow sinusoidal drift of the belt speed, relative to "
        "belt_speed_m_s (multiplies the schedule)",
    )
    speed_drift_period_s: float = Field(
        600.0, gt=1.0, le=1e6, description="period of the belt-speed drift, in s"
    )

    @model_validator(mode="after")
    def _fits(self) -> BeltConfig:
        if self.delay_s > self.max_delay_s:
            raise ValueError("sim.belt.delay_s: must be <= sim.belt.max_delay_s")
        ts = [pt[0] for pt in self.speed_profile]
        if any(b < a for a, b in itertools.pairwise(ts)):
            raise ValueError("sim.belt.speed_profile: times must not decrease")
        for a, b, c in zip(ts, ts[1:], ts[2:], strict=False):
            if a == b == c:
                raise ValueError("sim.belt.speed_profile: at most two points at one time")
        slowest = min((pt[1] for pt in self.speed_profile), default=1.0)
        slowest *= 1.0 - self.speed_drift_rel
        if self.delay_s / slowest > self.max_delay_s:
            raise ValueError(
                f"sim.belt: the slowest belt ({slowest:.3g} x belt_speed_m_s) makes the delay "
                f"{self.delay_s / slowest:.3g} s, beyond max_delay_s {self.max_delay_s:g} s"
            )
        return self


class LoadCellConfig(_Section):
    """Belt-scale transmitter."""

    filter_time_constant_s: float = Field(
        0.2, ge=0.0, le=10.0, description="first-order filter of the transmitter, in s"
    )
    noise_std_t_h: float = Field(
        10.0, ge=0.0, le=1000.0, description="std of the white noise on the output, in t/h"
    )
    quantum_t_h: float = Field(
        1.0, ge=0.0, le=100.0, description="output resolution (0 = none), in t/h"
    )
    range_max_t_h: float = Field(
        10_000.0,
        gt=0.0,
        le=30_000.0,
        description="measurement range; above it the output saturates and Overload is set, t/h",
    )
    zero_offset_t_h: float = Field(
        0.0, ge=-500.0, le=500.0, description="zero offset (drift) of the output, in t/h"
    )


class EncoderConfig(_Section):
    """Slew absolute encoder."""

    counts_per_turn: int = Field(
        1 << 18,
        ge=1 << 10,
        le=1 << 28,
        description="resolution in counts per revolution (position and speed are quantised)",
    )


class ValveAmpConfig(_Section):
    """Servo-valve current amplifier."""

    current_limit_ma: float = Field(
        10.0, gt=0.0, le=32.0, description="magnitude limit of the coil current, in mA"
    )
    current_loop_time_constant_s: float = Field(
        0.002, ge=0.0, le=0.2, description="first-order lag of the current loop, in s"
    )
    watchdog_timeout_s: float = Field(
        0.1,
        gt=0.0,
        le=10.0,
        description="no command frame for this long -> null current and disabled, in s",
    )
    watchdog_latches_fault: bool = Field(
        False,
        description="a watchdog expiry latches a fault (needs FaultReset) instead of "
        "merely disabling",
    )
    e2e_max_delta_counter: int = Field(
        2,
        ge=1,
        le=7,
        description="largest accepted alive-counter increment of the valve command (1 = no "
        "lost frame allowed); a repeat or a larger jump is an E2E error",
    )
    e2e_errors_fault: int = Field(
        3,
        ge=1,
        le=1000,
        description="E2E errors on the valve command (CRC, repeated or skipped counter) within "
        "e2e_error_window_s that latch an amplifier fault (null current until FaultReset)",
    )
    e2e_error_window_s: float = Field(
        1.0, gt=0.0, le=60.0, description="window over which E2E errors are counted, in s"
    )


class DeviceRatesConfig(_Section):
    """Transmit rates of the simulated CAN devices."""

    encoder_rate_hz: float = Field(100.0, gt=0.0, le=1000.0, description="encoder TPDO1, Hz")
    loadcell_rate_hz: float = Field(20.0, gt=0.0, le=1000.0, description="load-cell TPDO1, Hz")
    valve_status_rate_hz: float = Field(
        50.0, gt=0.0, le=1000.0, description="valve-amplifier status TPDO1, Hz"
    )
    heartbeat_rate_hz: float = Field(
        5.0, gt=0.0, le=100.0, description="heartbeat of every simulated node, Hz"
    )
    send_bootup: bool = Field(True, description="send a boot-up heartbeat (state 0) at start")


class PanelMode(StrEnum):
    """Mode requested by the simulated PLC / operator panel."""

    STOP = "stop"
    AUTO = "auto"
    MANUAL = "manual"


SetpointStep = tuple[
    Annotated[float, Field(ge=0.0, le=1.0e7)], Annotated[float, Field(ge=0.0, le=12_000.0)]
]
"""(simulated time in s, rate set-point in t/h) from which the panel requests that set-point."""


class PanelConfig(_Section):
    """Simulated PLC / operator panel: a set-point source for demos (not part of the plant)."""

    enabled: bool = Field(True, description="send the PLC command frame and PLC heartbeat")
    mode: PanelMode = Field(PanelMode.AUTO, description="requested mode: stop, auto or manual")
    setpoint_t_h: float = Field(
        2000.0, ge=0.0, le=12_000.0, description="rate set-point at start, in t/h"
    )
    manual_current_ma: float = Field(
        0.0, ge=-32.0, le=32.0, description="valve current requested in manual mode, in mA"
    )
    setpoint_schedule: tuple[SetpointStep, ...] = Field(
        (), max_length=1024, description="set-point steps (time s, set-point t/h) in order"
    )
    command_rate_hz: float = Field(10.0, gt=0.0, le=1000.0, description="PLC command frame, Hz")

    @model_validator(mode="after")
    def _ordered(self) -> PanelConfig:
        ts = [t for t, _ in self.setpoint_schedule]
        if any(b < a for a, b in itertools.pairwise(ts)):
            raise ValueError("sim.panel.setpoint_schedule: times must not decrease")
        return self


class SimConfig(_Section):
    """The simulated reclaimer (``sim:``): plant physics, sensors, CAN devices and panel."""

    seed: int = Field(1, ge=0, le=2**63 - 1, description="seed of every random draw (pile, noise)")
    physics_step_s: float = Field(
        0.001,
        ge=1.0e-5,
        le=0.001,
        description="fixed RK4 step of the physics, in s (>= 10x the fastest bus rate)",
    )
    realtime_tick_s: float = Field(
        0.002,
        ge=1.0e-4,
        le=0.05,
        description="wall-clock pacing period of `reclaimer-gateway sim`, in s",
    )
    hydraulics: HydraulicsConfig = Field(
        default_factory=HydraulicsConfig, description="hydraulic slew drive"
    )
    geometry: GeometryConfig = Field(
        default_factory=GeometryConfig, description="true machine geometry and hard stops"
    )
    pile: PileConfig = Field(default_factory=PileConfig, description="stockpile")
    belt: BeltConfig = Field(default_factory=BeltConfig, description="conveyor belt")
    loadcell: LoadCellConfig = Field(
        default_factory=LoadCellConfig, description="belt-scale transmitter"
    )
    encoder: EncoderConfig = Field(default_factory=EncoderConfig, description="slew encoder")
    valve_amp: ValveAmpConfig = Field(
        default_factory=ValveAmpConfig, description="servo-valve amplifier"
    )
    devices: DeviceRatesConfig = Field(
        default_factory=DeviceRatesConfig, description="CAN transmit rates"
    )
    panel: PanelConfig = Field(
        default_factory=PanelConfig, description="simulated PLC / operator panel"
    )

    @model_validator(mode="after")
    def _step_fast_enough(self) -> SimConfig:
        d = self.devices
        fastest = max(d.encoder_rate_hz, d.loadcell_rate_hz, d.valve_status_rate_hz)
        if self.physics_step_s * fastest * 10.0 > 1.0 + 1e-9:
            raise ValueError(
                f"sim.physics_step_s: must be <= 1/(10 x the fastest device rate, "
                f"{fastest:g} Hz) = {0.1 / fastest:g} s"
            )
        return self


__all__ = [
    "BeltConfig",
    "DeviceRatesConfig",
    "EncoderConfig",
    "GeometryConfig",
    "HydraulicsConfig",
    "LoadCellConfig",
    "PanelConfig",
    "PanelMode",
    "PileConfig",
    "SimConfig",
    "ValveAmpConfig",
]
