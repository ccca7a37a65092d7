"""The coupled plant in simulated time: determinism, reversals, cut rate, time keeping."""

from __future__ import annotations

import math

import pytest

from gateway.sim.config import SimConfig
from gateway.sim.faults import DelayChange, FaultSchedule, NoiseBurst
from gateway.sim.hydraulics import DEG
from gateway.sim.pile import T_S_TO_T_H
from gateway.sim.plant import SimulatedReclaimer


def trajectory(seed: int, seconds: float = 30.0) -> list[tuple[float, ...]]:
    """A scripted run: PRBS-like current, a reversal; every 10 ms the true state and sensors."""
    cfg = SimConfig.model_validate({"seed": seed})
    faults = FaultSchedule([NoiseBurst("loadcell", std=30.0, start_s=12.0, end_s=14.0)])
    plant = SimulatedReclaimer(cfg, faults)
    rows: list[tuple[float, ...]] = []
    for k in range(round(seconds / 0.01)):
        t = k * 0.01
        i = 2.5 if t < 15.0 else -2.5
        i += 0.3 * math.sin(3.1 * t) * (1 if (k // 37) % 2 else -1)
        if k % 2 == 0:
            plant.command_valve(True, False, i)
        plant.advance_to(t)
        s = plant.state
        enc = plant.read_encoder()
        lc = plant.read_loadcell() if k % 5 == 0 else None
        rows.append(
            (
                s.t_s,
                s.theta_deg,
                s.omega_deg_s,
                s.p_a_pa,
                s.p_b_pa,
                s.spool_ma,
                s.coil_current_ma,
                s.cut_rate_t_h,
                s.belt_rate_t_h,
                s.travel_m,
                s.density_t_m3,
                s.bench_height_m,
                enc.angle_deg if enc else math.nan,
                lc.mass_flow_t_h if lc else -1.0,
            )
        )
    return rows


def test_same_seed_gives_a_bit_identical_trajectory() -> None:
    a = trajectory(seed=11)
    b = trajectory(seed=11)
    assert a == b  # exact float equality, sample by sample
    c = trajectory(seed=12)
    assert a != c  # noise and pile differ with the seed
    assert [r[-1] for r in a] != [r[-1] for r in c]  # the load-cell noise, in particular


def test_time_is_whole_physics_steps_and_never_goes_back() -> None:
    plant = SimulatedReclaimer(SimConfig())
    plant.advance_to(1.0 / 15.0)
    assert plant.step_count == 66 and plant.t_s == pytest.approx(0.066)
    plant.advance_to(0.01)  # in the past: nothing
    assert plant.step_count == 66
    plant.step(0.5)
    assert plant.step_count == 566
    plant.advance_to(3.0)
    assert plant.step_count == 3000  # a target on a step boundary is reached exactly


def test_cut_rate_is_rho_h_l_omega_delta_and_reversal_advances_travel() -> None:
    cfg = SimConfig.model_validate({"geometry": {"initial_angle_deg": 30.0}})
    plant = SimulatedReclaimer(cfg)
    for k in range(1000):  # 20 s at +2.2 mA
        plant.command_valve(True, False, 2.2)
        plant.advance_to((k + 1) * 0.02)
    s = plant.state
    assert s.pass_direction == 1 and s.reversals == 0 and s.travel_m == 0.0
    expected = (
        s.density_t_m3
        * s.bench_height_m
        * cfg.geometry.boom_length_m
        * abs(s.omega_deg_s * DEG)
        * s.delta_m
        * T_S_TO_T_H
    )
    assert s.cut_rate_t_h == pytest.approx(expected, rel=1e-6)
    assert 1500.0 < s.cut_rate_t_h < 2500.0
    for k in range(1000, 1500):  # reverse
        plant.command_valve(True, False, -2.2)
        plant.advance_to((k + 1) * 0.02)
    s = plant.state
    assert s.pass_direction == -1 and s.reversals == 1
    assert s.travel_m == pytest.approx(cfg.geometry.advance_m)
    assert s.omega_deg_s < -0.3 and s.cut_rate_t_h > 1500.0


def test_disabled_amplifier_brings_the_plant_to_rest() -> None:
    plant = SimulatedReclaimer(SimConfig())
    for k in range(500):
        plant.command_valve(True, False, 3.0)
        plant.advance_to((k + 1) * 0.02)
    assert plant.state.omega_deg_s > 0.4
    for k in range(500, 1500):
        plant.command_valve(False, False, 3.0)
        plant.advance_to((k + 1) * 0.02)
    s = plant.state
    assert s.amp_state == "disabled" and abs(s.coil_current_ma) < 1e-9
    assert abs(s.omega_deg_s) < 1e-5 and s.cut_rate_t_h < 1.0


def test_delay_change_fault_changes_the_belt() -> None:
    plant = SimulatedReclaimer(SimConfig(), FaultSchedule([DelayChange(at_s=2.0, delay_s=9.5)]))
    plant.advance_to(1.999)
    assert plant.state.delay_s == pytest.approx(7.8)
    plant.advance_to(2.01)
    assert plant.state.delay_s == pytest.approx(9.5)
