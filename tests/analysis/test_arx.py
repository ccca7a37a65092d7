"""ARX identification on synthetic data with a known truth."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from gateway.analysis import arx
from gateway.errors import NotIdentifiableError

TRUE = np.array([-0.2592, 0.2166, 0.1429])  # paper Eq 28 in the config's convention
RATE = 15.0


def arx_data(
    n: int, seed: int, noise: float = 0.05, output_error: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.choice([-1.5, 1.5], n // 3 + 1), 3)[:n] + 2.0
    b, a = [0.0, TRUE[2]], [1.0, TRUE[0], TRUE[1]]
    e = noise * rng.standard_normal(n)
    if output_error:
        y = scipy.signal.lfilter(b, a, u) + e
    else:
        y = scipy.signal.lfilter(b, a, u) + scipy.signal.lfilter([1.0], a, e)
    return y, u, np.ones(n, dtype=bool)


def test_ls_equals_rls_with_unit_forgetting() -> None:
    y, u, ok = arx_data(3000, 1)
    ok[1000:1010] = False  # a gap: rows across it are left out by both
    ls = arx.arx_ls(y, u, ok, RATE)
    rls = arx.arx_rls(y, u, ok, RATE, 1.0)
    assert np.max(np.abs(ls.theta - rls.estimate.theta)) < 1e-9
    assert np.allclose(ls.std_errors, rls.estimate.std_errors, rtol=1e-6)


def test_coefficients_within_standard_errors() -> None:
    inside = 0
    trials = 40
    for seed in range(trials):
        y, u, ok = arx_data(2000, 100 + seed)
        est = arx.arx_ls(y, u, ok, RATE)
        inside += int(np.all(np.abs(est.theta - TRUE) <= 3.0 * est.std_errors))
    # 3 sigma per coefficient: nearly every trial; a wrong std error fails this
    assert inside >= trials - 2
    est = arx.arx_ls(*arx_data(20000, 7), RATE)
    assert np.all(np.abs(est.theta - TRUE) < 4 * est.std_errors)
    assert np.all(est.std_errors < 0.02)


def test_standard_errors_are_calibrated() -> None:
    errs = []
    for seed in range(60):
        y, u, ok = arx_data(1500, 500 + seed)
        est = arx.arx_ls(y, u, ok, RATE)
        errs.append((est.theta - TRUE) / est.std_errors)
    z = np.asarray(errs)
    assert 0.7 < float(np.std(z)) < 1.3


def test_forgetting_tracks_a_drift() -> None:
    y1, u1, _ = arx_data(3000, 3)
    b, a = [0.0, 0.25], [1.0, TRUE[0], TRUE[1]]
    u2 = u1.copy()
    y2 = scipy.signal.lfilter(b, a, u2) + 0.01 * np.random.default_rng(4).standard_normal(3000)
    y = np.concatenate([y1, y2])
    u = np.concatenate([u1, u2])
    ok = np.ones(y.size, dtype=bool)
    ok[3000:3002] = False
    fixed = arx.arx_rls(y, u, ok, RATE, 1.0).estimate
    forget = arx.arx_rls(y, u, ok, RATE, 0.995).estimate
    assert abs(forget.b0 - 0.25) < 0.01
    assert abs(fixed.b0 - 0.25) > abs(forget.b0 - 0.25)


def test_output_error_noise_is_detected_and_iv_fixes_it() -> None:
    y, u, ok = arx_data(9000, 11, noise=0.1, output_error=True)
    ls = arx.arx_ls(y, u, ok, RATE)
    iv = arx.arx_iv(y, u, ok, RATE)
    oe = arx.arx_oe(y, u, ok, RATE, iv)
    assert abs(ls.a1 - TRUE[0]) > 0.05  # LS is biased by output-error noise
    assert arx.oe_bias_check(ls, iv)["suspected"]
    assert np.all(np.abs(iv.theta - TRUE) < 4 * iv.std_errors + 0.01)
    assert np.all(np.abs(oe.theta - TRUE) < 4 * oe.std_errors + 0.01)
    assert not arx.residual_tests(ls, y, u, ok).white


def test_equation_error_noise_gives_white_residuals() -> None:
    y, u, ok = arx_data(5000, 12)
    ls = arx.arx_ls(y, u, ok, RATE)
    iv = arx.arx_iv(y, u, ok, RATE)
    assert not arx.oe_bias_check(ls, iv)["suspected"]
    r = arx.residual_tests(ls, y, u, ok)
    assert r.white and r.independent
    sim = arx.simulate(ls.theta, y, u, ok)
    assert arx.fit_percent(y, arx.one_step(ls, y, u, ok)) > arx.fit_percent(y, sim) - 50
    assert arx.fit_percent(y, sim) > 50


def test_continuous_equivalent_of_the_paper_model() -> None:
    est = arx.arx_ls(*arx_data(5000, 13, noise=1e-6), RATE)
    c = est.continuous()
    assert c["available"]
    num, den = np.asarray(c["num_s"]), np.asarray(c["den_s"])
    # the shipped model's (2.274 s + 75.41)/(s^2 + 22.95 s + 505.2), see control/model.py
    assert np.allclose(den / den[0], [1.0, 22.95, 505.2], rtol=2e-3)
    assert np.isclose(num[-1] / den[-1], 75.41 / 505.2, rtol=2e-3)


def test_constant_input_is_not_identifiable() -> None:
    n = 500
    u = np.full(n, 2.0)
    y = scipy.signal.lfilter([0.0, 0.1429], [1.0, -0.2592, 0.2166], u)
    with pytest.raises(NotIdentifiableError, match=r"^not identifiable: the current is constant"):
        arx.arx_ls(y, u, np.ones(n, dtype=bool), RATE)
