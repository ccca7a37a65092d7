"""Output gain ``k(theta) = dq/d|omega|`` against slew angle, from steady reclaiming.

Units: k in t/h per deg/s, angle in deg, the product ``rho h' L`` in t/m (density t/m^3 times
cut height m times boom length m).

Eq 10 with its boom length L (the paper drops it; see :mod:`gateway.control.model`):
``k(theta) = rho h' L delta(theta) (pi/180) 3600`` with Eq 8's ``delta(theta)``. With the delay
and lags from :mod:`gateway.analysis.delay`, the measured rate is compared with the nominal
wheel rate delayed and lagged, ``xhat(t)``, on *steady* samples (wheel speed above
``min_speed_deg_s``, ``xhat`` changing by less than ``max_rel_change_per_s`` per second). Per
angle bin, ``k_meas = k_nom(theta) * sum((q - c) xhat) / sum(xhat^2)``; over all steady samples
the same ratio times the config's ``rho h' L`` gives the measured product.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from gateway.analysis.delay import DelayEstimate, model_output
from gateway.control.model import RAD_PER_DEG, S_PER_H, NominalModel
from gateway.errors import NotIdentifiableError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def nominal_gain(model: NominalModel, theta_deg: FloatArray) -> FloatArray:
    """``k_nom(theta)`` in t/h per deg/s for an array of angles (deg)."""
    th = np.asarray(theta_deg, dtype=float) * RAD_PER_DEG
    length, d1 = model.boom_length_m, model.advance_m
    delta = (length + d1 * np.cos(th)) - np.sqrt(length**2 - (d1 * np.sin(th)) ** 2)
    prod = model.density_t_m3 * model.bench_height_m * model.boom_length_m
    return np.asarray(prod * delta * RAD_PER_DEG * S_PER_H, dtype=float)


@dataclass(frozen=True, eq=False)
class GainEstimate:
    """``product_t_m`` = measured rho h' L (t/m), ``nominal_product_t_m`` the config's;
    ``bins_deg`` bin centres, ``k_measured`` / ``k_nominal`` per bin (t/h per deg/s),
    ``counts`` samples per bin, ``steady_fraction`` of usable samples; ``steady_only`` False
    when too few steady samples existed and every moving sample was used."""

    product_t_m: float
    nominal_product_t_m: float
    ratio: float
    bins_deg: FloatArray
    k_measured: FloatArray
    k_nominal: FloatArray
    counts: npt.NDArray[np.int64]
    steady_samples: int
    steady_fraction: float
    steady_only: bool = True

    def as_dict(self) -> dict[str, object]:
        return {
            "rho_h_L_t_m": self.product_t_m,
            "rho_h_L_nominal_t_m": self.nominal_product_t_m,
            "ratio_measured_to_nominal": self.ratio,
            "angle_bins_deg": [float(v) for v in self.bins_deg],
            "k_measured_t_h_per_deg_s": [
                (float(v) if math.isfinite(v) else None) for v in self.k_measured
            ],
            "k_eq10_t_h_per_deg_s": [float(v) for v in self.k_nominal],
            "samples_per_bin": [int(v) for v in self.counts],
            "steady_samples": self.steady_samples,
            "steady_fraction": self.steady_fraction,
            "steady_only": self.steady_only,
        }


def estimate_gain(
    t: FloatArray,
    theta_deg: FloatArray,
    omega_deg_s: FloatArray,
    q_t_h: FloatArray,
    usable: BoolArray,
    model: NominalModel,
    delay: DelayEstimate,
    *,
    min_speed_deg_s: float = 0.05,
    max_rel_change_per_s: float = 0.02,
    bins: int = 12,
) -> GainEstimate:
    """k(theta) from steady reclaiming (see the module doc).

    Raises:
        NotIdentifiableError: fewer than 100 steady samples.
    """
    h = float(t[1] - t[0])
    x = nominal_gain(model, theta_deg) * np.abs(omega_deg_s)
    tau1, tau2 = delay.lags_s
    xhat = model_output(x, t, delay.delay_s, tau1, tau2, h)
    speed_at_wheel = np.interp(t - delay.delay_s, t, np.abs(omega_deg_s))
    theta_at_wheel = np.interp(t - delay.delay_s, t, theta_deg)
    dx = np.gradient(xhat, h)
    ok = np.asarray(usable, dtype=bool)
    lagged_ok = np.interp(t - delay.delay_s - 5.0 * (tau1 + tau2), t, ok.astype(float)) > 0.999
    steady = (
        ok
        & lagged_ok
        & (t - t[0] > delay.delay_s + 5.0 * (tau1 + tau2))
        & (speed_at_wheel > min_speed_deg_s)
        & (np.abs(dx) <= max_rel_change_per_s * np.maximum(np.abs(xhat), 1e-9))
    )
    n = int(steady.sum())
    steady_only = True
    if n < 100:
        # A persistently excited run has few steady samples: the delayed, lagged model rate
        # already carries the dynamics, so every moving sample is a valid regression point.
        steady_only = False
        steady = (
            ok
            & lagged_ok
            & (t - t[0] > delay.delay_s + 5.0 * (tau1 + tau2))
            & (speed_at_wheel > min_speed_deg_s)
        )
        n = int(steady.sum())
    if n < 100:
        raise NotIdentifiableError(
            f"only {n} reclaiming samples above {min_speed_deg_s:g} deg/s for the output gain "
            "(need 100)"
        )
    qc = q_t_h - delay.offset_t_h
    ratio = float(np.sum(qc[steady] * xhat[steady]) / np.sum(xhat[steady] ** 2))
    prod_nom = model.density_t_m3 * model.bench_height_m * model.boom_length_m
    th = theta_at_wheel[steady]
    edges = np.linspace(float(th.min()), float(th.max()) + 1e-9, bins + 1)
    which = np.clip(np.digitize(th, edges) - 1, 0, bins - 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    knom = nominal_gain(model, centres)
    kmeas = np.full(bins, np.nan)
    counts = np.zeros(bins, dtype=np.int64)
    qs, xs = qc[steady], xhat[steady]
    for b in range(bins):
        sel = which == b
        counts[b] = int(sel.sum())
        if counts[b] >= 20:
            kmeas[b] = knom[b] * float(np.sum(qs[sel] * xs[sel]) / np.sum(xs[sel] ** 2))
    return GainEstimate(
        product_t_m=ratio * prod_nom,
        nominal_product_t_m=prod_nom,
        ratio=ratio,
        bins_deg=centres,
        k_measured=kmeas,
        k_nominal=knom,
        counts=counts,
        steady_samples=n,
        steady_fraction=n / max(int(ok.sum()), 1),
        steady_only=steady_only,
    )


__all__ = ["GainEstimate", "estimate_gain", "nominal_gain"]
