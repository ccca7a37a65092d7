"""Laguerre form of the nominal boom model (paper Eqs 24 and 29).

Two bases with the pole ``xi`` (|xi| < 1), both orthonormal in l2 (``k = 0 .. p-1``):

- ``printed`` (Eq 29 as printed): ``lambda_k(z) = sqrt(1-xi^2)/(z-xi) * ((1-xi z)/(z-xi))^k``;
- ``undelayed``: the same without its one-sample delay,
  ``lambda_k(z) = sqrt(1-xi^2)/(1-xi z^-1) * ((z^-1-xi)/(1-xi z^-1))^k``
  (``printed = z^-1 * undelayed``).

The coefficients ``g(k)`` of a model are its l2 projections on the basis (inner products of
impulse responses). The paper's ``g(k)`` for Eq 28 with ``xi = 0.13`` come from the
*undelayed* basis (``tests/analysis/test_laguerre.py`` pins it). ``xi`` is the real part of
the dominant pole of the ARX model (Step 2). Dimensionless basis; ``g(k)`` carries the
model's unit (deg/s per mA).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.signal

from gateway.errors import NotIdentifiableError

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

BASES = ("printed", "undelayed")

#: The paper's g(k) (Section 5, Eq 29), xi = 0.13, p = 5.
PAPER_G = (0.0184, 0.1454, -0.0120, -0.0287, 0.0080)
PAPER_XI = 0.13


def _check(xi: float, basis: str) -> None:
    if not -1.0 < xi < 1.0:
        raise ValueError(f"Laguerre pole must satisfy |xi| < 1 (got {xi!r})")
    if basis not in BASES:
        raise ValueError(f"basis must be one of {BASES} (got {basis!r})")


def dominant_pole_xi(a1: float, a0: float) -> float:
    """Real part of the largest-magnitude pole of ``1 + a1 z^-1 + a0 z^-2``, clipped to
    ``[1e-3, 0.99]`` (the paper: a positive real number)."""
    poles = np.roots([1.0, a1, a0])
    p = poles[int(np.argmax(np.abs(poles)))]
    return float(np.clip(p.real, 1e-3, 0.99))


def filter_input(u: FloatArray, xi: float, p: int, basis: str = "undelayed") -> FloatArray:
    """``Phi`` (N x p): column k is ``lambda_k(q) u`` (the filter started at rest)."""
    _check(xi, basis)
    c = np.sqrt(1.0 - xi * xi)
    b0 = [0.0, c] if basis == "printed" else [c]
    out = np.empty((u.size, p))
    x = scipy.signal.lfilter(b0, [1.0, -xi], u)
    for k in range(p):
        out[:, k] = x
        x = scipy.signal.lfilter([-xi, 1.0], [1.0, -xi], x)
    return out


def impulse_responses(xi: float, p: int, n: int, basis: str = "undelayed") -> FloatArray:
    """``(p, n)``: impulse responses of the basis functions over ``n`` samples."""
    imp = np.zeros(n)
    imp[0] = 1.0
    return filter_input(imp, xi, p, basis).T.copy()


def frequency_response(
    xi: float, p: int, omega_rad_s: FloatArray, rate_hz: float, basis: str = "undelayed"
) -> ComplexArray:
    """``Lambda(e^{j omega h})`` as ``(len(omega), p)``."""
    _check(xi, basis)
    q = np.exp(-1j * np.asarray(omega_rad_s, dtype=float) / rate_hz)  # z^-1
    c = np.sqrt(1.0 - xi * xi)
    first = c / (1.0 - xi * q)
    if basis == "printed":
        first = first * q
    allpass = (q - xi) / (1.0 - xi * q)
    return np.asarray(np.stack([first * allpass**k for k in range(p)], axis=1), dtype=np.complex128)


def project(
    num: FloatArray, den: FloatArray, xi: float, p: int, basis: str = "undelayed", n: int = 2000
) -> FloatArray:
    """``g(k)``, k < p, of the stable ``num/den`` (ascending powers of z^-1) on the basis."""
    _check(xi, basis)
    imp = np.zeros(n)
    imp[0] = 1.0
    g = scipy.signal.lfilter(num, den, imp)
    if not np.all(np.isfinite(g)) or abs(g[-1]) > 1e-6 * max(1e-300, float(np.max(np.abs(g)))):
        raise NotIdentifiableError("the model's impulse response does not decay (unstable)")
    return np.asarray(impulse_responses(xi, p, n, basis) @ g, dtype=float)


def truncation_error(
    num: FloatArray, den: FloatArray, xi: float, p: int, basis: str = "undelayed", n: int = 2000
) -> float:
    """Relative l2 error of the p-term Laguerre approximation of ``num/den``."""
    imp = np.zeros(n)
    imp[0] = 1.0
    g = scipy.signal.lfilter(num, den, imp)
    coeffs = project(num, den, xi, p, basis, n)
    approx = coeffs @ impulse_responses(xi, p, n, basis)
    return float(np.linalg.norm(g - approx)) / max(float(np.linalg.norm(g)), 1e-300)


__all__ = [
    "BASES",
    "PAPER_G",
    "PAPER_XI",
    "dominant_pole_xi",
    "filter_input",
    "frequency_response",
    "impulse_responses",
    "project",
    "truncation_error",
]
