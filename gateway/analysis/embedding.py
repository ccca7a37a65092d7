"""Stochastic embedding of the model error (paper Eqs 25-27; Goodwin, Gevers & Ninness 1992).

Data model: ``Y = Phi theta_g + Psi eta + V`` with ``Phi`` (N x p) the Laguerre-filtered input
(Eq 25), ``Psi`` (N x m) the lagged input ``[u(k) .. u(k-m+1)]``, the undermodelling impulse
response ``eta ~ N(0, C_eta)``, ``C_eta = diag(M zeta^k)`` and the noise ``V ~ N(0, sigma_v^2 I)``
(errata: the paper prints ``C_v = sigma_v I``; the variance is ``sigma_v^2``). Units: ``u`` in
mA, ``y`` in deg/s; M in (deg/s per mA)^2, zeta dimensionless, sigma_v in deg/s.

Likelihood (Eq 26) of ``W = H^T Y`` with ``H`` an orthonormal basis of the orthogonal
complement of ``Phi`` (``H^T Phi = 0``, so ``W = H^T (Y - Phi theta)`` for *every* theta: the
errata), ``Sigma = A C_eta A^T + sigma_v^2 I`` with ``A = H^T Psi``.

Efficient evaluation, never forming an N x N or (N-p) x (N-p) matrix: with ``n = N - p``,
``G = A^T A = Psi^T (I - P_Phi) Psi`` and ``b = A^T W = Psi^T r`` (``r`` the LS residual),
``c = M zeta^k``, ``S = C^1/2 G C^1/2`` and ``K = I_m + S / sigma^2`` (SPD even when G is
rank-deficient, so its Cholesky factor always exists):

    ln det Sigma = n ln sigma^2 + ln det K                          (determinant lemma)
    W^T Sigma^-1 W = r^T r / sigma^2 - (C^1/2 b)^T K^-1 (C^1/2 b) / sigma^4   (Woodbury)

The O(N m^2) precomputation is done once; each evaluation is m x m algebra.
:func:`naive_loglik` forms H and Sigma explicitly (tests and the benchmark only).

Bound (Step 5, Eq 27) at ``z = e^{j omega h}``: the error of the *least-squares Laguerre
estimate from the same data*, ``G_* - Lambda Q Y = (Pi - Lambda Q Psi) eta - Lambda Q V``, has
variance ``(Pi - Lambda Q Psi) C_eta (Pi - Lambda Q Psi)^* + sigma_v^2 Lambda (Phi^T Phi)^-1
Lambda^*``. For another nominal G_o (the config's, or the ARX fit) the known offset
``G_o - Lambda Q Y`` is added: ``|G_o - G_*| <= |G_o - Lambda Q Y| + k sqrt(var)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from gateway.analysis import laguerre
from gateway.analysis.arx import hac_covariance
from gateway.errors import NotIdentifiableError

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

LOG_2PI = math.log(2.0 * math.pi)


def lagged(u: FloatArray, m: int) -> FloatArray:
    """``Psi`` (N x m): row k is ``[u(k), u(k-1), ..., u(k-m+1)]`` (zeros before the start)."""
    padded = np.concatenate([np.zeros(m - 1), np.asarray(u, dtype=float)])
    win = np.lib.stride_tricks.sliding_window_view(padded, m)
    return np.ascontiguousarray(win[:, ::-1])


@dataclass(frozen=True, eq=False)
class EmbeddingData:
    """The O(N m^2) precomputation.

    ``phi`` (N x p), ``psi`` (N x m), ``y`` (N); ``q1`` thin orthonormal basis of range(Phi),
    ``r_phi`` its triangular factor; ``theta_g`` the LS Laguerre coefficients; ``resid`` the
    LS residual; ``gram`` = Psi^T (I - P_Phi) Psi (m x m); ``proj`` = Psi^T r (m);
    ``rr`` = r^T r; ``n`` = N - p; ``q_psi`` = (Phi^T Phi)^-1 Phi^T Psi (p x m).
    """

    phi: FloatArray
    psi: FloatArray
    y: FloatArray
    r_phi: FloatArray
    theta_g: FloatArray
    resid: FloatArray
    gram: FloatArray
    proj: FloatArray
    rr: float
    n: int
    q_psi: FloatArray

    @property
    def m(self) -> int:
        return int(self.psi.shape[1])

    @property
    def p(self) -> int:
        return int(self.phi.shape[1])


def prepare(phi: FloatArray, psi: FloatArray, y: FloatArray) -> EmbeddingData:
    """Precompute from ``Phi`` (N x p), ``Psi`` (N x m), ``Y`` (N).

    Raises:
        NotIdentifiableError: Phi is rank-deficient or N <= p + m.
    """
    phi = np.asarray(phi, dtype=float)
    psi = np.asarray(psi, dtype=float)
    y = np.asarray(y, dtype=float)
    n_rows, p = phi.shape
    if n_rows <= p + psi.shape[1]:
        raise NotIdentifiableError(f"{n_rows} samples are too few for p={p}, m={psi.shape[1]}")
    q1, r = np.linalg.qr(phi)
    d = np.abs(np.diag(r))
    if not d.min() > 1e-9 * d.max():
        raise NotIdentifiableError(
            "the Laguerre regressors are collinear: the input does not excite the model"
        )
    qty = q1.T @ y
    theta = np.linalg.solve(r, qty)
    resid = y - q1 @ qty
    q1_psi = q1.T @ psi
    psi_perp = psi - q1 @ q1_psi
    gram = psi_perp.T @ psi_perp
    gram = 0.5 * (gram + gram.T)
    proj = psi.T @ resid
    q_psi = np.linalg.solve(r, q1_psi)
    return EmbeddingData(
        phi=phi,
        psi=psi,
        y=y,
        r_phi=r,
        theta_g=np.asarray(theta, dtype=float),
        resid=resid,
        gram=gram,
        proj=proj,
        rr=float(resid @ resid),
        n=n_rows - p,
        q_psi=q_psi,
    )


def _c(m_var: float, zeta: float, m: int) -> FloatArray:
    return m_var * zeta ** np.arange(m, dtype=float)


def loglik(data: EmbeddingData, m_var: float, zeta: float, sigma_v: float) -> float:
    """Eq 26 log-likelihood (constant ``-n/2 ln 2 pi`` included), efficient form."""
    return float(loglik_batch(data, np.array([[m_var, zeta, sigma_v]]))[0])


def loglik_batch(data: EmbeddingData, params: FloatArray) -> FloatArray:
    """Eq 26 for each row ``(M, zeta, sigma_v)`` of ``params`` (P x 3), batched."""
    params = np.atleast_2d(np.asarray(params, dtype=float))
    m = data.m
    k = np.arange(m, dtype=float)
    mv, zeta, sig = params[:, 0], params[:, 1], params[:, 2]
    s2 = sig * sig
    c = mv[:, None] * zeta[:, None] ** k[None, :]  # P x m
    sq = np.sqrt(np.maximum(c, 0.0))
    kmat = sq[:, :, None] * data.gram[None, :, :] * sq[:, None, :] / s2[:, None, None]
    kmat = kmat + np.eye(m)[None, :, :]
    chol = np.linalg.cholesky(kmat)
    logdet_k = 2.0 * np.sum(np.log(np.diagonal(chol, axis1=1, axis2=2)), axis=1)
    bw = sq * data.proj[None, :]
    # Solve L x = bw for each batch (forward substitution via solve on the triangle).
    x = np.linalg.solve(chol, bw[:, :, None])[:, :, 0]
    quad = data.rr / s2 - np.sum(x * x, axis=1) / (s2 * s2)
    logdet = data.n * np.log(s2) + logdet_k
    return np.asarray(-0.5 * logdet - 0.5 * quad - 0.5 * data.n * LOG_2PI, dtype=float)


def naive_loglik(
    phi: FloatArray, psi: FloatArray, y: FloatArray, m_var: float, zeta: float, sigma_v: float
) -> float:
    """Eq 26 by forming H (N x (N-p)) and Sigma ((N-p) x (N-p)) explicitly. O(N^3): small N."""
    n_rows, p = phi.shape
    q, _ = np.linalg.qr(phi, mode="complete")
    h = q[:, p:]
    w = h.T @ y
    a = h.T @ psi
    sigma = (a * _c(m_var, zeta, psi.shape[1])[None, :]) @ a.T + sigma_v**2 * np.eye(n_rows - p)
    sign, logdet = np.linalg.slogdet(sigma)
    if sign <= 0:
        raise np.linalg.LinAlgError("Sigma is not positive definite")
    quad = float(w @ np.linalg.solve(sigma, w))
    return float(-0.5 * logdet - 0.5 * quad - 0.5 * (n_rows - p) * LOG_2PI)


# ----------------------------------------------------------------------------- ML fit


@dataclass(frozen=True, eq=False)
class EmbeddingFit:
    """ML estimate of (M, zeta, sigma_v) and what the bound needs.

    ``m_var`` in (y unit per u unit)^2, ``zeta`` dimensionless, ``sigma_v`` in the y unit;
    ``loglik`` the maximum; ``evaluations`` likelihood evaluations; ``xi``, ``basis``, ``p``,
    ``m`` the Laguerre and embedding orders; ``rate_hz`` the sample rate (Hz).
    """

    data: EmbeddingData
    m_var: float
    zeta: float
    sigma_v: float
    loglik: float
    evaluations: int
    xi: float
    basis: str
    rate_hz: float
    theta_noise_cov: FloatArray | None = None
    """Covariance (p x p) of the LS Laguerre coefficients from noise that need not be white
    (a HAC sandwich, :func:`with_noise_covariance`); None: ``sigma_v^2 (Phi^T Phi)^-1``. The
    bound's noise term is the larger of the two at each frequency."""

    @property
    def c_eta(self) -> FloatArray:
        return _c(self.m_var, self.zeta, self.data.m)

    def estimate_response(self, omega_rad_s: FloatArray) -> ComplexArray:
        """The LS Laguerre estimate ``Lambda Q Y`` at ``e^{j omega h}``."""
        lam = laguerre.frequency_response(
            self.xi, self.data.p, omega_rad_s, self.rate_hz, self.basis
        )
        return np.asarray(lam @ self.data.theta_g, dtype=np.complex128)

    def error_variance(self, omega_rad_s: FloatArray) -> FloatArray:
        """Eq 27 (errata applied): E|G_* - Lambda Q Y|^2 at each omega (rad/s)."""
        w = np.asarray(omega_rad_s, dtype=float)
        lam = laguerre.frequency_response(self.xi, self.data.p, w, self.rate_hz, self.basis)
        m = self.data.m
        q = np.exp(-1j * w / self.rate_hz)
        pi = q[:, None] ** np.arange(m)[None, :]
        v = pi - lam @ self.data.q_psi
        bias = np.sum(np.abs(v) ** 2 * self.c_eta[None, :], axis=1)
        return np.asarray(np.real(bias + self._noise_variance(lam)), dtype=float)

    def _noise_variance(self, lam: npt.NDArray[Any]) -> FloatArray:
        """The noise part of Eq 27 for the rows of ``lam`` (frequencies or lags): ``sigma_v^2
        Lambda (Phi^T Phi)^-1 Lambda^*`` (``|Lambda R^-1|^2`` row-wise), or the coloured-noise
        ``Lambda C Lambda^*`` when :attr:`theta_noise_cov` is set and larger."""
        lr = np.linalg.solve(self.data.r_phi.T, lam.T).T
        white = self.sigma_v**2 * np.sum(np.abs(lr) ** 2, axis=1)
        if self.theta_noise_cov is None:
            return np.asarray(white, dtype=float)
        hac = np.real(np.einsum("ij,jk,ik->i", lam, self.theta_noise_cov, np.conj(lam)))
        return np.asarray(np.maximum(white, hac), dtype=float)

    def bound(
        self,
        omega_rad_s: FloatArray,
        nominal: ComplexArray | None = None,
        k_sigma: float = 2.0,
    ) -> FloatArray:
        """Bound on ``|G_o - G_*|``: ``|G_o - Lambda Q Y| + k_sigma sqrt(Eq 27)``.

        ``nominal``: G_o at the same frequencies (None: the LS Laguerre estimate itself, no
        offset).
        """
        sd = np.sqrt(self.error_variance(omega_rad_s))
        if nominal is None:
            return np.asarray(k_sigma * sd, dtype=float)
        offset = np.abs(np.asarray(nominal) - self.estimate_response(omega_rad_s))
        return np.asarray(offset + k_sigma * sd, dtype=float)

    def impulse_bound(self, k_sigma: float = 2.0) -> tuple[FloatArray, FloatArray]:
        """Fig 5: (lags, k_sigma * std of the error impulse response at lags 0..m-1)."""
        m = self.data.m
        lam_ir = laguerre.impulse_responses(self.xi, self.data.p, m, self.basis).T  # m x p
        v = np.eye(m) - lam_ir @ self.data.q_psi
        bias = np.sum(v**2 * self.c_eta[None, :], axis=1)
        noise = self._noise_variance(lam_ir)
        return np.arange(m, dtype=float), np.asarray(k_sigma * np.sqrt(bias + noise), dtype=float)

    def as_dict(self) -> dict[str, object]:
        return {
            "M": self.m_var,
            "zeta": self.zeta,
            "sigma_v": self.sigma_v,
            "loglik": self.loglik,
            "evaluations": self.evaluations,
            "p": self.data.p,
            "m": self.data.m,
            "xi": self.xi,
            "basis": self.basis,
            "rows": int(self.data.y.size),
            "laguerre_g_ls": [float(v) for v in self.data.theta_g],
        }


