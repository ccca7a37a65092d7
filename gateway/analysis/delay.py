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
   the lags discretised exactly for a piecewise-linear input), from the grid estimate, in
   (``T``, ``log(tau1 + tau2)``, ``tau1 tau2`` relative to its largest, ``K``, ``c``) (smooth
   also where the two lags are equal, see :func:`lag_pair`); two starts, and a restart should
   the loss profile below find a lower point.

Interval (level ``level``, 95 % by default), from the data themselves. The residuals of a load
cell are coloured (belt loading, pile texture), so the textbook Jacobian standard error, which
assumes white residuals, is optimistic; three estimates that hold with coloured residuals are
formed and the interval is their union (never narrower than any of them supports):

* ``hac``: ``T +- z se``, ``se`` from the sandwich covariance ``B^-1 M B^-1`` (``B = J'J``,
  ``M`` the Newey-West long-run covariance of the scores ``J_k r_k`` with a Bartlett kernel,
  bandwidth by Andrews' AR(1) plug-in rule), never below the white one;
* ``profile``: the loss profile over the delay (the lags, gain and offset refitted at fixed
  delays around the optimum), the set where the loss rises less than
  ``chi2_1(level) s^2 kappa`` (``s^2`` the residual variance, ``kappa`` the sandwich/white
  variance ratio of the delay: the residual variance inflated for their colour);
* ``windows``: full fits on ``n >= 4`` consecutive windows where the recording allows (window
  length ``min(window_s, usable/4)``, never shorter than a few delays plus lags, nor 60 s);
  the batch-means interval ``T +- t_{n-1} sd_w sqrt(L_w/L_fit)`` and the windows' range (a
  delay that drifts along the recording widens it).

The interval is never narrower than +- half a grid step. ``delay_std_s`` is the largest of the
sandwich, the white and the batch-means standard errors; the white one is also kept as
``delay_std_white_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import scipy.optimize
import scipy.signal
import scipy.stats

from gateway.analysis.arx import runs
from gateway.errors import AnalysisError, NotIdentifiableError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

#: a window is never shorter than this (s), nor than WINDOW_DELAYS x (delay + 3 x lags)
MIN_WINDOW_S = 60.0
WINDOW_DELAYS = 4.0
#: windows wanted over the recording (fewer, if the recording is too short for them)
TARGET_WINDOWS = 4
#: starts of the continuous fit: (tau1 + tau2 (s), split (see lag_pair))
LAG_STARTS = ((0.4, 0.75), (1.0, 0.2))
#: loss tolerance of the profile and window fits (their loss rises and delays need far less
#: precision than the fit itself)
AUX_FTOL = 1e-6
#: profile steps on each side of the optimum before giving up (the bound then is the last step)
PROFILE_MAX_STEPS = 12


@dataclass(frozen=True, eq=False)
class DelayEstimate:
    """Delay ``delay_s`` with ``interval_s`` (lo, hi), lag ``lag_s`` = tau1 + tau2 (s), gain
    ratio ``gain_ratio`` (measured / nominal), offset ``offset_t_h``; ``xcorr_delay_s`` the
    cross-correlation guess; ``arx_delays_s`` / ``arx_loss`` the delayest loss curve;
    ``window_delays_s`` per-window estimates; ``fit_percent`` of the model.

    ``delay_std_s`` (s) holds with coloured residuals (the largest of the sandwich, the white
    and the batch-means standard errors); ``delay_std_white_s`` is the white-residual one.
    ``interval_parts_s`` holds each method's interval (s) and ``interval_method`` the methods
    that set its lower and upper bound. ``profile_delays_s`` / ``profile_loss`` (mean square,
    (t/h)^2) and ``profile_threshold`` are the loss profile over the delay; ``window_s`` the
    window length (s, 0 without windows); ``lag_std_s`` (s) and ``gain_ratio_std`` sandwich
    standard errors; ``effective_samples`` the residuals' effective number of independent
    samples (``n (1 - rho) / (1 + rho)``, ``rho`` their lag-one autocorrelation)."""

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
    delay_std_white_s: float = math.nan
    level: float = 0.95
    interval_method: str = ""
    interval_parts_s: dict[str, tuple[float, float]] = field(default_factory=dict)
    profile_delays_s: FloatArray = field(default_factory=lambda: np.zeros(0))
    profile_loss: FloatArray = field(default_factory=lambda: np.zeros(0))
    profile_threshold: float = math.nan
    window_s: float = 0.0
    lag_std_s: float = math.nan
    gain_ratio_std: float = math.nan
    effective_samples: float = math.nan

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
            "delay_std_white_s": self.delay_std_white_s,
            "delay_interval_level": self.level,
            "delay_interval_method": self.interval_method,
            "delay_interval_parts_s": {k: [v[0], v[1]] for k, v in self.interval_parts_s.items()},
            "profile_delays_s": [float(v) for v in self.profile_delays_s],
            "profile_loss": [float(v) for v in self.profile_loss],
            "profile_threshold": self.profile_threshold,
            "window_s": self.window_s,
            "lag_std_s": self.lag_std_s,
            "gain_ratio_std": self.gain_ratio_std,
            "effective_samples": self.effective_samples,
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


