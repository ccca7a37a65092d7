"""Transport delay and measurement lag from slew speed to load-cell rate.

Units: time in s, rate in t/h, speed in deg/s.

The input is the rate the nominal output map predicts at the wheel, ``x(t) = k_nom(theta(t))
|omega(t)|`` (t/h, ``k_nom`` from the config's ``plant`` section); the output the measured rate
``q(t)``. The model is ``q(t) = K L(s) x(t - T) + c`` with ``L(s) = 1/((tau1 s + 1)(tau2 s + 1))``
(belt spreading and the transmitter filter), ``K`` the gain ratio measured/nominal and ``c`` an
offset; the *lag* reported is ``tau1 + tau2`` (the ``plant.measurement_lag_s`` convention: a
single lag with the same mean time).

Steps (like MATLAB's ``delayest`` followed by a refinement):

1. cross-correlation of the differenced, detrended signals over ``[min_s, max_s]`` (first
   guess ``T_xc``);
2. ARX fits ``q(k) = -a1 q(k-1) - a2 q(k-2) + b1 x(k-d) + b2 x(k-d-1) + c`` for every integer
   ``d`` within 3 s of ``T_xc``; the loss curve is reported and its minimum is the grid estimate;
3. nonlinear least squares of the continuous model above (fractional ``T`` by interpolation,
   the lags discretised exactly for a piecewise-linear input), from the grid estimate.

Interval: the union of ``T +- 2 se`` (se from the Jacobian, which assumes white residuals and
is optimistic) and the range of the estimates on separate windows of the data (``window_s``
each), so drift of the delay along a recording widens it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.signal

from gateway.analysis.arx import runs
from gateway.errors import NotIdentifiableError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class DelayEstimate:
    """Delay ``delay_s`` with ``interval_s`` (lo, hi), lag ``lag_s`` = tau1 + tau2 (s), gain
    ratio ``gain_ratio`` (measured / nominal), offset ``offset_t_h``; ``xcorr_delay_s`` the
    cross-correlation guess; ``arx_delays_s`` / ``arx_loss`` the delayest loss curve;
    ``window_delays_s`` per-window estimates; ``fit_percent`` of the model."""

    delay_s: float
    interval_s: tuple[float, float]
    delay_std_s: float
    lag_s: float
    lags_s: tuple[float, float]
    gain_ratio: float
    offset_t_h: float
    xcorr_delay_s: float
    arx_delays_s: FloatArray
    arx_loss: FloatArray
    window_delays_s: tuple[float, ...]
    fit_percent: float
    rate_hz: float
    notes: tuple[str, ...] = field(default=())

    def as_dict(self) -> dict[str, object]:
        return {
            "delay_s": self.delay_s,
            "delay_interval_s": [self.interval_s[0], self.interval_s[1]],
            "delay_std_s": self.delay_std_s,
            "lag_s": self.lag_s,
            "lag_time_constants_s": [self.lags_s[0], self.lags_s[1]],
            "gain_ratio": self.gain_ratio,
            "offset_t_h": self.offset_t_h,
            "xcorr_delay_s": self.xcorr_delay_s,
            "arx_delay_grid_s": [float(v) for v in self.arx_delays_s],
            "arx_loss": [float(v) for v in self.arx_loss],
            "window_delays_s": list(self.window_delays_s),
            "fit_percent": self.fit_percent,
            "grid_rate_hz": self.rate_hz,
            "notes": list(self.notes),
        }


def xcorr_delay(x: FloatArray, q: FloatArray, rate_hz: float, min_s: float, max_s: float) -> float:
    """Lag (s) of the peak cross-correlation of ``diff(x)`` and ``diff(q)`` in [min_s, max_s]."""
    dx = np.diff(x - x.mean())
    dq = np.diff(q - q.mean())
    n = dx.size
    nfft = 1 << math.ceil(math.log2(2 * n))
    c = np.fft.irfft(np.fft.rfft(dq, nfft) * np.conj(np.fft.rfft(dx, nfft)), nfft)
    lo, hi = max(0, math.floor(min_s * rate_hz)), min(n - 1, math.ceil(max_s * rate_hz))
    if hi <= lo:
        raise NotIdentifiableError("the recording is shorter than the delay search range")
    k = lo + int(np.argmax(c[lo : hi + 1]))
    return k / rate_hz


def _arx_loss(x: FloatArray, q: FloatArray, ok: BoolArray, d: int) -> float:
    n = q.size
    k = np.arange(d + 2, n)
    k = k[ok[k] & ok[k - d - 1] & ok[k - 2]]
    if k.size < 20:
        return math.inf
    a = np.column_stack([-q[k - 1], -q[k - 2], x[k - d], x[k - d - 1], np.ones(k.size)])
    sol = np.linalg.lstsq(a, q[k], rcond=None)[0]
    r = q[k] - a @ sol
    return float(r @ r) / k.size


def lag_filter(x: FloatArray, tau_s: float, h: float) -> FloatArray:
    """First-order lag ``1/(tau s + 1)`` (unit DC gain) of a piecewise-linear input."""
    if tau_s <= 1e-6 * h:
        return x.copy()
    a = math.exp(-h / tau_s)
    g = tau_s / h * (1.0 - a)
    b = [1.0 - g, g - a]
    zi = scipy.signal.lfiltic(b, [1.0, -a], [x[0]], [x[0]])
    y, _ = scipy.signal.lfilter(b, [1.0, -a], x, zi=zi)
    return np.asarray(y, dtype=float)


def model_output(
    x: FloatArray, t: FloatArray, delay_s: float, tau1: float, tau2: float, h: float
) -> FloatArray:
    """``L(s) x(t - delay)`` on the grid ``t`` (unit gain, no offset)."""
    xd = np.interp(t - delay_s, t, x)
    return lag_filter(lag_filter(xd, tau1, h), tau2, h)


def estimate_delay(
    t: FloatArray,
    x: FloatArray,
    q: FloatArray,
    usable: BoolArray,
    *,
    min_s: float = 0.5,
    max_s: float = 30.0,
    window_s: float = 600.0,
    refine_max_s: float = 1200.0,
) -> DelayEstimate:
    """Delay and lag from the nominal wheel rate ``x`` (t/h) to the measured rate ``q`` (t/h)
    on the uniform grid ``t`` (s).

    Raises:
        NotIdentifiableError: the wheel rate does not vary, or too little usable data.
    """
    import scipy.optimize

    h = float(t[1] - t[0])
    rate = 1.0 / h
    ok = np.asarray(usable, dtype=bool)
    if ok.sum() < 60 * rate:
        raise NotIdentifiableError("less than 60 s of usable data for the delay estimate")
    xs = x[ok]
    if not np.std(xs) > 1e-6 * max(1.0, float(np.max(np.abs(xs)))):
        raise NotIdentifiableError("the slew speed does not vary: the delay is not observable")
    notes: list[str] = []
    # 1. cross-correlation over the longest usable run (no gaps inside).
    s, e = max(runs(ok), key=lambda r: r[1] - r[0])
    if (e - s) * h < max_s + 30.0:
        max_s_eff = max(min_s + 1.0, (e - s) * h - 30.0)
        notes.append(f"longest run {(e - s) * h:.0f} s: delay search limited to {max_s_eff:.0f} s")
    else:
        max_s_eff = max_s
    t_xc = xcorr_delay(x[s:e], q[s:e], rate, min_s, max_s_eff)
    # 2. delayest-like loss over integer delays near the guess.
    d_lo = max(0, math.floor((t_xc - 3.0) * rate))
    d_hi = math.ceil((t_xc + 1.0) * rate)
    grid = np.arange(d_lo, d_hi + 1)
    loss = np.array([_arx_loss(x, q, ok, d) for d in grid.tolist()])
    if not np.any(np.isfinite(loss)):
        raise NotIdentifiableError("no usable rows for the delay fits")
    d_best = int(grid[int(np.argmin(loss))])
    # 3. continuous refinement.
    margin = round(4.0 * rate + d_hi)
    keep = ok.copy()
    keep[:margin] = False
    shifted = np.zeros_like(ok)
    shifted[d_hi:] = ok[:-d_hi] if d_hi > 0 else ok
    keep &= shifted
    if keep.sum() < 30 * rate:
        raise NotIdentifiableError("too little usable data after the delay for the lag fit")
    # The continuous fit needs no more than refine_max_s of data (its cost is linear in the
    # length); the windows below cover the whole recording.
    idx_keep = np.nonzero(keep)[0]
    fit_mask = keep.copy()
    if idx_keep.size * h > refine_max_s:
        fit_mask[idx_keep[round(refine_max_s * rate) :]] = False

    def fit_window(mask: BoolArray, x0: FloatArray, taus: tuple[float, float] | None) -> Any:
        # Only the span of the mask plus a history margin (the delay and the lags) is
        # simulated.
        sel = np.nonzero(mask)[0]
        lo_i = max(0, int(sel[0]) - round((max_s + 10.0) * rate))
        hi_i = int(sel[-1]) + 1
        xw, tw, mw, qw = x[lo_i:hi_i], t[lo_i:hi_i], mask[lo_i:hi_i], q[lo_i:hi_i]

        def resid(p: FloatArray) -> FloatArray:
            if taus is None:
                dl, l1, l2, k, c = p
                t1, t2 = math.exp(l1), math.exp(l2)
            else:
                dl, k, c = p
                t1, t2 = taus
            y = model_output(xw, tw, dl, t1, t2, h)
            return np.asarray((k * y + c - qw)[mw], dtype=float)

        if taus is None:
            lo_b = [min_s, math.log(1e-3), math.log(1e-3), -np.inf, -np.inf]
            hi_b = [max_s, math.log(30.0), math.log(30.0), np.inf, np.inf]
        else:
            lo_b, hi_b = [min_s, -np.inf, -np.inf], [max_s, np.inf, np.inf]
        x0 = np.clip(x0, np.array(lo_b) + 1e-9, np.array(hi_b) - 1e-9)
        return scipy.optimize.least_squares(
            resid, x0, method="trf", x_scale="jac", bounds=(lo_b, hi_b)
        )

    t0 = d_best * h
    qs = q[fit_mask]
    xs0 = model_output(x, t, t0, 0.3, 0.3, h)[fit_mask]
    k0, c0 = np.linalg.lstsq(np.column_stack([xs0, np.ones(xs0.size)]), qs, rcond=None)[0]
    try:
        sol = fit_window(fit_mask, np.array([t0, math.log(0.3), math.log(0.1), k0, c0]), None)
    except (ValueError, OverflowError, np.linalg.LinAlgError) as e:
        raise NotIdentifiableError(f"the delay/lag fit failed ({e})") from e
    if not sol.success or not abs(sol.x[3]) > 1e-3:
        raise NotIdentifiableError(
            "the load-cell rate does not follow the slew speed (no delay/lag fit)"
        )
    dl, l1, l2, k_ratio, off = (float(v) for v in sol.x)
    tau1, tau2 = sorted((math.exp(l1), math.exp(l2)), reverse=True)
    r = sol.fun
    dof = max(r.size - 5, 1)
    s2 = float(r @ r) / dof
    try:
        cov = s2 * np.linalg.inv(sol.jac.T @ sol.jac)
        se = float(math.sqrt(max(cov[0, 0], 0.0)))
    except np.linalg.LinAlgError:
        se = math.nan
        notes.append("delay standard error not available (singular Jacobian)")
    yhat = k_ratio * model_output(x, t, dl, tau1, tau2, h) + off
    qk = q[keep]
    fit = 100.0 * (1.0 - np.linalg.norm((yhat - q)[keep]) / np.linalg.norm(qk - qk.mean()))
    # Windows: the delay on each window with the lags fixed.
    wins: list[float] = []
    nwin = int(keep.sum() * h // window_s)
    if nwin >= 2:
        idx = np.nonzero(keep)[0]
        for chunk in np.array_split(idx, nwin):
            m = np.zeros_like(keep)
            m[chunk] = True
            try:
                sw = fit_window(m, np.array([dl, k_ratio, off]), (tau1, tau2))
                wins.append(float(sw.x[0]))
            except (ValueError, np.linalg.LinAlgError):
                continue
    lo = dl - 2.0 * se if math.isfinite(se) else dl - h
    hi = dl + 2.0 * se if math.isfinite(se) else dl + h
    if wins:
        lo, hi = min(lo, *wins), max(hi, *wins)
    # Never narrower than one grid step.
    lo, hi = min(lo, dl - 0.5 * h), max(hi, dl + 0.5 * h)
    return DelayEstimate(
        delay_s=dl,
        interval_s=(lo, hi),
        delay_std_s=se,
        lag_s=tau1 + tau2,
        lags_s=(tau1, tau2),
        gain_ratio=k_ratio,
        offset_t_h=off,
        xcorr_delay_s=t_xc,
        arx_delays_s=np.asarray(grid * h, dtype=float),
        arx_loss=loss,
        window_delays_s=tuple(wins),
        fit_percent=float(fit),
        rate_hz=rate,
        notes=tuple(notes),
    )


__all__ = ["DelayEstimate", "estimate_delay", "lag_filter", "model_output", "xcorr_delay"]
