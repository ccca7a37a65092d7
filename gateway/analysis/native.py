"""The boom model fitted at the recording's native rate, so no identification grid moves it.

The config's model is an ARX(2,1) at ``plant.arx.sample_rate_hz`` (15 Hz). Fitted on a 15 Hz
grid, its coefficients depend on where that grid falls whenever the real drive is not exactly
the continuous equivalent of an ARX(2,1) (a hydraulic slew drive never is: spool and current
loop lags, pressure dynamics): the excitation's steps then fall at other phases of the grid and
the undermodelling biases the fit differently (issue 17, finding 1). Here the model is fitted
where the data are: on a fine grid at twice the encoder's rate (at most
:data:`NATIVE_MAX_HZ`), the current as the mean over each fine interval (the zero-order hold
at that rate) and the speed interpolated between the encoder's samples. The parameters are
still the 15 Hz ``[a1, a0, b0]``: their exact continuous equivalent (``exp(A h) = Phi``, as
:meth:`gateway.control.model.NominalModel.continuous_tf`), discretised exactly at the fine
rate, is simulated from the current (output error, from rest at each run after a
:data:`BURN_IN_S` burn-in) and compared with the measured speed. A 15 Hz grid enters nowhere,
so its offset cannot move the answer; the fine grid's own offset moves it far less, since its
interval is more than ten times shorter against the drive's dynamics.

Units: s, Hz, mA, deg/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import scipy.linalg
import scipy.optimize
import scipy.signal

from gateway.analysis import arx as arxmod
from gateway.analysis.boom import segment_mask as seg_mask
from gateway.analysis.inputs import Recording, Uniform, uniform
from gateway.errors import NotIdentifiableError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

NATIVE_MAX_HZ = 400.0
"""Fastest fine grid, Hz."""
OVERSAMPLE = 2.0
"""The fine grid runs at this many times the encoder's rate (the zero-order hold of the
current over a fine interval is then close to exact: at 2x the shipped 100 Hz encoder the
coefficients move by about 0.5 standard errors over grid offsets on an hour of data, at 1x by
about 2)."""
NATIVE_MIN_FACTOR = 2.0
"""The fine grid must be at least this many times the identification rate to be worth it."""
BURN_IN_S = 2.0
"""Each run's first seconds are simulated but not compared (the start from rest), s."""
MAX_FIT_S = 1200.0
"""Longest span of data the fit uses, s (its cost is linear in the length)."""


@dataclass(frozen=True, eq=False)
class NativeData:
    """The fine grid: ``grid`` (its ``current_ma`` the interval means), ``mask`` its usable
    points, ``runs`` the contiguous runs simulated; ``sample_time_s`` / ``sample_speed_deg_s``
    the encoder's own samples the simulation is compared with (inside the runs, past each
    run's burn-in: no interpolated measurement), ``sample_index`` the fine point at or before
    each."""

    grid: Uniform
    mask: BoolArray
    runs: list[tuple[int, int]]
    sample_time_s: FloatArray
    sample_speed_deg_s: FloatArray
    sample_index: npt.NDArray[np.int64]

    @property
    def rate_hz(self) -> float:
        """Fine-grid rate, Hz."""
        return self.grid.rate_hz


def _samples(
    rec: Recording, grid: Uniform, runs: list[tuple[int, int]]
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64]]:
    """The encoder samples strictly inside the runs past their burn-in (see NativeData)."""
    t, v = rec.speed_deg_s.time_s, rec.speed_deg_s.value
    burn = round(BURN_IN_S * grid.rate_hz)
    keep = np.zeros(t.size, dtype=bool)
    for s, e in runs:
        # Two fine points of margin on each side for the cubic interpolation.
        keep |= (t >= grid.time_s[s + burn]) & (t <= grid.time_s[e - 3])
    ts = np.asarray(t[keep], dtype=float)
    idx = np.searchsorted(grid.time_s, ts, side="right").astype(np.int64) - 1
    return ts, np.asarray(v[keep], dtype=float), idx


def native_rate_hz(rec: Recording, ident_rate_hz: float) -> float | None:
    """The fine grid's rate (Hz): :data:`OVERSAMPLE` times the encoder's median sample rate,
    at most :data:`NATIVE_MAX_HZ`; None when the encoder's rate is not
    :data:`NATIVE_MIN_FACTOR` times the identification rate ``ident_rate_hz`` (a file already
    at that rate is fitted as it is)."""
    t = rec.speed_deg_s.time_s
    if t.size < 3:
        return None
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return None
    enc = float(round(1.0 / dt, 1))
    if enc < NATIVE_MIN_FACTOR * ident_rate_hz:
        return None
    return min(OVERSAMPLE * enc, NATIVE_MAX_HZ)


