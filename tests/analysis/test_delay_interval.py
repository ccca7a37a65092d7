"""The delay interval comes from the data and holds the truth (issue 17, finding 3).

A 600 s run used to get no window estimates (they needed 2 x 600 s) and its interval fell back
to +- half a grid step, with a Jacobian standard error that assumes white residuals. The data
sets here have a known truth: a slow random slew ``x(t)`` (t/h at the wheel), delayed and passed
through two lags on a 10x finer grid, plus coloured (AR(1)) and white measurement noise.

:func:`coverage_monte_carlo` is the Monte-Carlo that ``bench/analysis.py`` can run at full size
(50 data sets); the test runs a smaller one.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import scipy.signal

from gateway.analysis.delay import (
    DelayEstimate,
    andrews_bandwidth,
    ar1_coefficient,
    estimate_delay,
    lag_pair,
    newey_west,
)
from gateway.errors import AnalysisError

RATE_HZ = 20.0  # the pipeline's delay grid (AnalysisOptions.delay_rate_hz)
NOMINAL_DELAY_S = 7.8  # config/gateway.yaml plant.delay_s


@dataclass(frozen=True)
class Truth:
    """One data set's plant: delay (s), lags (s), gain ratio; noise: AR(1) std (t/h) and
    correlation time (s), white std (t/h)."""

    delay_s: float
    tau1_s: float
    tau2_s: float
    gain: float = 1.0
    coloured_t_h: float = 20.0
    colour_s: float = 1.0
    white_t_h: float = 5.0


def simulate(
    truth: Truth, duration_s: float, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Time (s), wheel rate x (t/h), load-cell rate q (t/h) and the usable mask at RATE_HZ."""
    rng = np.random.default_rng(seed)
    fine = 10
    hf = 1.0 / (RATE_HZ * fine)
    n = round(duration_s * RATE_HZ)
    nf = n * fine
    tf = np.arange(nf) * hf
    # slow random slew: speed levels held for random times, through a 1.5 s boom lag
    levels = np.empty(nf)
    i = 0
    while i < nf:
        hold = max(1, round(rng.exponential(6.0) / hf))
        levels[i : i + hold] = rng.uniform(0.1, 0.5)
        i += hold
    omega = _lag(levels, 1.5, hf)
    xf = 4000.0 * omega
    y = np.interp(tf - truth.delay_s, tf, xf)
    y = _lag(_lag(y, truth.tau1_s, hf), truth.tau2_s, hf)
    a = math.exp(-1.0 / (RATE_HZ * truth.colour_s))
    coloured = scipy.signal.lfilter([math.sqrt(1.0 - a * a)], [1.0, -a], rng.standard_normal(n))
    q = truth.gain * y[::fine] + 15.0
    q = q + truth.coloured_t_h * coloured + truth.white_t_h * rng.standard_normal(n)
    return tf[::fine].copy(), xf[::fine].copy(), q, np.ones(n, dtype=bool)


def _lag(u: np.ndarray, tau_s: float, h: float) -> np.ndarray:
    a = math.exp(-h / tau_s)
    y, _ = scipy.signal.lfilter([1.0 - a], [1.0, -a], u, zi=[a * u[0]])
    return np.asarray(y, dtype=float)


def random_truth(rng: np.random.Generator) -> Truth:
    """A plant with the delay within +-20 % of nominal and other lags, and a noise colour."""
    return Truth(
        delay_s=NOMINAL_DELAY_S * rng.uniform(0.8, 1.2),
        tau1_s=rng.uniform(0.3, 0.9),
        tau2_s=rng.uniform(0.08, 0.3),
        gain=rng.uniform(0.8, 1.2),
        coloured_t_h=rng.uniform(5.0, 40.0),
        colour_s=float(np.exp(rng.uniform(np.log(0.1), np.log(5.0)))),
        white_t_h=rng.uniform(2.0, 15.0),
    )


@dataclass(frozen=True)
class Coverage:
    """How often the stated interval held the truth over ``n`` data sets; the point estimates'
    worst and RMS delay errors (s) and worst relative lag error; the median half-width (s) and
    the mean time per call (s)."""

    n: int
    held: int
    worst_delay_error_s: float
    rms_delay_error_s: float
    worst_lag_error: float
    median_half_width_s: float
    seconds_per_call: float

    @property
    def fraction(self) -> float:
        return self.held / self.n

    def as_dict(self) -> dict[str, float]:
        """The figures for ``analysis.json`` (``fraction`` the coverage, 0-1)."""
        return {
            "data_sets": self.n,
            "held": self.held,
            "fraction": self.fraction,
            "worst_delay_error_s": self.worst_delay_error_s,
            "rms_delay_error_s": self.rms_delay_error_s,
            "worst_lag_error": self.worst_lag_error,
            "median_half_width_s": self.median_half_width_s,
            "seconds_per_call": self.seconds_per_call,
        }


