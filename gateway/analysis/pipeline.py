"""Per-file analysis: one pure, picklable entry point, :func:`analyze_file`.

``analyze_file(path, config) -> dict`` reads one recording (MCAP or CSV), estimates the delay,
lag, output gain, boom ARX model, Laguerre form and stochastic-embedding bound, re-checks Eq 18
for the controller in use and re-tunes. It returns plain JSON-ready data (the ``result.json``
row, keys in the README) plus, under ``"_arrays"``, the series the report plots (dropped by
:func:`gateway.analysis.result.json_ready`). It never raises for bad data: the row carries
``"status": "ok" | "not_identifiable" | "error"`` and a ``"reason"``; stages that could not be
computed are absent, never faked.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gateway.analysis import arx as arxmod
from gateway.analysis import embedding, laguerre
from gateway.analysis.delay import estimate_delay
from gateway.analysis.gain import estimate_gain, nominal_gain
from gateway.analysis.inputs import Recording, read_any, uniform
from gateway.errors import AnalysisError, ControlError, NotIdentifiableError

if TYPE_CHECKING:
    from gateway.config import GatewayConfig


@dataclass(frozen=True)
class AnalysisOptions:
    """Knobs: Laguerre order ``p``, embedding length ``m``, delay search range (s), RLS
    forgetting factor, whether to re-tune, the tuner's effort, the optimiser seed, the bound's
    ``k_sigma``, and the analysis rate of the delay/gain stage (Hz)."""

    p: int = 5
    m: int = 30
    delay_min_s: float = 0.5
    delay_max_s: float = 30.0
    forgetting: float = 0.999
    retune: bool = True
    tune_maxiter: int = 40
    seed: int = 0
    k_sigma: float = 2.0
    delay_rate_hz: float = 20.0


def _stage(times: dict[str, float], name: str, t0: float) -> float:
    now = time.perf_counter()
    times[name] = times.get(name, 0.0) + now - t0
    return now


def identification_mask(rec: Recording, t: np.ndarray[Any, Any], usable: Any) -> Any:
    """Usable samples, restricted to the experiment's segments when the file marks any."""
    if not rec.segments:
        return usable
    inside = np.zeros(t.shape, dtype=bool)
    for s in rec.segments:
        inside |= (t >= s.start_s) & (t <= s.end_s)
    return usable & inside