def _arx_losses(x: FloatArray, q: FloatArray, ok: BoolArray, delays: IntArray) -> FloatArray:
    """Mean square residual ((t/h)^2) of the ARX fit above for each input delay in ``delays``
    (samples): the least squares from the sums of
    products over shifted views of the signals (rows weighted 0/1 by usability), with the
    regressors centred (the offset) and scaled; ``inf`` where fewer than 20 rows are usable."""
    n = q.size
    qc = q - float(np.mean(q[ok]))
    xc = x - float(np.mean(x[ok]))
    out = np.full(delays.size, math.inf)
    for j, d in enumerate(int(v) for v in delays):
        lo = d + 2
        if n - lo < 20:
            continue
        w = (ok[lo:] & ok[1 : n - d - 1] & ok[lo - 2 : n - 2]).astype(float)
        m = float(w.sum())
        if m < 20:
            continue
        a = np.stack([-qc[lo - 1 : n - 1], -qc[lo - 2 : n - 2], xc[2 : n - d], xc[1 : n - d - 1]])
        y = qc[lo:]
        aw = a * w
        mean_a = aw.sum(axis=1) / m
        mean_y = float(w @ y) / m
        gram = aw @ a.T - m * np.outer(mean_a, mean_a)
        cross = aw @ y - m * mean_a * mean_y
        yy = float(w @ (y * y)) - m * mean_y * mean_y
        scale = np.sqrt(np.maximum(np.diag(gram), 0.0))
        scale[scale == 0.0] = 1.0
        gs, cs = gram / np.outer(scale, scale), cross / scale
        try:
            sol = np.linalg.solve(gs, cs)
        except np.linalg.LinAlgError:
            sol = np.linalg.lstsq(gs, cs, rcond=None)[0]
        out[j] = max(yy - float(sol @ cs), 0.0) / m
    return out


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


def ar1_coefficient(r: FloatArray, rows: IntArray) -> float:
    """Lag-one autocorrelation of the residuals ``r`` at sample indices ``rows`` (only pairs
    of consecutive samples count; a gap breaks the pair), clipped to [0, 0.999]."""
    if r.size < 3:
        return 0.0
    pair = np.nonzero(np.diff(rows) == 1)[0]
    if pair.size < 2:
        return 0.0
    rc = r - r.mean()
    den = float(rc @ rc)
    if not den > 0.0:
        return 0.0
    rho = float(rc[pair + 1] @ rc[pair]) / den * (r.size / pair.size)
    return min(max(rho, 0.0), 0.999)


