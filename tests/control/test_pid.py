"""Discrete PID: linear behaviour, limits (ramp, magnitude, slew), bumpless transfer, hold."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.control.design import nominal_loop, step_metrics
from gateway.control.model import NominalModel
from gateway.control.pid import Pid, PidGains, PidInputs, PidParams, PidState
from gateway.errors import ControlError


def _params(**kw: float) -> PidParams:
    base = dict(
        period_s=0.02,
        setpoint_weight=0.7,
        antiwindup_tracking_s=1.0,
        setpoint_ramp_t_h_s=math.inf,
        current_limit_ma=100.0,
        current_slew_ma_s=math.inf,
    )
    base.update(kw)
    return PidParams(gains=PidGains(1e-4, 1.5e-3, 1e-4, 0.3), **base)


def _rest() -> PidState:
    return PidState(0.0, 0.0, 0.0, 0.0, 0.0, tracking=False)


def test_linear_response_equals_the_design_polynomials(model: NominalModel) -> None:
    """The time-domain step() and design.py's transfer functions describe the same PID."""
    params = _params()
    pid = Pid(params)
    boom = model.discretise(50.0)
    k = model.output_gain(45.0)
    state, x = _rest(), boom.steady_state(0.0)
    ys, us = [], []
    for _ in range(3001):
        y = k * boom.output(x)
        state, out = pid.step(state, PidInputs(setpoint_t_h=500.0, feedback_t_h=y))
        x = boom.advance(x, out.current_ma)
        ys.append(y)
        us.append(out.current_ma)
    ref = step_metrics(nominal_loop(params, model, 45.0), 500.0, 60.0)
    np.testing.assert_allclose(ys, ref.rate_t_h, atol=1e-6)
    np.testing.assert_allclose(us, ref.current_ma, atol=1e-9)


def test_setpoint_weight_and_derivative_on_measurement() -> None:
    pid = Pid(_params(setpoint_weight=0.0))
    state, out = pid.step(_rest(), PidInputs(setpoint_t_h=1000.0, feedback_t_h=0.0))
    # b = 0: no proportional kick; derivative acts on y only: no derivative kick either.
    assert out.proportional_ma == 0.0
    assert out.derivative_ma == 0.0
    state, out = pid.step(state, PidInputs(setpoint_t_h=1000.0, feedback_t_h=10.0))
    assert out.derivative_ma < 0.0  # rising measurement is damped
    assert out.proportional_ma == pytest.approx(-1e-4 * 10.0)


step_inputs = st.lists(
    st.tuples(
        st.floats(-500.0, 6000.0),  # set-point t/h
        st.floats(-500.0, 6000.0),  # feedback t/h
        st.booleans(),  # auto
        st.floats(-5.0, 40.0),  # manual current mA
        st.one_of(st.just(math.inf), st.floats(0.0, 20.0)),  # cap mA
        st.booleans(),  # hold
    ),
    min_size=2,
    max_size=80,
)


@settings(max_examples=150, deadline=None)
@given(step_inputs)
def test_limits_hold_for_any_input_sequence(
    seq: list[tuple[float, float, bool, float, float, bool]],
) -> None:
    params = PidParams(
        gains=PidGains(5e-3, 2e-2, 1e-3, 0.1),
        period_s=0.02,
        setpoint_weight=1.0,
        antiwindup_tracking_s=0.5,
        setpoint_ramp_t_h_s=50.0,
        current_limit_ma=10.0,
        current_slew_ma_s=20.0,
    )
    pid = Pid(params)
    state = pid.initial_state()
    h = params.period_s
    prev_u, prev_r, prev_auto = state.current_ma, state.setpoint_ramped_t_h, False
    for sp, fb, auto, manual, cap, hold in seq:
        state, out = pid.step(state, PidInputs(sp, fb, auto, manual, cap, hold))
        u = out.current_ma
        assert 0.0 <= u <= params.current_limit_ma
        assert abs(u - prev_u) <= params.current_slew_ma_s * h + 1e-12
        if auto and prev_auto:
            assert abs(out.setpoint_ramped_t_h - prev_r) <= params.setpoint_ramp_t_h_s * h + 1e-9
        if hold:
            assert u == pytest.approx(max(0.0, prev_u - params.current_slew_ma_s * h))
        elif u > prev_u + 1e-12:  # rising only towards an admissible target
            assert u <= min(params.current_limit_ma, cap) + 1e-12
        prev_u, prev_r, prev_auto = u, out.setpoint_ramped_t_h, auto


def test_ramp_limit_is_followed_exactly() -> None:
    params = _params(setpoint_ramp_t_h_s=20.0)
    pid = Pid(params)
    state = pid.initial_state(setpoint_t_h=0.0)
    rs = []
    for _ in range(200):
        state, out = pid.step(state, PidInputs(setpoint_t_h=2000.0, feedback_t_h=0.0))
        rs.append(out.setpoint_ramped_t_h)
    np.testing.assert_allclose(np.diff(rs), 20.0 * 0.02, rtol=1e-12)


