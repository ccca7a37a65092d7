"""Nominal model: d2c/c2d, output gain, the paper's C_o zero, delay line, config reading."""

from __future__ import annotations

import math
from types import SimpleNamespace

import control
import numpy as np
import pytest
import scipy.linalg

from gateway.control.design import TuneResult
from gateway.control.model import (
    DelaySpec,
    NominalModel,
    delay_line_init,
    delay_line_peek,
    delay_line_step,
    from_config,
)
from gateway.errors import ControlError


def test_continuous_equivalent_matches_the_brief(model: NominalModel) -> None:
    tf = model.continuous_tf()
    num = np.squeeze(tf.num[0][0])
    den = np.squeeze(tf.den[0][0])
    num, den = num / den[0], den / den[0]
    np.testing.assert_allclose(num, [2.274, 75.41], rtol=2e-4)
    np.testing.assert_allclose(den, [1.0, 22.95, 505.2], rtol=2e-4)
    wn = math.sqrt(den[2])
    assert wn == pytest.approx(22.5, abs=0.05)
    assert den[1] / (2 * wn) == pytest.approx(0.51, abs=0.005)
    assert control.dcgain(tf) == pytest.approx(0.1493, abs=1e-4)
    assert model.dc_gain_deg_s_per_ma() == pytest.approx(float(control.dcgain(tf)), rel=1e-9)


def test_round_trip_to_the_identification_rate_gives_the_arx_back(model: NominalModel) -> None:
    num, den = model.discretise(model.sample_rate_hz).transfer_function()
    np.testing.assert_allclose(den, [1.0, model.a1, model.a0], atol=1e-12)
    np.testing.assert_allclose(num[-2:], [model.b0, 0.0], atol=1e-12)


@pytest.mark.parametrize("rate_hz", [10.0, 15.0, 50.0, 100.0])
def test_discretisation_matches_the_continuous_step_response(
    model: NominalModel, rate_hz: float
) -> None:
    # Common sample times of 10, 15, 50 and 100 Hz: multiples of 0.2 s.
    times = np.arange(0.0, 2.0 + 1e-9, 0.2)
    sc = model.continuous()
    a, b, c = np.asarray(sc.A), np.asarray(sc.B), np.asarray(sc.C)
    n = a.shape[0]
    exact = []
    for t in times:  # step response of x' = Ax + Bu: x(t) = int_0^t e^{As} B ds, from expm
        aug = np.zeros((n + 1, n + 1))
        aug[:n, :n], aug[:n, n:] = a * t, b * t
        exact.append(float((c @ scipy.linalg.expm(aug)[:n, n:]).item()))
    boom = model.discretise(rate_hz)
    x = boom.steady_state(0.0)
    per = round(0.2 * rate_hz)
    got = []
    for k in range(per * (len(times) - 1) + 1):
        if k % per == 0:
            got.append(boom.output(x))
        x = boom.advance(x, 1.0)
    np.testing.assert_allclose(got, exact, atol=1e-10)
    assert boom.dc_gain() == pytest.approx(model.dc_gain_deg_s_per_ma(), rel=1e-9)


def test_output_gain_has_the_boom_length_factor(model: NominalModel) -> None:
    k = model.output_gain(45.0)
    assert k == pytest.approx(6.1e3, rel=0.01)
    # dq/d|omega| is the derivative of the rate map and includes L (Eq 10 corrected).
    eps = 1e-4
    fd = (model.rate_t_h(45.0, 0.4 + eps) - model.rate_t_h(45.0, 0.4 - eps)) / (2 * eps)
    assert k == pytest.approx(fd, rel=1e-9)
    longer = NominalModel(boom_length_m=100.0)
    assert longer.rate_t_h(45.0, 0.4) > 1.9 * model.rate_t_h(45.0, 0.4)
    # ~2000 t/h needs ~0.33 deg/s and ~2.2 mA at 45 deg.
    omega = 2000.0 / k
    assert omega == pytest.approx(0.33, abs=0.01)
    assert omega / model.dc_gain_deg_s_per_ma() == pytest.approx(2.2, abs=0.05)
    # delta(theta) is even in theta; the speed sign does not matter.
    assert model.rate_t_h(-30.0, -0.3) == pytest.approx(model.rate_t_h(30.0, 0.3), rel=1e-12)


