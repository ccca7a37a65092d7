"""The control-performance supervisor on synthetic error signals (pure step)."""

from __future__ import annotations

import math
from collections.abc import Callable

from gateway.config import SupervisorAction, SupervisorConfig
from gateway.safety import NO_ALARM, Alarm
from gateway.supervisor import SupervisorInputs, SupervisorState, step

CFG = SupervisorConfig()


def run(error: callable, seconds: float = 300.0, **kw: object) -> list[tuple[float, Alarm, bool]]:  # type: ignore[valid-type]
    st = SupervisorState()
    changes = []
    for k in range(int(seconds * 50)):
        t = k * 0.02
        st, _, ch = step(
            st,
            SupervisorInputs(t, True, 2000.0, 2000.0 - error(t), **kw),
            CFG,  # type: ignore[arg-type]
        )
        changes += [(t, c.alarm, c.raised) for c in ch]
    return changes


def test_quiet_on_good_tracking() -> None:
    assert run(lambda t: 50.0 * math.sin(t / 3.0)) == []


def test_sustained_tracking_error() -> None:
    (t, alarm, raised), *_ = run(lambda t: 600.0 if t > 10 else 0.0)
    assert alarm == Alarm.TRACKING_ERROR and raised
    assert abs(t - 10.0 - CFG.tracking_error_s) < 0.05


def test_oscillation() -> None:
    changes = run(lambda t: 800.0 * math.sin(2 * math.pi * t / 40.0))
    assert (Alarm.OSCILLATION, True) in {(a, r) for _, a, r in changes}


def test_pinned_adaptation_and_clear() -> None:
    changes = run(
        lambda t: 0.0, delay_estimate_s=9.8, delay_range_s=(5.8, 9.8), gain_range=(0.5, 2.0)
    )
    assert changes[0][1] == Alarm.ADAPTATION_PINNED and changes[0][0] >= CFG.pinned_s
    _, bits, ch = step(
        SupervisorState(alarms=Alarm.ADAPTATION_PINNED),
        SupervisorInputs(0.0, False, 0.0, 0.0),
        CFG,
    )
    assert bits == NO_ALARM and ch[0].alarm == Alarm.ADAPTATION_PINNED and not ch[0].raised


def _run_states(
    cfg: SupervisorConfig, seconds: float, auto: Callable[[float], bool] = lambda t: True
) -> list[tuple[float, bool, Alarm]]:
    """Pinned delay estimate throughout; (t, fallback latched, bits) per tick."""
    st = SupervisorState()
    out = []
    for k in range(int(seconds * 50)):
        t = k * 0.02
        st, bits, _ = step(
            st,
            SupervisorInputs(
                t, auto(t), 2000.0, 2000.0, delay_estimate_s=9.8, delay_range_s=(5.8, 9.8)
            ),
            cfg,
        )
        out.append((t, st.fallback, bits))
    return out


def test_default_action_is_fallback_latched_until_auto_is_left() -> None:
    assert CFG.effective_action == SupervisorAction.FALLBACK
    rows = _run_states(CFG, 80.0, auto=lambda t: not 60.0 <= t < 61.0)
    on = next(t for t, fb, _ in rows if fb)
    assert abs(on - CFG.pinned_s) < 0.05
    assert all(fb for t, fb, _ in rows if on <= t < 60.0)  # latched
    assert not any(fb for t, fb, _ in rows if 60.0 <= t < 61.0 + CFG.pinned_s - 0.1)  # cleared


def test_alarm_action_and_the_old_trip_switch() -> None:
    alarm_only = SupervisorConfig(action=SupervisorAction.ALARM)
    rows = _run_states(alarm_only, 40.0)
    assert not any(fb for _, fb, _ in rows) and rows[-1][2] & Alarm.ADAPTATION_PINNED
    assert SupervisorConfig(trip=True).effective_action == SupervisorAction.TRIP
    assert SupervisorConfig(action=SupervisorAction.TRIP).effective_action == SupervisorAction.TRIP
    assert not any(fb for _, fb, _ in _run_states(SupervisorConfig(trip=True), 40.0))


def test_tracking_error_alone_does_not_fall_back() -> None:
    st = SupervisorState()
    for k in range(80 * 50):
        st, bits, _ = step(st, SupervisorInputs(k * 0.02, True, 2000.0, 1400.0), CFG)
    assert bits & Alarm.TRACKING_ERROR and not st.fallback
