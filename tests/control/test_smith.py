"""Smith predictor: defining property, windup, rates, robustness to Eq 32 and delay error."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import control
import numpy as np
import pytest

from gateway.control.design import TuneResult, eq32_polynomials, tune
from gateway.control.model import DelaySpec, NominalModel
from gateway.control.pid import Pid, PidInputs, PidParams
from gateway.control.sequencer import SequencerInputs
from gateway.control.smith import (
    FILTERED_SMITH,
    SMITH,
    SmithInputs,
    SmithParams,
    SmithPredictor,
    SmithState,
)
from gateway.errors import ControlError
from tests.control.conftest import template_params
from tests.control.plant import LinearPlant, boom_from_tf

FloatArray = np.ndarray


def _pid(
    tuned: TuneResult,
    rate_hz: float,
    *,
    current_limit_ma: float | None = None,
    setpoint_ramp_t_h_s: float | None = None,
) -> PidParams:
    p = replace(tuned.params, period_s=1.0 / rate_hz)
    if current_limit_ma is not None:
        p = replace(p, current_limit_ma=current_limit_ma)
    if setpoint_ramp_t_h_s is not None:
        p = replace(p, setpoint_ramp_t_h_s=setpoint_ramp_t_h_s)
    return p


def _run_smith(
    smith: SmithPredictor,
    plant: LinearPlant,
    duration_s: float,
    setpoint: float | FloatArray,
    cap_until_s: float = 0.0,
    cap_ma: float = math.inf,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    rate = 1.0 / smith.params.pid.period_s
    n = round(duration_s * rate)
    sp = np.broadcast_to(np.asarray(setpoint, dtype=float), (n,))
    state = smith.initial_state(angle_deg=plant.angle_deg)
    q_out, u_out = np.empty(n), np.empty(n)
    for k in range(n):
        q, theta, _ = plant.measure()
        cap = cap_ma if k / rate < cap_until_s else math.inf
        state, out = smith.step(state, SmithInputs(float(sp[k]), q, theta, current_cap_ma=cap))
        plant.apply(out.current_ma)
        q_out[k], u_out[k] = q, out.current_ma
    return np.arange(n) / rate, q_out, u_out


@pytest.mark.parametrize("predictor", [SMITH, FILTERED_SMITH])
def test_perfect_model_equals_the_delay_free_loop_delayed(
    model: NominalModel, tuned: TuneResult, predictor: str
) -> None:
    """Defining property: with a perfect model the Smith loop is the delay-free loop, delayed.

    Holds through the limits (current limit and slew rate active here) and with the gain
    k(theta) varying along the slew, because the predictor is fed the applied current.
    """
    rate = 50.0
    pid_params = _pid(tuned, rate, current_limit_ma=2.0, setpoint_ramp_t_h_s=math.inf)
    smith = SmithPredictor(SmithParams.build(model, pid_params, predictor=predictor))
    boom = model.discretise(rate)
    delayed = LinearPlant(boom=boom, nominal=model, delay=model.delay(rate), angle_deg=-20.0)
    free = LinearPlant(
        boom=boom, nominal=model, delay=DelaySpec(0, 0.0, 1.0 / rate), angle_deg=-20.0
    )
    n = int(60 * rate)
    setpoint = np.where(np.arange(n) < 20 * rate, 1500.0, 2500.0)
    _, q_smith, u_smith = _run_smith(smith, delayed, 60.0, setpoint)

    pid = Pid(pid_params)
    state = pid.initial_state()
    q_free, u_free = np.empty(n), np.empty(n)
    for k in range(n):
        q, _, _ = free.measure()
        state, out = pid.step(state, PidInputs(float(setpoint[k]), q))
        free.apply(out.current_ma)
        q_free[k], u_free[k] = q, out.current_ma

    d = smith.params.delay.ticks
    assert smith.params.delay.fraction == 0.0 and d == 390
    assert np.max(u_smith) == pytest.approx(2.0)  # the current limit was active
    np.testing.assert_allclose(u_smith, u_free, atol=1e-9)
    np.testing.assert_allclose(q_smith[d:], q_free[:-d], atol=1e-6)
    assert np.all(q_smith[:d] == 0.0)


def test_no_windup_after_a_long_saturation(model: NominalModel, tuned: TuneResult) -> None:
    """120 s with the current capped at 1 mA (rate ~915 t/h for a 2000 t/h set-point), then
    released: with the recommended tracking time the measured rate overshoots the set-point
    by at most 1 %; without anti-windup by more than 100 %."""
    rate = 50.0

    def overshoot(params: PidParams) -> float:
        smith = SmithPredictor(SmithParams.build(model, params))
        plant = LinearPlant(
            boom=model.discretise(rate),
            nominal=model,
            delay=model.delay(rate),
            angle_deg=45.0,
            fixed_angle=True,
        )
        t, q, _ = _run_smith(smith, plant, 200.0, 2000.0, cap_until_s=120.0, cap_ma=1.0)
        assert q[(t > 100) & (t < 120)].max() < 0.5 * 2000.0  # it was saturated
        assert q[-1] == pytest.approx(2000.0, rel=1e-3)  # and it recovers
        return float(q[t > 120].max() / 2000.0 - 1.0)

    shipped = _pid(tuned, rate, setpoint_ramp_t_h_s=math.inf)
    assert tuned.recommended_tracking_s == shipped.antiwindup_tracking_s
    assert overshoot(shipped) <= 0.01
    assert overshoot(replace(shipped, antiwindup_tracking_s=math.inf)) > 1.0


def _continuous_reference(model: NominalModel, tuned: TuneResult) -> control.TransferFunction:
    """Continuous-time r -> y of the delay-free primary loop with the tuned PID."""
    g = tuned.gains
    tf_ = g.derivative_filter_s
    c_y = control.tf(
        [
            g.kd_ma_s_per_t_h + g.kp_ma_per_t_h * tf_,
            g.kp_ma_per_t_h + g.ki_ma_per_t_h_s * tf_,
            g.ki_ma_per_t_h_s,
        ],
        [tf_, 1.0, 0.0],
    )
    b = tuned.params.setpoint_weight
    c_r = control.tf([b * g.kp_ma_per_t_h, g.ki_ma_per_t_h_s], [1.0, 0.0])
    p = model.continuous_tf() * model.output_gain(45.0)
    return control.minreal(p * c_r / (1 + p * c_y), verbose=False)


def test_loop_at_10_15_50_100_hz_matches_continuous_time(
    model: NominalModel, tuned: TuneResult
) -> None:
    """Same gains at 10, 15, 50, 100 Hz: the delayed step response matches the continuous-time
    loop at common times (multiples of 0.2 s) within 0.6 h * step (first-order convergence of
    the forward-Euler integral)."""
    step = 2000.0
    ref_tf = _continuous_reference(model, tuned)
    t_fine = np.arange(0.0, 30.0, 1e-3)
    _, y_fine = control.step_response(ref_tf * step, t_fine)
    y_fine = np.squeeze(y_fine)
    errors = {}
    for rate in (10.0, 15.0, 50.0, 100.0):
        smith = SmithPredictor(
            SmithParams.build(model, _pid(tuned, rate, setpoint_ramp_t_h_s=math.inf))
        )
        plant = LinearPlant(
            boom=model.discretise(rate),
            nominal=model,
            delay=model.delay(rate),
            angle_deg=45.0,
            fixed_angle=True,
        )
        t, q, _ = _run_smith(smith, plant, 30.0, step)
        every = round(0.2 * rate)
        tc, qc = t[::every], q[::every]
        ref = np.interp(tc - model.delay_s, t_fine, y_fine, left=0.0)
        errors[rate] = float(np.max(np.abs(qc - ref)))
        assert errors[rate] <= 0.6 * step / rate, (rate, errors[rate])
    assert errors[100.0] < errors[50.0] < errors[15.0] < errors[10.0]


def test_robust_design_survives_eq32_and_a_longer_delay(model: NominalModel) -> None:
    """At 15 Hz (Eq 32's rate) the true boom is G_o + G_Delta and the true delay 5 % longer:
    the robust tuning stays stable and settles; an ITAE tuning without Eq 18 does not."""
    rate = 15.0
    h = 1.0 / rate
    g_true = control.tf(*model.arx_polynomials(), h) + control.tf(*eq32_polynomials(), h)
    true_boom = boom_from_tf(
        list(np.squeeze(g_true.num[0][0])), list(np.squeeze(g_true.den[0][0])), h
    )
    robust = tune(model, template_params(rate))
    unconstrained = tune(model, template_params(rate), margin=1e9)
    assert robust.robust.worst <= 0.5 + 1e-9
    assert unconstrained.robust.worst > 1.0

    def run(result: TuneResult) -> tuple[FloatArray, FloatArray]:
        params = replace(result.params, setpoint_ramp_t_h_s=50.0)
        smith = SmithPredictor(SmithParams.build(model, params))
        plant = LinearPlant(
            boom=true_boom,
            nominal=model,
            delay=model.delay(rate, 1.05 * model.delay_s),
            angle_deg=45.0,
            fixed_angle=True,
        )
        t, q, _ = _run_smith(smith, plant, 150.0, 2000.0)
        return t, q

    t, q = run(robust)
    late = q[t > 120.0]
    assert np.max(np.abs(late - 2000.0)) < 0.01 * 2000.0
    assert q.max() < 1.05 * 2000.0  # with the set-point ramp the delay error costs < 5 %
    t, q = run(unconstrained)
    assert np.ptp(q[t > 120.0]) > 0.5 * 2000.0  # sustained oscillation / limit cycle


@pytest.mark.parametrize("feedforward", [False, True])
def test_prediction_tracks_the_plant_through_a_cap_and_a_hold(
    model: NominalModel, feedforward: bool
) -> None:
    """The model is driven by the applied current: after caps and holds the prediction error
    is still zero for a perfect model (with or without the set-point feedforward)."""
    rate = 50.0
    params = template_params(rate)
    smith = SmithPredictor(SmithParams.build(model, params, setpoint_feedforward=feedforward))
    plant = LinearPlant(
        boom=model.discretise(rate), nominal=model, delay=model.delay(rate), angle_deg=10.0
    )
    state = smith.initial_state(angle_deg=10.0)
    worst = 0.0
    for k in range(int(60 * rate)):
        q, theta, _ = plant.measure()
        t = k / rate
        state, out = smith.step(
            state,
            SmithInputs(
                2000.0, q, theta, current_cap_ma=1.0 if 10 < t < 20 else math.inf, hold=30 < t < 40
            ),
        )
        plant.apply(out.current_ma)
        worst = max(worst, abs(out.prediction_error_t_h))
    assert worst < 1e-6


def test_filtered_predictor_rejects_an_output_disturbance(model: NominalModel) -> None:
    rate = 50.0
    params = replace(template_params(rate), setpoint_ramp_t_h_s=math.inf)
    smith = SmithPredictor(
        SmithParams.build(model, params, predictor=FILTERED_SMITH, prediction_filter_s=2.0)
    )
    plant = LinearPlant(
        boom=model.discretise(rate),
        nominal=model,
        delay=model.delay(rate),
        angle_deg=45.0,
        fixed_angle=True,
    )
    state = smith.initial_state(angle_deg=45.0)
    q_last = 0.0
    for k in range(int(200 * rate)):
        q, theta, _ = plant.measure()
        q_meas = q - (300.0 if k / rate > 60 else 0.0)  # e.g. a density drop seen at the scale
        state, out = smith.step(state, SmithInputs(2000.0, q_meas, theta))
        plant.apply(out.current_ma)
        q_last = q_meas
    assert q_last == pytest.approx(2000.0, abs=2.0)


def test_invalid_predictor_is_rejected(model: NominalModel) -> None:
    with pytest.raises(ControlError):
        SmithParams.build(model, template_params(), predictor="pade")


def test_controllers_from_the_shipped_config() -> None:
    from gateway.config import parse_config
    from gateway.control.sequencer import Sequencer, SequencerParams

    cfg = parse_config({"controller": {"predictor": "filtered_smith"}})
    params = SmithParams.from_config(cfg)
    assert params.predictor == FILTERED_SMITH
    assert params.pid.period_s == pytest.approx(1.0 / cfg.loop.rate_hz)
    assert params.pid.current_limit_ma == cfg.controller.current_limit_ma
    assert params.delay.delay_s == pytest.approx(cfg.plant.delay_s)
    seq = SequencerParams.from_config(cfg)
    assert (seq.arc_min_deg, seq.arc_max_deg) == (
        cfg.safety.soft_limit_min_deg,
        cfg.safety.soft_limit_max_deg,
    )
    smith = SmithPredictor(params)
    _, out = smith.step(smith.initial_state(), SmithInputs(2000.0, 0.0, 0.0))
    assert out.current_ma >= 0.0
    sequencer = Sequencer(seq)
    _, s_out = sequencer.step(sequencer.initial_state(0.0), SequencerInputs(0.0, 0.0))
    assert s_out.direction == 1 and not s_out.hold


def _predictor_and_plant(
    model: NominalModel,
    *,
    plant_gain: float = 1.0,
    true_delay_s: float | None = None,
    **smith: Any,
) -> tuple[SmithPredictor, LinearPlant]:
    """A predictor at 50 Hz (set-point ramp off; ``smith``: keywords of
    :meth:`SmithParams.build`) and a linear plant at 45 deg with ``plant_gain`` and the true
    delay ``true_delay_s`` (s, default the nominal)."""
    rate = 50.0
    params = replace(template_params(rate), setpoint_ramp_t_h_s=math.inf)
    predictor = SmithPredictor(SmithParams.build(model, params, **smith))
    plant = LinearPlant(
        boom=model.discretise(rate),
        nominal=model,
        delay=model.delay(rate, true_delay_s),
        angle_deg=45.0,
        fixed_angle=True,
        gain=plant_gain,
    )
    return predictor, plant


def _adaptive_run(
    model: NominalModel,
    *,
    plant_gain: float = 1.0,
    true_delay_s: float | None = None,
    gain_adaptation_s: float = 60.0,
    delay_range_s: float = 0.0,
    step_at_s: float = 100.0,
    high: tuple[tuple[float, float], ...] = (),
    not_free: tuple[tuple[float, float], ...] = (),
) -> tuple[SmithState, float]:
    """Ramp up to 1500 t/h in 5 s (the excitation), settle, step to 2000 t/h at
    ``step_at_s``; returns the final predictor state and the step's overshoot (fraction of
    2000 t/h). Before, the set-point is 2000 t/h within each (start, end) of ``high`` (s);
    within each (start, end) of ``not_free`` (s) the sequencer says the cut is not in free
    slew."""
    rate = 50.0
    smith, plant = _predictor_and_plant(
        model,
        plant_gain=plant_gain,
        true_delay_s=true_delay_s,
        gain_adaptation_s=gain_adaptation_s,
        delay_adaptation_range_s=delay_range_s,
    )
    state = smith.initial_state(angle_deg=45.0)
    peak = 0.0
    for k in range(int((step_at_s + 60.0) * rate)):
        t = k / rate
        q, theta, _ = plant.measure()
        sp = 2000.0 if t >= step_at_s else 1500.0 * min(1.0, t / 5.0)
        if any(t0 <= t < t1 for t0, t1 in high):
            sp = 2000.0
        free = not any(t0 <= t < t1 for t0, t1 in not_free)
        state, out = smith.step(state, SmithInputs(sp, q, theta, free_slew=free))
        plant.apply(out.current_ma)
        if t >= step_at_s:
            peak = max(peak, q)
    return state, peak / 2000.0 - 1.0


@pytest.mark.parametrize("plant_gain", [0.85, 1.2])
def test_gain_adaptation_learns_the_gain_error_and_removes_the_step_overshoot(
    model: NominalModel, plant_gain: float
) -> None:
    """A plant whose gain is off: after steady reclaiming the adapted predictor knows the
    gain, so the next set-point step overshoots far less than with the fixed nominal gain."""
    fixed, overshoot_fixed = _adaptive_run(
        model, plant_gain=plant_gain, gain_adaptation_s=0.0, step_at_s=300.0
    )
    adapted, overshoot_adapted = _adaptive_run(
        model, plant_gain=plant_gain, gain_adaptation_s=30.0, step_at_s=300.0
    )
    assert fixed.gain_estimate == 1.0
    assert adapted.gain_estimate == pytest.approx(plant_gain, rel=0.01)
    assert overshoot_adapted < 0.01
    if plant_gain > 1.0:
        # More gain than the model: until the measurement arrives the fixed predictor acts on
        # the model, so the 500 t/h step overshoots by about the gain error on the step.
        assert overshoot_fixed > 0.5 * (plant_gain - 1.0) * 500.0 / 2000.0
        assert overshoot_adapted < 0.5 * overshoot_fixed


def test_delay_adaptation_finds_a_longer_delay_and_removes_the_overshoot(
    model: NominalModel,
) -> None:
    """The start-up and one step up and down are the transients the estimate learns from
    (each takes about half of the error left); the next step no longer overshoots."""
    true_delay = 1.05 * model.delay_s

    def run(
        delay_range_s: float, high: tuple[tuple[float, float], ...]
    ) -> tuple[SmithState, float]:
        return _adaptive_run(
            model,
            plant_gain=1.08,
            true_delay_s=true_delay,
            step_at_s=220.0,
            delay_range_s=delay_range_s,
            high=high,
        )

    fixed, fixed_overshoot = run(0.0, ((100.0, 160.0),))
    adapted, overshoot = run(2.0, ((100.0, 160.0),))
    once, _ = run(2.0, ())
    assert fixed.delay_estimate_s is None
    assert adapted.delay_estimate_s == pytest.approx(true_delay, abs=0.05)
    assert once.delay_estimate_s is not None
    assert abs(once.delay_estimate_s - true_delay) < 0.5 * (true_delay - model.delay_s)
    assert fixed_overshoot > 0.03
    assert overshoot < 0.01


def test_nothing_is_learnt_from_a_cut_outside_free_slew(model: NominalModel) -> None:
    """The output equation holds only in free slew: what is cut while the sequencer
    decelerates, holds or restarts teaches neither the delay nor the gain, nor moves the
    prediction error, while it passes the scale; the same transients in free slew teach both."""
    true_delay = 1.05 * model.delay_s
    run: dict[str, Any] = {
        "model": model,
        "plant_gain": 1.08,
        "true_delay_s": true_delay,
        "gain_adaptation_s": 30.0,
        "delay_range_s": 2.0,
        "high": ((100.0, 160.0),),
        "step_at_s": 220.0,
    }
    free, _ = _adaptive_run(**run)
    assert free.delay_estimate_s == pytest.approx(true_delay, abs=0.05)
    assert free.gain_estimate == pytest.approx(1.08, rel=0.01)
    # Nothing in free slew: nothing learnt, and the prediction error holds its start (0)
    # although the plant's gain is 8 % off the model's.
    blind, _ = _adaptive_run(**run, not_free=((0.0, 300.0),))
    assert blind.delay_estimate_s == model.delay_s
    assert blind.gain_estimate == 1.0
    assert blind.prediction_error_t_h == 0.0
    # Only the start-up marked: the blackout ends one delay + range + 5 lags after it, and
    # the later steps teach as before.
    late, _ = _adaptive_run(**run, not_free=((0.0, 40.0),))
    assert late.delay_estimate_s == pytest.approx(true_delay, abs=0.05)
    assert late.gain_estimate == pytest.approx(1.08, rel=0.01)


def test_a_plain_pid_keeps_its_feedback_outside_free_slew(model: NominalModel) -> None:
    """With the null model (a plain PID, the benchmark's rows 1 and 2) the prediction error is
    the measurement itself: it is fed back whatever the sequencer's phase."""
    from gateway.sim.closedloop import without_predictor

    smith, _ = _predictor_and_plant(model, delay_adaptation_range_s=2.0)
    plain = SmithPredictor(without_predictor(smith.params))
    state = plain.initial_state(angle_deg=45.0)
    for k in range(int(30.0 * 50)):
        measured = 1500.0 + 300.0 * math.sin(k / 50.0)
        state, out = plain.step(state, SmithInputs(2000.0, measured, 45.0, free_slew=k > 500))
        assert out.feedback_t_h == pytest.approx(measured)


def test_delay_estimate_stays_put_with_a_perfect_model_and_within_its_range(
    model: NominalModel,
) -> None:
    state, overshoot = _adaptive_run(model, delay_range_s=2.0)
    assert state.delay_estimate_s == pytest.approx(model.delay_s, abs=1.0 / 50.0)
    assert overshoot < 0.01
    far, _ = _adaptive_run(model, true_delay_s=model.delay_s + 3.0, delay_range_s=0.5)
    assert far.delay_estimate_s is not None
    assert far.delay_estimate_s <= model.delay_s + 0.5 + 1e-9


def test_gain_estimate_learns_only_in_steady_reclaiming(model: NominalModel) -> None:
    """Issue 19: with the true delay 1 s long, a gain estimate that learnt inside the step's
    transient would read the late measurement as a gain error. It holds while the delayed
    prediction moves (and for the delay range plus the lag after) and learns the true gain
    (1.2) at steady state within a few of its 10 s time constants."""
    rate = 50.0
    smith, plant = _predictor_and_plant(
        model,
        plant_gain=1.2,
        true_delay_s=model.delay_s + 1.0,
        gain_adaptation_s=10.0,
        delay_adaptation_range_s=2.0,
        measurement_lag_s=0.0,
    )
    assert smith.params.gain_quiet_s == pytest.approx(2.0)
    state = smith.initial_state(angle_deg=45.0)
    moving_changes: list[float] = []
    g_before_step = math.nan
    last_moving_t = -math.inf
    for k in range(int(160.0 * rate)):
        t = k / rate
        q, theta, _ = plant.measure()
        sp = 2000.0 if t >= 100.0 else 1500.0 * min(1.0, t / 5.0)
        g_prev, lagged_prev = state.gain_estimate, state.delayed_lagged_t_h
        state, out = smith.step(state, SmithInputs(sp, q, theta))
        plant.apply(out.current_ma)
        slope = abs(state.delayed_lagged_t_h - lagged_prev) * rate
        if slope >= 0.05 * sp:
            last_moving_t = t
        if t - last_moving_t < smith.params.gain_quiet_s:
            moving_changes.append(abs(state.gain_estimate - g_prev))
        if k == int(100.0 * rate) - 1:
            g_before_step = state.gain_estimate
    assert moving_changes and max(moving_changes) == 0.0
    assert g_before_step == pytest.approx(1.2, rel=0.01)
    assert state.gain_estimate == pytest.approx(1.2, rel=0.01)


def _feedforward_run(
    model: NominalModel,
    feedforward: bool,
    setpoint: Any,
    duration_s: float,
    *,
    current_ma: float = 0.0,
    auto: Any = lambda t: True,
    plant_gain: Any = lambda t: 1.0,
) -> tuple[FloatArray, FloatArray, FloatArray, int]:
    """(t, measured rate, current, delay ticks) of the predictor (set-point ramp off) on a
    perfect linear plant at 45 deg, both starting at rest at ``current_ma``; ``setpoint``,
    ``auto`` and ``plant_gain`` are functions of the time (s)."""
    smith, plant = _predictor_and_plant(model, setpoint_feedforward=feedforward)
    plant.x = smith.params.boom.steady_state(current_ma)
    rate = 1.0 / smith.params.pid.period_s
    state = smith.initial_state(current_ma=current_ma, angle_deg=45.0)
    plant.line = smith.initial_state(current_ma=current_ma, angle_deg=45.0).delay
    n = round(duration_s * rate)
    q_out, u_out = np.empty(n), np.empty(n)
    for k in range(n):
        t = k / rate
        plant.gain = plant_gain(t)
        q, theta, _ = plant.measure()
        state, out = smith.step(
            state,
            SmithInputs(setpoint(t), q, theta, auto=auto(t), manual_current_ma=current_ma),
        )
        plant.apply(out.current_ma)
        q_out[k], u_out[k] = q, out.current_ma
    return np.arange(n) / rate, q_out, u_out, smith.params.delay.ticks


def test_setpoint_feedforward_follows_a_ramp_one_delay_late(model: NominalModel) -> None:
    """A 1500 -> 2500 t/h ramp at 20 t/h/s on a perfect model: the 1-DOF primary follows it
    one delay late plus its velocity lag 1/(ki K) (~20 t/h behind); with the feedforward the
    measured rate is the set-point one delay late, within a few t/h (the slew limit)."""

    def ramp(t: float) -> float:
        return min(2500.0, 1500.0 + 20.0 * max(0.0, t - 10.0))

    current_1500 = 1500.0 / (model.output_gain(45.0) * model.discretise(50.0).dc_gain())
    err = {}
    for ff in (False, True):
        t, q, _, d = _feedforward_run(model, ff, ramp, 100.0, current_ma=current_1500)
        delayed = np.array([ramp(x - d / 50.0) for x in t])
        during = (t > 20.0 + d / 50.0) & (t < 60.0 + d / 50.0)
        err[ff] = float(np.max(np.abs(q - delayed)[during]))
        assert q[-1] == pytest.approx(2500.0, rel=1e-4)
        assert np.max(q) <= 2500.0 * 1.005  # no overshoot at the ramp's end
    assert err[False] > 15.0
    assert err[True] < 2.0


def test_setpoint_feedforward_leaves_the_feedback_loop_unchanged(model: NominalModel) -> None:
    """At a constant set-point the feedforward is a constant: the response to a plant gain
    change (the output disturbance the feedback is designed for, Eq 18) is the same current,
    tick for tick, with and without it."""
    k_dc = model.output_gain(45.0) * model.discretise(50.0).dc_gain()
    u0 = 2000.0 / k_dc
    runs = [
        _feedforward_run(
            model,
            ff,
            lambda t: 2000.0,
            60.0,
            current_ma=u0,
            plant_gain=lambda t: 1.15 if t >= 5.0 else 1.0,
        )
        for ff in (False, True)
    ]
    (_, q0, u_plain, _), (_, _, u_fed, _) = runs
    assert np.ptp(u_plain) > 0.1  # the disturbance was rejected ...
    assert q0[-1] == pytest.approx(2000.0, rel=1e-3)
    np.testing.assert_allclose(u_fed, u_plain, atol=1e-9)  # ... alike


def test_setpoint_feedforward_is_bumpless_from_manual(model: NominalModel) -> None:
    """MANUAL at 3 mA, then AUTO at the rate that current gives: the current does not move
    (the feedforward starts at the applied current and the integral takes the rest). Then a
    set-point step: the feedforward's current steps at the slew limit, so the rate settles
    (2 %) one delay plus about the model's own settling after it, where the 1-DOF primary
    needs its integral's seconds more."""
    k_dc = model.output_gain(45.0) * model.discretise(50.0).dc_gain()

    def settled_after_s(ff: bool) -> float:
        t, q, u, d = _feedforward_run(
            model,
            ff,
            lambda t: 3.0 * k_dc if t < 40.0 else 3.5 * k_dc,
            80.0,
            current_ma=3.0,
            auto=lambda t: t >= 20.0,
        )
        np.testing.assert_allclose(u[t < 40.0], 3.0, atol=1e-9)
        assert u[-1] == pytest.approx(3.5, rel=1e-4)
        outside = np.abs(q / (3.5 * k_dc) - 1.0) > 0.02
        return float(t[np.nonzero(outside)[0][-1] + 1] - 40.0 - d / 50.0)

    fed, plain = settled_after_s(True), settled_after_s(False)
    assert fed < 1.0
    assert plain > fed + 1.5


def test_setpoint_feedforward_is_read_from_the_config() -> None:
    """Off unless the config turns it on; a non-boolean is refused with the key named."""
    from gateway.config import parse_config
    from gateway.errors import ConfigError

    assert not SmithParams.from_config(parse_config({})).setpoint_feedforward
    on = parse_config({"controller": {"setpoint_feedforward": True}})
    assert SmithParams.from_config(on).setpoint_feedforward
    with pytest.raises(ConfigError, match="setpoint_feedforward"):
        parse_config({"controller": {"setpoint_feedforward": "sometimes"}})
