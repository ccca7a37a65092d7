"""The closed-loop harness: Eq 32 as a plant change, the null-model PID, the lagged predictor,
and runs against the nonlinear simulator in simulated time."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import control
import numpy as np
import pytest

from gateway.control.design import eq32_polynomials
from gateway.control.model import NominalModel
from gateway.control.pid import Pid, PidInputs
from gateway.control.reclaim import ReclaimController, ReclaimParams
from gateway.control.smith import SmithInputs, SmithPredictor
from gateway.errors import ControlError
from gateway.sim.closedloop import (
    DiscreteFilter,
    GainScheduledPidAdapter,
    LaggedPredictionAdapter,
    ReclaimAdapter,
    Sample,
    eq32_plant,
    first_order_lags,
    gain_schedule_factor,
    run_closed_loop,
    with_params,
    without_predictor,
    zoh_continuous_equivalent,
)
from gateway.sim.composed import SimGatewayConfig, load_sim_config
from gateway.sim.plant import SimulatedReclaimer
from tests.control.plant import LinearPlant


@pytest.fixture(scope="module")
def cfg() -> SimGatewayConfig:
    """The shipped configuration."""
    return load_sim_config()


def _impulse(sys: control.TransferFunction | control.StateSpace, n: int) -> np.ndarray:
    return np.asarray(control.impulse_response(sys, T=np.arange(n) * sys.dt).outputs).ravel()


def test_eq32_continuous_equivalents_sample_back_to_eq32() -> None:
    model = NominalModel()
    eq = eq32_plant(model)
    h = 1.0 / 15.0
    num, den = eq32_polynomials()
    printed = _impulse(control.tf(num, den, h), 60)
    g_delta = _impulse(control.c2d(control.ss(eq.g_delta_s), h, "zoh"), 60)
    # Equal to Eq 32's printed precision (its denominator is Eq 28's times F2 to ~2e-5).
    assert np.max(np.abs(g_delta - printed)) < 1e-3 * np.max(np.abs(printed))
    assert abs(float(eq.g_delta_s.dcgain())) < 1e-9  # Eq 32's numerator sums to zero
    assert np.all(np.real(eq.g_delta_s.poles()) < 0)
    # G_o(s) F(s) sampled at 15 Hz is G_o + G_Delta; F has unit DC gain and is stable.
    star = _impulse(control.tf(*eq.g_star_z, h), 60)
    through_filter = _impulse(
        control.c2d(control.ss(model.continuous_tf() * eq.filter_s), h, "zoh"), 60
    )
    assert np.max(np.abs(through_filter - star)) < 1e-9
    assert float(eq.filter_s.dcgain()) == pytest.approx(1.0, abs=1e-9)
    assert np.all(np.real(eq.filter_s.poles()) < 0)


def test_zoh_continuous_equivalent_inverts_c2d() -> None:
    sys_c = control.ss(control.tf([3.0, 40.0], [1.0, 12.0, 400.0]))
    sys_d = control.c2d(sys_c, 0.02, "zoh")
    back = control.c2d(zoh_continuous_equivalent(sys_d), 0.02, "zoh")
    assert np.allclose(np.asarray(back.A), np.asarray(sys_d.A), atol=1e-12)
    assert np.allclose(np.asarray(back.B), np.asarray(sys_d.B), atol=1e-12)
    with pytest.raises(ControlError):
        zoh_continuous_equivalent(control.ss(control.tf([1.0], [1.0, 0.5], 0.1)))


def test_discrete_filter_matches_python_control() -> None:
    f = DiscreteFilter.zoh(control.tf([1.0], [0.5, 1.0]), 0.02)
    x = f.steady_state(0.0)
    y = []
    for _ in range(100):
        y.append(f.output(x, 1.0))
        x = f.advance(x, 1.0)
    expected = 1.0 - np.exp(-np.arange(100) * 0.02 / 0.5)
    assert np.allclose(y, expected, atol=1e-12)
    assert f.output(f.steady_state(2.0), 2.0) == pytest.approx(2.0)


def test_without_predictor_is_the_plain_pid_on_the_measurement(cfg: SimGatewayConfig) -> None:
    smith = ReclaimController(ReclaimParams.from_config(cfg)).params.smith
    sp = SmithPredictor(without_predictor(smith))
    pid = Pid(smith.pid)
    s_state = sp.initial_state(current_ma=1.0, angle_deg=30.0, setpoint_t_h=900.0)
    p_state = pid.initial_state(current_ma=1.0, feedback_t_h=0.0, setpoint_t_h=900.0)
    rng = np.random.default_rng(4)
    for k in range(400):
        y = 900.0 + 300.0 * math.sin(0.05 * k) + float(rng.normal(0.0, 20.0))
        auto = k > 20
        s_state, s_out = sp.step(
            s_state, SmithInputs(2000.0, y, 30.0 + 0.01 * k, auto=auto, manual_current_ma=1.0)
        )
        p_state, p_out = pid.step(p_state, PidInputs(2000.0, y, auto=auto, manual_current_ma=1.0))
        assert s_out.feedback_t_h == y
        assert s_out.current_ma == pytest.approx(p_out.current_ma, abs=1e-12)


def test_lagged_prediction_adapter_makes_a_lagged_plant_perfectly_predicted(
    cfg: SimGatewayConfig,
) -> None:
    """Defining property: with the exact lags on the delayed branch the prediction error of a
    lagged plant is zero, so the currents equal those for the same plant without the lags."""
    base = ReclaimController(ReclaimParams.from_config(cfg))
    smith = replace(base.params.smith, measurement_lag_s=0.0, belt_length_m=0.0)
    controller = with_params(base, smith)
    h = smith.pid.period_s
    lags = first_order_lags((0.5, 0.2), h)

    def run(with_lags: bool) -> np.ndarray:
        plant = LinearPlant(boom=smith.boom, nominal=smith.nominal, delay=smith.delay)
        adapter = ReclaimAdapter(controller)
        lagged = LaggedPredictionAdapter(adapter, lags)
        state_l = lagged.initial_state(plant.angle_deg)
        state_p = adapter.initial_state(plant.angle_deg)
        lag_x = lags.steady_state(0.0)
        out = []
        for k in range(round(30.0 / h)):
            q, theta, speed = plant.measure()
            if with_lags:
                q, lag_x = lags.output(lag_x, q), lags.advance(lag_x, q)
                state_l, u = lagged.step(state_l, Sample(k * h, 1500.0, q, theta, speed))
            else:
                state_p, u = adapter.step(state_p, Sample(k * h, 1500.0, q, theta, speed))
            plant.apply(u)
            out.append(u)
        return np.array(out)

    lagged_currents, plain_currents = run(True), run(False)
    assert np.max(np.abs(plain_currents)) > 1.0  # the boom was driven
    assert np.allclose(lagged_currents, plain_currents, atol=1e-9)
    with pytest.raises(ControlError):
        LaggedPredictionAdapter(ReclaimAdapter(base), lags)  # its own lag as well


def _constant(
    current_ma: float, switch_s: float = math.inf, then_ma: float = 0.0
) -> Callable[[None, Sample], tuple[None, float]]:
    """A controller commanding ``current_ma`` (mA), then ``then_ma`` from ``switch_s`` (s)."""

    def step(state: None, s: Sample) -> tuple[None, float]:
        return None, current_ma if s.t_s < switch_s - 1e-9 else then_ma

    return step


def _zero(t_s: float) -> float:
    return 0.0


def test_open_loop_run_matches_driving_the_simulator_directly(cfg: SimGatewayConfig) -> None:
    direct = SimulatedReclaimer(cfg.sim)
    angles, frames = [], []

    def frame(m: int) -> None:
        direct.advance_to(m * 0.05)
        lc = direct.read_loadcell()
        assert lc is not None
        frames.append((m * 0.05, lc.mass_flow_t_h))

    frame(0)
    for k in range(250):  # ticks every 20 ms, frames every 50 ms (integer ms to be exact)
        angles.append(direct.state.theta_deg)
        direct.command_valve(True, False, 2.0)
        for m in range(1, 101):
            if 20 * k < 50 * m <= 20 * (k + 1):
                frame(m)
        direct.advance_to((k + 1) * 0.02)
    _, tr = run_closed_loop(
        SimulatedReclaimer(cfg.sim),
        _constant(2.0),
        None,
        rate_hz=50.0,
        duration_s=5.0,
        setpoint=lambda t: 0.0,
    )
    assert tr.t_s.shape == (250,)
    assert np.allclose(tr.t_s, np.arange(250) * 0.02)
    assert np.array_equal(tr.angle_deg, np.array(angles))
    assert tr.final.theta_deg == direct.state.theta_deg
    # The load cell is read at its 20 Hz frame times; a tick sees the last frame sent.
    for t, value in zip(tr.t_s, tr.measured_t_h, strict=True):
        last = max(f for f in frames if f[0] <= t + 1e-9)
        assert value == last[1]


def test_speed_perturbation_adds_g_delta_to_the_speed_and_reaches_the_load_cell(
    cfg: SimGatewayConfig,
) -> None:
    eq = eq32_plant(NominalModel.from_config(cfg))
    step = _constant(2.0, switch_s=3.0, then_ma=2.5)
    _, plain = run_closed_loop(
        SimulatedReclaimer(cfg.sim), step, None, rate_hz=50.0, duration_s=10.0, setpoint=_zero
    )
    _, pert = run_closed_loop(
        SimulatedReclaimer(cfg.sim),
        step,
        None,
        rate_hz=50.0,
        duration_s=10.0,
        setpoint=_zero,
        speed_perturbation=eq.g_delta_s,
    )
    # The hydraulics do not see it, so the difference is the perturbation alone ...
    d_speed = pert.speed_deg_s - plain.speed_deg_s
    t = plain.t_s
    i_ma = np.where(t < 3.0, 2.0, 2.5)
    expected = np.asarray(
        control.forced_response(control.c2d(control.ss(eq.g_delta_s), 0.02, "zoh"), t, i_ma).outputs
    ).ravel()
    assert np.max(np.abs(d_speed)) > 0.05  # a 0.5 mA step moves the perturbation visibly
    assert np.allclose(d_speed, expected, atol=1e-9)
    # ... the cut rate follows k |omega + omega_Delta| at once, the delivered rate one delay later.
    d_cut = pert.cut_rate_t_h - plain.cut_rate_t_h
    assert np.max(np.abs(d_cut)) > 100.0
    d_rate = pert.rate_t_h - plain.rate_t_h
    delay = cfg.sim.belt.delay_s  # the first current step (0 -> 2 mA) is at t = 0
    assert np.max(np.abs(d_rate[t < delay - 0.05])) < 1e-9
    assert np.max(np.abs(d_rate[t > delay + 0.2])) > 10.0
    assert np.max(np.abs(pert.measured_t_h - plain.measured_t_h)[t > delay + 0.2]) > 10.0


def test_input_filter_shapes_the_valve_current(cfg: SimGatewayConfig) -> None:
    eq = eq32_plant(NominalModel.from_config(cfg))
    _, tr = run_closed_loop(
        SimulatedReclaimer(cfg.sim),
        _constant(1.0),
        None,
        rate_hz=50.0,
        duration_s=2.0,
        setpoint=lambda t: 0.0,
        input_filter=eq.filter_s,
    )
    # Last physics step of each tick of the unit-step response of F (DC gain 1).
    t_ms = np.arange(2001) * 0.001
    response = np.asarray(control.step_response(eq.filter_s, T=t_ms).outputs).ravel()
    expected = response[np.round((tr.t_s + 0.019) / 0.001).astype(int)]
    assert np.allclose(tr.valve_ma, expected, atol=1e-3)
    assert tr.valve_ma[-1] == pytest.approx(1.0, abs=1e-3)


def test_shipped_controller_reaches_the_setpoint_on_the_simulator(cfg: SimGatewayConfig) -> None:
    controller = ReclaimController(ReclaimParams.from_config(cfg))
    adapter = ReclaimAdapter(controller)
    sim = SimulatedReclaimer(cfg.sim)
    _, tr = run_closed_loop(
        sim,
        adapter.step,
        adapter.initial_state(sim.state.theta_deg),
        rate_hz=cfg.loop.rate_hz,
        duration_s=80.0,
        setpoint=lambda t: 2000.0,
    )
    late = tr.t_s > 70.0
    assert np.all(np.abs(tr.rate_t_h[late] - 2000.0) < 0.05 * 2000.0)
    assert tr.final.stop_hits == 0
    with pytest.raises(ControlError):  # 1/300 s is not a whole number of physics steps
        run_closed_loop(sim, _constant(0.0), None, rate_hz=300.0, duration_s=1.0, setpoint=_zero)


def test_gain_schedule_factor_maps_the_cut_at_any_angle_to_the_design_angle(
    cfg: SimGatewayConfig,
) -> None:
    nominal = NominalModel.from_config(cfg)
    assert gain_schedule_factor(nominal, 45.0, 45.0) == 1.0
    for angle in (-55.0, -20.0, 0.0, 16.0, 42.0, 60.0):
        f = gain_schedule_factor(nominal, 45.0, angle)
        # f k(theta) = k(45): the same slew speed cuts k(45) |omega| at the design angle.
        assert f * nominal.rate_t_h(angle, 0.3) == pytest.approx(nominal.rate_t_h(45.0, 0.3))
    # The cut is widest at the centre (delta(0) = d1) and narrows with |theta|: towards the
    # centre the plant's gain rises, so the schedule lowers the controller's gain there.
    assert gain_schedule_factor(nominal, 45.0, 0.0) < gain_schedule_factor(nominal, 45.0, 16.0)
    assert gain_schedule_factor(nominal, 45.0, 16.0) < 1.0 < gain_schedule_factor(nominal, 45, 55)
    assert gain_schedule_factor(nominal, 45.0, -30.0) == pytest.approx(
        gain_schedule_factor(nominal, 45.0, 30.0)
    )
    with pytest.raises(ControlError):
        gain_schedule_factor(nominal, 45.0, math.nan)


def test_gain_scheduled_pid_inverts_k_theta_at_the_valve(cfg: SimGatewayConfig) -> None:
    """Defining property: the scheduled PID commands ``f = k(45)/k(theta)`` times what the
    plain PID commands on the same inputs, so the rate ``k(theta) |G i|`` the PID's output
    makes is ``k(45) |G i|`` at every angle; MANUAL passes the manual current through and the
    transfer to AUTO is bumpless; the valve limit holds; a Smith predictor is refused."""
    base = ReclaimController(ReclaimParams.from_config(cfg))
    smith = without_predictor(base.params.smith)
    smith = replace(smith, pid=replace(smith.pid, setpoint_ramp_t_h_s=math.inf))
    nominal = base.params.smith.nominal
    h = smith.pid.period_s
    limit = smith.pid.current_limit_ma
    manual = -1.6

    def run(
        scheduled: bool, angle_of: Callable[[int], float], swing_t_h: float, auto_s: float = 0.0
    ) -> np.ndarray:
        adapter = ReclaimAdapter(
            with_params(base, smith), auto_from_s=auto_s, manual_current_ma=manual
        )
        ctl = GainScheduledPidAdapter(adapter, nominal, 45.0) if scheduled else adapter
        state = ctl.initial_state(angle_of(0))
        rng = np.random.default_rng(7)
        out = []
        for k in range(round(40.0 / h)):
            y = 2000.0 + swing_t_h * math.sin(0.02 * k) + float(rng.normal(0.0, 30.0))
            state, u = ctl.step(state, Sample(k * h, 2000.0, y, angle_of(k), -0.4))
            out.append(u)
        return np.array(out)

    def drifting(k: int) -> float:
        return 50.0 - 30.0 * k * h / 40.0  # 50 -> 20 deg over the run

    f = np.array([gain_schedule_factor(nominal, 45.0, drifting(k)) for k in range(2000)])
    assert f.min() < 0.95 and f.max() > 1.0  # the schedule moves both ways
    sched, plain = run(True, drifting, 300.0), run(False, drifting, 300.0)
    assert np.max(np.abs(plain)) < limit / f.max()  # the clip does not act here
    assert np.allclose(sched, f * plain, rtol=1e-12, atol=1e-12)
    manual_ticks = round(2.0 / h)
    with_manual = run(True, drifting, 300.0, auto_s=2.0)
    # MANUAL: the manual current itself (after the slew limit's ramp from 0)
    assert np.allclose(with_manual[manual_ticks // 2 : manual_ticks], manual)
    assert abs(with_manual[manual_ticks] - manual) < 0.05  # bumpless into AUTO
    assert np.max(np.abs(sched - plain)) > 0.05  # the schedule changed the command
    assert np.array_equal(run(True, lambda k: 45.0, 300.0), run(False, lambda k: 45.0, 300.0))
    # Driven hard into the limit the scaled current is still within it.
    assert np.max(np.abs(run(True, lambda k: 60.0, 5000.0))) <= limit
    with pytest.raises(ControlError):  # a Smith predictor carries k(theta) already
        GainScheduledPidAdapter(ReclaimAdapter(base), nominal, 45.0)
