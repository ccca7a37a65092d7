"""The simulated reclaimer, stepped in simulated time.

:class:`SimulatedReclaimer` couples the amplifier (:mod:`~gateway.sim.valve_amp`), the
hydraulic slew drive (:mod:`~gateway.sim.hydraulics`), the pile and travel drive
(:mod:`~gateway.sim.pile`), the belt (:mod:`~gateway.sim.belt`) and the sensors
(:mod:`~gateway.sim.sensors`). It never sleeps and never reads a clock: time advances only by
:meth:`~SimulatedReclaimer.step` / :meth:`~SimulatedReclaimer.advance_to`, in whole physics
steps (time = step count x step, so there is no accumulated rounding). Every random draw comes
from numpy Generators seeded from ``cfg.seed`` (one stream for the pile, one for sensor noise,
one for fault noise), so a run is bit-for-bit reproducible for a seed and a command sequence.

One physics step of length h from t to t + h:

1. one-shot plant faults due at t are applied (amplifier fault, delay change, density step);
2. the drive is integrated (RK4) with the coil current at t held and the cutting torque of the
   pile at the current angle;
3. the amplifier's current loop and watchdog advance to t + h;
4. the travel drive sees the new speed (a reversal advances the travel by d1);
5. the cut rate q = rho h' L |omega| delta(theta) enters the belt, whose output feeds the load
   cell's transmitter filter.

Pile properties (density, bench height, delta, cutting torque) are re-evaluated every
``PILE_REFRESH_S`` of simulated time and at each reversal; they vary over metres of arc, i.e.
over seconds at slewing speed, so holding them for 10 ms is exact to well below the noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from gateway.sim.belt import Belt
from gateway.sim.config import SimConfig
from gateway.sim.faults import (
    Bias,
    DelayChange,
    DensityStep,
    Device,
    FaultSchedule,
    NoiseBurst,
    OutOfRange,
    PlantEvent,
    SensorDropout,
    StuckValue,
    ValveAmpFault,
)
from gateway.sim.hydraulics import DEG, SlewDrive, SlewParams
from gateway.sim.pile import T_S_TO_T_H, Pile, TravelDrive
from gateway.sim.sensors import Encoder, EncoderSample, LoadCell, LoadCellSample
from gateway.sim.valve_amp import AmpStatus, ValveAmp

PILE_REFRESH_S = 0.01
"""Interval at which pile properties are re-evaluated, s."""


@dataclass(frozen=True, slots=True)
class PlantState:
    """The true state of the simulated reclaimer (for tests, plots and recordings).

    Attributes:
        t_s: simulated time, s.
        theta_deg: slew angle, deg.
        omega_deg_s: slew speed, deg/s.
        p_a_pa, p_b_pa: motor chamber pressures, Pa.
        spool_ma: spool position as an equivalent current, mA.
        coil_current_ma: amplifier output current, mA.
        amp_state: "disabled", "enabled" or "fault".
        cut_rate_t_h: rate being cut at the wheel, t/h.
        belt_delayed_t_h: rate leaving the delay line (cut one delay ago), t/h.
        belt_rate_t_h: rate arriving at the load cell (after spreading), t/h.
        loadcell_filtered_t_h: transmitter filter output (noise-free), t/h.
        travel_m: travel position along the pile, m.
        pass_direction: +1 / -1 (0 before the first motion).
        reversals: slew reversals so far.
        density_t_m3: density at the wheel, t/m^3.
        bench_height_m: bench height at the wheel, m.
        delta_m: crescent width delta(theta), m.
        cutting_torque_n_m: magnitude of the cutting resistance, N m.
        delay_s: true transport delay at the nominal belt speed (belt length / nominal
            speed), s.
        at_stop: the boom rests against a hard stop.
        stop_hits: hard-stop impacts so far.
        clip_count: steps at which a pressure had to be clipped to [0, p_s].
        belt_speed_m_s: belt speed now, m/s.
    """

    t_s: float
    theta_deg: float
    omega_deg_s: float
    p_a_pa: float
    p_b_pa: float
    spool_ma: float
    coil_current_ma: float
    amp_state: str
    cut_rate_t_h: float
    belt_delayed_t_h: float
    belt_rate_t_h: float
    loadcell_filtered_t_h: float
    travel_m: float
    pass_direction: int
    reversals: int
    density_t_m3: float
    bench_height_m: float
    delta_m: float
    cutting_torque_n_m: float
    delay_s: float
    at_stop: bool
    stop_hits: int
    clip_count: int
    belt_speed_m_s: float = math.nan


class SimulatedReclaimer:
    """The plant in simulated time.

    Args:
        cfg: the ``sim:`` section.
        faults: fault schedule shared with the device layer (a new empty one if None).
    """

    def __init__(self, cfg: SimConfig, faults: FaultSchedule | None = None) -> None:
        self.cfg = cfg
        self.faults = faults if faults is not None else FaultSchedule()
        self.step_s = cfg.physics_step_s
        self.step_count = 0
        seeds = np.random.SeedSequence(cfg.seed).spawn(3)
        self.pile_rng = np.random.Generator(np.random.PCG64(seeds[0]))
        self.noise_rng = np.random.Generator(np.random.PCG64(seeds[1]))
        self.fault_rng = np.random.Generator(np.random.PCG64(seeds[2]))
        g = cfg.geometry
        self.params = SlewParams.from_config(
            cfg.hydraulics,
            arc_min_deg=g.arc_min_deg,
            arc_max_deg=g.arc_max_deg,
            coulomb_smoothing_deg_s=cfg.pile.cutting_smoothing_deg_s,
        )
        self.drive = SlewDrive(self.params, g.initial_angle_deg)
        self.amp = ValveAmp(cfg.valve_amp, self.step_s)
        self.pile = Pile(cfg.pile, g, self.pile_rng)
        self.travel = TravelDrive(g)
        self.belt = Belt(cfg.belt, self.step_s)
        self.loadcell = LoadCell(cfg.loadcell, self.step_s, cfg.belt.belt_speed_m_s)
        self.encoder = Encoder(cfg.encoder)
        self.cut_rate_t_h = 0.0
        """Rate being cut at the wheel, t/h."""
        self._refresh_steps = max(1, round(PILE_REFRESH_S / self.step_s))
        self._applied: set[int] = set()
        self._pending: list[PlantEvent] = []
        self._faults_version = -1
        self._stuck: dict[int, EncoderSample | LoadCellSample | AmpStatus] = {}
        self._refresh_pile()

    # -- time ---------------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulated time, s (step count x physics step)."""
        return self.step_count * self.step_s

    def advance_to(self, t_s: float) -> None:
        """Advance by whole physics steps to the last step at or before ``t_s`` (s).

        A target within 1e-6 of a step counts as that step boundary; a target in the past does
        nothing. One-shot faults due at the time reached are applied before returning.
        """
        target = math.floor(t_s / self.step_s + 1e-6)
        while self.step_count < target:
            self._physics_step()
        if self._faults_version != self.faults.version or self._pending:
            self._apply_events(self.t_s)  # so that a reading at exactly at_s sees the fault

    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s`` seconds (rounded to whole physics steps)."""
        self.advance_to(self.t_s + dt_s)

    # -- inputs -------------------------------------------------------------------------------

    def command_valve(self, enable: bool, fault_reset: bool, current_ma: float) -> None:
        """A valve command frame arriving now: Enable, FaultReset bits and set-point (mA)."""
        self.amp.command(self.t_s, enable, fault_reset, current_ma)

    # -- sensors ------------------------------------------------------------------------------

    def read_encoder(self) -> EncoderSample | None:
        """Encoder measurement now with sensor faults applied; None during a dropout."""
        t = self.t_s
        if self._dropped("encoder", t):
            return None
        d = self.drive
        sample = self.encoder.sample(t, d.theta_rad, d.omega_rad_s)
        angle = self._faulted_value("encoder", t, sample.angle_deg)
        if angle != sample.angle_deg:
            sample = self.encoder.sample(t, angle * DEG, d.omega_rad_s)
        out = self._stuck_value("encoder", t, sample)
        assert isinstance(out, EncoderSample)
        return out

    def read_loadcell(self) -> LoadCellSample | None:
        """Load-cell measurement now (draws noise) with sensor faults; None during a dropout."""
        t = self.t_s
        if self._dropped("loadcell", t):
            return None
        speed = self.belt.speed_m_s
        sample = self.loadcell.sample(t, self.noise_rng, belt_speed_m_s=speed)
        value = self._faulted_value("loadcell", t, sample.mass_flow_t_h)
        if value != sample.mass_flow_t_h:
            sample = replace(
                sample,
                mass_flow_t_h=value,
                belt_load_kg_m=min(max(value, 0.0) * 1000.0 / 3600.0 / speed, 6000.0),
            )
        out = self._stuck_value("loadcell", t, sample)
        assert isinstance(out, LoadCellSample)
        return out

    def read_valve_status(self) -> AmpStatus | None:
        """Amplifier status now with sensor faults on its current; None during a dropout."""
        t = self.t_s
        if self._dropped("valve", t):
            return None
        status = self.amp.status(t)
        value = self._faulted_value("valve", t, status.current_ma)
        if value != status.current_ma:
            status = replace(status, current_ma=value)
        out = self._stuck_value("valve", t, status)
        assert isinstance(out, AmpStatus)
        return out

    # -- observation --------------------------------------------------------------------------

    @property
    def state(self) -> PlantState:
        """The true state now."""
        d = self.drive
        return PlantState(
            t_s=self.t_s,
            theta_deg=d.theta_rad / DEG,
            omega_deg_s=d.omega_rad_s / DEG,
            p_a_pa=d.p_a_pa,
            p_b_pa=d.p_b_pa,
            spool_ma=d.spool_ma,
            coil_current_ma=self.amp.current_ma,
            amp_state=self.amp.state.value,
            cut_rate_t_h=self.cut_rate_t_h,
            belt_delayed_t_h=self.belt.delayed_t_h,
            belt_rate_t_h=self.belt.output_t_h,
            loadcell_filtered_t_h=self.loadcell.filtered_t_h,
            travel_m=self.travel.travel_m,
            pass_direction=self.travel.direction,
            reversals=self.travel.reversals,
            density_t_m3=self._density,
            bench_height_m=self._height,
            delta_m=self._delta,
            cutting_torque_n_m=self._coulomb,
            delay_s=self.belt.delay_s,
            at_stop=d.at_stop,
            stop_hits=d.stop_hits,
            clip_count=d.clip_count,
            belt_speed_m_s=self.belt.speed_m_s,
        )

    # -- internals ----------------------------------------------------------------------------

    def _refresh_pile(self) -> None:
        pile, theta, travel = self.pile, self.drive.theta_rad, self.travel.travel_m
        self._density = pile.density_t_m3(travel, theta)
        self._height = pile.bench_height_m(travel, theta)
        self._delta = pile.delta_m(theta)
        self._coulomb = pile.cutting_torque_n_m(self._height, self._delta)
        self._rate_per_rad_s = (
            self._density * self._height * pile.boom_length_m * self._delta * T_S_TO_T_H
        )

    def _apply_events(self, t_s: float) -> None:
        if self._faults_version != self.faults.version:
            self._faults_version = self.faults.version
            self._pending = [e for e in self.faults.plant_events() if id(e) not in self._applied]
        while self._pending and self._pending[0].at_s <= t_s + 1e-12:
            event = self._pending.pop(0)
            self._applied.add(id(event))
            if isinstance(event, ValveAmpFault):
                self.amp.inject_fault(event.reason)
            elif isinstance(event, DelayChange):
                self.belt.delay_s = min(event.delay_s, self.belt.max_delay_s)
            elif isinstance(event, DensityStep):
                self.pile.density_factor *= event.factor
                self._refresh_pile()

    def _physics_step(self) -> None:
        h = self.step_s
        t = self.t_s
        if self._faults_version != self.faults.version or self._pending:
            self._apply_events(t)
        d = self.drive
        d.step(h, self.amp.current_ma, self._coulomb)
        self.step_count += 1
        self.amp.update(self.step_count * h)
        travel = self.travel
        if travel.update(d.omega_rad_s) or self.step_count % self._refresh_steps == 0:
            self._refresh_pile()
        self.cut_rate_t_h = q = self._rate_per_rad_s * travel.cutting_speed_rad_s(d.omega_rad_s)
        self.loadcell.advance(self.belt.push(q))

    def _dropped(self, device: Device, t_s: float) -> bool:
        return bool(self.faults.device_active(SensorDropout, device, t_s))

    def _faulted_value(self, device: Device, t_s: float, value: float) -> float:
        faults = self.faults
        for burst in faults.device_active(NoiseBurst, device, t_s):
            value += float(self.fault_rng.normal(0.0, burst.std))
        for bias in faults.device_active(Bias, device, t_s):
            value += bias.offset
        for oor in faults.device_active(OutOfRange, device, t_s):
            value = oor.value
        return value

    def _stuck_value(
        self, device: Device, t_s: float, sample: EncoderSample | LoadCellSample | AmpStatus
    ) -> EncoderSample | LoadCellSample | AmpStatus:
        stuck = self.faults.device_active(StuckValue, device, t_s)
        if not stuck:
            return sample
        key = id(stuck[0])
        frozen = self._stuck.setdefault(key, sample)
        return replace(frozen, timestamp_s=t_s)