def test_angle_sensitivity_is_the_derivative_of_the_rate(model: NominalModel) -> None:
    for theta in (-50.0, -10.0, 20.0, 45.0):
        eps = 1e-4
        fd = (model.rate_t_h(theta + eps, 0.4) - model.rate_t_h(theta - eps, 0.4)) / (2 * eps)
        assert model.angle_sensitivity(theta, 0.4) == pytest.approx(fd, rel=1e-6)


def test_paper_theta_term_puts_a_rhp_zero_and_an_integrator_into_the_loop(
    model: NominalModel, tuned: TuneResult
) -> None:
    """Eq 12's C_o(s) = k_w + k_th/s at (45 deg, 0.4 deg/s) is non-minimum phase.

    dq/dtheta < 0 at +45 deg, so the zero -k_th/k_w of (k_w s + k_th)/s is positive; with the
    integral action of any offset-free K_o the loop K_o C_o G_o then has a negative
    low-frequency gain and is unstable, while the scheduled static gain k(theta) works.
    """
    c_o = model.paper_output_filter(45.0, 0.4)
    assert c_o.k_th < 0 < c_o.k_w
    tf = control.tf([c_o.k_w, c_o.k_th], [1.0, 0.0])
    zeros = np.real_if_close(tf.zeros())
    poles = np.real_if_close(tf.poles())
    assert zeros.size == 1 and float(np.real(zeros[0])) > 0.0
    assert float(np.real(zeros[0])) == pytest.approx(c_o.zero_1_s, rel=1e-9)
    assert c_o.zero_1_s == pytest.approx(6.9e-3, rel=0.02)
    assert np.allclose(poles, [0.0])
    # On the other side of the arc (same slew direction) the zero changes sign: no single
    # linearisation covers a pass.
    assert model.paper_output_filter(-45.0, 0.4).zero_1_s < 0.0

    g = tuned.gains
    k_o = control.tf(
        [
            g.kd_ma_s_per_t_h + g.kp_ma_per_t_h * g.derivative_filter_s,
            g.kp_ma_per_t_h + g.ki_ma_per_t_h_s * g.derivative_filter_s,
            g.ki_ma_per_t_h_s,
        ],
        [g.derivative_filter_s, 1.0, 0.0],
    )
    g_o = model.continuous_tf()
    scheduled = control.feedback(k_o * model.output_gain(45.0) * g_o, 1)
    with_theta_term = control.feedback(k_o * tf * g_o, 1)
    assert np.max(np.real(scheduled.poles())) < 0.0
    rhp = [p for p in with_theta_term.poles() if np.real(p) > 0]
    assert rhp, "the loop through the paper's C_o(s) should be unstable"


def test_delay_spec_splits_whole_and_fractional_ticks() -> None:
    assert DelaySpec.from_seconds(7.8, 1 / 50) == DelaySpec(390, 0.0, 1 / 50)
    assert DelaySpec.from_seconds(7.8, 1 / 15).ticks == 117
    spec = DelaySpec.from_seconds(7.83, 1 / 50)
    assert spec.ticks == 391 and spec.fraction == pytest.approx(0.5, abs=1e-9)
    assert spec.delay_s == pytest.approx(7.83, abs=1e-12)
    with pytest.raises(ControlError):
        DelaySpec.from_seconds(-1.0, 0.02)


