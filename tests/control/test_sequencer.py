"""Slew sequencer: phases, and a closed-loop slew pass with reversals inside the hard limits."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from gateway.control.design import TuneResult
from gateway.control.model import NominalModel
from gateway.control.sequencer import (
    Phase,
    Sequencer,
    SequencerInputs,
    SequencerParams,
)
from gateway.control.smith import SmithInputs, SmithParams, SmithPredictor
from gateway.errors import ControlError
from tests.control.plant import LinearPlant

SOFT = 20.0  # soft limits +-20 deg (the arc ends)
HARD = 22.0  # hard stops +-22 deg


def _params(model: NominalModel, rate_hz: float = 50.0) -> SequencerParams:
    return SequencerParams(
        arc_min_deg=-SOFT,
        arc_max_deg=SOFT,
        decel_zone_deg=3.0,
        reversal_speed_deg_s=0.05,
        advance_pause_s=5.0,
        dc_gain_deg_s_per_ma=model.dc_gain_deg_s_per_ma(),
        period_s=1.0 / rate_hz,
    )


def test_phases_and_profile(model: NominalModel) -> None:
    seq = Sequencer(_params(model))
    state = seq.initial_state(angle_deg=0.0)
    assert state.direction == 1
    state, out = seq.step(state, SequencerInputs(10.0, 0.33))
    assert out.phase is Phase.SLEW and math.isinf(out.current_cap_ma) and not out.hold
    caps = []
    for angle in (17.5, 18.0, 19.0, 19.9):
        state, out = seq.step(state, SequencerInputs(angle, 0.33))
        assert out.phase is Phase.DECEL
        caps.append(out.speed_cap_deg_s)
    assert caps == sorted(caps, reverse=True) and caps[0] <= 0.33
    # The cap is the constant-deceleration profile v0 sqrt(d / zone).
    assert caps[2] == pytest.approx(0.33 * math.sqrt(1.0 / 3.0))
    assert out.current_cap_ma == pytest.approx(out.speed_cap_deg_s / model.dc_gain_deg_s_per_ma())
    state, out = seq.step(state, SequencerInputs(20.0, 0.01))
    assert out.phase is Phase.HOLD and out.hold and out.advance_request
    assert out.current_cap_ma == 0.0
    ticks = 0
    while out.hold:
        state, out = seq.step(state, SequencerInputs(20.0, 0.0))
        ticks += 1
    assert ticks == seq.params.pause_ticks == 250  # 5 s at 50 Hz
    assert out.direction == -1 and out.phase is Phase.SLEW


def test_hold_waits_for_the_boom_to_stop(model: NominalModel) -> None:
    seq = Sequencer(_params(model))
    state = seq.initial_state(angle_deg=19.0, direction=1)
    state, out = seq.step(state, SequencerInputs(20.1, 0.2))  # beyond the end: hold
    assert out.hold
    for _ in range(1000):
        state, out = seq.step(state, SequencerInputs(20.1, 0.2))  # still moving
    assert out.hold and out.direction == 1
    state, out = seq.step(state, SequencerInputs(20.1, 0.0))
    assert not out.hold and out.direction == -1


def test_invalid_parameters(model: NominalModel) -> None:
    with pytest.raises(ControlError):
        replace(_params(model), decel_zone_deg=25.0)
    with pytest.raises(ControlError):
        Sequencer(_params(model)).initial_state(0.0, direction=0)


@pytest.mark.parametrize("plant_gain", [0.7, 1.0, 1.3])
def test_slew_pass_with_reversals_stays_inside_the_limits(
    model: NominalModel, tuned: TuneResult, plant_gain: float
) -> None:
    """Closed loop: Smith predictor + sequencer + a linear plant whose boom gain is off by
    -30 %..+30 %. Three reversals; the angle never passes a hard stop and overshoots a soft
    limit by at most 0.05 deg; the rate comes back to the set-point (3 %) on every pass and
    never exceeds ``max(1, g) + 10 %`` of it (no windup on resume)."""
    rate = 50.0
    setpoint = 2000.0
    smith = SmithPredictor(SmithParams.build(model, tuned.params))
    seq = Sequencer(_params(model, rate))
    plant = LinearPlant(
        boom=model.discretise(rate),
        nominal=model,
        delay=model.delay(rate),
        gain=plant_gain,
        angle_deg=0.0,
    )
    s_state = smith.initial_state(angle_deg=0.0)
    q_state = seq.initial_state(angle_deg=0.0)
    n = int(620 * rate)
    theta = np.empty(n)
    rate_meas = np.empty(n)
    current = np.empty(n)
    hold = np.zeros(n, dtype=bool)
    direction = np.empty(n)
    for k in range(n):
        q, angle, speed = plant.measure()
        q_state, so = seq.step(q_state, SequencerInputs(angle, speed))
        s_state, out = smith.step(
            s_state,
            SmithInputs(setpoint, q, angle, current_cap_ma=so.current_cap_ma, hold=so.hold),
        )
        plant.apply(so.direction * out.current_ma)
        theta[k], rate_meas[k], current[k] = angle, q, out.current_ma
        hold[k], direction[k] = so.hold, so.direction

    reversals = int(np.count_nonzero(np.diff(direction) != 0))
    assert reversals >= 3
    assert theta.min() > -HARD and theta.max() < HARD
    assert theta.max() <= SOFT + 0.05 and theta.min() >= -SOFT - 0.05
    # In every hold the applied current reaches zero.
    ends = np.nonzero(hold[:-1] & ~hold[1:])[0]
    assert ends.size >= 3 and np.all(current[ends] == 0.0)
    # After the first reversal (the start-up ramp is over) the rate is back at the set-point
    # in the middle of each pass (|theta| < 5 deg), and no resume overshoots by windup.
    mid = (np.abs(theta) < 5.0) & (np.arange(n) > ends[0])
    assert np.count_nonzero(mid) > 2 * 10 * rate  # two passes through the middle at least
    assert np.all(np.abs(rate_meas[mid] - setpoint) < 0.03 * setpoint)
    # A boom gain error g shows up in full for one delay after a resume (nothing can see it
    # earlier); beyond that, windup would add to it.
    assert rate_meas.max() < (max(1.0, plant_gain) + 0.10) * setpoint