def analyze_file(
    path: str | Path,
    config: GatewayConfig | None,
    options: AnalysisOptions | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Analyse one file (see the module doc). ``config`` is used when the file carries none."""
    opts = options or AnalysisOptions()
    times: dict[str, float] = {}
    row: dict[str, Any] = {"source": str(path), "status": "ok", "warnings": []}
    t0 = time.perf_counter()
    try:
        rec = read_any(path)
    except AnalysisError as e:
        return {**row, "status": "error", "reason": str(e), "stage_times_s": times}
    t0 = _stage(times, "read", t0)
    row["warnings"] = list(rec.warnings)
    cfg = rec.config if rec.config is not None else config
    if cfg is None:
        return {
            **row,
            "status": "error",
            "reason": f"{path}: the file carries no config; pass --config",
            "stage_times_s": times,
        }
    row["config_source"] = "recording" if rec.config is not None else "command line"
    row["duration_s"] = rec.duration_s
    row["segments"] = [
        {"start_s": s.start_s, "end_s": s.end_s, "label": s.label} for s in rec.segments
    ]
    try:
        _analyze(rec, cfg, opts, row, times, progress)
    except NotIdentifiableError as e:
        row["status"] = "not_identifiable"
        row["reason"] = str(e)
    except (AnalysisError, ControlError) as e:
        row["status"] = "error"
        row["reason"] = str(e)
    row["stage_times_s"] = times
    return row


def _analyze(
    rec: Recording,
    cfg: GatewayConfig,
    opts: AnalysisOptions,
    row: dict[str, Any],
    times: dict[str, float],
    progress: Callable[[str], None] | None,
) -> None:
    from gateway.control.model import NominalModel

    def note(stage: str) -> None:
        if progress is not None:
            progress(stage)

    nominal = NominalModel.from_config(cfg)
    arrays: dict[str, Any] = {"config": cfg, "recording": rec}
    row["_arrays"] = arrays
    t0 = time.perf_counter()

    # ---- delay, lag, gain (wheel rate -> load cell) on a fine grid
    note("delay")
    fine = uniform(rec, opts.delay_rate_hz)
    x_nom = nominal_gain(nominal, fine.angle_deg) * np.abs(fine.speed_deg_s)
    arrays["fine"] = fine
    delay = None
    try:
        delay = estimate_delay(
            fine.time_s,
            x_nom,
            fine.rate_t_h,
            fine.usable,
            min_s=opts.delay_min_s,
            max_s=opts.delay_max_s,
        )
        row["delay"] = delay.as_dict()
        row["delay"]["nominal_delay_s"] = cfg.plant.delay_s
        row["delay"]["nominal_lag_s"] = cfg.plant.measurement_lag_s
        arrays["delay"] = delay
    except NotIdentifiableError as e:
        row["delay"] = {"status": "not_identifiable", "reason": str(e)}
    t0 = _stage(times, "delay", t0)
    note("gain")
    gain = None
    if delay is not None:
        try:
            gain = estimate_gain(
                fine.time_s,
                fine.angle_deg,
                fine.speed_deg_s,
                fine.rate_t_h,
                fine.usable,
                nominal,
                delay,
            )
            row["gain"] = gain.as_dict()
            arrays["gain"] = gain
        except NotIdentifiableError as e:
            row["gain"] = {"status": "not_identifiable", "reason": str(e)}
    t0 = _stage(times, "gain", t0)

    # ---- boom model at the identification rate
    note("arx")
    rate = float(cfg.plant.arx.sample_rate_hz)
    ident = uniform(rec, rate)
    mask = identification_mask(rec, ident.time_s, ident.usable)
    y, u = ident.speed_deg_s, ident.current_ma
    arrays["ident"] = ident
    arrays["ident_mask"] = mask
    ls = arxmod.arx_ls(y, u, mask, rate)
    rls1 = arxmod.arx_rls(y, u, mask, rate, 1.0)
    rlsf = arxmod.arx_rls(y, u, mask, rate, opts.forgetting)
    iv = arxmod.arx_iv(y, u, mask, rate)
    bias = arxmod.oe_bias_check(ls, iv)
    estimates = {"ls": ls, "iv": iv}
    oe = None
    try:
        oe = arxmod.arx_oe(y, u, mask, rate, iv)
        estimates["oe"] = oe
    except NotIdentifiableError as e:
        bias["oe_reason"] = str(e)
    chosen_name = "ls"
    if bias["suspected"]:
        chosen_name = "oe" if oe is not None and oe.stable else "iv"
    chosen = estimates[chosen_name]
    if not chosen.stable:
        raise NotIdentifiableError(
            f"the {chosen_name.upper()} model is unstable (poles {chosen.poles()})"
        )
    fits: dict[str, dict[str, float]] = {}
    for name, est in estimates.items():
        fits[name] = {
            "one_step_fit_percent": arxmod.fit_percent(y, arxmod.one_step(est, y, u, mask)),
            "simulation_fit_percent": arxmod.fit_percent(y, arxmod.simulate(est.theta, y, u, mask))
            if est.stable
            else math.nan,
        }
    resid = arxmod.residual_tests(chosen, y, u, mask)
    arx_row = chosen.as_dict()
    arx_row.update(
        {
            "chosen": chosen_name,
            "estimates": {k: v.as_dict() for k, v in estimates.items()},
            "fits": fits,
            "one_step_fit_percent": fits[chosen_name]["one_step_fit_percent"],
            "simulation_fit_percent": fits[chosen_name]["simulation_fit_percent"],
            "rls_forgetting_1": rls1.estimate.as_dict(),
            "rls_forgetting": {
                **rlsf.estimate.as_dict(),
                "forgetting": opts.forgetting,
                "a1_range": [float(rlsf.history[:, 0].min()), float(rlsf.history[:, 0].max())],
            },
            "ls_rls_max_abs_difference": float(np.max(np.abs(ls.theta - rls1.estimate.theta))),
            "output_error_check": bias,
            "residual_tests": resid.as_dict(),
            "continuous": chosen.continuous(),
            "nominal": {"a1": nominal.a1, "a0": nominal.a0, "b0": nominal.b0},
            "usable_samples": int(mask.sum()),
        }
    )
    row["arx"] = arx_row
    arrays["arx"] = {"chosen": chosen, "ls": ls, "rls": rlsf, "resid": resid, "y": y, "u": u}
    t0 = _stage(times, "arx", t0)

    # ---- Laguerre form (Step 2)
    note("laguerre")
    xi = laguerre.dominant_pole_xi(chosen.a1, chosen.a0)
    num, den = chosen.polynomials()
    lag_row: dict[str, Any] = {"xi": xi, "p": opts.p}
    for basis in laguerre.BASES:
        lag_row[f"g_{basis}"] = [float(v) for v in laguerre.project(num, den, xi, opts.p, basis)]
        lag_row[f"truncation_error_{basis}"] = laguerre.truncation_error(
            num, den, xi, opts.p, basis
        )
    row["laguerre"] = lag_row
    t0 = _stage(times, "laguerre", t0)

    # ---- stochastic embedding (Steps 3-6)
    note("embedding")
    u_runs, y_runs = [], []
    for a, b in arxmod.runs(mask):
        u_runs.append(u[a:b])
        y_runs.append(y[a:b])
    data = embedding.build(u_runs, y_runs, xi=xi, p=opts.p, m=opts.m, basis="undelayed")
    u_all = np.concatenate(u_runs)
    fit = embedding.fit(
        data,
        xi=xi,
        basis="undelayed",
        rate_hz=rate,
        u_rms=float(np.sqrt(np.mean(u_all**2))),
        seed=opts.seed,
    )
    t0 = _stage(times, "embedding", t0)
    from gateway.analysis import recheck

    omega = recheck.frequency_grid(cfg, rate)
    g_id = recheck.arx_response(chosen.a1, chosen.a0, chosen.b0, rate, omega)
    g_cfg = recheck.arx_response(nominal.a1, nominal.a0, nominal.b0, rate, omega)
    b_id = fit.bound(omega, g_id, opts.k_sigma)
    b_cfg = fit.bound(omega, g_cfg, opts.k_sigma)
    b_ls = fit.bound(omega, None, opts.k_sigma)
    lags, ir_bound = fit.impulse_bound(opts.k_sigma)
    row["embedding"] = {
        **fit.as_dict(),
        "k_sigma": opts.k_sigma,
        "impulse_bound_lags": [int(v) for v in lags],
        "impulse_bound": [float(v) for v in ir_bound],
    }
    row["delta_bound"] = {
        "omega_rad_s": [float(v) for v in omega],
        "additive_bound_ls": [float(v) for v in b_ls],
        "additive_bound_identified": [float(v) for v in b_id],
        "additive_bound_config": [float(v) for v in b_cfg],
        "delta_identified": [float(v) for v in b_id / np.abs(g_id)],
        "delta_config": [float(v) for v in b_cfg / np.abs(g_cfg)],
        "k_sigma": opts.k_sigma,
        "note": (
            "|G_o - G_*| <= |G_o - LS Laguerre| + k_sigma sqrt(Eq 27); delta = bound / |G_o|. "
            "'identified' uses the new ARX model as G_o, 'config' the model in the config."
        ),
    }
    arrays["embedding"] = fit
    arrays["omega"] = omega
    t0 = _stage(times, "bound", t0)

    # ---- Eq 18 re-check and re-tune
    note("recheck")
    rc = recheck.recheck(cfg, row, opts)
    row["recheck"] = rc
    _stage(times, "recheck", t0)


__all__ = ["AnalysisOptions", "analyze_file", "identification_mask"]