def continuous_equivalent(
    theta: FloatArray, rate_hz: float
) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """``(A, B, C)`` of the exact ZOH continuous equivalent of ``b0 q/(1 + a1 q + a0 q^2)``
    at ``rate_hz`` (Hz), or None when none is real (a pole on the negative real axis) or the
    model is unstable."""
    a1, a0, b0 = (float(v) for v in theta)
    if not (abs(a0) < 1.0 and abs(a1) < 1.0 + a0):
        return None
    m = np.zeros((3, 3))
    m[:2, :2] = [[-a1, -a0], [1.0, 0.0]]
    m[0, 2] = 1.0
    m[2, 2] = 1.0
    eig = np.linalg.eigvals(m[:2, :2])
    if np.any((np.abs(eig.imag) < 1e-12) & (eig.real <= 0.0)):
        return None
    log = scipy.linalg.logm(m)
    if np.max(np.abs(np.imag(log))) > 1e-9:
        return None
    log = np.real(log) * rate_hz
    return log[:2, :2], log[:2, 2:], np.array([[b0, 0.0]])


def fine_filter(theta: FloatArray, rate_hz: float, fine_hz: float) -> tuple[FloatArray, FloatArray]:
    """``(num, den)`` in powers of ``z^-1`` of the model's exact ZOH discretisation at the fine
    rate ``fine_hz`` (Hz).

    Raises:
        NotIdentifiableError: no real continuous equivalent (see :func:`continuous_equivalent`).
    """
    ce = continuous_equivalent(theta, rate_hz)
    if ce is None:
        raise NotIdentifiableError("the model has no real continuous-time ZOH equivalent")
    a, b, c = ce
    big = np.zeros((3, 3))
    big[:2, :2] = a
    big[:2, 2:] = b
    e = scipy.linalg.expm(big / fine_hz)
    num, den = scipy.signal.ss2tf(e[:2, :2], e[:2, 2:], c, np.zeros((1, 1)))
    return np.asarray(num[0], dtype=float), np.asarray(den, dtype=float)


def native_data(
    rec: Recording,
    fine_hz: float,
    segment_mask: BoolArray | None = None,
    offset_s: float = 0.0,
    *,
    input_current: str = "auto",
) -> NativeData:
    """The fine grid at ``fine_hz`` (Hz, shifted by ``offset_s`` s), its usable samples
    (intersected with ``segment_mask`` evaluated on it, when the file marks segments) and runs
    (all of them: :func:`fit_native` fits on at most :data:`MAX_FIT_S` of them).

    Raises:
        NotIdentifiableError: too few samples.
    """
    grid = uniform(rec, fine_hz, offset_s=offset_s, input_current=input_current)
    mask = seg_mask(rec, grid.time_s, grid.usable)
    if segment_mask is not None:
        mask &= segment_mask
    runs = [(s, e) for s, e in arxmod.runs(mask) if (e - s) / fine_hz > 2.0 * BURN_IN_S]
    if not runs:
        raise NotIdentifiableError(
            f"no usable run longer than {2.0 * BURN_IN_S:g} s at {fine_hz:g} Hz"
        )
    return NativeData(grid, mask, runs, *_samples(rec, grid, runs))


def capped(data: NativeData, max_s: float = MAX_FIT_S) -> NativeData:
    """``data`` limited to ``max_s`` (s) of runs, the longest first (what a fit needs: its
    cost is linear in the length)."""
    n_max = round(max_s * data.rate_hz)
    if sum(e - s for s, e in data.runs) <= n_max:
        return data
    keep = np.zeros(data.mask.shape, dtype=bool)
    total = 0
    for s, e in sorted(data.runs, key=lambda r: r[0] - r[1]):
        if total >= n_max:
            break
        e = min(e, s + n_max - total)
        keep[s:e] = True
        total += e - s
    return restrict(data, keep)


def restrict(data: NativeData, keep: BoolArray) -> NativeData:
    """``data`` with only the samples where ``keep`` holds compared and simulated (its runs
    recomputed: an estimation or a validation part).

    Raises:
        NotIdentifiableError: no run left that is longer than twice the burn-in.
    """
    mask = data.mask & np.asarray(keep, dtype=bool)
    runs = [(s, e) for s, e in arxmod.runs(mask) if (e - s) / data.rate_hz > 2.0 * BURN_IN_S]
    if not runs:
        raise NotIdentifiableError(f"no fine-grid run longer than {2.0 * BURN_IN_S:g} s")
    burn = round(BURN_IN_S * data.rate_hz)
    inside = np.zeros(data.sample_index.size, dtype=bool)
    for s, e in runs:
        inside |= (data.sample_index >= s + burn) & (data.sample_index <= e - 4)
    return NativeData(
        data.grid,
        mask,
        runs,
        data.sample_time_s[inside],
        data.sample_speed_deg_s[inside],
        data.sample_index[inside],
    )