@pytest.mark.parametrize(("delay_s", "period_s"), [(0.0, 0.1), (0.3, 0.1), (0.37, 0.1)])
def test_delay_line_delays_a_ramp_exactly(delay_s: float, period_s: float) -> None:
    spec = DelaySpec.from_seconds(delay_s, period_s)
    state = delay_line_init(spec, 0.0)
    for k in range(40):
        state, y = delay_line_step(spec, state, float(k))
        expected = max(0.0, k - delay_s / period_s)
        if k * period_s >= delay_s + period_s:
            assert y == pytest.approx(expected, abs=1e-9)
    assert len(state.buffer) == spec.ticks + 2


def test_delay_line_ring_state_is_spent_after_a_step_and_forks_independently() -> None:
    spec = DelaySpec.from_seconds(0.25, 0.1)  # 2.5 ticks
    state = delay_line_init(spec, 1.0)
    for k in range(5):
        state, _ = delay_line_step(spec, state, float(k))
    assert state.buffer == (1.0, 2.0, 3.0, 4.0)  # oldest first
    peek = delay_line_peek(spec, state, 5.0)
    branch = state.fork()
    state2, y = delay_line_step(spec, state, 5.0)
    assert y == peek == pytest.approx(0.5 * 3.0 + 0.5 * 2.0)
    with pytest.raises(ControlError, match="already advanced"):
        delay_line_step(spec, state, 5.0)  # the spent state
    with pytest.raises(ControlError, match="already advanced"):
        delay_line_peek(spec, state, 5.0)
    _, y_branch = delay_line_step(spec, branch, 50.0)  # the fork is unaffected by state2
    assert (
        y_branch == y and state2.buffer[-1] == 5.0 and branch.buffer == (*state2.buffer[:-1], 50.0)
    )
    with pytest.raises(ControlError, match="needs"):
        delay_line_step(DelaySpec.from_seconds(0.5, 0.1), state2, 0.0)


def _cfg() -> SimpleNamespace:
    arx = SimpleNamespace(sample_rate_hz=15.0, a1=-0.2592, a0=0.2166, b0=0.1429)
    plant = SimpleNamespace(
        arx=arx,
        delay_s=6.0,
        boom_length_m=40.0,
        advance_m=0.4,
        bench_height_m=2.0,
        density_t_m3=1.8,
    )
    return SimpleNamespace(plant=plant)


def test_from_config_reads_the_plant_section() -> None:
    m = from_config(_cfg())
    assert (m.delay_s, m.boom_length_m, m.advance_m, m.bench_height_m, m.density_t_m3) == (
        6.0,
        40.0,
        0.4,
        2.0,
        1.8,
    )
    assert (m.a1, m.a0, m.b0, m.sample_rate_hz) == (-0.2592, 0.2166, 0.1429, 15.0)


def test_from_config_with_the_real_config() -> None:
    config = pytest.importorskip("gateway.config")
    cfg = config.parse_config({})
    m = NominalModel.from_config(cfg)
    assert m.delay_s == cfg.plant.delay_s
    assert m.a1 == cfg.plant.arx.a1


def test_invalid_models_are_rejected() -> None:
    with pytest.raises(ControlError):
        NominalModel(a1=-2.5, a0=0.9)
    with pytest.raises(ControlError):
        NominalModel(a1=0.5, a0=0.0).continuous()  # pole at z = -0.5: no real ZOH equivalent


@pytest.mark.parametrize("rate_hz", [10.0, 50.0, 200.0])
def test_discretise_matches_python_control_c2d(model: NominalModel, rate_hz: float) -> None:
    # discretise() avoids importing python-control (the run path); it must agree with c2d.
    sd = control.c2d(model.continuous(), 1.0 / rate_hz, "zoh")
    boom = model.discretise(rate_hz)
    np.testing.assert_allclose(np.array(boom.A), np.asarray(sd.A), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.array(boom.B), np.asarray(sd.B).reshape(-1), atol=1e-12)
    np.testing.assert_allclose(np.array(boom.C), np.asarray(sd.C).reshape(-1), atol=1e-12)
    assert abs(boom.D - float(np.asarray(sd.D).reshape(-1)[0])) <= 1e-12