def andrews_bandwidth(rho: float, n: int) -> int:
    """Bartlett-kernel bandwidth (samples) of Andrews' (1991) AR(1) plug-in rule for ``n``
    scores with lag-one autocorrelation ``rho``, capped at ``n / 10``."""
    alpha = 4.0 * rho * rho / ((1.0 - rho) ** 2 * (1.0 + rho) ** 2)
    band = math.ceil(1.1447 * (alpha * n) ** (1.0 / 3.0))
    return int(min(max(band, 1), max(n // 10, 1)))


def newey_west(scores: FloatArray, rows: IntArray, bandwidth: int) -> FloatArray:
    """Long-run covariance ``sum_l w_l sum_k g_k g_(k-l)'`` of the score rows ``scores``
    (one row per residual, at sample indices ``rows``; samples not in ``rows`` count as zero
    scores) with the Bartlett weights ``w_l = 1 - |l| / (bandwidth + 1)``."""
    span = int(rows[-1] - rows[0]) + 1
    p = scores.shape[1]
    g = np.zeros((span, p))
    g[rows - rows[0]] = scores
    nfft = 1 << math.ceil(math.log2(span + bandwidth + 1))
    f = np.fft.rfft(g, nfft, axis=0)
    # cross[l, i, j] = sum_k g[k + l, i] g[k, j]
    cross = np.fft.irfft(f[:, :, None] * np.conj(f[:, None, :]), nfft, axis=0)
    lags = np.arange(1, min(bandwidth, span - 1) + 1)
    w = 1.0 - lags / (bandwidth + 1.0)
    gam = cross[lags]
    m = cross[0] + np.tensordot(w, gam + np.transpose(gam, (0, 2, 1)), axes=1)
    return np.asarray(0.5 * (m + m.T), dtype=float)


def lag_pair(log_sum: float, split: float) -> tuple[float, float]:
    """The lags (tau1 >= tau2, s) with ``tau1 + tau2 = exp(log_sum)`` (s) and
    ``tau1 tau2 = split (tau1 + tau2)^2 / 4`` (``split`` in [0, 1]: 0 one lag, 1 two equal).

    The fit uses (``log_sum``, ``split``): ``L(s) = 1/(tau1 tau2 s^2 + (tau1 + tau2) s + 1)`` is
    smooth in them, also where the two lags are equal (in (log tau1, log tau2) the loss has a
    ridge there, along which the optimiser crawls)."""
    total = math.exp(log_sum)
    root = math.sqrt(max(1.0 - min(max(split, 0.0), 1.0), 0.0))
    return 0.5 * total * (1.0 + root), 0.5 * total * (1.0 - root)


@dataclass(frozen=True)
class _Fit:
    x: FloatArray  # delay_s, log(tau1 + tau2), split (see lag_pair), gain, offset
    r: FloatArray  # residuals (t/h)
    rows: IntArray  # their sample indices
    jac: FloatArray
    success: bool

    @property
    def loss(self) -> float:
        return float(self.r @ self.r)


class _Model:
    """The continuous model on one recording: fits on masks, all or part of the parameters."""

    def __init__(
        self, t: FloatArray, x: FloatArray, q: FloatArray, h: float, min_s: float, max_s: float
    ) -> None:
        self.t, self.x, self.q, self.h = t, x, q, h
        self.min_s, self.max_s = min_s, max_s
        self.history = round((max_s + 10.0) / h)

    def fit(
        self, mask: BoolArray, x0: FloatArray, delay_s: float | None = None, ftol: float = 1e-8
    ) -> _Fit:
        """All five parameters from ``x0``, or (``delay_s`` given) the four others; ``ftol``
        the relative change of the loss that ends the fit."""
        sel = np.nonzero(mask)[0]
        # Only the span of the mask plus a history margin (the delay and the lags) is
        # simulated.
        lo_i = max(0, int(sel[0]) - self.history)
        hi_i = int(sel[-1]) + 1
        xw, tw, qw = self.x[lo_i:hi_i], self.t[lo_i:hi_i], self.q[lo_i:hi_i]
        mw = mask[lo_i:hi_i]
        h = self.h

        def resid(p: FloatArray) -> FloatArray:
            if delay_s is None:
                dl, ls, split, k, c = p
            else:
                dl, (ls, split, k, c) = delay_s, p
            y = model_output(xw, tw, dl, *lag_pair(ls, split), h)
            return np.asarray((k * y + c - qw)[mw], dtype=float)

        lo_b = [self.min_s, math.log(2e-3), 0.0, -np.inf, -np.inf]
        hi_b = [self.max_s, math.log(60.0), 1.0, np.inf, np.inf]
        start = np.asarray(x0, dtype=float)
        if delay_s is not None:
            lo_b, hi_b, start = lo_b[1:], hi_b[1:], start[1:]
        start = np.clip(start, np.array(lo_b) + 1e-9, np.array(hi_b) - 1e-9)
        sol = scipy.optimize.least_squares(
            resid, start, method="trf", x_scale="jac", bounds=(lo_b, hi_b), ftol=ftol
        )
        p = np.asarray(sol.x, dtype=float)
        if delay_s is not None:
            p = np.concatenate([[delay_s], p])
        return _Fit(p, np.asarray(sol.fun, dtype=float), sel, np.asarray(sol.jac), sol.success)


def _covariances(fit: _Fit) -> tuple[FloatArray, FloatArray, float]:
    """White and sandwich (Newey-West) covariances of ``fit``'s parameters, and the AR(1)
    coefficient of its residuals."""
    r, jac = fit.r, fit.jac
    n, p = jac.shape
    dof = max(n - p, 1)
    bread = np.linalg.inv(jac.T @ jac)
    white = float(r @ r) / dof * bread
    rho = ar1_coefficient(r, fit.rows)
    meat = newey_west(jac * r[:, None], fit.rows, andrews_bandwidth(rho, n)) * (n / dof)
    return white, bread @ meat @ bread, rho


def _profile(
    model: _Model,
    mask: BoolArray,
    best: _Fit,
    step_s: float,
    threshold: float,
) -> tuple[tuple[float, float], list[tuple[float, float]], bool, _Fit]:
    """Delays where the profile loss (sum of squares) stays below ``best.loss + threshold``:
    steps of ``step_s`` out from the optimum on each side, the crossing interpolated linearly.
    Returns the interval, the (delay, loss) points, whether a side ran out of steps and the
    lowest fit met (``best`` unless a profile point lies lower: ``best`` was not the optimum)."""
    points = [(float(best.x[0]), best.loss)]
    bounds: list[float] = []
    capped = False
    lowest = best
    for sign in (-1.0, 1.0):
        prev_d, prev_loss, x0 = float(best.x[0]), best.loss, best.x
        edge = prev_d + sign * PROFILE_MAX_STEPS * step_s
        for j in range(1, PROFILE_MAX_STEPS + 1):
            d = float(best.x[0]) + sign * j * step_s
            if not model.min_s <= d <= model.max_s:
                edge = min(max(d, model.min_s), model.max_s)
                break
            f = model.fit(mask, x0, delay_s=d, ftol=AUX_FTOL)
            points.append((d, f.loss))
            if f.loss < lowest.loss:
                lowest = f
            rise = f.loss - best.loss
            if rise >= threshold:
                prev_rise = prev_loss - best.loss
                frac = (threshold - prev_rise) / (rise - prev_rise) if rise > prev_rise else 1.0
                edge = prev_d + frac * (d - prev_d)
                break
            prev_d, prev_loss, x0 = d, f.loss, f.x
        else:
            capped = True
        bounds.append(edge)
    points.sort()
    return (bounds[0], bounds[1]), points, capped, lowest


@dataclass(frozen=True)
class _Spread:
    """The sandwich standard errors (s; lag s, gain ratio), the residuals' effective number of
    samples, the ``hac`` and ``profile`` intervals (s), the loss profile (delay s, mean square
    (t/h)^2 and its threshold), notes, and a fit lower than the one given (or None)."""

    se_white: float
    se_hac: float
    lag_se: float
    gain_se: float
    n_eff: float
    parts: dict[str, tuple[float, float]]
    profile_delays_s: FloatArray
    profile_loss: FloatArray
    threshold: float
    notes: list[str]
    lower: _Fit | None


def _spread(model: _Model, mask: BoolArray, best: _Fit, level: float) -> _Spread:
    """Sandwich standard errors and the loss profile of the fit ``best`` on ``mask``."""
    dl, log_sum = float(best.x[0]), float(best.x[1])
    z = float(scipy.stats.norm.ppf(0.5 + level / 2.0))
    parts: dict[str, tuple[float, float]] = {}
    notes: list[str] = []
    se_white = se_hac = lag_se = gain_se = n_eff = math.nan
    try:
        white, hac, rho = _covariances(best)
        se_white = math.sqrt(max(float(white[0, 0]), 0.0))
        se_hac = math.sqrt(max(float(hac[0, 0]), 0.0))
        grad = np.array([0.0, math.exp(log_sum), 0.0, 0.0, 0.0])
        lag_se = math.sqrt(max(float(grad @ hac @ grad), 0.0))
        gain_se = math.sqrt(max(float(hac[3, 3]), 0.0))
        n_eff = best.r.size * (1.0 - rho) / (1.0 + rho)
        # The sandwich may come out below the white error (scores that alternate in sign);
        # the interval never claims more than either supports.
        wide = max(se_hac, se_white)
        parts["hac"] = (dl - z * wide, dl + z * wide)
    except np.linalg.LinAlgError:
        notes.append("delay standard error not available (singular Jacobian)")
    # Loss profile over the delay: the rise allowed is chi2_1(level) residual variances,
    # inflated by the sandwich/white variance ratio of the delay (the residuals' colour).
    prof_d: FloatArray = np.zeros(0)
    prof_l: FloatArray = np.zeros(0)
    threshold = math.nan
    lower: _Fit | None = None
    if math.isfinite(se_hac) and se_white > 0.0:
        kappa = max(1.0, (se_hac / se_white) ** 2)
        s2 = best.loss / max(best.r.size - 5, 1)
        threshold = float(scipy.stats.chi2.ppf(level, 1)) * s2 * kappa
        step = max(se_hac, 0.1 * model.h)
        try:
            (plo, phi), pts, capped, lowest = _profile(model, mask, best, step, threshold)
            parts["profile"] = (plo, phi)
            prof_d = np.array([p[0] for p in pts])
            prof_l = np.array([p[1] for p in pts]) / best.r.size
            if capped:
                notes.append(
                    f"the delay loss profile stays below its threshold {PROFILE_MAX_STEPS} "
                    "steps out: the interval bound is the last step"
                )
            if lowest.loss < best.loss - 1e-9 * threshold:
                lower = lowest
        except (ValueError, np.linalg.LinAlgError) as e:
            notes.append(f"delay loss profile not available ({e})")
        threshold /= best.r.size
    return _Spread(
        se_white, se_hac, lag_se, gain_se, n_eff, parts, prof_d, prof_l, threshold, notes, lower
    )


def _windows(
    model: _Model,
    keep: BoolArray,
    best: _Fit,
    window_s: float,
    min_window_s: float,
) -> tuple[list[float], float, list[str]]:
    """Full fits on consecutive windows of ``keep``: the window delays (s) and their length
    (s, 0 if the data hold fewer than two windows)."""
    h = model.h
    idx = np.nonzero(keep)[0]
    usable_s = idx.size * h
    length = min(window_s, max(min_window_s, usable_s / TARGET_WINDOWS))
    nwin = int(usable_s // length)
    notes: list[str] = []
    if nwin < 2:
        notes.append(
            f"{usable_s:.0f} s usable: fewer than two {length:.0f} s windows, no window estimates"
        )
        return [], 0.0, notes
    fits: list[_Fit] = []
    for chunk in np.array_split(idx, nwin):
        m = np.zeros_like(keep)
        m[chunk] = True
        try:
            fits.append(model.fit(m, best.x, ftol=AUX_FTOL))
        except (ValueError, np.linalg.LinAlgError):
            continue
    # A window without excitation gives an arbitrary delay: only windows whose own (white)
    # standard error is near the others' count, and none at a search bound.
    ses: list[float] = []
    for f in fits:
        try:
            bread = np.linalg.inv(f.jac.T @ f.jac)
            ses.append(math.sqrt(max(float(f.r @ f.r) / max(f.r.size - 5, 1) * bread[0, 0], 0.0)))
        except np.linalg.LinAlgError:
            ses.append(math.inf)
    finite = [s for s in ses if math.isfinite(s)]
    limit = 5.0 * float(np.median(finite)) if finite else math.inf
    wins: list[float] = []
    for f, se in zip(fits, ses, strict=True):
        d = float(f.x[0])
        at_bound = min(d - model.min_s, model.max_s - d) < h
        if f.success and se <= limit and not at_bound:
            wins.append(d)
    if len(wins) < len(fits) or len(fits) < nwin:
        notes.append(f"{nwin - len(wins)} of {nwin} delay windows without a usable estimate")
    return wins, float(np.mean([c.size for c in np.array_split(idx, nwin)]) * h), notes


def _union(parts: dict[str, tuple[float, float]]) -> tuple[tuple[float, float], str]:
    lo_name = min(parts, key=lambda k: parts[k][0])
    hi_name = max(parts, key=lambda k: parts[k][1])
    lo, hi = parts[lo_name][0], parts[hi_name][1]
    method = lo_name if lo_name == hi_name else f"{lo_name}/{hi_name}"
    return (lo, hi), method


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
    level: float = 0.95,
) -> DelayEstimate:
    """Delay and lag from the nominal wheel rate ``x`` (t/h) to the measured rate ``q`` (t/h)
    on the uniform grid ``t`` (s), with an interval of confidence ``level`` (s) that holds with
    coloured residuals (see the module docstring). ``min_s``/``max_s`` bound the delay (s);
    ``window_s`` is the longest window of the per-window estimates (s); ``refine_max_s`` caps
    the data (s) of the continuous fit and of the loss profile.

    Raises:
        NotIdentifiableError: the wheel rate does not vary, or too little usable data.
        AnalysisError: ``level`` is not in (0, 1).
    """
    if not 0.0 < level < 1.0:
        raise AnalysisError(f"delay interval level {level!r} is not in (0, 1)")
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
    loss = _arx_losses(x, q, ok, grid)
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
    model = _Model(t, x, q, h, min_s, max_s)

    t0 = d_best * h
    qs = q[fit_mask]
    xs0 = model_output(x, t, t0, 0.3, 0.3, h)[fit_mask]
    k0, c0 = np.linalg.lstsq(np.column_stack([xs0, np.ones(xs0.size)]), qs, rcond=None)[0]
    # The loss has a long valley along delay + lag = const where a single start can stop
    # short: two starts, the lower loss kept.
    fits: list[_Fit] = []
    for lag_sum, split0 in LAG_STARTS:
        try:
            fits.append(model.fit(fit_mask, np.array([t0, math.log(lag_sum), split0, k0, c0])))
        except (ValueError, OverflowError, np.linalg.LinAlgError) as e:
            raise NotIdentifiableError(f"the delay/lag fit failed ({e})") from e
    good = [f for f in fits if f.success] or fits
    best = min(good, key=lambda f: f.loss)
    if not best.success or not abs(best.x[3]) > 1e-3:
        raise NotIdentifiableError(
            "the load-cell rate does not follow the slew speed (no delay/lag fit)"
        )
    spread = _spread(model, fit_mask, best, level)
    if spread.lower is not None:
        # A profile point lies below the fit: the fit stopped short of the optimum. Refit from
        # there (the lower of the two kept) and take the spread again.
        refit = model.fit(fit_mask, spread.lower.x)
        best = refit if refit.success and refit.loss < spread.lower.loss else spread.lower
        spread = _spread(model, fit_mask, best, level)
        notes.append("the delay fit was restarted from a lower point of its loss profile")
    notes.extend(spread.notes)
    dl, log_sum, split, k_ratio, off = (float(v) for v in best.x)
    tau1, tau2 = lag_pair(log_sum, split)
    yhat = k_ratio * model_output(x, t, dl, tau1, tau2, h) + off
    qk = q[keep]
    fit = 100.0 * (1.0 - np.linalg.norm((yhat - q)[keep]) / np.linalg.norm(qk - qk.mean()))
    parts = dict(spread.parts)
    parts["grid"] = (dl - 0.5 * h, dl + 0.5 * h)

    # Windows along the whole recording (a drifting delay widens the interval).
    min_window_s = max(MIN_WINDOW_S, WINDOW_DELAYS * (dl + 3.0 * (tau1 + tau2)))
    wins, win_len, win_notes = _windows(model, keep, best, window_s, min_window_s)
    notes.extend(win_notes)
    se_bm = math.nan
    if len(wins) >= 2:
        # Batch means: each window's spread scaled to the length of the full fit.
        fit_len = float(fit_mask.sum()) * h
        se_bm = float(np.std(wins, ddof=1)) * math.sqrt(win_len / fit_len)
        tq = float(scipy.stats.t.ppf(0.5 + level / 2.0, len(wins) - 1))
        parts["windows"] = (dl - tq * se_bm, dl + tq * se_bm)
        parts["window_range"] = (min(wins), max(wins))
    interval, method = _union(parts)
    ses = (spread.se_hac, spread.se_white, se_bm)
    std = max((v for v in ses if math.isfinite(v)), default=math.nan)
    return DelayEstimate(
        delay_s=dl,
        interval_s=interval,
        delay_std_s=std,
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
        delay_std_white_s=spread.se_white,
        level=level,
        interval_method=method,
        interval_parts_s=parts,
        profile_delays_s=spread.profile_delays_s,
        profile_loss=spread.profile_loss,
        profile_threshold=spread.threshold,
        window_s=win_len,
        lag_std_s=spread.lag_se,
        gain_ratio_std=spread.gain_se,
        effective_samples=spread.n_eff,
    )


__all__ = [
    "DelayEstimate",
    "andrews_bandwidth",
    "ar1_coefficient",
    "estimate_delay",
    "lag_filter",
    "lag_pair",
    "model_output",
    "newey_west",
    "xcorr_delay",
]