def at_samples(sim: FloatArray, data: NativeData) -> FloatArray:
    """The fine-grid series ``sim`` at the encoder's sample times, by cubic (4-point Lagrange)
    interpolation (error O(h^4) against the linear interpolation's O(h^2))."""
    i = data.sample_index
    x = (data.sample_time_s - data.grid.time_s[i]) * data.rate_hz  # in [0, 1)
    p0, p1, p2, p3 = sim[i - 1], sim[i], sim[i + 1], sim[i + 2]
    return np.asarray(
        -x * (x - 1) * (x - 2) / 6 * p0
        + (x + 1) * (x - 1) * (x - 2) / 2 * p1
        - (x + 1) * x * (x - 2) / 2 * p2
        + (x + 1) * x * (x - 1) / 6 * p3,
        dtype=float,
    )


def simulate_fine(theta: FloatArray, rate_hz: float, data: NativeData) -> FloatArray:
    """The model's speed (deg/s) on the fine grid, each run from rest (NaN outside runs and in
    each run's burn-in).

    Raises:
        NotIdentifiableError: no real continuous equivalent.
    """
    num, den = fine_filter(theta, rate_hz, data.rate_hz)
    u = data.grid.current_ma
    out = np.full(u.shape, np.nan)
    burn = round(BURN_IN_S * data.rate_hz)
    for s, e in data.runs:
        y = scipy.signal.lfilter(num, den, u[s:e])
        out[s + burn : e] = y[burn:]
    return out


def fit_native(
    data: NativeData, rate_hz: float, start: FloatArray, *, method: str = "native"
) -> arxmod.ArxEstimate:
    """Output-error fit of ``[a1, a0, b0]`` (at ``rate_hz`` Hz) on the fine grid (at most
    :data:`MAX_FIT_S` of it, :func:`capped`) from ``start``; covariance HAC (Newey-West) from
    the Jacobian, the white-residual one in ``cov_iid``.

    Raises:
        NotIdentifiableError: too few compared samples, or no fit with a real continuous
            equivalent.
    """
    data = capped(data)
    yk = data.sample_speed_deg_s
    if yk.size < 60:
        raise NotIdentifiableError(f"only {yk.size} encoder samples to compare")
    big = 1e3 * (1.0 + float(np.max(np.abs(yk))))

    def resid(th: FloatArray) -> FloatArray:
        try:
            sim = simulate_fine(th, rate_hz, data)
        except NotIdentifiableError:
            return np.full(yk.shape, big)
        r = at_samples(sim, data) - yk
        return np.asarray(np.where(np.isfinite(r), r, big), dtype=float)

    sol = scipy.optimize.least_squares(
        resid, np.asarray(start, dtype=float), method="lm", xtol=1e-10, ftol=1e-10
    )
    theta = np.asarray(sol.x, dtype=float)
    if continuous_equivalent(theta, rate_hz) is None:
        raise NotIdentifiableError("the native-rate fit has no real continuous equivalent")
    r = np.asarray(sol.fun, dtype=float)
    n, p = r.size, 3
    s2 = float(r @ r) / max(n - p, 1)
    j = np.asarray(sol.jac, dtype=float)
    try:
        bread = np.linalg.inv(j.T @ j)
    except np.linalg.LinAlgError as e:
        raise NotIdentifiableError(f"the native-rate fit is not informative ({e})") from e
    iid = s2 * bread
    # The encoder's samples as the HAC's time index (one per encoder period).
    step = max(1, round(data.rate_hz * float(np.median(np.diff(data.sample_time_s)))))
    idx = (data.sample_index // step).astype(np.int64)
    cov, lags = arxmod.hac_covariance(j * r[:, None], bread, idx)
    notes: tuple[str, ...] = (
        f"output error at the native rate {data.rate_hz:g} Hz on {n} samples, "
        f"parameters of the {rate_hz:g} Hz ARX(2,1)",
    )
    if not sol.success:
        notes += (f"optimiser: {sol.message}",)
    return arxmod.ArxEstimate(
        theta,
        cov,
        math.sqrt(s2),
        n,
        method,
        rate_hz,
        notes,
        cov_iid=iid,
        hac_lags=lags,
    )


def fine_fit_percent(theta: FloatArray, rate_hz: float, data: NativeData, mask: BoolArray) -> float:
    """Simulation fit % of ``theta`` against the fine-grid speed on ``mask`` (NaN if the model
    has no real continuous equivalent)."""
    try:
        sim = at_samples(simulate_fine(np.asarray(theta, dtype=float), rate_hz, data), data)
    except NotIdentifiableError:
        return math.nan
    on = np.asarray(mask, dtype=bool)[data.sample_index]
    return arxmod.fit_percent(np.where(on, data.sample_speed_deg_s, np.nan), sim)


__all__ = [
    "BURN_IN_S",
    "MAX_FIT_S",
    "NATIVE_MAX_HZ",
    "NativeData",
    "at_samples",
    "capped",
    "continuous_equivalent",
    "fine_filter",
    "fine_fit_percent",
    "fit_native",
    "native_data",
    "native_rate_hz",
    "restrict",
    "simulate_fine",
]
