"""Design tools: Eq 32 reading, Eq 18 check, T_o, the tuner, and the paper's Eq 31 gains."""

from __future__ import annotations

import math
from dataclasses import replace

import control
import numpy as np
import pytest

from gateway.control.design import (
    EQ31_GAINS,
    TuneResult,
    default_true_lags,
    default_uncertainty,
    delay_interval_uncertainty,
    delay_mismatch_uncertainty,
    design_frequencies,
    eq32_multiplicative_uncertainty,
    eq32_polynomials,
    lag_response,
    nominal_loop,
    robust_check,
    robust_check_pid,
    step_metrics,
    tune,
    uncertainty_bound,
)
from gateway.control.model import NominalModel
from gateway.control.pid import PidGains, PidParams
from gateway.errors import ControlError
from tests.control.conftest import template_params


def test_eq32_read_literally_is_unstable() -> None:
    _, den = eq32_polynomials(literal=True)
    assert np.min(np.abs(np.roots(den))) > 1.0  # every pole outside the unit circle


def test_eq32_read_with_positive_exponents_factors_over_eq28(model: NominalModel) -> None:
    num, den = eq32_polynomials()
    assert np.max(np.abs(np.roots(den))) < 1.0
    assert abs(float(np.sum(num))) < 1e-12  # zero DC gain: the coefficients sum to zero
    quotient, remainder = np.polydiv(den, [1.0, model.a1, model.a0])
    assert len(quotient) == 3  # a second-order factor
    assert np.max(np.abs(remainder)) < 5e-5  # exact up to the 4 printed decimals
    # So Delta_G = G_Delta/G_o = N_32 / (b0 z F(z)): evaluate that closed form.
    w = np.array([0.1, 1.0, 10.0])
    z = np.exp(1j * w / 15.0)
    closed = np.polyval(num, z) / (model.b0 * z * np.polyval(quotient, z))
    np.testing.assert_allclose(eq32_multiplicative_uncertainty(model, w), closed, rtol=1e-3)


def test_delay_mismatch_term() -> None:
    w = np.array([0.01, 0.5, 3.0])
    got = delay_mismatch_uncertainty(np.zeros(3, dtype=complex), w, 0.4)
    np.testing.assert_allclose(got, 2 * np.abs(np.sin(w * 0.4 / 2)), rtol=1e-12)
    dg = np.full(3, 0.2 + 0.1j)
    np.testing.assert_allclose(delay_mismatch_uncertainty(dg, w, 0.0), abs(0.2 + 0.1j))


def test_robust_check_reports_worst_frequency() -> None:
    w = np.array([0.1, 1.0, 10.0])
    check = robust_check(np.array([1.0, 0.8, 0.1]), np.array([0.1, 0.9, 2.0]), w)
    np.testing.assert_allclose(check.t_delta, [0.1, 0.72, 0.2])
    assert check.worst == pytest.approx(0.72) and check.omega_worst_rad_s == 1.0
    np.testing.assert_allclose(check.slack, [9.0, 1 / 0.9 - 0.8, 0.4])
    assert check.satisfied
    assert not robust_check(np.array([2.0]), np.array([0.6]), np.array([1.0])).satisfied
    with pytest.raises(ControlError):
        robust_check(np.ones(2), np.ones(3), np.ones(3))


def test_complementary_sensitivity_matches_python_control(model: NominalModel) -> None:
    params = replace(
        template_params(), gains=PidGains(2e-4, 1.2e-3, 5e-5, 0.2), setpoint_weight=0.5
    )
    loop = nominal_loop(params, model, 45.0)
    h = params.period_s
    g = params.gains
    z = control.tf([1.0, 0.0], [1.0], h)
    c_y = (
        g.kp_ma_per_t_h
        + g.ki_ma_per_t_h_s * h / (z - 1)
        + params.derivative_gain * (z - 1) / (z - params.derivative_pole)
    )
    num, den = model.discretise(1 / h).transfer_function()
    p_o = control.tf(list(num * model.output_gain(45.0)), list(den), h)
    t_ref = control.feedback(c_y * p_o, 1)
    w = design_frequencies(1 / h, 50)
    resp = t_ref(np.exp(1j * w * h))
    np.testing.assert_allclose(loop.complementary_sensitivity(w), resp, rtol=1e-8)
    assert loop.spectral_radius() == pytest.approx(np.max(np.abs(t_ref.poles())), rel=1e-6)


