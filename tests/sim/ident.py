"""Identification helpers for the simulator tests: PRBS, least-squares ARX (Eq 7), exact d2c."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import scipy.linalg

FloatArray = npt.NDArray[np.float64]

# Feedback taps of maximal-length Fibonacci LFSRs (x^n + x^m + 1).
_TAPS = {7: 6, 9: 5, 10: 7, 11: 9}


def prbs(n_bits: int, length: int, hold: int) -> FloatArray:
    """Maximal-length PRBS of +-1, each bit held for ``hold`` samples, ``length`` samples."""
    tap = _TAPS[n_bits]
    state = (1 << n_bits) - 1
    bits: list[float] = []
    while len(bits) * hold < length:
        bits.append(1.0 if state & 1 else -1.0)
        fb = ((state >> (n_bits - 1)) ^ (state >> (tap - 1))) & 1
        state = ((state << 1) | fb) & ((1 << n_bits) - 1)
    return np.repeat(np.array(bits), hold)[:length]


def arx2(u: FloatArray, y: FloatArray) -> tuple[float, float, float]:
    """Least squares of Eq 7: y(k) = -a1 y(k-1) - a0 y(k-2) + b0 u(k-1); returns (a1, a0, b0).

    Means are removed first (the fit is around the operating point).
    """
    du = u - u.mean()
    dy = y - y.mean()
    phi = np.column_stack([-dy[1:-1], -dy[:-2], du[1:-1]])
    theta, *_ = np.linalg.lstsq(phi, dy[2:], rcond=None)
    return float(theta[0]), float(theta[1]), float(theta[2])


def d2c_arx2(a1: float, a0: float, b0: float, period_s: float) -> tuple[float, float, float]:
    """Exact ZOH continuous equivalent of b0 z^-1/(1 + a1 z^-1 + a0 z^-2).

    Returns (DC gain, natural frequency rad/s, damping ratio), using
    ``[[A, B], [0, 0]] = logm([[Ad, Bd], [0, 1]]) / T``.
    """
    ad = np.array([[-a1, -a0], [1.0, 0.0]])
    bd = np.array([[1.0], [0.0]])
    m = np.zeros((3, 3))
    m[:2, :2] = ad
    m[:2, 2:] = bd
    m[2, 2] = 1.0
    log = np.real(scipy.linalg.logm(m)) / period_s
    a, b = log[:2, :2], log[:2, 2:]
    c = np.array([[b0, 0.0]])
    dc = float((-c @ np.linalg.solve(a, b))[0, 0])
    char = np.poly(a)  # s^2 + c1 s + c0
    wn = math.sqrt(float(char[2]))
    return dc, wn, float(char[1]) / (2.0 * wn)