def with_noise_covariance(fit: EmbeddingFit, residuals: FloatArray) -> EmbeddingFit:
    """``fit`` whose bound also holds for coloured noise: the HAC (Newey-West) covariance of
    the LS Laguerre coefficients from ``residuals`` (the rows' errors once the nominal model
    *and* the undermodelling FIR are fitted, so the undermodelling is not counted as noise)."""
    d = fit.data
    e = np.asarray(residuals, dtype=float)
    r_inv = np.linalg.inv(d.r_phi)
    bread = r_inv @ r_inv.T  # (Phi^T Phi)^-1
    cov, _ = hac_covariance(d.phi * e[:, None], bread, np.arange(e.size, dtype=np.int64))
    return dataclasses.replace(fit, theta_noise_cov=cov)


def fit(
    data: EmbeddingData,
    *,
    xi: float,
    basis: str,
    rate_hz: float,
    u_rms: float,
    seed: int = 0,
    maxiter: int = 40,
    popsize: int = 8,
) -> EmbeddingFit:
    """ML estimate by differential evolution (the analogue of the paper's genetic algorithm)
    over ``log10 M``, ``zeta`` and ``log10 sigma_v``, polished with L-BFGS-B.

    Bounds scale with the data: ``sigma_v`` from 1e-4 to 1.5 times the LS residual rms, ``M``
    over 10 decades around ``rms(r)^2 / rms(u)^2``, ``zeta`` in [0.01, 0.999].
    """
    import scipy.optimize

    v = data.rr / max(data.n, 1)
    if not v > 0:
        raise NotIdentifiableError("the Laguerre model fits the data exactly (zero residual)")
    if not u_rms > 0:
        raise NotIdentifiableError("the input is zero")
    ls = math.log10(math.sqrt(v))
    lm = math.log10(v / (u_rms * u_rms))
    bounds = [(lm - 8.0, lm + 2.0), (0.01, 0.999), (ls - 4.0, ls + math.log10(1.5))]
    count = 0

    def to_params(x: FloatArray) -> FloatArray:
        x = np.atleast_2d(x)
        return np.column_stack([10.0 ** x[:, 0], x[:, 1], 10.0 ** x[:, 2]])

    def neg_vec(x: FloatArray) -> FloatArray:
        nonlocal count
        xt = np.asarray(x, dtype=float).T  # DE passes (3, P)
        count += xt.shape[0]
        return -loglik_batch(data, to_params(xt))

    de = scipy.optimize.differential_evolution(
        neg_vec,
        bounds,
        seed=seed,
        maxiter=maxiter,
        popsize=popsize,
        tol=1e-10,
        polish=False,
        vectorized=True,
        updating="deferred",
        init="sobol",
    )

    def neg(x: FloatArray) -> float:
        return float(neg_vec(np.asarray(x, dtype=float)[:, None])[0])

    pol = scipy.optimize.minimize(neg, de.x, method="L-BFGS-B", bounds=bounds)
    x = pol.x if pol.fun <= de.fun else de.x
    mv, zeta, sig = (float(t) for t in to_params(np.asarray(x))[0])
    return EmbeddingFit(
        data=data,
        m_var=mv,
        zeta=zeta,
        sigma_v=sig,
        loglik=-float(min(pol.fun, de.fun)),
        evaluations=count,
        xi=xi,
        basis=basis,
        rate_hz=rate_hz,
    )


def build(
    u_runs: list[FloatArray],
    y_runs: list[FloatArray],
    *,
    xi: float,
    p: int,
    m: int,
    basis: str = "undelayed",
) -> EmbeddingData:
    """Phi, Psi, Y from contiguous runs (each filtered from rest; its first m rows dropped)."""
    phis, psis, ys = [], [], []
    for u, y in zip(u_runs, y_runs, strict=True):
        if u.size <= 2 * m:
            continue
        phis.append(laguerre.filter_input(u, xi, p, basis)[m:])
        psis.append(lagged(u, m)[m:])
        ys.append(y[m:])
    if not phis:
        raise NotIdentifiableError(f"no contiguous run longer than {2 * m} samples")
    return prepare(np.vstack(phis), np.vstack(psis), np.concatenate(ys))


__all__ = [
    "EmbeddingData",
    "EmbeddingFit",
    "build",
    "fit",
    "lagged",
    "loglik",
    "loglik_batch",
    "naive_loglik",
    "prepare",
    "with_noise_covariance",
]