def test_tuner_meets_its_constraints(tuned: TuneResult) -> None:
    assert tuned.robust.worst <= tuned.margin + 1e-9
    assert tuned.robust.satisfied
    assert tuned.step.stable
    assert tuned.step.peak_current_ma <= tuned.params.current_limit_ma
    assert math.isfinite(tuned.step.settling_s) and tuned.step.settling_s < 10.0
    assert tuned.delay_mismatch_s == pytest.approx(0.05 * 7.8)
    assert tuned.params.antiwindup_tracking_s == tuned.recommended_tracking_s
    assert 0 < tuned.robust.omega_worst_rad_s <= math.pi * 15.0


def test_tuner_robust_constraint_is_active(model: NominalModel, tuned: TuneResult) -> None:
    """The robust bound, not the search box, limits the design: 10 % more integral gain
    violates it."""
    g = tuned.gains
    hotter = tuned.params.with_gains(replace(g, ki_ma_per_t_h_s=1.1 * g.ki_ma_per_t_h_s))
    worse = robust_check_pid(hotter, model, 45.0, tuned.delay_mismatch_s)
    assert worse.worst > tuned.margin
    # A larger design delay mismatch forces a slower loop.
    slow = tune(model, template_params(), delay_mismatch_s=2.0, maxiter=25)
    assert slow.gains.ki_ma_per_t_h_s < g.ki_ma_per_t_h_s
    assert slow.step.settling_s > tuned.step.settling_s


def test_tuner_is_deterministic(model: NominalModel) -> None:
    a = tune(model, template_params(), maxiter=5, popsize=6)
    b = tune(model, template_params(), maxiter=5, popsize=6)
    assert a.gains == b.gains


def test_tuner_reports_infeasible_constraints(model: NominalModel) -> None:
    with pytest.raises(ControlError):
        tune(model, replace(template_params(), current_limit_ma=0.1), maxiter=5, popsize=6)


def test_default_uncertainty_takes_both_signs_of_the_delay_error(model: NominalModel) -> None:
    w = design_frequencies(50.0, 20)
    both = default_uncertainty(model, w, 0.4)
    dg = eq32_multiplicative_uncertainty(model, w)
    assert np.all(both >= delay_mismatch_uncertainty(dg, w, 0.4) - 1e-15)
    assert np.all(both >= delay_mismatch_uncertainty(dg, w, -0.4) - 1e-15)


def test_paper_eq31_gains_are_unusable_with_the_15hz_model(
    model: NominalModel, tuned: TuneResult
) -> None:
    """Eq 31 (kp 10.3, ki 0.17, kd 20.2), read in this project's units (mA per t/h,
    mA per (t/h s), mA s per t/h), on the 15 Hz nominal loop K_o k(45 deg) G_o.

    * as stated, with no derivative filter, and with filters of 0.1..10 s: unstable;
    * in any other unit convention the three gains scale by one common factor c (their
      ratios Ti = kp/ki = 61 s and Td = kd/kp = 2 s are unit-free); for every c on a grid
      from 1e-8 to 1 that is stable, the 2 % settling time is longer than a whole slew pass
      (> 300 s) and over 100x the tuned loop's.
    """
    kp, ki, kd = EQ31_GAINS
    base = PidParams(gains=PidGains(kp, ki, kd, 0.0), period_s=1 / 15.0, current_limit_ma=10.0)
    filters = (0.0, 0.1, 1.0, 10.0)
    for tf_ in filters:
        loop = nominal_loop(base.with_gains(PidGains(kp, ki, kd, tf_)), model, 45.0)
        assert loop.spectral_radius() > 1.0, tf_
    stable = []
    for tf_ in filters:
        for c in np.logspace(-8, 0, 49):
            params = base.with_gains(PidGains(c * kp, c * ki, c * kd, tf_))
            loop = nominal_loop(params, model, 45.0)
            if loop.spectral_radius() < 1.0:
                stable.append(step_metrics(loop, 1.0, horizon_s=1500.0).settling_s)
    assert len(stable) > 10
    fastest = min(stable)
    assert fastest > 300.0
    assert fastest > 100.0 * tuned.step.settling_s


#: The PID gains shipped before the bound covered the whole delay interval (kp, ki, kd, Tf).
PRE_INTERVAL_GAINS = (0.0, 0.001483, 0.000101, 0.5348)


