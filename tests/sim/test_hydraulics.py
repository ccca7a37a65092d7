"""Physics sanity of the hydraulic slew drive (gateway.sim.hydraulics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gateway.sim.config import SimConfig
from gateway.sim.hydraulics import (
    DEG,
    SlewDrive,
    SlewParams,
    linearise,
    power_terms,
    rest_pressure,
    steady_state,
)
from gateway.sim.pile import delta_m

H = 1e-3  # the default physics step, s


@pytest.fixture(scope="module")
def cfg() -> SimConfig:
    return SimConfig()


@pytest.fixture(scope="module")
def params(cfg: SimConfig) -> SlewParams:
    g = cfg.geometry
    return SlewParams.from_config(
        cfg.hydraulics,
        arc_min_deg=g.arc_min_deg,
        arc_max_deg=g.arc_max_deg,
        coulomb_smoothing_deg_s=cfg.pile.cutting_smoothing_deg_s,
    )


@pytest.fixture(scope="module")
def cutting_torque_45(cfg: SimConfig) -> float:
    """Cutting resistance at 45 deg with the nominal pile, N m."""
    p, g = cfg.pile, cfg.geometry
    d = delta_m(45.0 * DEG, g.boom_length_m, g.advance_m)
    return p.cutting_resistance_pa * p.bench_height_m * d * g.boom_length_m


def run(drive: SlewDrive, current_ma: float, seconds: float, coulomb: float) -> None:
    for _ in range(round(seconds / H)):
        drive.step(H, current_ma, coulomb)


@pytest.mark.parametrize("coulomb_factor", [0.0, 1.0])
def test_zero_current_brings_the_boom_to_rest(
    params: SlewParams, cutting_torque_45: float, coulomb_factor: float
) -> None:
    tc = coulomb_factor * cutting_torque_45
    drive = SlewDrive(params, 0.0)
    run(drive, 2.2, 10.0, tc)
    assert drive.omega_rad_s / DEG > 0.2  # it was slewing
    run(drive, 0.0, 15.0, tc)
    theta_before = drive.theta_rad
    run(drive, 0.0, 5.0, tc)
    assert abs(drive.omega_rad_s / DEG) < 1e-5
    assert abs(drive.theta_rad - theta_before) / DEG < 1e-4  # no creep
    # and the pressures settle back to the symmetric rest pressure of the null leak
    assert drive.p_a_pa == pytest.approx(rest_pressure(params), rel=1e-3)
    assert drive.p_b_pa == pytest.approx(rest_pressure(params), rel=1e-3)


def test_negative_current_swaps_the_ports(params: SlewParams, cutting_torque_45: float) -> None:
    pos = steady_state(params, 3.0, cutting_torque_45)
    neg = steady_state(params, -3.0, cutting_torque_45)
    assert pos.omega_rad_s > 0.0
    assert neg.omega_rad_s == pytest.approx(-pos.omega_rad_s, rel=1e-9)
    assert neg.p_a_pa == pytest.approx(pos.p_b_pa, rel=1e-9)
    assert neg.p_b_pa == pytest.approx(pos.p_a_pa, rel=1e-9)
    # the integrated drive reaches the same speeds from rest
    for i, expected in ((3.0, pos.omega_rad_s), (-3.0, neg.omega_rad_s)):
        drive = SlewDrive(params, 0.0)
        run(drive, i, 8.0, cutting_torque_45)
        assert drive.omega_rad_s == pytest.approx(expected, rel=1e-4)


def slewed_reversals(
    params: SlewParams, amplitude_ma: float, slew_ma_s: float | None, coulomb: float
) -> tuple[float, float, int]:
    """Passes of +-amplitude (reversing every 10 s), current rate-limited; (pmin, pmax, clips)."""
    drive = SlewDrive(params, 0.0)
    i = 0.0
    pmin, pmax = math.inf, -math.inf
    for k in range(40_000):
        target = amplitude_ma if (k * H) % 20.0 < 10.0 else -amplitude_ma
        if slew_ma_s is None:
            i = target
        else:
            i += max(-slew_ma_s * H, min(slew_ma_s * H, target - i))
        drive.step(H, i, coulomb)
        pmin = min(pmin, drive.p_a_pa, drive.p_b_pa)
        pmax = max(pmax, drive.p_a_pa, drive.p_b_pa)
    return pmin, pmax, drive.clip_count


@pytest.mark.parametrize("amplitude_ma", [2.2, 5.0, 10.0])
def test_pressures_stay_inside_zero_and_supply_without_clipping(
    params: SlewParams, cutting_torque_45: float, amplitude_ma: float
) -> None:
    # normal operation: reversals at the controller's default current slew limit (20 mA/s)
    pmin, pmax, clips = slewed_reversals(params, amplitude_ma, 20.0, cutting_torque_45)
    assert clips == 0
    assert pmin > 0.0 and pmax < params.supply_pressure_pa


def test_violent_reversal_is_held_at_the_physical_bounds(
    params: SlewParams, cutting_torque_45: float
) -> None:
    # an instantaneous full reversal makes the boom's inertia pump: relief / cavitation act
    pmin, pmax, clips = slewed_reversals(params, 10.0, None, cutting_torque_45)
    assert clips > 0
    assert pmin >= 0.0 and pmax <= params.supply_pressure_pa


def test_energy_balance(params: SlewParams, cutting_torque_45: float) -> None:
    """Supply = throttling + leakage + motor + d(compression); motor = friction + load + d(KE).

    Both hold exactly for the continuous model; integrated with the trapezoidal rule over the
    RK4 trajectory the residual is the quadrature error, O(h^2 T max|P''|/12) ~ 1e-7 of the
    energies here (the current changes only at step boundaries). A tolerance of 1e-5 of the
    supplied energy is 100x that, and far below any modelling error worth catching (a term
    missing from the balance is >= 1e-2 of it: leakage, the smallest, is 1.4 %).
    """
    drive = SlewDrive(params, 0.0)
    tc = cutting_torque_45
    start = power_terms(params, drive.state, tc)
    totals = dict.fromkeys(
        ("supply_w", "throttling_w", "leakage_w", "motor_w", "friction_w", "load_w"), 0.0
    )
    i = 0.0
    before = start
    for k in range(30_000):
        target = 3.0 if (k * H) % 15.0 < 7.5 else -3.0
        i += max(-20.0 * H, min(20.0 * H, target - i))
        drive.step(H, i, tc)
        after = power_terms(params, drive.state, tc)
        for name in totals:
            totals[name] += 0.5 * H * (getattr(before, name) + getattr(after, name))
        before = after
    end = before
    assert drive.clip_count == 0 and drive.stop_hits == 0
    supply = totals["supply_w"]
    hyd = (
        supply
        - totals["throttling_w"]
        - totals["leakage_w"]
        - totals["motor_w"]
        - (end.compression_j - start.compression_j)
    )
    mech = (
        totals["motor_w"]
        - totals["friction_w"]
        - totals["load_w"]
        - (end.kinetic_j - start.kinetic_j)
    )
    assert abs(hyd) < 1e-5 * supply
    assert abs(mech) < 1e-5 * supply
    assert totals["leakage_w"] > 1e-2 * supply  # every term is significant
    assert totals["friction_w"] > 1e-2 * supply


def test_hard_limits_are_stops(params: SlewParams) -> None:
    drive = SlewDrive(params, 57.0)
    run(drive, 5.0, 20.0, 0.0)
    assert drive.theta_rad == params.arc_max_rad
    assert drive.omega_rad_s == 0.0 and drive.at_stop
    assert drive.stop_hits == 1
    assert drive.impact_energy_j > 0.0
    run(drive, 5.0, 5.0, 0.0)  # pushing on: it stays, the pressure builds up
    assert drive.theta_rad == params.arc_max_rad and drive.omega_rad_s == 0.0
    assert drive.p_a_pa > 0.9 * params.supply_pressure_pa
    assert drive.clip_count == 0
    run(drive, -5.0, 5.0, 0.0)  # reversing leaves the stop
    assert drive.omega_rad_s < 0.0 and drive.theta_rad < params.arc_max_rad
    low = SlewDrive(params, -58.0)
    run(low, -5.0, 20.0, 0.0)
    assert low.theta_rad == params.arc_min_rad and low.omega_rad_s == 0.0


def test_physics_step_is_converged(params: SlewParams, cutting_torque_45: float) -> None:
    """The default 1 ms RK4 step agrees with a 4x finer step to well below sensor resolution."""
    coarse = SlewDrive(params, 0.0)
    fine = SlewDrive(params, 0.0)
    for k in range(5000):
        i = 2.2 + (0.5 if (k // 200) % 2 else -0.5)
        coarse.step(H, i, cutting_torque_45)
        for _ in range(4):
            fine.step(H / 4, i, cutting_torque_45)
        assert abs(coarse.omega_rad_s - fine.omega_rad_s) / DEG < 1e-6
    assert abs(coarse.theta_rad - fine.theta_rad) / DEG < 1e-6
    assert abs(coarse.p_a_pa - fine.p_a_pa) < 10.0  # Pa


def test_linearisation_matches_the_docstring_formulas(
    params: SlewParams, cutting_torque_45: float
) -> None:
    """The finite-difference linearisation agrees with the analytic one used for the design."""
    lm = linearise(params, 2.2, cutting_torque_45)
    op = lm.operating_point
    ps, kf = params.supply_pressure_pa, params.flow_gain_m3_s_per_ma_sqrt_pa
    dpv = 0.5 * ((ps - op.p_a_pa) + op.p_b_pa)
    kx = kf * math.sqrt(dpv)
    gv = kf * (op.spool_ma + params.null_opening_ma) / (2.0 * math.sqrt(dpv))
    g = gv + 1.0 / params.leakage_resistance_pa_s_m3
    d, j = params.displacement_m3_rad, params.inertia_kg_m2
    b, mu = params.viscous_friction_n_m_s_rad, params.capacitance_m3_pa
    wn = math.sqrt((g * b + 2.0 * d * d) / (mu * j))
    zeta = (g / mu + b / j) / (2.0 * wn)
    dc = 2.0 * kx * d / (g * b + 2.0 * d * d) / DEG
    wn_num, zeta_num = lm.dominant_mode()
    assert lm.dc_gain_deg_s_per_ma == pytest.approx(dc, rel=0.01)
    assert wn_num == pytest.approx(wn, rel=0.01)
    assert zeta_num == pytest.approx(zeta, rel=0.05)
    # the operating point is the one the brief names (~0.33-0.4 deg/s)
    assert 0.33 < op.omega_rad_s / DEG < 0.4
    # the spool pole is there, the rest is stable
    eig = np.linalg.eigvals(lm.a)
    assert np.all(eig.real < 0.0)
    assert min(eig.real) == pytest.approx(-1.0 / params.spool_time_constant_s, rel=1e-3)