def test_bumpless_manual_to_auto() -> None:
    params = _params(current_slew_ma_s=20.0, setpoint_ramp_t_h_s=50.0)
    pid = Pid(params)
    state = pid.initial_state()
    for _ in range(100):  # manual at 2.5 mA, plant delivering 1800 t/h
        state, out = pid.step(state, PidInputs(2000.0, 1800.0, auto=False, manual_current_ma=2.5))
    assert out.current_ma == pytest.approx(2.5)
    state, out = pid.step(state, PidInputs(2000.0, 1800.0, auto=True))
    # The first AUTO output equals the last manual current: no bump.
    assert out.unlimited_ma == pytest.approx(2.5, abs=1e-12)
    assert out.current_ma == pytest.approx(2.5, abs=1e-12)
    # The ramped set-point starts at the feedback, not at the target.
    assert out.setpoint_ramped_t_h == pytest.approx(1800.0 + 50.0 * 0.02)


def test_hold_freezes_the_integrator_and_zeroes_the_output() -> None:
    params = _params(current_slew_ma_s=20.0)
    pid = Pid(params)
    state = pid.initial_state(current_ma=2.0, feedback_t_h=1800.0, setpoint_t_h=2000.0)
    state, _ = pid.step(state, PidInputs(2000.0, 1800.0))
    frozen = state.integral_ma
    outs = []
    for _ in range(500):
        state, out = pid.step(state, PidInputs(2000.0, 0.0, hold=True))
        outs.append(out.current_ma)
    assert state.integral_ma == frozen
    assert outs[-1] == 0.0
    assert outs[0] == pytest.approx(2.0 - 20.0 * 0.02)


def test_invalid_parameters_are_rejected() -> None:
    with pytest.raises(ControlError):
        _params(period_s=0.0)
    with pytest.raises(ControlError):
        PidParams(gains=PidGains(-1.0, 0.0, 0.0, 0.1), period_s=0.02)


def test_feedforward_adds_inside_the_limits_and_does_not_wind_up() -> None:
    """The feedforward current is added to P + I + D before the limits: it moves the output
    one for one, it is clamped like any term, and the back-calculation keeps the integral from
    winding up while the feedforward alone holds the output at the limit."""
    params = _params(current_limit_ma=5.0, antiwindup_tracking_s=0.02)
    pid = Pid(params)
    at_900 = PidState(1.0, 0.0, 900.0, 1000.0, 1.0, tracking=False)
    _, plain = pid.step(at_900, PidInputs(1000.0, 900.0))
    _, fed = pid.step(at_900, PidInputs(1000.0, 900.0, feedforward_ma=1.5))
    assert 0.0 < plain.current_ma < 2.0
    assert fed.current_ma == pytest.approx(plain.current_ma + 1.5)
    assert fed.feedforward_ma == 1.5
    state = PidState(0.0, 0.0, 1000.0, 1000.0, 0.0, tracking=False)
    for _ in range(500):  # 10 s with the feedforward beyond the limit and the error at 0
        state, out = pid.step(state, PidInputs(1000.0, 1000.0, feedforward_ma=8.0))
        assert out.current_ma == 5.0
    # Tracking pulled the integral down by the excess (the unlimited output is back at the
    # limit), so the output leaves the limit at once when the feedforward drops back.
    assert out.unlimited_ma == pytest.approx(5.0, abs=1e-9)
    assert state.integral_ma == pytest.approx(5.0 - 8.0 - out.proportional_ma, abs=1e-9)
    _, out = pid.step(state, PidInputs(1000.0, 1000.0, feedforward_ma=4.0))
    assert out.current_ma == pytest.approx(5.0 - 4.0, abs=1e-9)  # 8 -> 4 mA: 4 mA off the limit


def test_feedforward_is_ignored_outside_auto_and_bumpless_into_auto() -> None:
    """In MANUAL and during a hold the feedforward does not reach the valve; the first AUTO
    tick starts from the applied current whatever the feedforward (the integral takes the
    difference)."""
    pid = Pid(_params())
    state = pid.initial_state(current_ma=3.0, feedback_t_h=1500.0)
    state, out = pid.step(
        state, PidInputs(2000.0, 1500.0, auto=False, manual_current_ma=3.0, feedforward_ma=9.0)
    )
    assert out.current_ma == 3.0 and out.feedforward_ma == 0.0
    _, out = pid.step(state, PidInputs(2000.0, 1500.0, hold=True, feedforward_ma=9.0))
    assert out.current_ma == 0.0 and out.feedforward_ma == 0.0
    _, out = pid.step(state, PidInputs(1500.0, 1500.0, feedforward_ma=2.5))
    assert out.current_ma == pytest.approx(3.0, abs=1e-9)
    assert out.integral_ma == pytest.approx(3.0 - 2.5 - out.proportional_ma - out.derivative_ma)
