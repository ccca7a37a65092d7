"""The boom model fitted at the recording's native rate (issue 17, finding 1).

- On the continuous equivalent of Eq 28 recorded as the gateway records it (a jittered 50 Hz
  command, a 100 Hz encoder), the native-rate fit recovers Eq 28 within its standard errors.
- On a drive the ARX(2,1) undermodels (the same plant behind a 12 ms valve lag, as a real
  spool and current loop are), shifting the 15 Hz grid moves the 15 Hz fit by several standard
  errors, and the native-rate fit, whose own fine grid is shifted too, by at most one.
"""

from __future__ import annotations

import numpy as np

from gateway.analysis import inputs, native
from gateway.analysis.boom import identify_boom
from gateway.sim.composed import load_sim_config
from tests.analysis.test_sampling import continuous_recording

EQ28 = np.array([-0.2592, 0.2166, 0.1429])
RATE = 15.0


def recording(duration_s: float, seed: int, lag_s: float) -> inputs.Recording:
    """The continuous plant of the sampling tests behind a valve lag ``lag_s`` (s), its
    command times on the simulation's grid (so the recorded times are the plant's own)."""
    return continuous_recording(duration_s, seed, lag_s=lag_s, on_sim_grid=True)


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
