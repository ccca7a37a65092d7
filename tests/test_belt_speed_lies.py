"""Issue 18 part 2: a lying belt speed in the load-cell frame, in co-simulation.

The true belt runs at 4.0 m/s, the set-point is 2000 t/h; from 30 s every LOADCELL_TPDO1 the
gateway receives carries a rewritten speed (:mod:`gateway.sim.belt_lie`). Each lie must reach
the time-based fallback (BELT_SPEED_FALLBACK, bit 10) within 10 s, hold it, and the mean
|set-point - measured| afterwards must stay within 2x the honest run's over the same window.
The window starts one nominal delay after the fallback: what was cut before it is on the belt
and reaches the scale whatever the gateway does.
"""

from __future__ import annotations

import pytest

from drivers.contracts import EventKind
from gateway.safety import Alarm, State
from gateway.sim.belt_lie import (
    LIE_START_S,
    T_AUTO_S,
    BeltSpeedLie,
    LieRun,
    drift_lie,
    lie_cfg,
    run_lie,
    step_lie,
    window,
)

BOUND_S = 10.0
END_S = 55.0
DELAY_S = lie_cfg().plant.delay_s


@pytest.fixture(scope="module")
def honest() -> LieRun:
    return run_lie(None, END_S)


def _judge(run: LieRun, honest: LieRun, onset_s: float) -> tuple[float, str]:
    t, what = run.first_response_s(onset_s)
    assert t is not None, "no fallback and no trip"
    assert t - onset_s <= BOUND_S, (t - onset_s, what)
    after = window(run, t + DELAY_S, END_S)
    base = window(honest, t + DELAY_S, END_S)
    assert after["mean_error_t_h"] <= 2.0 * base["mean_error_t_h"], (after, base)
    assert after["ticks_not_auto"] == 0  # a fallback, not a stop
    return t, what


LIES = [
    step_lie("step_2", 2.0),
    step_lie("step_15.9", 15.9),
    step_lie("step_1.001", 1.001),
    drift_lie("drift_4_to_3_over_60s", 3.0, 60.0),
]


@pytest.mark.parametrize("lie", LIES, ids=[lie.name for lie in LIES])
def test_a_lying_belt_speed_falls_back_within_10_s(lie: BeltSpeedLie, honest: LieRun) -> None:
    run = run_lie(lie, END_S)
    t, what = _judge(run, honest, LIE_START_S)
    assert what.startswith("BELT_SPEED_FALLBACK"), what
    # Held, not flapping: raised once, never cleared, bit 10 in every report after it.
    fb = [e for e in run.events if e.alarm == Alarm.BELT_SPEED_FALLBACK]
    assert [e.kind for e in fb] == [EventKind.ALARM]
    assert all(r.alarms & Alarm.BELT_SPEED_FALLBACK for r in run.reports if r.time_s > t + 0.05)


def test_honest_scale_raises_nothing(honest: LieRun) -> None:
    assert not [e for e in honest.events if e.kind in (EventKind.ALARM, EventKind.TRIP)]
    assert honest.reports[-1].state == State.AUTO


def test_the_delay_check_catches_a_belt_the_speed_does_not_explain() -> None:
    """An honest 4 m/s, but the belt is 14 s long where the config says 7.8 s: the delay the
    speed implies and the delay the data show disagree (the frame check cannot see it, there
    is no jump). The delay check needs the belt-length trim to reach its limit and a transient
    first: it acts after ~24 s of AUTO here, not within 10 s (see the report)."""
    changes = {"sim.belt.delay_s": 14.0, "sim.belt.max_delay_s": 20.0}
    run = run_lie(None, 40.0, changes)
    t, what = run.first_response_s(0.0)
    assert t is not None and "delay check" in what, (t, what)
    assert t - T_AUTO_S <= 30.0, t
    fb = [e for e in run.events if e.alarm == Alarm.BELT_SPEED_FALLBACK]
    assert [e.kind for e in fb] == [EventKind.ALARM]  # held


def test_supervisor_falls_back_when_the_belt_checks_are_off(honest: LieRun) -> None:
    """With the plausibility checks off (old behaviour: the range check only), the 4 -> 2 m/s
    lie drives the loop into oscillation; the supervisor's default action now falls back to
    the time-based line with conservative gains, latched, instead of an alarm alone."""
    run = run_lie(step_lie("step_2", 2.0), 110.0, changes={"plant.belt_accel_max_m_s2": 0.0})
    t, what = run.first_response_s(LIE_START_S)
    assert t is not None and what.startswith("supervisor fallback"), what
    assert not [e for e in run.events if e.kind == EventKind.TRIP]
    late = window(run, 105.0, 110.0)
    assert late["mean_error_t_h"] < 100.0, late  # settled (without the action: > 1000)
