"""The exact input of the boom's discrete model when the current changes inside grid intervals.

The ARX model (paper Eq 6) is the zero-order-hold discretisation at ``h = 1/rate`` of a
continuous boom model: exact when the current is held over each whole grid interval and the
speed is taken at the grid points. A recording is not like that: the gateway commands at its
loop rate (50 Hz, jittered) and the encoder reports at its own (100 Hz), so a 15 Hz grid cuts
the current's steps at arbitrary places and the speed must be interpolated. Taking the current
at a grid point (or its interval mean) then makes the fitted model depend on where the grid
falls (issue 17, finding 1).

Here the output is the *mean* speed over each interval ``[t_{k-1}, t_k)`` (an anti-aliasing
box filter that uses every encoder sample, :attr:`gateway.analysis.inputs.Uniform.speed_mean_deg_s`)
and the input is what the current, as it really ran inside the intervals, contributes to those
means under a given model ``theta = [a1, a0, b0]``. With the continuous model
``x' = A x + B i, omega = C x`` behind the ARX model (``exp(A h) = Phi``, its exact ZOH
equivalent) and, per interval, ``v_k = int exp(A (t_{k+1} - s)) B i(s) ds`` and
``r_k = (1/h) int F(t_{k+1} - s) B i(s) ds`` (``F(s) = int_0^s exp(A r) dr``), the interval
means ``W_k`` of the speed obey exactly (Cayley-Hamilton on ``Phi``)::

    W_k + a1 W_{k-1} + a0 W_{k-2} = C M v_{k-2} + C (Phi + a1 I) M v_{k-3}
                                    + C r_{k-1} + a1 C r_{k-2} + a0 C r_{k-3},

with ``M = F(h)/h``. The right-hand side divided by ``b0`` is :func:`effective_input`: the
input ``u(k-1)`` of Eq 7 that makes the regression exact for this model, whatever the grid's
offset. It depends on the model, so the fit is iterated to its fixed point
(:func:`gateway.analysis.boom.identify_boom`), starting from the config's model. The integrals
are closed-form per piece of the current (held between its samples for the command, linear for
the applied current the amplifier measures), in the eigen-coordinates of ``A``: O(N).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from gateway.analysis.inputs import Channel
from gateway.errors import ControlError

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

_SERIES_BELOW = 0.05
"""|lambda s| under which the kernels are evaluated by their Taylor series (no cancellation)."""


def _kernels(lam: complex, s: FloatArray) -> tuple[ComplexArray, ...]:
    """``f = int_0^s e^{lam r} dr``, ``g = int_0^s r e^{lam r} dr``, ``F1 = int_0^s f``,
    ``G1 = int_0^s r f(r) dr`` at each ``s`` (s)."""
    x = lam * s.astype(complex)
    small = np.abs(x) < _SERIES_BELOW
    safe_lam = lam if abs(lam) > 0 else 1.0
    ex = np.exp(x)
    with np.errstate(all="ignore"):
        f = np.expm1(x) / safe_lam
        g = (ex * (x - 1.0) + 1.0) / safe_lam**2
        f1 = (f - s) / safe_lam
        g1 = (g - s**2 / 2.0) / safe_lam
    if np.any(small):
        xs, ss = x[small], s[small].astype(complex)
        f[small] = ss * (1 + xs / 2 + xs**2 / 6 + xs**3 / 24 + xs**4 / 120)
        g[small] = ss**2 * (1 / 2 + xs / 3 + xs**2 / 8 + xs**3 / 30 + xs**4 / 144)
        f1[small] = ss**2 * (1 / 2 + xs / 6 + xs**2 / 24 + xs**3 / 120 + xs**4 / 720)
        g1[small] = ss**3 * (1 / 3 + xs / 8 + xs**2 / 30 + xs**3 / 144 + xs**4 / 840)
    return f, g, f1, g1


def continuous_modes(
    theta: FloatArray, period_s: float
) -> tuple[ComplexArray, ComplexArray, ComplexArray, ComplexArray]:
    """``(mu, lam, beta, c)``: the discrete poles ``mu``, their continuous ``lam = log(mu)/h``
    (1/s), and ``B`` and ``C / b0`` of the exact ZOH continuous equivalent of ``theta`` in
    the eigen-coordinates of ``A`` (the companion realisation of
    :meth:`gateway.control.model.NominalModel._arx_matrices`).

    Raises:
        ControlError: a pole on the non-positive real axis (no real continuous equivalent),
            repeated poles, or a pole at 1.
    """
    a1, a0 = float(theta[0]), float(theta[1])
    mu = np.roots([1.0, a1, a0]).astype(complex)
    if any(abs(m.imag) < 1e-12 and m.real <= 0.0 for m in mu):
        raise ControlError(f"ARX poles {mu} include one on the non-positive real axis")
    if abs(mu[0] - mu[1]) < 1e-6 or np.any(np.abs(mu - 1.0) < 1e-9):
        raise ControlError(f"ARX poles {mu} repeated or at 1: no eigen-coordinates")
    lam = np.log(mu) / period_s
    # Companion form: eigenvectors [mu, 1]; V^-1 [1, 0]^T = [1, -1] / (mu1 - mu2).
    gamma = np.array([1.0, -1.0], dtype=complex) / (mu[0] - mu[1])
    beta = lam / (mu - 1.0) * gamma  # B = (Phi - I)^-1 A Gamma
    c = mu.copy()  # C V / b0 with C = [b0, 0], V = [[mu1, mu2], [1, 1]]
    return mu, lam, beta, c


def _pieces(
    ch: Channel, t: FloatArray, period_s: float, held: bool
) -> tuple[npt.NDArray[np.int64], FloatArray, FloatArray, FloatArray, FloatArray]:
    """The current over the grid's intervals as pieces ``[a, b)`` inside one interval each:
    ``(interval, s_a, s_b, p, q)`` with ``s = t_{k+1} - time`` (s), value ``p`` (mA) at ``a``
    and slope ``q`` (mA/s)."""
    h = period_s
    hi = t[-1] + h
    ts = ch.time_s
    inside = ts[(ts > t[0]) & (ts < hi)]
    bps = np.union1d(np.concatenate([t, [hi]]), inside)
    a, b = bps[:-1], bps[1:]
    k = np.clip(np.searchsorted(t, a, side="right") - 1, 0, t.size - 1).astype(np.int64)
    if held:
        idx = np.clip(np.searchsorted(ts, a, side="right") - 1, 0, ts.size - 1)
        p = np.asarray(ch.value[idx], dtype=float)
        q = np.zeros_like(p)
    else:
        p = np.asarray(np.interp(a, ts, ch.value), dtype=float)
        pb = np.asarray(np.interp(b, ts, ch.value), dtype=float)
        q = (pb - p) / np.maximum(b - a, 1e-300)
    end = t[k] + h
    return k, end - a, end - b, p, q


def effective_input(
    ch: Channel, t: FloatArray, period_s: float, theta: FloatArray, *, held: bool
) -> FloatArray:
    """The input ``u`` (mA) of Eq 7 on the grid ``t`` (s) that makes the regression of the
    interval-mean speeds exact for the model ``theta`` (see the module doc): ``u[k-1]`` pairs
    with the mean speed over ``[t_{k-1}, t_k)``. The current ``ch`` is held between its
    samples (``held``) or linear between them. The first three samples lack their history
    (use them as unusable).

    Raises:
        ControlError: ``theta`` has no real continuous ZOH equivalent (see
            :func:`continuous_modes`) or ``b0`` is 0.
    """
    if float(theta[2]) == 0.0:
        raise ControlError("b0 = 0: the model has no input")
    a1, a0 = float(theta[0]), float(theta[1])
    mu, lam, beta, c = continuous_modes(theta, period_s)
    h = period_s
    k, sa, sb, p, q = _pieces(ch, t, period_s, held)
    n = t.size
    out = np.zeros(n, dtype=complex)
    for j in range(2):
        fa, ga, f1a, g1a = _kernels(complex(lam[j]), sa)
        fb, gb, f1b, g1b = _kernels(complex(lam[j]), sb)
        iv = p * (fa - fb) + q * (sa * (fa - fb) - (ga - gb))
        ir = p * (f1a - f1b) + q * (sa * (f1a - f1b) - (g1a - g1b))
        v = np.bincount(k, iv.real, n) + 1j * np.bincount(k, iv.imag, n)
        r = (np.bincount(k, ir.real, n) + 1j * np.bincount(k, ir.imag, n)) / h
        fh = _kernels(complex(lam[j]), np.array([h]))[0][0] / h  # M in eigen-coordinates
        w = c[j] * beta[j]
        # u[i] = C M v_{i-1} + C (Phi + a1) M v_{i-2} + C r_i + a1 C r_{i-1} + a0 C r_{i-2}
        term = w * r
        term[1:] += w * (fh * v[:-1] + a1 * r[:-1])
        term[2:] += w * ((mu[j] + a1) * fh * v[:-2] + a0 * r[:-2])
        out += term
    return np.asarray(out.real, dtype=float)


__all__ = ["continuous_modes", "effective_input"]
