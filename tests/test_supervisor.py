"""The control-performance supervisor on synthetic error signals (pure step)."""

from __future__ import annotations

import math

from gateway.config import SupervisorConfig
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
