"""Non-parametric frequency response of the boom (like MATLAB's ``etfe``/``spa``), with
confidence bands, to set beside the ARX model's Bode plot.

Welch's method (Hann windows, 50 % overlap, means removed) on each usable run, the spectra of
all runs averaged by their segment counts: ``G = P_uy / P_uu`` (the H1 estimate, unbiased by
output noise), the coherence ``gamma^2 = |P_uy|^2 / (P_uu P_yy)`` and, from the standard
result for averaged periodograms (Bendat & Piersol, Random Data, 4th ed., Eq 9.90), the
relative standard deviation of ``|G|`` and the standard deviation of its phase (rad)::

    eps = sqrt(1 - gamma^2) / (|gamma| sqrt(2 n_d)),

with ``n_d`` the number of independent averages (counted here as the data length over the
segment length: the 50 % overlap is not credited, which keeps the band conservative). The
bands are ``|G| exp(+-z eps)`` and ``arg G +- z eps`` at normal quantile ``z``. O(N log N).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from gateway.analysis.arx import runs
from gateway.errors import NotIdentifiableError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

Z95 = 1.959963984540054
"""Two-sided 95 % normal quantile."""


@dataclass(frozen=True, eq=False)
class FrequencyResponse:
    """``freq_hz`` (Hz), ``g`` (complex, deg/s per mA), ``coherence`` (0..1), ``eps`` (the
    relative std of ``|g|`` and std of its phase, rad), ``averages`` and ``segment``
    (samples per Welch segment)."""

    freq_hz: FloatArray
    g: npt.NDArray[np.complex128]
    coherence: FloatArray
    eps: FloatArray
    averages: float
    segment: int
    z: float = Z95

    @property
    def magnitude(self) -> FloatArray:
        return np.asarray(np.abs(self.g), dtype=float)

    @property
    def band(self) -> tuple[FloatArray, FloatArray]:
        """Lower and upper magnitude bands (deg/s per mA)."""
        m = self.magnitude
        return m * np.exp(-self.z * self.eps), m * np.exp(self.z * self.eps)

    def outside(self, g_model: npt.NDArray[np.complex128], min_coherence: float = 0.5) -> float:
        """Fraction of the frequencies with coherence >= ``min_coherence`` where the model's
        magnitude or phase lies outside the band (NaN if none qualifies)."""
        ok = (self.coherence >= min_coherence) & (self.freq_hz > 0)
        if not ok.any():
            return math.nan
        lo, hi = self.band
        mag = np.abs(g_model)
        dphi = np.angle(g_model * np.conj(self.g))
        out = (mag < lo) | (mag > hi) | (np.abs(dphi) > self.z * self.eps)
        return float(np.mean(out[ok]))

    def as_dict(self, g_model: npt.NDArray[np.complex128] | None = None) -> dict[str, Any]:
        """JSON-ready arrays (magnitudes in deg/s per mA, phases in deg)."""
        lo, hi = self.band
        ph = np.degrees(np.unwrap(np.angle(self.g)))
        dph = np.degrees(self.z * self.eps)
        out: dict[str, Any] = {
            "method": "Welch H1 (etfe-like), Hann, 50 % overlap",
            "segment_samples": self.segment,
            "averages": self.averages,
            "confidence": 0.95,
            "freq_hz": [float(v) for v in self.freq_hz],
            "magnitude": [float(v) for v in self.magnitude],
            "magnitude_lo": [float(v) for v in lo],
            "magnitude_hi": [float(v) for v in hi],
            "phase_deg": [float(v) for v in ph],
            "phase_lo_deg": [float(v) for v in ph - dph],
            "phase_hi_deg": [float(v) for v in ph + dph],
            "coherence": [float(v) for v in self.coherence],
        }
        if g_model is not None:
            out["model_magnitude"] = [float(v) for v in np.abs(g_model)]
            out["model_phase_deg"] = [float(v) for v in np.degrees(np.unwrap(np.angle(g_model)))]
            out["model_outside_band_fraction"] = self.outside(g_model)
        return out


def etfe(
    y: FloatArray, u: FloatArray, mask: BoolArray, rate_hz: float, segment: int = 256
) -> FrequencyResponse:
    """Welch estimate of the response from ``u`` (mA) to ``y`` (deg/s) over the usable runs
    of ``mask`` at ``rate_hz`` (Hz); ``segment`` samples per window (shortened to the longest
    run).

    Raises:
        NotIdentifiableError: no run as long as 16 samples, or no input power.
    """
    import scipy.signal

    rr = [(a, b) for a, b in runs(mask) if b - a >= 16]
    if not rr:
        raise NotIdentifiableError("no usable run of 16 samples for a spectral estimate")
    nper = int(min(segment, max(b - a for a, b in rr)))
    puu = pyy = puy = None
    weight = 0.0
    total = 0
    for a, b in rr:
        if b - a < nper:
            continue
        uu, yy = u[a:b], y[a:b]
        kw = {"fs": rate_hz, "nperseg": nper, "detrend": "constant"}
        f, s_uu = scipy.signal.welch(uu, **kw)
        _, s_yy = scipy.signal.welch(yy, **kw)
        _, s_uy = scipy.signal.csd(uu, yy, **kw)
        nseg = 1 + (b - a - nper) // (nper // 2)
        if puu is None:
            puu, pyy, puy = nseg * s_uu, nseg * s_yy, nseg * s_uy
        else:
            puu, pyy, puy = puu + nseg * s_uu, pyy + nseg * s_yy, puy + nseg * s_uy
        weight += nseg
        total += b - a
    assert puu is not None and pyy is not None and puy is not None
    if not float(np.max(puu)) > 0:
        raise NotIdentifiableError("the current has no power: no spectral estimate")
    puu, pyy, puy = puu / weight, pyy / weight, puy / weight
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(puu > 0, puy / puu, np.nan)
        coh = np.clip(np.abs(puy) ** 2 / (puu * pyy), 0.0, 1.0)
        n_d = max(total / nper, 1.0)
        eps = np.sqrt(1.0 - coh) / (np.sqrt(coh) * math.sqrt(2.0 * n_d))
    eps = np.where(np.isfinite(eps), eps, np.inf)
    return FrequencyResponse(
        np.asarray(f, dtype=float),
        np.asarray(g, dtype=np.complex128),
        np.asarray(np.nan_to_num(coh), dtype=float),
        np.asarray(eps, dtype=float),
        float(n_d),
        nper,
    )


def arx_frequency_response(
    theta: FloatArray, rate_hz: float, freq_hz: FloatArray
) -> npt.NDArray[np.complex128]:
    """``b0 z^-1 / (1 + a1 z^-1 + a0 z^-2)`` at ``z = exp(j 2 pi f / rate)`` (deg/s per mA)."""
    q = np.exp(-2j * np.pi * np.asarray(freq_hz, dtype=float) / rate_hz)
    a1, a0, b0 = (float(v) for v in theta[:3])
    return np.asarray(b0 * q / (1.0 + a1 * q + a0 * q * q), dtype=np.complex128)


__all__ = ["FrequencyResponse", "arx_frequency_response", "etfe"]
