"""The residual check that decides a proposal, and the bound's noise term under coloured noise.

The robust design relies on the nominal model plus the bound on Delta: a plant that the
ARX(2,1) undermodels fails the nominal model's residual tests, and that alone must not refuse
a proposal; residuals of the nominal-plus-undermodelling model that still depend on the input
must. Coloured noise is not a dependence on the input (Bartlett's band).
"""

from __future__ import annotations

import numpy as np
import scipy.signal

from gateway.analysis import arx as arxmod
from gateway.analysis import embedding, laguerre
from gateway.analysis.proposal import residuals_passed


def _ar1(n: int, rho: float, rng: np.random.Generator) -> np.ndarray:
    return np.asarray(scipy.signal.lfilter([1.0], [1.0, -rho], rng.standard_normal(n)))


def _row(nominal_passed: bool, with_delta_independent: bool | None) -> dict[str, object]:
    row: dict[str, object] = {
        "arx": {
            "residual_tests": {
                "white": nominal_passed,
                "independent_of_input": nominal_passed,
                "passed": nominal_passed,
            }
        }
    }
    if with_delta_independent is not None:
        row["embedding"] = {
            "residual_tests": {"independent_of_input": with_delta_independent, "white": False}
        }
    return row


def test_an_undermodelled_nominal_passes_when_the_bound_explains_the_input() -> None:
    assert residuals_passed(_row(False, True))[0]
    assert not residuals_passed(_row(False, False))[0]
    assert residuals_passed(_row(True, False))[0]
    # A row without the embedding's tests is judged on the nominal model alone.
    assert not residuals_passed(_row(False, None))[0]
    assert residuals_passed(_row(True, None))[0]


def test_coloured_noise_is_not_taken_for_a_dependence_on_the_input() -> None:
    rng = np.random.default_rng(3)
    n = 9000
    fails = 0
    naive_fails = 0
    for _ in range(10):
        u = _ar1(n, 0.9, rng)  # a slow (coloured) input
        e = _ar1(n, 0.9, rng)  # coloured noise, independent of u
        t = arxmod.correlation_tests(e, u, 15.0, 100)
        fails += not t.independent
        out = int(np.sum(np.abs(t.cross) > t.bound))
        naive_fails += out > t._allowed(len(t.cross))
        assert not t.white
    assert fails <= 1
    assert naive_fails >= 8  # the white band would have refused nearly every one


def test_a_residual_that_still_carries_the_input_is_dependent() -> None:
    rng = np.random.default_rng(4)
    n = 9000
    u = _ar1(n, 0.5, rng)
    # Dynamics left in the residual: a filtered copy of the input, plus coloured noise.
    e = 0.3 * scipy.signal.lfilter([0.0, 0.0, 1.0], [1.0, -0.7], u) + _ar1(n, 0.8, rng)
    assert not arxmod.correlation_tests(e, u, 15.0, 100).independent


def test_the_bound_noise_term_grows_with_coloured_noise_and_never_shrinks() -> None:
    rng = np.random.default_rng(5)
    n, m, p, xi = 6000, 30, 5, 0.13
    u = rng.standard_normal(n)
    y_true = scipy.signal.lfilter([0.0, 0.1429], [1.0, -0.2592, 0.2166], u)
    w = np.linspace(0.05, 40.0, 50)

    def noise_terms(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        data = embedding.build([u], [y_true + v], xi=xi, p=p, m=m)
        fit = embedding.fit(data, xi=xi, basis="undelayed", rate_hz=15.0, u_rms=1.0, seed=0)
        hac = embedding.with_noise_covariance(fit, data.resid)
        lam = laguerre.frequency_response(xi, p, w, 15.0, "undelayed")
        return fit._noise_variance(lam), hac._noise_variance(lam)

    white_fit, white_hac = noise_terms(0.05 * rng.standard_normal(n))
    assert np.all(white_hac >= white_fit)  # never below the white-noise term
    assert np.median(white_hac / white_fit) < 1.5  # and about it when the noise is white
    col_fit, col_hac = noise_terms(0.05 * _ar1(n, 0.9, rng) * np.sqrt(1 - 0.81))
    # Slow (AR 0.9) noise: at low frequencies, where it has its power, the HAC term is larger.
    assert col_hac[0] / col_fit[0] > 2.0
    assert np.all(col_hac >= col_fit)
