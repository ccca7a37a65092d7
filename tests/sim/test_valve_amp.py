"""Valve amplifier: state machine, watchdog, current loop and limits."""

from __future__ import annotations

import math

import pytest

from gateway.sim.config import ValveAmpConfig
from gateway.sim.valve_amp import AmpState, ValveAmp

H = 1e-3


def state(amp: ValveAmp) -> AmpState:
    """The amplifier's state (a call, so that type checkers do not narrow across commands)."""
    return amp.state


def run(
    amp: ValveAmp,
    t0: float,
    seconds: float,
    command: tuple[bool, bool, float] | None,
    every_s: float = 0.02,
) -> float:
    """Advance from t0 for ``seconds``, sending ``command`` every ``every_s`` (None: silence)."""
    n = round(seconds / H)
    per = round(every_s / H)
    for k in range(n):
        t = t0 + k * H
        if command is not None and k % per == 0:
            amp.command(t, *command)
        amp.update(t + H)
    return t0 + n * H


def test_follows_setpoint_through_the_current_loop_lag_when_enabled() -> None:
    cfg = ValveAmpConfig(current_loop_time_constant_s=0.002)
    amp = ValveAmp(cfg, H)
    assert state(amp) is AmpState.DISABLED and amp.status(0.0).ready
    amp.command(0.0, True, False, 4.0)
    assert state(amp) is AmpState.ENABLED
    amp.update(H)
    amp.update(2 * H)
    assert amp.current_ma == pytest.approx(4.0 * (1.0 - math.exp(-1.0)), rel=1e-9)
    run(amp, 2 * H, 0.05, (True, False, 4.0))
    assert amp.current_ma == pytest.approx(4.0, rel=1e-6)
    st = amp.status(0.05)
    assert st.enabled and st.ready and not st.fault


def test_current_is_limited() -> None:
    amp = ValveAmp(ValveAmpConfig(current_limit_ma=10.0), H)
    run(amp, 0.0, 0.1, (True, False, 25.0))
    assert amp.current_ma == pytest.approx(10.0)
    run(amp, 0.1, 0.1, (True, False, -25.0))
    assert amp.current_ma == pytest.approx(-10.0)


def test_disable_returns_to_null() -> None:
    amp = ValveAmp(ValveAmpConfig(), H)
    t = run(amp, 0.0, 0.1, (True, False, 3.0))
    t = run(amp, t, 0.1, (False, False, 3.0))
    assert state(amp) is AmpState.DISABLED
    assert abs(amp.current_ma) < 1e-9


def test_watchdog_nulls_the_current_when_frames_stop() -> None:
    cfg = ValveAmpConfig(watchdog_timeout_s=0.1)
    amp = ValveAmp(cfg, H)
    t = run(amp, 0.0, 0.5, (True, False, 3.0))
    t_last = amp.last_command_s
    quiet = cfg.watchdog_timeout_s - (t - t_last) - 0.005
    t = run(amp, t, quiet, None)  # still inside the timeout since the last frame
    assert state(amp) is AmpState.ENABLED and amp.current_ma == pytest.approx(3.0)
    t = run(amp, t, 0.1, None)
    assert state(amp) is AmpState.DISABLED and amp.watchdog_trips == 1
    assert t - t_last > cfg.watchdog_timeout_s
    assert abs(amp.current_ma) < 1e-6
    # frames resume: it re-enables (no latch by default)
    run(amp, t, 0.1, (True, False, 3.0))
    assert state(amp) is AmpState.ENABLED and amp.current_ma == pytest.approx(3.0)


def test_watchdog_can_latch_a_fault() -> None:
    amp = ValveAmp(ValveAmpConfig(watchdog_timeout_s=0.1, watchdog_latches_fault=True), H)
    t = run(amp, 0.0, 0.2, (True, False, 3.0))
    t = run(amp, t, 0.2, None)
    assert state(amp) is AmpState.FAULT and amp.fault_reason == "watchdog"
    t = run(amp, t, 0.1, (True, False, 3.0))
    assert state(amp) is AmpState.FAULT and abs(amp.current_ma) < 1e-9


def test_fault_needs_a_reset_and_then_a_fresh_enable() -> None:
    amp = ValveAmp(ValveAmpConfig(), H)
    t = run(amp, 0.0, 0.1, (True, False, 3.0))
    amp.inject_fault("coil open")
    st = amp.status(t)
    assert st.fault and not st.ready and not st.enabled
    t = run(amp, t, 0.1, (True, False, 3.0))  # enable alone does not clear it
    assert state(amp) is AmpState.FAULT and abs(amp.current_ma) < 1e-9
    amp.command(t, True, True, 3.0)  # reset: to DISABLED, the enable bit of this frame ignored
    assert state(amp) is AmpState.DISABLED
    amp.command(t + 0.02, True, False, 3.0)
    assert state(amp) is AmpState.ENABLED
