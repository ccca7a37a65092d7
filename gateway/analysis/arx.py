"""Boom model G_o from current to slew speed: ARX (paper Eqs 6-7) by LS, RLS, IV and OE.

Convention (the config's ``plant.arx``): ``omega(k) = -a1 omega(k-1) - a0 omega(k-2) + b0 i(k-1)``
with ``i`` in mA and ``omega`` in deg/s at ``sample_rate_hz``; ``theta = [a1, a0, b0]`` and the
regressor ``phi(k-1) = [-omega(k-1), -omega(k-2), i(k-1)]`` (Eq 7).

- :func:`arx_ls`: least squares (Eq 7) with standard errors ``sqrt(diag(s^2 (Phi^T Phi)^-1))``.
- :func:`arx_rls`: recursive least squares with forgetting factor ``lam`` (1 = none): with
  ``lam = 1`` it equals :func:`arx_ls` on the same rows to rounding (it is started from the
  batch solution of the first rows, so no prior biases it).
- :func:`arx_iv`: instrumental variables with instruments from the simulated LS model (the
  fix for output-error noise, which biases LS); standard errors from the IV covariance.
- :func:`arx_oe`: output-error fit (simulation error minimised), standard errors from its
  Jacobian.
- :func:`residual_tests`: like MATLAB's ``resid``: auto-correlation of the residuals
  (lags 1..25) and cross-correlation with the input (lags -25..25) against 99 % bands
  ``2.576/sqrt(N)``.
- :func:`fit_percent`: ``100 (1 - |y - yhat| / |y - mean y|)`` for one-step and simulation.

Rows use only samples where ``usable`` holds for k, k-1 and k-2; simulations restart at each
gap from the measured outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from gateway.errors import ControlError, NotIdentifiableError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

PARAMS = ("a1", "a0", "b0")
Z99 = 2.5758293035489
"""Two-sided 99 % normal quantile."""


@dataclass(frozen=True, eq=False)
class ArxEstimate:
    """An ARX estimate in the config's convention.

    ``theta = [a1, a0, b0]`` (a1, a0 dimensionless; b0 in deg/s per mA); ``cov`` its 3x3
    covariance; ``sigma`` the residual std (deg/s); ``n`` the rows used; ``method`` one of
    ``ls``, ``rls``, ``iv``, ``oe``; ``sample_rate_hz`` the rate (Hz).
    """

    theta: FloatArray
    cov: FloatArray
    sigma: float
    n: int
    method: str
    sample_rate_hz: float
    notes: tuple[str, ...] = field(default=())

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
        """JSON-ready: coefficients, standard errors, sigma, rows, method, rate."""
        se = self.std_errors
        return {
            "method": self.method,
            "a1": self.a1,
            "a0": self.a0,
            "b0": self.b0,
            "a1_std": float(se[0]),
            "a0_std": float(se[1]),
            "b0_std": float(se[2]),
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
    if np.any(scale == 0):
        raise NotIdentifiableError("a regressor is identically zero (no motion recorded)")
    s = np.linalg.svd(phi / scale, compute_uv=False)
    if not s[-1] > 1e-6 * s[0]:
        raise NotIdentifiableError(
            f"the regressors are collinear (condition {s[0] / max(s[-1], 1e-300):.3g}): the "
            "input does not excite the second-order dynamics (persistency of excitation)"
        )


def simulate(theta: FloatArray, y: FloatArray, u: FloatArray, usable: BoolArray) -> FloatArray:
    """Simulated output of the ARX model driven by ``u``, restarted from the measured
    outputs at the start of each usable run (NaN outside runs)."""
    import scipy.signal

    a1, a0, b0 = (float(v) for v in theta)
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
    """Least squares (Eq 7) over the usable rows.

    Raises:
        NotIdentifiableError: too few rows, constant input or collinear regressors.
    """
    phi, yy = regressors(y, u, usable)
    _check_excitation(phi, u, usable)
    theta, *_ = np.linalg.lstsq(phi, yy, rcond=None)
    r = yy - phi @ theta
    n, p = phi.shape
    s2 = float(r @ r) / max(n - p, 1)
    cov = s2 * np.linalg.inv(phi.T @ phi)
    return ArxEstimate(np.asarray(theta, float), cov, math.sqrt(s2), n, "ls", rate_hz)


@dataclass(frozen=True, eq=False)
class RlsResult:
    """Recursive least squares: ``history`` (rows x 3) of theta after each row, ``time_index``
    (the sample index of each row), the final ``estimate`` (covariance ``s^2 P``)."""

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
    ``forgetting = 1`` the final estimate equals :func:`arx_ls` to rounding.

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
    est = ArxEstimate(np.asarray(theta, float), s2 * P, math.sqrt(s2), n, "rls", rate_hz)
    return RlsResult(hist, idx.astype(np.int64), est, forgetting)


# ----------------------------------------------------------------------------- IV / OE


def arx_iv(
    y: FloatArray, u: FloatArray, usable: BoolArray, rate_hz: float, iterations: int = 4
) -> ArxEstimate:
    """Instrumental variables: instruments ``[-x(k-1), -x(k-2), u(k-1)]`` with ``x`` the
    output simulated by the previous estimate (LS first), iterated ``iterations`` times.

    Covariance ``s^2 (Z^T Phi)^-1 Z^T Z (Phi^T Z)^-1``.
    """
    est = arx_ls(y, u, usable, rate_hz)
    phi, yy = regressors(y, u, usable)
    ok = rows_mask(usable)
    k = np.nonzero(ok)[0]
    theta = est.theta
    notes: list[str] = []
    for _ in range(iterations):
        if not (abs(theta[1]) < 1.0 and abs(theta[0]) < 1.0 + theta[1]):
            notes.append("instrument model unstable; stopped iterating")
            break
        x = _simulate_free(theta, u, usable)
        z = np.column_stack([-x[k - 1], -x[k - 2], u[k - 1]])
        try:
            theta = np.asarray(np.linalg.solve(z.T @ phi, z.T @ yy), dtype=float)
        except np.linalg.LinAlgError as e:
            raise NotIdentifiableError(f"instrument matrix is singular ({e})") from e
    r = yy - phi @ theta
    n, p = phi.shape
    s2 = float(r @ r) / max(n - p, 1)
    zp = np.linalg.inv(z.T @ phi)
    cov = s2 * zp @ (z.T @ z) @ zp.T
    return ArxEstimate(np.asarray(theta, float), cov, math.sqrt(s2), n, "iv", rate_hz, tuple(notes))


def _simulate_free(theta: FloatArray, u: FloatArray, usable: BoolArray) -> FloatArray:
    """Noise-free simulated output from rest at the start of each run (0 outside runs)."""
    import scipy.signal

    a1, a0, b0 = (float(v) for v in theta)
    out = np.zeros(u.shape)
    for s, e in runs(usable):
        out[s:e] = scipy.signal.lfilter([0.0, b0], [1.0, a1, a0], u[s:e])
    return out


def arx_oe(
    y: FloatArray, u: FloatArray, usable: BoolArray, rate_hz: float, start: ArxEstimate
) -> ArxEstimate:
    """Output-error fit: minimise the simulation error (from rest at each run, the first 2 s
    of each run discarded) starting from ``start``; covariance from the Jacobian."""
    import scipy.optimize

    ok = rows_mask(usable)
    burn = round(2.0 * rate_hz)
    keep = np.zeros_like(ok)
    for s, e in runs(usable):
        keep[s + burn : e] = True
    keep &= ok
    if keep.sum() < 30:
        raise NotIdentifiableError("too few samples for an output-error fit")
    yk = y[keep]
    # Remove the initial-condition transient by fitting y - mean offset via the model itself.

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
        cov = s2 * np.linalg.inv(j.T @ j)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.nan)
    notes = () if sol.success else (f"optimiser: {sol.message}",)
    return ArxEstimate(np.asarray(sol.x, float), cov, math.sqrt(s2), n, "oe", rate_hz, notes)


# ----------------------------------------------------------------------------- residuals


def _xcorr(a: FloatArray, b: FloatArray, lags: range) -> FloatArray:
    """Normalised cross-correlation ``E[a(k) b(k - lag)]`` for each lag."""
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    n = a.size
    out = np.empty(len(lags))
    for i, lag in enumerate(lags):
        if lag >= 0:
            out[i] = float(a[lag:] @ b[: n - lag]) if lag < n else 0.0
        else:
            out[i] = float(a[: n + lag] @ b[-lag:]) if -lag < n else 0.0
    return out / den if den > 0 else np.zeros(len(lags))


@dataclass(frozen=True, eq=False)
class ResidualTests:
    """Residual auto- and cross-correlation with the 99 % band ``bound``."""

    auto_lags: list[int]
    auto: FloatArray
    cross_lags: list[int]
    cross: FloatArray
    bound: float

    @property
    def white(self) -> bool:
        """Auto-correlation within the band at every lag >= 1 (allowing 1 % of lags out)."""
        return int(np.sum(np.abs(self.auto) > self.bound)) <= max(0, len(self.auto) // 100)

    @property
    def independent(self) -> bool:
        """Cross-correlation with the input within the band at every lag."""
        return int(np.sum(np.abs(self.cross) > self.bound)) <= max(0, len(self.cross) // 100)

    def as_dict(self) -> dict[str, object]:
        return {
            "bound_99": self.bound,
            "auto_lags": self.auto_lags,
            "auto_correlation": [float(v) for v in self.auto],
            "cross_lags": self.cross_lags,
            "cross_correlation": [float(v) for v in self.cross],
            "white": self.white,
            "independent_of_input": self.independent,
            "auto_max_abs": float(np.max(np.abs(self.auto))),
            "cross_max_abs": float(np.max(np.abs(self.cross))),
        }


def residuals(est: ArxEstimate, y: FloatArray, u: FloatArray, usable: BoolArray) -> FloatArray:
    """One-step prediction errors over the usable rows (deg/s)."""
    phi, yy = regressors(y, u, usable)
    return np.asarray(yy - phi @ est.theta, dtype=float)


def residual_tests(
    est: ArxEstimate, y: FloatArray, u: FloatArray, usable: BoolArray, max_lag: int = 25
) -> ResidualTests:
    """Whiteness and input-independence of the one-step residuals (99 % bands)."""
    e = residuals(est, y, u, usable)
    k = np.nonzero(rows_mask(usable))[0]
    uu = u[k - 1]
    lags_a = list(range(1, max_lag + 1))
    lags_c = list(range(-max_lag, max_lag + 1))
    return ResidualTests(
        auto_lags=lags_a,
        auto=_xcorr(e, e, range(1, max_lag + 1)),
        cross_lags=lags_c,
        cross=_xcorr(e, uu, range(-max_lag, max_lag + 1)),
        bound=Z99 / math.sqrt(e.size),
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
    "fit_percent",
    "oe_bias_check",
    "one_step",
    "regressors",
    "residual_tests",
    "residuals",
    "rows_mask",
    "runs",
    "simulate",
]