def test_interval_bound_is_the_brute_force_maximum_over_the_delay(model: NominalModel) -> None:
    """The exact interval maximum equals a dense delay grid's, and is reached at the reported
    delay; the two ends alone can be far below it."""
    w = design_frequencies(50.0, 400)
    dg = eq32_multiplicative_uncertainty(model, w)
    d = 0.39
    got, at = delay_interval_uncertainty(1.0 + dg, w, d)
    grid = np.linspace(-d, d, 4001)
    brute = np.max([delay_mismatch_uncertainty(dg, w, x) for x in grid], axis=0)
    assert np.all(got >= brute - 1e-12)
    np.testing.assert_allclose(got, brute, atol=2e-5)
    assert np.all(np.abs(at) <= d + 1e-12)
    reached = np.abs(np.exp(-1j * w * at) * (1.0 + dg) - 1.0)
    np.testing.assert_allclose(reached, got, rtol=1e-12)
    ends = default_uncertainty(model, w, 0.0)  # no delay error: the interval can only add
    assert np.all(got >= ends - 1e-12)
    assert np.max(got - np.maximum(*(delay_mismatch_uncertainty(dg, w, s) for s in (d, -d)))) > 0.1


def test_interval_check_catches_the_interior_worst_case(model: NominalModel) -> None:
    """The pre-interval gains passed at dT = +-0.39 s but reach 0.513 at dT = +0.195 s,
    24.5 rad/s; the interval check finds it (the reported dT is one of the equivalent
    delays, dT + 2 pi k / omega, inside the interval)."""
    kp, ki, kd, tf = PRE_INTERVAL_GAINS
    params = template_params().with_gains(PidGains(kp, ki, kd, tf))
    w = design_frequencies(50.0, 2000)
    t = np.abs(nominal_loop(params, model, 45.0).complementary_sensitivity(w))
    dg = eq32_multiplicative_uncertainty(model, w)
    ends = max(float(np.max(t * delay_mismatch_uncertainty(dg, w, s))) for s in (0.39, -0.39))
    assert ends < 0.5
    interior = float(np.max(t * delay_mismatch_uncertainty(dg, w, 0.195)))
    assert interior > 0.51
    check = robust_check_pid(params, model, 45.0, 0.39)
    assert check.worst >= interior - 1e-9 and check.worst > 0.51
    assert check.omega_worst_rad_s == pytest.approx(24.5, abs=0.3)
    wrapped = (check.delay_worst_s - 0.195) * check.omega_worst_rad_s / (2 * math.pi)
    assert abs(wrapped - round(wrapped)) < 0.02
    assert check.delay_mismatch_s == 0.39


def test_lag_mismatch_cases_and_bound(model: NominalModel) -> None:
    cases = default_true_lags(0.7)
    assert cases[0] == (0.7,) and cases[-1] == pytest.approx((0.35, 0.35))
    assert all(sum(c) == pytest.approx(0.7) for c in cases)
    assert default_true_lags(0.0) == ((),)
    w = design_frequencies(50.0, 300)
    same = uncertainty_bound(model, w, 0.2, measurement_lag_s=0.7, true_lags_s=[(0.7,)])
    np.testing.assert_allclose(same.delta_mag, default_uncertainty(model, w, 0.2), rtol=1e-12)
    split = uncertainty_bound(model, w, 0.2, measurement_lag_s=0.7, true_lags_s=[(0.5, 0.2)])
    ratio = lag_response(w, (0.5, 0.2)) / lag_response(w, (0.7,))
    direct, _ = delay_interval_uncertainty(
        (1.0 + eq32_multiplicative_uncertainty(model, w)) * ratio, w, 0.2
    )
    np.testing.assert_allclose(split.delta_mag, direct, rtol=1e-12)
    both = uncertainty_bound(model, w, 0.2, measurement_lag_s=0.7, true_lags_s=[(0.7,), (0.5, 0.2)])
    np.testing.assert_allclose(both.delta_mag, np.maximum(same.delta_mag, split.delta_mag))
    with pytest.raises(ControlError):
        uncertainty_bound(model, w, -0.1)
    with pytest.raises(ControlError):
        uncertainty_bound(model, w, 0.1, measurement_lag_s=0.7, true_lags_s=[(-0.1,)])


def test_shipped_gains_hold_the_margin_over_the_interval_and_lags(model: NominalModel) -> None:
    from gateway.config import DEFAULT_CONFIG_PATH
    from gateway.sim.composed import load_sim_config

    cfg = load_sim_config(DEFAULT_CONFIG_PATH)
    check = robust_check_pid(
        PidParams.from_config(cfg),
        NominalModel.from_config(cfg),
        45.0,
        cfg.controller.design_delay_mismatch_s,
        measurement_lag_s=cfg.plant.measurement_lag_s,
    )
    assert check.worst <= cfg.controller.design_margin
