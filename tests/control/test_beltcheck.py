"""The belt-speed plausibility checks (gateway.control.beltcheck), on synthetic inputs."""

from __future__ import annotations

import math
from collections.abc import Callable

from gateway.control.beltcheck import (
    BeltCheckInputs,
    BeltCheckParams,
    BeltCheckState,
    BeltSpeedFault,
    step,
)

H = 0.02
L_M = 31.2  # 7.8 s at 4 m/s
P = BeltCheckParams(period_s=H, belt_length_m=L_M, accel_max_m_s2=0.5, window_s=0.5)
RATE = 2000.0


def run(
    speed: Callable[[float], float],
    seconds: float,
    *,
    true_speed: Callable[[float], float] | None = None,
    data_delay: Callable[[float], float | None] | None = None,
    p: BeltCheckParams = P,
) -> list[tuple[float, bool, BeltSpeedFault]]:
    """(t, fallback, fault) per tick; the frame's load follows the true speed."""
    st = BeltCheckState()
    out = []
    true = true_speed or speed
    for k in range(round(seconds / H)):
        t = k * H
        v_true = true(t)
        st, o = step(
            st,
            BeltCheckInputs(
                speed_m_s=speed(t),
                rate_t_h=RATE,
                load_kg_m=RATE / (3.6 * v_true),
                data_delay_s=L_M / v_true if data_delay is None else data_delay(t),
            ),
            p,
        )
        out.append((t, o.fallback, o.fault))
    return out


def first(rows: list[tuple[float, bool, BeltSpeedFault]]) -> float | None:
    return next((t for t, fb, _ in rows if fb), None)


def test_a_plausible_belt_passes() -> None:
    # start-up at 0.4 m/s^2, a +-25 % drift of 60 s period (0.105 m/s^2), noise of 5 mm/s
    def v(t: float) -> float:
        base = min(4.0, 1.0 + 0.4 * t)
        return base * (1 + 0.25 * math.sin(2 * math.pi * t / 60.0)) + 0.005 * math.sin(7 * t)

    assert first(run(v, 120.0)) is None


def test_a_step_is_an_acceleration_fault_at_once() -> None:
    rows = run(
        lambda t: 2.0 if t >= 10.0 else 4.0, 20.0, true_speed=lambda t: 2.0 if t >= 10 else 4.0
    )
    t = first(rows)
    assert t is not None and abs(t - 10.0) < 1.5 * H
    assert next(f for tt, _, f in rows if tt >= 10.0) is BeltSpeedFault.ACCELERATION


def test_just_over_the_acceleration_limit_is_caught_just_under_is_not() -> None:
    for accel, caught in ((0.45, False), (0.6, True)):

        def v(t: float, a: float = accel) -> float:
            return 4.0 - a * min(max(0.0, t - 1.0), 4.0)

        rows = run(v, 10.0)
        assert (first(rows) is not None) is caught, accel


def test_a_speed_rewritten_alone_fails_the_frame_check() -> None:
    # drift 4 -> 3 m/s over 60 s, the true belt at 4 m/s (the load says 4 m/s)
    rows = run(lambda t: 4.0 - t / 60.0, 30.0, true_speed=lambda t: 4.0)
    t = first(rows)
    # 2 % of 4 m/s is 0.08 m/s: 4.8 s into the drift
    assert t is not None and abs(t - 4.8) < 0.1, t
    assert next(f for tt, _, f in rows if tt >= t) is BeltSpeedFault.FRAME


def test_delay_mismatch_must_persist() -> None:
    p = P
    # implied 7.8 s, data 12 s (ratio 0.65): a blip of 1 s passes, 2 s of it latches
    blip = run(lambda t: 4.0, 10.0, data_delay=lambda t: 12.0 if 3.0 <= t < 4.0 else 7.8)
    assert first(blip) is None
    held = run(lambda t: 4.0, 10.0, data_delay=lambda t: 12.0 if t >= 3.0 else 7.8)
    t = first(held)
    assert t is not None and abs(t - 3.0 - p.delay_mismatch_s) < 2 * H
    assert next(f for tt, _, f in held if tt >= t) is BeltSpeedFault.DELAY
    # within the tolerance (ratio 1/1.25): never
    assert first(run(lambda t: 4.0, 10.0, data_delay=lambda t: 7.8 * 1.25)) is None


def test_fallback_holds_until_hold_s_of_plausible_data() -> None:
    # a 2 s glitch to 2 m/s, then the true speed again
    rows = run(lambda t: 2.0 if 5.0 <= t < 7.0 else 4.0, 30.0, true_speed=lambda t: 4.0)
    on = [t for t, fb, _ in rows if fb]
    assert on[0] == 5.0
    # back to 4 m/s at 7 s, the reference slews back by 7 + 2/0.5 s at worst; then hold_s
    assert 7.0 + P.hold_s - H <= on[-1] <= 7.0 + 4.0 + P.hold_s
    assert all(fb for t, fb, _ in rows if on[0] <= t <= on[-1])  # no flapping


def test_a_lie_that_holds_never_comes_back() -> None:
    # steps to 2 m/s and holds: the reference catches up, but the frame keeps disagreeing
    rows = run(lambda t: 2.0 if t >= 5.0 else 4.0, 60.0, true_speed=lambda t: 4.0)
    assert rows[-1][1] and first(rows) == 5.0


def test_off_without_an_acceleration_limit() -> None:
    p = BeltCheckParams(period_s=H, belt_length_m=L_M, accel_max_m_s2=0.0)
    assert first(run(lambda t: 2.0 if t >= 1 else 4.0, 5.0, true_speed=lambda t: 4.0, p=p)) is None


def test_missing_speed_is_not_judged() -> None:
    st, o = step(BeltCheckState(), BeltCheckInputs(speed_m_s=None), P)
    assert st == BeltCheckState() and not o.use_speed and not o.fallback
