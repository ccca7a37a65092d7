"""Data sets with known truth for the analysis benchmark (a helper module: not run by make bench).

One data set is a CSV in ``analyze``'s form (``time_s,current_ma,speed_deg_s,angle_deg,rate_tph``)
whose boom *is* an ARX(2,1) at 15 Hz (paper Eq 28 by default) and whose load-cell rate is the
nominal output map ``k(theta)|omega|`` (Eq 10) times a density ratio, delayed by a transport
delay and passed through two first-order lags, so every figure ``analyze`` states has a true
value to be checked against:

- the input: the operator's slow slew (a base current reversed before each soft limit) plus a
  PRBS or a multisine and white noise, held for each 15 Hz sample (mA);
- the boom: ``omega(k) = -a1 omega(k-1) - a0 omega(k-2) + b0 i(k-1) + e(k)`` (deg/s), with
  equation-error noise ``e`` (white) and, on the recorded speed, output noise that may be
  coloured (AR(1));
- the load cell: the wheel rate on a 10x finer grid (speed linear between samples), delayed,
  lagged (exact for piecewise-linear input), sampled at the 15 Hz times, plus white noise (t/h);
- time stamps optionally rounded (``round_s``), as a historian writes them.

Units: s, mA, deg, deg/s, t/h.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal

from gateway.analysis.gain import nominal_gain
from gateway.control.model import NominalModel

EQ28: tuple[float, float, float] = (-0.2592, 0.2166, 0.1429)
"""(a1, a0, b0) of paper Eq 28 at 15 Hz."""


@dataclass(frozen=True)
class Truth:
    """The true plant of one data set (units in the names)."""

    a1: float = EQ28[0]
    a0: float = EQ28[1]
    b0: float = EQ28[2]
    rate_hz: float = 15.0
    delay_s: float = 7.8
    lag1_s: float = 0.5
    lag2_s: float = 0.2
    density_ratio: float = 1.0
    duration_s: float = 900.0
    base_ma: float = 2.0
    signal: str = "prbs"  # prbs | multisine
    amplitude_ma: float = 1.5
    clock_s: float = 0.2
    white_ma: float = 0.3
    equation_noise_deg_s: float = 0.01
    output_noise_deg_s: float = 0.0
    output_noise_ar: float = 0.0
    rate_noise_t_h: float = 10.0
    round_s: float = 0.0
    seed: int = 0

    @property
    def dc_gain_deg_s_per_ma(self) -> float:
        """Static gain of the boom, deg/s per mA."""
        return self.b0 / (1.0 + self.a1 + self.a0)

    @property
    def lag_s(self) -> float:
        """Sum of the two lags (the ``plant.measurement_lag_s`` convention), s."""
        return self.lag1_s + self.lag2_s

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields plus the DC gain and the lag sum."""
        return {**asdict(self), "dc_gain": self.dc_gain_deg_s_per_ma, "lag_s": self.lag_s}


def _input(tr: Truth, n: int, rng: np.random.Generator) -> np.ndarray:
    h = 1.0 / tr.rate_hz
    t = np.arange(n) * h
    if tr.signal == "prbs":
        hold = max(1, round(tr.clock_s / h))
        bits = rng.choice([-1.0, 1.0], size=n // hold + 1)
        exc = tr.amplitude_ma * np.repeat(bits, hold)[:n]
    else:
        freqs = (0.05, 0.13, 0.31, 0.7)
        exc = sum(
            tr.amplitude_ma / 2.0 * np.sin(2 * math.pi * f * t + rng.uniform(0, 2 * math.pi))
            for f in freqs
        )
    return np.asarray(exc + tr.white_ma * rng.standard_normal(n), dtype=float)


def make(tr: Truth, nominal: NominalModel, soft_limit_deg: float = 50.0) -> dict[str, np.ndarray]:
    """The data set's columns (see the module doc) for ``tr`` and the config's ``nominal``."""
    rng = np.random.default_rng(tr.seed)
    h = 1.0 / tr.rate_hz
    n = round(tr.duration_s * tr.rate_hz)
    exc = _input(tr, n, rng)
    cur = np.empty(n)
    omega = np.zeros(n)
    theta = np.zeros(n)
    e = tr.equation_noise_deg_s * rng.standard_normal(n)
    direction = 1.0
    for k in range(n):
        if k >= 2:
            omega[k] = -tr.a1 * omega[k - 1] - tr.a0 * omega[k - 2] + tr.b0 * cur[k - 1] + e[k]
        elif k == 1:
            omega[k] = -tr.a1 * omega[0] + tr.b0 * cur[0] + e[k]
        theta[k] = theta[k - 1] + h * 0.5 * (omega[k] + omega[k - 1]) if k else 0.0
        if direction > 0 and theta[k] > soft_limit_deg:
            direction = -1.0
        elif direction < 0 and theta[k] < -soft_limit_deg:
            direction = 1.0
        cur[k] = direction * tr.base_ma + exc[k]
    t = np.arange(n) * h
    # The load cell: the wheel rate on a fine grid, delayed and lagged, sampled at t.
    fine = 10
    tf = np.arange(n * fine) * (h / fine)
    wf = np.interp(tf, t, omega)
    thf = np.interp(tf, t, theta)
    x = nominal_gain(nominal, thf) * np.abs(wf) * tr.density_ratio
    shift = round(tr.delay_s / (h / fine))
    xd = np.concatenate([np.full(shift, x[0]), x[:-shift]]) if shift else x
    sys = scipy.signal.lti([1.0], np.polymul([tr.lag1_s, 1.0], [tr.lag2_s, 1.0]))
    _, q, _ = scipy.signal.lsim(sys, xd, tf, X0=None, interp=True)
    q = np.asarray(q, dtype=float)[::fine][:n] + tr.rate_noise_t_h * rng.standard_normal(n)
    v = tr.output_noise_deg_s * rng.standard_normal(n)
    if tr.output_noise_ar:
        ar = tr.output_noise_ar
        v = scipy.signal.lfilter([math.sqrt(1 - ar**2)], [1, -ar], v)
    ts = np.round(t / tr.round_s) * tr.round_s if tr.round_s > 0 else t
    return {
        "time_s": ts,
        "current_ma": cur,
        "speed_deg_s": omega + v,
        "angle_deg": theta,
        "rate_tph": q,
    }


def write_csv(cols: dict[str, np.ndarray], path: Path) -> Path:
    """Write ``cols`` as an ``analyze`` CSV (9 significant digits)."""
    names = ("time_s", "current_ma", "speed_deg_s", "angle_deg", "rate_tph")
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in zip(*(cols[c] for c in names), strict=True):
            w.writerow([f"{v:.9g}" for v in row])
    return path


__all__ = ["EQ28", "Truth", "make", "write_csv"]