def coverage_monte_carlo(n: int, duration_s: float = 600.0, seed: int = 2026) -> Coverage:
    """Run ``estimate_delay`` on ``n`` simulated data sets of ``duration_s`` (s) with known
    truth (:func:`random_truth`) and count the intervals that hold the true delay."""
    rng = np.random.default_rng(seed)
    held, errors, l_err, widths, spent = 0, [], 0.0, [], 0.0
    for k in range(n):
        truth = random_truth(rng)
        t, x, q, ok = simulate(truth, duration_s, seed + k)
        t0 = time.perf_counter()
        est = estimate_delay(t, x, q, ok)
        spent += time.perf_counter() - t0
        lo, hi = est.interval_s
        held += int(lo <= truth.delay_s <= hi)
        errors.append(est.delay_s - truth.delay_s)
        true_lag = truth.tau1_s + truth.tau2_s
        l_err = max(l_err, abs(est.lag_s - true_lag) / true_lag)
        widths.append(0.5 * (hi - lo))
    err = np.abs(errors)
    return Coverage(
        n=n,
        held=held,
        worst_delay_error_s=float(err.max()),
        rms_delay_error_s=float(np.sqrt(np.mean(err**2))),
        worst_lag_error=l_err,
        median_half_width_s=float(np.median(widths)),
        seconds_per_call=spent / n,
    )


def _estimate(truth: Truth, duration_s: float, seed: int) -> DelayEstimate:
    return estimate_delay(*simulate(truth, duration_s, seed))


def test_600s_run_gets_a_data_interval_wider_than_half_a_step_that_holds_the_truth() -> None:
    truth = Truth(delay_s=7.8, tau1_s=0.5, tau2_s=0.2, coloured_t_h=30.0, colour_s=2.0)
    est = _estimate(truth, 600.0, seed=11)
    h = 1.0 / RATE_HZ
    lo, hi = est.interval_s
    assert lo <= truth.delay_s <= hi
    # wider than the old fallback on both sides
    assert lo < est.delay_s - 0.5 * h and hi > est.delay_s + 0.5 * h
    assert est.interval_method and "grid" not in est.interval_method
    # the windows now exist on a 600 s run: at least 4 of them, each shorter than the run
    assert len(est.window_delays_s) >= 4 and 60.0 <= est.window_s < 600.0 / 3
    # coloured residuals: the sandwich error exceeds the white one, and the stated one holds it
    assert est.delay_std_s >= est.delay_std_white_s * 1.5
    assert est.effective_samples < 0.5 * 600.0 * RATE_HZ
    # the profile was taken, is lowest at the estimate and rises past its threshold
    d: dict[str, Any] = est.as_dict()
    prof_d, prof_l = np.array(d["profile_delays_s"]), np.array(d["profile_loss"])
    assert prof_d.size >= 3 and np.all(np.diff(prof_d) > 0)
    assert prof_d[np.argmin(prof_l)] == pytest.approx(est.delay_s)
    assert prof_l[0] - prof_l.min() >= d["profile_threshold"] * 0.999
    assert prof_l[-1] - prof_l.min() >= d["profile_threshold"] * 0.999
    # the interval is the union: it holds every method's interval
    for plo, phi in est.interval_parts_s.values():
        assert lo <= plo and phi <= hi
    assert abs(est.delay_s - truth.delay_s) < 0.1
    assert est.lag_s == pytest.approx(truth.tau1_s + truth.tau2_s, rel=0.1)


def test_as_dict_keeps_the_old_keys_and_adds_the_method() -> None:
    est = _estimate(Truth(delay_s=7.0, tau1_s=0.6, tau2_s=0.15), 300.0, seed=3)
    d: dict[str, Any] = est.as_dict()
    for key in (
        "delay_s",
        "delay_interval_s",
        "delay_std_s",
        "lag_s",
        "lag_time_constants_s",
        "gain_ratio",
        "offset_t_h",
        "window_delays_s",
        "fit_percent",
        "grid_rate_hz",
        "notes",
    ):
        assert key in d
    assert set(d["delay_interval_parts_s"]) >= {"grid", "hac", "profile", "windows"}
    assert d["delay_interval_level"] == 0.95
    assert math.isfinite(d["lag_std_s"]) and d["lag_std_s"] > 0.0
    assert math.isfinite(d["gain_ratio_std"]) and d["gain_ratio_std"] > 0.0


def test_monte_carlo_coverage_of_the_stated_interval() -> None:
    """30 data sets of 300 s (delay +-20 %, lags, gain, noise level and colour varied): the
    95 % interval holds the truth in at least 90 % of them, and it is not vacuous."""
    cov = coverage_monte_carlo(30, duration_s=300.0)
    assert cov.fraction >= 0.9, cov
    # honest, not vacuous: a typical interval stays well inside the shipped +-0.39 s
    assert cov.median_half_width_s < 0.3, cov
    assert cov.rms_delay_error_s < 0.1, cov


