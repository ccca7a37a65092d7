"""The distance-based delay line: exact through belt-speed changes, time-based fallback."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from gateway.control.model import NominalModel
from gateway.control.smith import SmithInputs, SmithParams, SmithPredictor
from gateway.errors import ControlError
from gateway.sim.belt import Belt
from gateway.sim.config import BeltConfig
from tests.control.conftest import template_params

RATE_HZ = 50.0
H = 1.0 / RATE_HZ
SPEED_M_S = 4.0
DELAY_S = 7.8
ANGLE_DEG = 30.0


def _smith(model: NominalModel, *, distance: bool = True) -> SmithPredictor:
    return SmithPredictor(
        SmithParams.build(
            model,
            template_params(RATE_HZ),
            belt_length_m=DELAY_S * SPEED_M_S if distance else 0.0,
            belt_speed_min_m_s=1.0,
        )
    )


def _current(t: float) -> float:
    """Manual current steps (mA) that make the cut rate move."""
    return 1.0 + 1.5 * (t >= 2.0) - 1.0 * (t >= 20.0) + 0.8 * (t >= 31.0)


def _run(
    smith: SmithPredictor,
    profile: tuple[tuple[float, float], ...],
    duration_s: float,
    speed_seen: Callable[[float], bool] = lambda t: True,
) -> dict[str, np.ndarray]:
    """Open loop (MANUAL): the plant is the nominal model itself, carried by a simulated
    distance-based belt with the speed ``profile``; the predictor sees the belt's speed."""
    p = smith.params
    belt = Belt(
        BeltConfig(delay_s=DELAY_S, spreading_time_constant_s=0.0, speed_profile=profile), H
    )
    boom = p.boom
    x = boom.steady_state(0.0)
    state = smith.initial_state(angle_deg=ANGLE_DEG)
    k_gain = p.nominal.output_gain(ANGLE_DEG)
    rows = []
    for k in range(round(duration_s / H)):
        t = k * H
        u = _current(t)
        measured = belt.push(k_gain * abs(boom.output(x)))
        seen = speed_seen(t)
        state, out = smith.step(
            state,
            SmithInputs(
                setpoint_t_h=0.0,
                measured_rate_t_h=measured,
                angle_deg=ANGLE_DEG,
                auto=False,
                manual_current_ma=u,
                belt_speed_m_s=belt.speed_m_s if seen else None,
            ),
        )
        rows.append((t, measured, out.predicted_delayed_t_h, out.delay_s, out.belt_speed_fallback))
        x = boom.advance(x, out.current_ma)
    a = np.array(rows)
    return {"t": a[:, 0], "y": a[:, 1], "yd": a[:, 2], "delay": a[:, 3], "fallback": a[:, 4]}


def test_distance_line_predicts_exactly_through_speed_steps_and_drift(
    model: NominalModel,
) -> None:
    # -25 % at 5 s, +25 % at 25 s, then a ramp back to nominal.
    profile = ((5.0, 1.0), (5.0, 0.75), (25.0, 0.75), (25.0, 1.25), (35.0, 1.25), (45.0, 1.0))
    r = _run(_smith(model), profile, 60.0)
    assert not r["fallback"].any()
    np.testing.assert_allclose(r["yd"], r["y"], atol=1e-6 * np.max(r["y"]))
    # The delay is the belt length over the speed once a whole belt ran at that speed.
    at = lambda t: round(t / H)  # noqa: E731
    assert r["delay"][at(4.0)] == pytest.approx(DELAY_S, abs=1e-6)
    assert r["delay"][at(24.0)] == pytest.approx(DELAY_S / 0.75, abs=1e-6)
    assert r["delay"][at(34.0)] == pytest.approx(DELAY_S / 1.25, abs=1e-6)


def test_time_based_line_mispredicts_the_same_speed_step(model: NominalModel) -> None:
    profile = ((5.0, 1.0), (5.0, 0.75))
    r = _run(_smith(model, distance=False), profile, 40.0)
    error = np.max(np.abs(r["yd"] - r["y"]))
    assert error > 0.2 * np.max(r["y"])  # a 2.6 s delay error across the rate steps


def test_missing_speed_falls_back_to_the_time_line_with_an_alarm(model: NominalModel) -> None:
    """Speed lost 20..24 s: fallback at once at the last delay; after it returns, the line
    stays time-based until a whole belt length has been measured again."""
    profile = ((5.0, 1.0), (5.0, 0.8))
    lost = (20.0, 24.0)
    r = _run(_smith(model), profile, 40.0, lambda t: not (lost[0] <= t < lost[1]))
    t, fb = r["t"], r["fallback"].astype(bool)
    assert not fb[t < lost[0]].any()
    assert fb[(t >= lost[0]) & (t < lost[1])].all()
    # The delay held through the loss is the distance delay just before it.
    before = r["delay"][t < lost[0]][-1]
    assert before == pytest.approx(DELAY_S / 0.8, abs=1e-6)
    assert np.allclose(r["delay"][(t >= lost[0]) & (t < lost[1])], before, atol=H)
    back = t[~fb & (t >= lost[1])][0]
    assert lost[1] + DELAY_S / 0.8 - 2 * H <= back <= lost[1] + DELAY_S / 0.8 + 2 * H
    # With the speed constant through the loss, the fallback delay was right: still exact.
    np.testing.assert_allclose(r["yd"], r["y"], atol=1e-3 * np.max(r["y"]))


def test_implausible_speeds_count_as_missing(model: NominalModel) -> None:
    smith = _smith(model)
    state = smith.initial_state(angle_deg=ANGLE_DEG)
    for v in (0.5, math.nan, math.inf, 100.0, None):
        state, out = smith.step(
            state,
            SmithInputs(0.0, 0.0, ANGLE_DEG, auto=False, belt_speed_m_s=v),
        )
        assert out.belt_speed_fallback, v


def test_belt_parameters_are_validated(model: NominalModel) -> None:
    with pytest.raises(ControlError):
        SmithParams.build(model, template_params(RATE_HZ), belt_length_m=-1.0)
    with pytest.raises(ControlError):  # the slowest speed must be below the nominal one
        SmithParams.build(
            model, template_params(RATE_HZ), belt_length_m=31.2, belt_speed_min_m_s=5.0
        )
    p = SmithParams.build(model, template_params(RATE_HZ), belt_length_m=31.2)
    assert p.nominal_belt_speed_m_s == pytest.approx(4.0)
    assert p.longest_delay.delay_s == pytest.approx(31.2 / 1.0, abs=H)
