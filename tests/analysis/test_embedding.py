"""Stochastic embedding: efficient vs naive likelihood, errata, coverage of the bound."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from gateway.analysis import embedding, laguerre
from gateway.errors import NotIdentifiableError

XI, P, M = 0.13, 5, 30
B28, A28 = [0.0, 0.1429], [1.0, -0.2592, 0.2166]
# Paper Eq 32 read with exponents z^{+k} (stable), in powers of z^-1.
B32 = [0.0, -0.0334, -0.1726, 0.2284, -0.0224]
A32 = [1.0, -0.6567, 0.4550, -0.1212, 0.0293]
RATE = 15.0


def _data(u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    phi = laguerre.filter_input(u, XI, P)[M:]
    psi = embedding.lagged(u, M)[M:]
    return phi, psi, y[M:]


@pytest.mark.parametrize("params", [(0.41, 0.79, 0.12), (1e-3, 0.5, 0.05), (2.0, 0.95, 0.3)])
def test_efficient_equals_naive(params: tuple[float, float, float]) -> None:
    rng = np.random.default_rng(1)
    n = 300 + M
    u = rng.standard_normal(n)
    y = scipy.signal.lfilter(B28, A28, u) + 0.05 * rng.standard_normal(n)
    phi, psi, yy = _data(u, y)
    d = embedding.prepare(phi, psi, yy)
    a = embedding.loglik(d, *params)
    b = embedding.naive_loglik(phi, psi, yy, *params)
    assert abs(a - b) <= 1e-9 * abs(b)


def test_efficient_equals_naive_rank_deficient() -> None:
    rng = np.random.default_rng(2)
    n = 300 + M
    u = np.tile([1.0, -1.0, 0.5, 2.0, -0.3], n // 5 + 1)[:n]  # period 5: Psi has rank 5
    y = scipy.signal.lfilter(B28, A28, u) + 0.05 * rng.standard_normal(n)
    phi, psi, yy = _data(u, y)
    d = embedding.prepare(phi, psi, yy)
    assert np.linalg.matrix_rank(d.gram) < M  # A^T A is rank-deficient
    for params in [(0.41, 0.79, 0.12), (1e-2, 0.3, 0.05)]:
        a = embedding.loglik(d, *params)
        b = embedding.naive_loglik(phi, psi, yy, *params)
        assert abs(a - b) <= 1e-9 * abs(b)


def test_w_does_not_depend_on_theta() -> None:
    """Errata: W = H^T (Y - Phi theta) is the same for every theta since H^T Phi = 0."""
    rng = np.random.default_rng(3)
    n = 200
    phi = rng.standard_normal((n, P))
    y = rng.standard_normal(n)
    q, _ = np.linalg.qr(phi, mode="complete")
    h = q[:, P:]
    w0 = h.T @ y
    for _ in range(3):
        theta = rng.standard_normal(P) * 10
        assert np.allclose(h.T @ (y - phi @ theta), w0, atol=1e-10)


def test_noise_variance_is_sigma_squared() -> None:
    """Errata: C_v = sigma_v^2 I. With no undermodelling the ML sigma_v is the noise std
    (not its square root) and the bound's noise term is sigma_v^2 Lambda (Phi^T Phi)^-1 Lambda*."""
    rng = np.random.default_rng(4)
    n = 4000
    u = rng.standard_normal(n)
    sigma = 0.2
    lam_true = laguerre.filter_input(u, XI, P)
    g_true = np.array([0.02, 0.15, -0.01, -0.03, 0.008])
    y = lam_true @ g_true + sigma * rng.standard_normal(n)
    d = embedding.build([u], [y], xi=XI, p=P, m=M)
    fit = embedding.fit(d, xi=XI, basis="undelayed", rate_hz=RATE, u_rms=1.0)
    assert abs(fit.sigma_v - sigma) < 0.05 * sigma
    w = np.array([0.5, 5.0, 30.0])
    lam = laguerre.frequency_response(XI, P, w, RATE)
    noise = fit.sigma_v**2 * np.real(
        np.einsum("ij,jk,ik->i", lam, np.linalg.inv(d.phi.T @ d.phi), lam.conj())
    )
    var = fit.error_variance(w)
    assert np.all(var >= noise * (1 - 1e-9))
    assert np.all(var - noise < 0.5 * noise + 1e-12)  # eta negligible here


def test_known_offset_is_added_for_another_nominal() -> None:
    """Errata: the Step-5 bound is for the LS estimate; another nominal adds its offset."""
    rng = np.random.default_rng(5)
    n = 2000
    u = rng.standard_normal(n)
    y = scipy.signal.lfilter(B28, A28, u) + 0.05 * rng.standard_normal(n)
    d = embedding.build([u], [y], xi=XI, p=P, m=M)
    fit = embedding.fit(d, xi=XI, basis="undelayed", rate_hz=RATE, u_rms=1.0)
    w = np.linspace(0.05, 45.0, 40)
    nominal = fit.estimate_response(w) * 1.3
    own = fit.bound(w)
    other = fit.bound(w, nominal)
    offset = np.abs(nominal - fit.estimate_response(w))
    assert np.allclose(other, own + offset)


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_bound_covers_the_least_squares_error(seed: int) -> None:
    """Known truth G_* = Eq 28 + Eq 32; the 2-sigma bound covers |LS Laguerre - G_*| at
    >= 90 % of the frequencies."""
    rng = np.random.default_rng(seed)
    n = 3000
    u = rng.standard_normal(n)
    y = (
        scipy.signal.lfilter(B28, A28, u)
        + scipy.signal.lfilter(B32, A32, u)
        + 0.1 * rng.standard_normal(n)
    )
    d = embedding.build([u], [y], xi=XI, p=P, m=M)
    fit = embedding.fit(d, xi=XI, basis="undelayed", rate_hz=RATE, u_rms=1.0)
    w = np.logspace(-2, np.log10(0.999 * np.pi * RATE), 200)
    q = np.exp(-1j * w / RATE)
    pv = np.polynomial.polynomial.polyval
    g_true = pv(q, B28) / pv(q, A28) + pv(q, B32) / pv(q, A32)
    err = np.abs(fit.estimate_response(w) - g_true)
    assert np.mean(err <= fit.bound(w)) >= 0.9
    # and the bound is informative: not orders of magnitude above the error
    assert np.median(fit.bound(w) / np.maximum(err, 1e-6)) < 50


def test_collinear_laguerre_regressors_are_rejected() -> None:
    u = np.ones(500)
    with pytest.raises(NotIdentifiableError, match=r"^not identifiable"):
        embedding.build([u], [u], xi=XI, p=P, m=M)