@pytest.mark.parametrize(
    ("delay_s", "tau1_s", "tau2_s"),
    [(0.8 * NOMINAL_DELAY_S, 0.3, 0.1), (1.2 * NOMINAL_DELAY_S, 0.8, 0.25), (7.8, 0.6, 0.6)],
)
def test_delay_and_lags_stay_accurate_on_other_plants(
    delay_s: float, tau1_s: float, tau2_s: float
) -> None:
    """The simulator's load-cell noise (10 t/h white) plus a mild coloured part: the delay
    within 0.1 s and the lag within 10 % (two equal lags included, where the old (log tau1,
    log tau2) fit crawled along a ridge). (Coverage is the Monte-Carlo's: one data set's 95 %
    interval may miss.)"""
    truth = Truth(delay_s, tau1_s, tau2_s, coloured_t_h=5.0, colour_s=1.0, white_t_h=10.0)
    est = _estimate(truth, 300.0, seed=21)
    assert abs(est.delay_s - delay_s) < 0.1
    assert est.lag_s == pytest.approx(tau1_s + tau2_s, rel=0.1)


def test_interval_does_not_explode_on_clean_data() -> None:
    truth = Truth(delay_s=8.5, tau1_s=0.4, tau2_s=0.2, coloured_t_h=0.0, white_t_h=0.5)
    est = _estimate(truth, 600.0, seed=5)
    lo, hi = est.interval_s
    assert hi - lo < 0.2
    assert lo <= truth.delay_s + 0.01 and truth.delay_s - 0.01 <= hi
    assert abs(est.delay_s - truth.delay_s) < 0.01


def test_delay_that_drifts_along_the_recording_widens_the_interval() -> None:
    """Two halves with delays 0.4 s apart: the window estimates see both, and so does the
    interval."""
    a = simulate(Truth(delay_s=7.6, tau1_s=0.5, tau2_s=0.2, coloured_t_h=5.0), 400.0, seed=8)
    b = simulate(Truth(delay_s=8.0, tau1_s=0.5, tau2_s=0.2, coloured_t_h=5.0), 400.0, seed=8)
    half = a[0].size // 2
    t, x = a[0], a[1]
    q = np.concatenate([a[2][:half], b[2][half:]])
    est = estimate_delay(t, x, q, a[3])
    lo, hi = est.interval_s
    assert lo <= 7.65 and hi >= 7.95, est.interval_s


def test_newey_west_matches_the_long_run_variance_of_an_ar1_series() -> None:
    rng = np.random.default_rng(0)
    rho, n = 0.8, 40000
    e = scipy.signal.lfilter([1.0], [1.0, -rho], rng.standard_normal(n))
    rows = np.arange(n)
    assert ar1_coefficient(e, rows) == pytest.approx(rho, abs=0.02)
    band = andrews_bandwidth(ar1_coefficient(e, rows), n)
    lrv = newey_west(e[:, None], rows, band)[0, 0] / n
    # long-run variance of AR(1) with unit innovations: 1 / (1 - rho)^2 = 25
    assert lrv == pytest.approx(1.0 / (1.0 - rho) ** 2, rel=0.15)
    # a gap breaks the pairs: no cross term spans it (constant unit scores, sums exact)
    m, band = 500, 20
    ones = np.ones((2 * m, 1))
    w = 1.0 - np.arange(1, band + 1) / (band + 1.0)
    joined = 2 * m + 2.0 * np.sum(w * (2 * m - np.arange(1, band + 1)))
    split = 2.0 * (m + 2.0 * np.sum(w * (m - np.arange(1, band + 1))))
    contiguous = np.arange(2 * m)
    gap = np.concatenate([contiguous[:m], contiguous[m:] + band + 5])
    assert newey_west(ones, contiguous, band)[0, 0] == pytest.approx(joined)
    assert newey_west(ones, gap, band)[0, 0] == pytest.approx(split)


def test_lag_pair_spans_one_lag_to_two_equal_ones() -> None:
    tau1, tau2 = lag_pair(math.log(0.7), 4.0 * 0.5 * 0.2 / 0.7**2)
    assert [tau1, tau2] == pytest.approx([0.5, 0.2])
    assert list(lag_pair(math.log(1.2), 1.0)) == pytest.approx([0.6, 0.6])
    assert list(lag_pair(math.log(0.9), 0.0)) == pytest.approx([0.9, 0.0])


def test_bad_level_is_one_clear_error() -> None:
    t, x, q, ok = simulate(Truth(delay_s=7.8, tau1_s=0.5, tau2_s=0.2), 120.0, seed=1)
    with pytest.raises(AnalysisError, match="level"):
        estimate_delay(t, x, q, ok, level=1.5)
