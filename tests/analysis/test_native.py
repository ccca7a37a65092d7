"""The boom model fitted at the recording's native rate (issue 17, finding 1).

- On the continuous equivalent of Eq 28 recorded as the gateway records it (a jittered 50 Hz
  command, a 100 Hz encoder), the native-rate fit recovers Eq 28 within its standard errors.
- On a drive the ARX(2,1) undermodels (the same plant behind a 12 ms valve lag, as a real
  spool and current loop are), shifting the 15 Hz grid moves the 15 Hz fit by several standard
  errors, and the native-rate fit, whose own fine grid is shifted too, by at most one.
"""

from __future__ import annotations

import control
import numpy as np
import scipy.signal

from gateway.analysis import inputs, native
from gateway.analysis.boom import identify_boom
from gateway.sim.composed import load_sim_config

EQ28 = np.array([-0.2592, 0.2166, 0.1429])
RATE = 15.0


def recording(duration_s: float, seed: int, lag_s: float) -> inputs.Recording:
    """Eq 28's continuous equivalent (2.274 s + 75.41)/(s^2 + 22.95 s + 505.2), behind a
    first-order valve lag ``lag_s`` (s, 0 = none), driven by a 50 Hz command with 2 ms jitter
    (a 0.2 s PRBS of +-1.5 mA around 2 mA plus 0.3 mA white noise; its times on the 1 ms
    simulation grid), simulated at 1 kHz; the encoder reports the speed at 100 Hz with
    0.005 deg/s noise."""
    rng = np.random.default_rng(seed)
    fs, n50 = 1000, round(duration_s * 50)
    t50 = np.sort(np.arange(n50) / 50 + 0.002 * rng.standard_normal(n50))
    # On the simulation's 1 ms grid, so the recorded command times are the plant's own.
    t50 = np.round((t50 - t50[0]) * fs) / fs
    prbs = np.repeat(rng.choice([-1.5, 1.5], n50 // 10 + 1), 10)[:n50]
    u50 = 2.0 + prbs + 0.3 * rng.standard_normal(n50)
    tf = np.arange(round(duration_s * fs)) / fs
    uf = u50[np.clip(np.searchsorted(t50, tf, side="right") - 1, 0, n50 - 1)]
    plant = control.tf([2.274, 75.41], [1.0, 22.95, 505.2])
    if lag_s > 0:
        plant = plant * control.tf([1.0], [lag_s, 1.0])
    g = control.c2d(plant, 1.0 / fs, "zoh")
    den = np.squeeze(g.den[0][0])
    num = np.squeeze(g.num[0][0])
    num = np.concatenate([np.zeros(den.size - num.size), num])
    yf = scipy.signal.lfilter(num, den, uf)
    t100, y100 = tf[::10], yf[::10] + 0.005 * rng.standard_normal(tf[::10].size)
    ch = inputs.Channel
    return inputs.Recording(
        "continuous plant",
        ch(t50, u50),
        ch(t100, y100),
        ch(t100, np.cumsum(y100) / 100.0),
        ch(t100, np.zeros(t100.size)),
    )


def test_the_native_fit_recovers_the_model_it_was_made_from() -> None:
    rec = recording(240.0, 2, 0.0)
    fine = native.native_rate_hz(rec, RATE)
    assert fine == 200.0
    est = native.fit_native(native.native_data(rec, fine), RATE, np.array([-0.5, 0.3, 0.1]))
    z = np.abs(est.theta - EQ28) / est.std_errors
    assert np.all(z < 3.0), (est.theta, est.std_errors)


def test_the_native_fit_does_not_move_with_the_grid_where_the_15_hz_fit_does() -> None:
    rec = recording(300.0, 3, 0.012)
    cfg = load_sim_config()
    fine = native.native_rate_hz(rec, RATE)
    assert fine is not None
    nat, g15 = [], []
    for off in np.arange(6) / 6 / RATE:
        nat.append(native.fit_native(native.native_data(rec, fine, offset_s=off), RATE, EQ28))
        g15.append(identify_boom(rec, cfg, RATE, float(off))[0])

    def spread(ests: list) -> np.ndarray:  # type: ignore[type-arg]
        th = np.array([e.theta for e in ests])
        se = np.max(np.array([e.std_errors for e in ests]), axis=0)
        return np.asarray(np.ptp(th, axis=0) / se)

    s_nat, s_15 = spread(nat), spread(g15)
    assert np.all(s_nat <= 1.0), s_nat
    assert np.max(s_15) > 3.0 * np.max(s_nat), (s_15, s_nat)


def test_a_file_at_the_identification_rate_has_no_native_fit() -> None:
    t = np.arange(900) / RATE
    ch = inputs.Channel
    rec = inputs.Recording("rows", ch(t, t), ch(t, t), ch(t, t), ch(t, t))
    assert native.native_rate_hz(rec, RATE) is None
