"""Boom model G_o from current to slew speed: ARX (paper Eqs 6-7) by LS, RLS, IV and OE.

Convention (the config's ``plant.arx``): ``omega(k) = -a1 omega(k-1) - a0 omega(k-2) + b0 i(k-1)``
with ``i`` in mA and ``omega`` in deg/s at ``sample_rate_hz``; ``theta = [a1, a0, b0]`` and the
regressor ``phi(k-1) = [-omega(k-1), -omega(k-2), i(k-1)]`` (Eq 7).

``i(k-1)`` is the current that drove the boom over the grid interval ``[t_{k-1}, t_k)``: a
row of a file already on the grid, or the exact intersample input of
:func:`gateway.analysis.intersample.effective_input` (see :mod:`gateway.analysis.boom`).

- :func:`arx_ls`: least squares (Eq 7).
- :func:`arx_rls`: recursive least squares with forgetting factor ``lam`` (1 = none): with
  ``lam = 1`` it equals :func:`arx_ls` on the same rows to rounding (it is started from the
  batch solution of the first rows, so no prior biases it).
- :func:`arx_iv`: instrumental variables with instruments from the simulated LS model (the
  fix for output-error noise, which biases LS).
- :func:`arx_oe`: output-error fit (simulation error minimised).
- Covariances are sandwich (heteroscedasticity- and autocorrelation-consistent) estimates,
  ``B S B^T`` with ``B`` the estimator's bread and ``S`` the long-run covariance of its scores
  (``phi e`` for LS, ``z e`` for IV, ``J e`` for OE): Newey-West with the Bartlett kernel
  (:func:`hac_covariance`; prewhitening was tried and rejected: with regressors that have a
  mean the scores share a component and the fitted VAR misstates S). The lag window
  is twice Andrews' (1991) AR(1) plug-in (:func:`hac_lags`, :data:`BANDWIDTH_FACTOR`): it
  widens as the residuals grow coloured and shrinks to a few lags when they are white, where
  the result is close to the classical ``s^2 (Phi^T Phi)^-1`` (kept as ``cov_iid``).
- :func:`residual_tests`: like MATLAB's ``resid``: auto-correlation of the residuals
  (lags 1..L) and cross-correlation with the input (lags -L..L) against 99 % bands
  ``2.576/sqrt(N)``, with ``L`` chosen by the caller to reach past the delay and the
  excitation period (:func:`residual_lags`); computed by FFT.
- :func:`fit_percent`: ``100 (1 - |y - yhat| / |y - mean y|)`` for one-step and simulation.

Rows use only samples where ``usable`` holds for k, k-1 and k-2; simulations restart at each
gap from the measured outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from gateway.errors import ControlError, NotIdentifiableError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

PARAMS = ("a1", "a0", "b0")
Z99 = 2.5758293035489
"""Two-sided 99 % normal quantile."""
BANDWIDTH_FACTOR = 2.0
"""The Bartlett window is this multiple of Andrews' MSE-optimal plug-in: intervals need a longer
window than the best estimate of S does (the coverage error falls as the window grows, Kiefer &
Vogelsang 2005); twice keeps 95 % intervals at >= 90 % coverage with strongly coloured residuals
and costs nothing with white ones (Monte Carlo in tests/analysis/test_validation.py)."""
RHO_MAX = 0.97
"""Largest AR(1) coefficient the HAC plug-in takes (Andrews 1991 truncates below 1)."""


@dataclass(frozen=True, eq=False)
class ArxEstimate:
    """An ARX estimate in the config's convention.

    ``theta = [a1, a0, b0]`` (a1, a0 dimensionless; b0 in deg/s per mA); ``cov`` its 3x3
    covariance (HAC sandwich, see the module doc), ``cov_iid`` the classical one that assumes
    white residuals; ``sigma`` the residual std (deg/s); ``n`` the rows used; ``method`` one of
    ``ls``, ``rls``, ``iv``, ``oe``; ``sample_rate_hz`` the rate (Hz); ``hac_lags`` the
    Bartlett window's lags.
    """

    theta: FloatArray
    cov: FloatArray
    sigma: float
    n: int
    method: str
    sample_rate_hz: float
    notes: tuple[str, ...] = field(default=())
    cov_iid: FloatArray | None = None
    hac_lags: int = 0

    @property
    def a1(self) -> float:
        return float(self.theta[0])

    @property
    def a0(self) -> float:
        return float(self.theta[1])

    @property
    def b0(self) -> float:
        return float(self.theta[2])

    @property
    def std_errors(self) -> FloatArray:
        """Standard errors of a1, a0, b0."""
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))

    @property
    def stable(self) -> bool:
        """Poles inside the unit circle."""
        return bool(abs(self.a0) < 1.0 and abs(self.a1) < 1.0 + self.a0)

    def poles(self) -> npt.NDArray[np.complex128]:
        """Poles of ``1 + a1 z^-1 + a0 z^-2`` in the z plane."""
        return np.asarray(np.roots([1.0, self.a1, self.a0]), dtype=np.complex128)

    def dc_gain(self) -> float:
        """Static gain in deg/s per mA."""
        return self.b0 / (1.0 + self.a1 + self.a0)

    def polynomials(self) -> tuple[FloatArray, FloatArray]:
        """``(num, den)`` in ascending powers of ``q = z^-1``: ``b0 q / (1 + a1 q + a0 q^2)``."""
        return np.array([0.0, self.b0]), np.array([1.0, self.a1, self.a0])

    def continuous(self) -> dict[str, object]:
        """The exact ZOH continuous equivalent (``gateway.control.model``), or why none."""
        from gateway.control.model import NominalModel

        try:
            tf = NominalModel(
                a1=self.a1, a0=self.a0, b0=self.b0, sample_rate_hz=self.sample_rate_hz
            ).continuous_tf()
        except ControlError as e:
            return {"available": False, "reason": str(e)}
        num = [float(v) for v in np.asarray(tf.num[0][0], dtype=float)]
        den = [float(v) for v in np.asarray(tf.den[0][0], dtype=float)]
        return {"available": True, "num_s": num, "den_s": den}

    def as_dict(self) -> dict[str, object]:
        """JSON-ready: coefficients, standard errors, full covariance, sigma, rows, method,
        rate."""
        se = self.std_errors
        iid = (
            np.sqrt(np.maximum(np.diag(self.cov_iid), 0.0))
            if self.cov_iid is not None
            else np.full(3, math.nan)
        )
        return {
            "method": self.method,
            "a1": self.a1,
            "a0": self.a0,
            "b0": self.b0,
            "a1_std": float(se[0]),
            "a0_std": float(se[1]),
            "b0_std": float(se[2]),
            "covariance": [[float(v) for v in r] for r in self.cov],
            "covariance_params": list(PARAMS),
            "covariance_kind": f"HAC sandwich (Bartlett, {self.hac_lags} lags)",
            "std_white_residuals": {k: float(v) for k, v in zip(PARAMS, iid, strict=True)},
            "sigma_deg_s": self.sigma,
            "rows": self.n,
            "sample_rate_hz": self.sample_rate_hz,
            "stable": self.stable,
            "dc_gain_deg_s_per_ma": self.dc_gain() if 1 + self.a1 + self.a0 != 0 else math.nan,
            "notes": list(self.notes),
        }


# ----------------------------------------------------------------------------- helpers


def runs(mask: BoolArray) -> list[tuple[int, int]]:
    """Contiguous ``[start, stop)`` index ranges where ``mask`` is True."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.diff(m.astype(np.int8))
    starts = np.nonzero(d == 1)[0]
    stops = np.nonzero(d == -1)[0]
    return [(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


def rows_mask(usable: BoolArray) -> BoolArray:
    """Rows k >= 2 with samples k, k-1, k-2 usable."""
    u = np.asarray(usable, dtype=bool)
    ok = np.zeros_like(u)
    ok[2:] = u[2:] & u[1:-1] & u[:-2]
    return ok


def regressors(y: FloatArray, u: FloatArray, usable: BoolArray) -> tuple[FloatArray, FloatArray]:
    """``(Phi, Y)`` of Eq 7 over the usable rows."""
    ok = rows_mask(usable)
    k = np.nonzero(ok)[0]
    phi = np.column_stack([-y[k - 1], -y[k - 2], u[k - 1]])
    return phi, y[k]


def _check_excitation(phi: FloatArray, u: FloatArray, usable: BoolArray) -> None:
    n = phi.shape[0]
    if n < 30:
        raise NotIdentifiableError(f"only {n} usable samples (need at least 30)")
    uu = u[np.asarray(usable, dtype=bool)]
    if not np.std(uu) > 1e-9 * max(1.0, float(np.max(np.abs(uu)))):
        raise NotIdentifiableError("the current is constant: nothing excites the boom")
    scale = np.sqrt(np.sum(phi**2, axis=0))
    if np.any(scale[:3] == 0):
        raise NotIdentifiableError("a regressor is identically zero (no motion recorded)")
    s = np.linalg.svd(phi[:, :3] / scale[:3], compute_uv=False)
    if not s[-1] > 1e-6 * s[0]:
        raise NotIdentifiableError(
            f"the regressors are collinear (condition {s[0] / max(s[-1], 1e-300):.3g}): the "
            "input does not excite the second-order dynamics (persistency of excitation)"
        )


# ----------------------------------------------------------------------------- covariance


def _grid_scores(scores: FloatArray, index: npt.NDArray[np.int64]) -> FloatArray:
    """The rows of ``scores`` placed at their sample ``index`` (zeros in the gaps)."""
    k = np.asarray(index, dtype=np.int64)
    out = np.zeros((int(k.max() - k.min()) + 1, scores.shape[1]))
    out[k - k.min()] = scores
    return out


def _autocov(x: FloatArray, max_lag: int) -> FloatArray:
    """``G[l, i, j] = sum_k x[k + l, i] x[k, j]`` for ``l = 0..max_lag`` (by FFT)."""
    n = x.shape[0]
    nfft = 1 << math.ceil(math.log2(max(2 * n, 2)))
    f = np.fft.rfft(x, nfft, axis=0)
    cross = f[:, :, None] * np.conj(f[:, None, :])
    g = np.fft.irfft(cross, nfft, axis=0)[: max_lag + 1]
    return np.asarray(g, dtype=float)


def hac_lags(scores: FloatArray, index: npt.NDArray[np.int64]) -> int:
    """Bartlett lag window by Andrews' (1991) AR(1) plug-in: each (standardised) score column
    is fitted an AR(1) ``rho_j``, ``alpha = sum 4 rho^2 / ((1-rho)^6 (1+rho)^2) / sum
    1/(1-rho)^4`` (unit innovation variances) and the bandwidth is
    ``BANDWIDTH_FACTOR * 1.1447 (alpha N)^(1/3)`` (:data:`BANDWIDTH_FACTOR`); returned as whole
    lags, at least 1, at most N/4."""
    x = _grid_scores(scores / np.maximum(np.std(scores, axis=0), 1e-300), index)
    n = scores.shape[0]
    num = den = 0.0
    for j in range(x.shape[1]):
        c = x[:, j]
        g0 = float(c @ c)
        rho = float(c[1:] @ c[:-1]) / g0 if g0 > 0 else 0.0
        rho = min(max(rho, -RHO_MAX), RHO_MAX)
        s2 = max(1.0 - rho * rho, 1e-12)  # innovation variance of a unit-variance AR(1)
        num += 4.0 * rho**2 * s2**2 / ((1.0 - rho) ** 6 * (1.0 + rho) ** 2)
        den += s2**2 / (1.0 - rho) ** 4
    alpha = num / den if den > 0 else 0.0
    bw = BANDWIDTH_FACTOR * 1.1447 * (alpha * n) ** (1.0 / 3.0)
    return int(min(max(1, math.ceil(bw)), max(1, n // 4)))


def hac_covariance(
    scores: FloatArray,
    bread: FloatArray,
    index: npt.NDArray[np.int64],
    lags: int | None = None,
) -> tuple[FloatArray, int]:
    """Sandwich ``B S B^T`` with ``S`` the Newey-West (Bartlett) long-run sum of the score
    rows ``scores`` (N x p, at sample ``index``: pairs are taken at their distance on the grid,
    so a gap is not bridged as if adjacent), and the lag window used (:func:`hac_lags`)."""
    lags = hac_lags(scores, index) if lags is None else lags
    x = _grid_scores(scores, index)
    g = _autocov(x, min(lags, x.shape[0] - 1))
    s = g[0].copy()
    for lag in range(1, g.shape[0]):
        w = 1.0 - lag / (lags + 1.0)
        s += w * (g[lag] + g[lag].T)
    n, p = scores.shape
    s *= n / max(n - p, 1)  # the usual small-sample degrees-of-freedom correction
    cov = bread @ s @ bread.T
    return np.asarray(0.5 * (cov + cov.T), dtype=float), lags


# ----------------------------------------------------------------------------- simulation


def simulate(theta: FloatArray, y: FloatArray, u: FloatArray, usable: BoolArray) -> FloatArray:
    """Simulated output of the ARX model driven by ``u``, restarted from the measured
    outputs at the start of each usable run (NaN outside runs)."""
    import scipy.signal

    a1, a0, b0 = (float(v) for v in theta[:3])
    out = np.full(y.shape, np.nan)
    for s, e in runs(usable):
        if e - s < 3:
            continue
        yy, uu = y[s:e], u[s:e]
        # Output k = s+2 onwards from the measured y[s+1], y[s] and input u[s+1], u[s].
        zi = scipy.signal.lfiltic([0.0, b0], [1.0, a1, a0], [yy[1], yy[0]], [uu[1], uu[0]])
        sim, _ = scipy.signal.lfilter([0.0, b0], [1.0, a1, a0], uu[2:], zi=zi)
        out[s] = yy[0]
        out[s + 1] = yy[1]
        out[s + 2 : e] = sim
    return out


def fit_percent(y: FloatArray, yhat: FloatArray) -> float:
    """NRMSE fit in %: ``100 (1 - |y - yhat| / |y - mean(y)|)`` over finite samples."""
    ok = np.isfinite(y) & np.isfinite(yhat)
    if ok.sum() < 2:
        return math.nan
    yy, yh = y[ok], yhat[ok]
    den = float(np.linalg.norm(yy - yy.mean()))
    if den == 0:
        return math.nan
    return 100.0 * (1.0 - float(np.linalg.norm(yy - yh)) / den)


# ----------------------------------------------------------------------------- LS / RLS


def arx_ls(y: FloatArray, u: FloatArray, usable: BoolArray, rate_hz: float) -> ArxEstimate:
    """Least squares (Eq 7) over the usable rows (``rate_hz`` in Hz), with the HAC covariance
    (see the module doc).

    Raises:
        NotIdentifiableError: too few rows, constant input or collinear regressors.
    """
    phi, yy = regressors(y, u, usable)
    _check_excitation(phi, u, usable)
    theta, *_ = np.linalg.lstsq(phi, yy, rcond=None)
    r = yy - phi @ theta
    n, p = phi.shape
    s2 = float(r @ r) / max(n - p, 1)
    bread = np.asarray(np.linalg.inv(phi.T @ phi), dtype=float)
    k = np.nonzero(rows_mask(usable))[0]
    cov, lags = hac_covariance(phi * r[:, None], bread, k)
    return ArxEstimate(
        np.asarray(theta, float),
        cov,
        math.sqrt(s2),
        n,
        "ls",
        rate_hz,
        cov_iid=s2 * bread,
        hac_lags=lags,
    )


@dataclass(frozen=True, eq=False)
class RlsResult:
    """Recursive least squares: ``history`` (rows x 3) of theta after each row, ``time_index``
    (the sample index of each row), the final ``estimate``."""

    history: FloatArray
    time_index: npt.NDArray[np.int64]
    estimate: ArxEstimate
    forgetting: float


def arx_rls(
    y: FloatArray,
    u: FloatArray,
    usable: BoolArray,
    rate_hz: float,
    forgetting: float = 1.0,
) -> RlsResult:
    """RLS with forgetting factor ``forgetting`` in (0, 1] over the usable rows.

    Started from the batch LS solution of the first 10 rows (P = (Phi_0^T Phi_0)^-1), so with
    ``forgetting = 1`` the final estimate equals :func:`arx_ls` to rounding (its covariance is
    the same HAC sandwich around the final estimate; ``cov_iid`` is ``s^2 P``).

    Raises:
        NotIdentifiableError: as :func:`arx_ls`, or the first rows are not informative.
        ValueError: forgetting not in (0, 1].
    """
    if not 0.0 < forgetting <= 1.0:
        raise ValueError("forgetting factor must be in (0, 1]")
    phi, yy = regressors(y, u, usable)
    _check_excitation(phi, u, usable)
    idx = np.nonzero(rows_mask(usable))[0]
    n, p = phi.shape
    n0 = p
    while n0 < n:
        g = phi[:n0].T @ phi[:n0]
        if np.linalg.cond(g) < 1e8:
            break
        n0 += 1
    if n0 >= n:
        raise NotIdentifiableError("no initial block of rows determines the three parameters")
    P = np.linalg.inv(phi[:n0].T @ phi[:n0])
    theta = P @ (phi[:n0].T @ yy[:n0])
    hist = np.empty((n, p))
    hist[:n0] = theta
    lam = forgetting
    for k in range(n0, n):
        x = phi[k]
        px = P @ x
        gain = px / (lam + x @ px)
        theta = theta + gain * (yy[k] - x @ theta)
        P = (P - np.outer(gain, px)) / lam
        P = 0.5 * (P + P.T)
        hist[k] = theta
    r = yy - phi @ theta
    s2 = float(r @ r) / max(n - p, 1)
    bread = np.asarray(np.linalg.inv(phi.T @ phi), dtype=float)
    cov, lags = hac_covariance(phi * r[:, None], bread, idx)
    est = ArxEstimate(
        np.asarray(theta, float),
        cov,
        math.sqrt(s2),
        n,
        "rls",
        rate_hz,
        cov_iid=s2 * P,
        hac_lags=lags,
    )
    return RlsResult(hist, idx.astype(np.int64), est, forgetting)


# ----------------------------------------------------------------------------- IV / OE


def _stable(theta: FloatArray) -> bool:
    return bool(abs(theta[1]) < 1.0 and abs(theta[0]) < 1.0 + theta[1])


def arx_iv(
    y: FloatArray, u: FloatArray, usable: BoolArray, rate_hz: float, iterations: int = 4
) -> ArxEstimate:
    """Instrumental variables: instruments ``[-x(k-1), -x(k-2), u(k-1)]`` with ``x`` the
    output simulated by the previous estimate (LS first), iterated ``iterations`` times.
    Covariance: the HAC sandwich ``(Z^T Phi)^-1 S (Phi^T Z)^-1`` of the scores ``z e``.

    Raises:
        NotIdentifiableError: as :func:`arx_ls`, the instrument matrix is singular, or the
            LS model that would make the first instruments is unstable.
    """
    est = arx_ls(y, u, usable, rate_hz)
    phi, yy = regressors(y, u, usable)
    k = np.nonzero(rows_mask(usable))[0]
    theta = est.theta
    notes: list[str] = []
    z: FloatArray | None = None
    for _ in range(iterations):
        if not _stable(theta):
            if z is None:
                raise NotIdentifiableError(
                    "the LS model that would make the instruments is unstable"
                )
            notes.append("instrument model unstable; stopped iterating")
            break
        x = _simulate_free(theta, u, usable)
        z = np.column_stack([-x[k - 1], -x[k - 2], u[k - 1]])
        try:
            theta = np.asarray(np.linalg.solve(z.T @ phi, z.T @ yy), dtype=float)
        except np.linalg.LinAlgError as e:
            raise NotIdentifiableError(f"instrument matrix is singular ({e})") from e
    assert z is not None
    r = yy - phi @ theta
    n, p = phi.shape
    s2 = float(r @ r) / max(n - p, 1)
    zp = np.asarray(np.linalg.inv(z.T @ phi), dtype=float)
    cov, lags = hac_covariance(z * r[:, None], zp, k)
    return ArxEstimate(
        np.asarray(theta, float),
        cov,
        math.sqrt(s2),
        n,
        "iv",
        rate_hz,
        tuple(notes),
        cov_iid=s2 * zp @ (z.T @ z) @ zp.T,
        hac_lags=lags,
    )


def _simulate_free(theta: FloatArray, u: FloatArray, usable: BoolArray) -> FloatArray:
    """Noise-free simulated output from rest at the start of each run (0 outside runs)."""
    import scipy.signal

    a1, a0, b0 = (float(v) for v in theta[:3])
    out = np.zeros(u.shape)
    for s, e in runs(usable):
        out[s:e] = scipy.signal.lfilter([0.0, b0], [1.0, a1, a0], u[s:e])
    return out


def arx_oe(
    y: FloatArray, u: FloatArray, usable: BoolArray, rate_hz: float, start: ArxEstimate
) -> ArxEstimate:
    """Output-error fit: minimise the simulation error (from rest at each run, the first 2 s
    of each run discarded) starting from ``start``; covariance: the HAC sandwich of the
    Jacobian scores ``(J^T J)^-1 S (J^T J)^-1``.

    Raises:
        NotIdentifiableError: too few samples, or the start is unstable.
    """
    import scipy.optimize

    ok = rows_mask(usable)
    burn = round(2.0 * rate_hz)
    keep = np.zeros_like(ok)
    for s, e in runs(usable):
        keep[s + burn : e] = True
    keep &= ok
    if keep.sum() < 30:
        raise NotIdentifiableError("too few samples for an output-error fit")
    if not _stable(start.theta):
        raise NotIdentifiableError("the start of the output-error fit is unstable")
    yk = y[keep]
    kidx = np.nonzero(keep)[0]

    def resid(th: FloatArray) -> FloatArray:
        if not (abs(th[1]) < 0.999 and abs(th[0]) < 0.999 + th[1]):
            return np.full(yk.shape, 1e3 * (1 + float(np.max(np.abs(yk)))))
        return np.asarray(_simulate_free(th, u, usable)[keep] - yk, dtype=float)

    sol = scipy.optimize.least_squares(resid, start.theta, method="lm", xtol=1e-12, ftol=1e-12)
    r = sol.fun
    n, p = int(keep.sum()), 3
    s2 = float(r @ r) / max(n - p, 1)
    j = sol.jac
    try:
        bread = np.asarray(np.linalg.inv(j.T @ j), dtype=float)
        cov, lags = hac_covariance(j * r[:, None], bread, kidx)
        iid = s2 * bread
    except np.linalg.LinAlgError:
        cov, iid, lags = np.full((3, 3), np.nan), np.full((3, 3), np.nan), 0
    notes = () if sol.success else (f"optimiser: {sol.message}",)
    return ArxEstimate(
        np.asarray(sol.x, float),
        cov,
        math.sqrt(s2),
        n,
        "oe",
        rate_hz,
        notes,
        cov_iid=iid,
        hac_lags=lags,
    )


# ----------------------------------------------------------------------------- residuals


def _xcorr(a: FloatArray, b: FloatArray, lags: range) -> FloatArray:
    """Normalised cross-correlation ``E[a(k) b(k - lag)]`` for each lag (by FFT)."""
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    n = a.size
    if den == 0 or n == 0:
        return np.zeros(len(lags))
    nfft = 1 << math.ceil(math.log2(max(2 * n, 2)))
    c = np.fft.irfft(np.fft.rfft(a, nfft) * np.conj(np.fft.rfft(b, nfft)), nfft)
    out = np.array([c[lag % nfft] if abs(lag) < n else 0.0 for lag in lags], dtype=float)
    return np.asarray(out / den, dtype=float)


@dataclass(frozen=True, eq=False)
class ResidualTests:
    """Residual auto- and cross-correlation with the 99 % band ``bound``."""

    auto_lags: list[int]
    auto: FloatArray
    cross_lags: list[int]
    cross: FloatArray
    bound: float
    max_lag_s: float = math.nan
    lag_reason: str = ""
    cross_bound: float | None = None
    """99 % band of the cross-correlation when the residuals are not white (Bartlett's
    variance ``sum_j rho_e(j) rho_u(j) / N`` under independence); None: ``bound``."""

    @staticmethod
    def _allowed(count: int) -> int:
        """Lags allowed outside a 99 % band by chance: the binomial(count, 0.01) 99 % point."""
        import scipy.stats

        return int(scipy.stats.binom.ppf(0.99, count, 0.01))

    @property
    def n(self) -> int:
        """Residuals the correlations were computed from."""
        return max(1, round((Z99 / self.bound) ** 2))

    def _portmanteau_p(self, r: FloatArray, lags: list[int]) -> float:
        """p-value of the Ljung-Box statistic ``N (N+2) sum r_l^2 / (N - |l|)`` against
        chi-square with one degree of freedom per lag (valid for the cross-correlation too
        when the residuals are white, whatever the input's colour)."""
        import scipy.stats

        n = self.n
        la = np.abs(np.asarray(lags, dtype=float))
        q = float(n * (n + 2) * np.sum(r**2 / np.maximum(n - la, 1.0)))
        return float(scipy.stats.chi2.sf(q, len(lags)))

    @property
    def auto_p_value(self) -> float:
        """Ljung-Box p-value of the auto-correlation (small: not white)."""
        return self._portmanteau_p(self.auto, self.auto_lags)

    @property
    def cross_p_value(self) -> float:
        """Portmanteau p-value of the cross-correlation with the input."""
        return self._portmanteau_p(self.cross, self.cross_lags)

    @property
    def white(self) -> bool:
        """White at the 1 % level: the Ljung-Box test passes and no more lags than chance
        leaves outside the 99 % band (:meth:`_allowed`)."""
        out = int(np.sum(np.abs(self.auto) > self.bound))
        return self.auto_p_value >= 0.01 and out <= self._allowed(len(self.auto))

    @property
    def independent(self) -> bool:
        """Independent of the input at the 1 % level (likewise, over lags -L..L). With a
        Bartlett band (:attr:`cross_bound`, coloured residuals) the band count alone decides:
        the portmanteau statistic assumes white residuals."""
        if self.cross_bound is not None:
            out = int(np.sum(np.abs(self.cross) > self.cross_bound))
            return out <= self._allowed(len(self.cross))
        out = int(np.sum(np.abs(self.cross) > self.bound))
        return self.cross_p_value >= 0.01 and out <= self._allowed(len(self.cross))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: the correlations, their bands and lags, and the verdicts."""
        return {
            "bound_99": self.bound,
            "max_lag": len(self.auto_lags),
            "max_lag_s": self.max_lag_s,
            "lag_reason": self.lag_reason,
            "auto_lags": self.auto_lags,
            "auto_correlation": [float(v) for v in self.auto],
            "cross_lags": self.cross_lags,
            "cross_correlation": [float(v) for v in self.cross],
            "auto_outside_band": int(np.sum(np.abs(self.auto) > self.bound)),
            "cross_bound_99": self.bound if self.cross_bound is None else self.cross_bound,
            "cross_outside_band": int(
                np.sum(
                    np.abs(self.cross)
                    > (self.bound if self.cross_bound is None else self.cross_bound)
                )
            ),
            "allowed_outside_band": self._allowed(len(self.auto)),
            "auto_p_value": self.auto_p_value,
            "cross_p_value": self.cross_p_value,
            "white": self.white,
            "independent_of_input": self.independent,
            "passed": self.white and self.independent,
            "auto_max_abs": float(np.max(np.abs(self.auto))),
            "cross_max_abs": float(np.max(np.abs(self.cross))),
        }


def residuals(est: ArxEstimate, y: FloatArray, u: FloatArray, usable: BoolArray) -> FloatArray:
    """One-step prediction errors over the usable rows (deg/s)."""
    phi, yy = regressors(y, u, usable)
    return np.asarray(yy - phi @ est.theta, dtype=float)


def residual_lags(
    rate_hz: float, rows: int, *, delay_s: float = 0.0, period_s: float = 0.0
) -> tuple[int, str]:
    """Lags (samples at ``rate_hz`` Hz) the residual tests cover: 25, or 1.25 times the longer
    of the delay ``delay_s`` (s) and the excitation period ``period_s`` (s) when that is
    more, at most a quarter of the ``rows``; and why."""
    want = math.ceil(1.25 * max(delay_s, period_s, 0.0) * rate_hz)
    cap = max(1, rows // 4)
    lags = min(max(25, want), cap)
    why = (
        f"1.25 x max(delay {delay_s:.3g} s, excitation period {period_s:.3g} s)"
        if want > 25
        else "25 lags (more than 1.25 x the delay and the excitation period)"
    )
    if lags < max(25, want):
        why += f", capped at a quarter of the {rows} rows"
    return lags, why


def excitation_period_s(u: FloatArray, usable: BoolArray, rate_hz: float) -> float:
    """The input's period (s): the lag of the highest peak of its auto-correlation after the
    first zero crossing when that peak exceeds 0.5 (a periodic excitation), else 0."""
    x = np.asarray(u[np.asarray(usable, dtype=bool)], dtype=float)
    if x.size < 8:
        return 0.0
    r = _xcorr(x, x, range(0, x.size // 2))
    neg = np.nonzero(r <= 0)[0]
    if neg.size == 0:
        return 0.0
    tail = r[neg[0] :]
    i = int(np.argmax(tail))
    return float((neg[0] + i) / rate_hz) if tail[i] > 0.5 else 0.0


def residual_tests(
    est: ArxEstimate,
    y: FloatArray,
    u: FloatArray,
    usable: BoolArray,
    max_lag: int = 25,
    lag_reason: str = "",
) -> ResidualTests:
    """Whiteness and input-independence of the one-step residuals (99 % bands) over lags
    ``1..max_lag`` (auto) and ``-max_lag..max_lag`` (cross)."""
    e = residuals(est, y, u, usable)
    k = np.nonzero(rows_mask(usable))[0]
    uu = u[k - 1]
    max_lag = max(1, min(max_lag, e.size - 1))
    lags_a = list(range(1, max_lag + 1))
    lags_c = list(range(-max_lag, max_lag + 1))
    return ResidualTests(
        auto_lags=lags_a,
        auto=_xcorr(e, e, range(1, max_lag + 1)),
        cross_lags=lags_c,
        cross=_xcorr(e, uu, range(-max_lag, max_lag + 1)),
        bound=Z99 / math.sqrt(e.size),
        max_lag_s=max_lag / est.sample_rate_hz,
        lag_reason=lag_reason,
    )


def correlation_tests(
    e: FloatArray, u: FloatArray, rate_hz: float, max_lag: int, lag_reason: str = ""
) -> ResidualTests:
    """Whiteness of residuals ``e`` and their independence of the aligned input ``u`` (same
    rows, mA) over lags ``1..max_lag`` / ``-max_lag..max_lag`` (samples at ``rate_hz`` Hz).

    The cross-correlation's band is Bartlett's for two autocorrelated series that are
    independent, ``z99 sqrt(sum_|j|<=L rho_e(j) rho_u(j) / N)`` (never below the white band), so
    coloured noise is not taken for a dependence on the input; the whiteness test is the
    usual one and says whether the noise is white.
    """
    e = np.asarray(e, dtype=float)
    u = np.asarray(u, dtype=float)
    max_lag = max(1, min(max_lag, e.size - 1))
    n = e.size
    auto = _xcorr(e, e, range(1, max_lag + 1))
    white_band = Z99 / math.sqrt(n)
    rho_e = _xcorr(e, e, range(-max_lag, max_lag + 1))
    rho_u = _xcorr(u, u, range(-max_lag, max_lag + 1))
    var = max(1.0, float(np.sum(rho_e * rho_u))) / n
    return ResidualTests(
        auto_lags=list(range(1, max_lag + 1)),
        auto=auto,
        cross_lags=list(range(-max_lag, max_lag + 1)),
        cross=_xcorr(e, u, range(-max_lag, max_lag + 1)),
        bound=white_band,
        max_lag_s=max_lag / rate_hz,
        lag_reason=lag_reason,
        cross_bound=Z99 * math.sqrt(var),
    )


def one_step(est: ArxEstimate, y: FloatArray, u: FloatArray, usable: BoolArray) -> FloatArray:
    """One-step predictions on the grid (NaN where not a usable row)."""
    out = np.full(y.shape, np.nan)
    ok = rows_mask(usable)
    k = np.nonzero(ok)[0]
    out[k] = -est.a1 * y[k - 1] - est.a0 * y[k - 2] + est.b0 * u[k - 1]
    return out


def oe_bias_check(ls: ArxEstimate, iv: ArxEstimate) -> dict[str, object]:
    """Does output-error noise bias LS? Compare LS with IV in units of the IV std errors."""
    se = np.sqrt(np.diag(iv.cov) + np.diag(ls.cov))
    z = np.abs(ls.theta - iv.theta) / np.where(se > 0, se, np.inf)
    suspected = bool(np.max(z) > 3.0)
    return {
        "suspected": suspected,
        "z_scores": {k: float(v) for k, v in zip(PARAMS, z, strict=True)},
        "reason": (
            "LS and IV differ by more than 3 standard errors: output-error (measurement) "
            "noise biases least squares; use the IV or OE estimate"
            if suspected
            else "LS and IV agree within 3 standard errors"
        ),
    }


__all__ = [
    "PARAMS",
    "ArxEstimate",
    "ResidualTests",
    "RlsResult",
    "arx_iv",
    "arx_ls",
    "arx_oe",
    "arx_rls",
    "excitation_period_s",
    "fit_percent",
    "hac_covariance",
    "hac_lags",
    "oe_bias_check",
    "one_step",
    "regressors",
    "residual_lags",
    "residual_tests",
    "residuals",
    "rows_mask",
    "runs",
    "simulate",
]
