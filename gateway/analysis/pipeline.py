"""Per-file analysis: one pure, picklable entry point, :func:`analyze_file`.

``analyze_file(path, config) -> dict`` reads one recording (MCAP or CSV), estimates the delay,
lag, output gain, boom ARX model, Laguerre form and stochastic-embedding bound, re-checks Eq 18
for the controller in use and re-tunes. It returns plain JSON-ready data (the ``result.json``
row, keys in docs/reference/result-json.md) plus, under ``"_arrays"``, the series the report
plots (dropped by :func:`gateway.analysis.result.json_ready`). It never raises for bad data:
the row carries
``"status": "ok" | "not_identifiable" | "no_stable_model" | "error"`` and a ``"reason"``;
stages that could not be computed are absent, never faked.

The boom model (:func:`_boom`): the data of :func:`gateway.analysis.boom.boom_data` (the same
model whatever the grid's offset; the applied current where recorded), LS, IV and OE fitted on
the first 2/3 of the usable samples and judged by their simulation fit on the last 1/3 (MATLAB's
``compare``); the best stable one (LS on a tie) is refitted on all of them. An estimator that
raises or is unstable is reported under ``arx.estimator_failures`` and the others go on;
``not_identifiable`` means no excitation (constant input, collinear regressors, too few
samples), nothing else; ``no_stable_model`` that every estimator failed or is unstable (the
row still carries the embedding bound around the config's model). The row also carries the
order/delay search (``arx.structure``), the Welch frequency response with its 95 % band beside
the model's (``arx.frequency_response``), the full HAC covariances and residual tests over lags
past the delay and the excitation period (``arx.residual_tests``, with ``passed``).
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
from gateway.analysis import boom, embedding, laguerre, native, spectral, structure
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
    ``k_sigma``, the analysis rate of the delay/gain stage (Hz), and whether to run the
    closed-loop recheck (``closed_loop``: most of a file's time; the fleet's trend rows skip
    it, and without it no proposal passes its ``closed_loop`` check)."""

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
    closed_loop: bool = True


def _stage(times: dict[str, float], name: str, t0: float) -> float:
    now = time.perf_counter()
    times[name] = times.get(name, 0.0) + now - t0
    return now


def identification_mask(rec: Recording, t: np.ndarray[Any, Any], usable: Any) -> Any:
    """Usable samples, restricted to the experiment's segments when the file marks any."""
    return boom.segment_mask(rec, t, usable)


identify_boom = boom.identify_boom
"""``identify_boom(rec, cfg, rate_hz, offset_s=0.0, *, input_current="auto") -> (ArxEstimate,
BoomData)``: the LS boom model with the grid shifted by ``offset_s`` (see
:func:`gateway.analysis.boom.identify_boom`), for the grid-shift benchmark."""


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
        rec = read_any(path, config)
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
    chosen, y, u, mask = _boom(rec, cfg, opts, row, arrays, nominal)
    t0 = _stage(times, "arx", t0)

    # ---- Laguerre form (Step 2)
    note("laguerre")
    base = chosen
    a1_l, a0_l = (base.a1, base.a0) if base is not None else (nominal.a1, nominal.a0)
    xi = laguerre.dominant_pole_xi(a1_l, a0_l)
    if base is not None:
        num, den = base.polynomials()
    else:
        num, den = np.array([0.0, nominal.b0]), np.array([1.0, nominal.a1, nominal.a0])
    lag_row: dict[str, Any] = {
        "xi": xi,
        "p": opts.p,
        "model": "identified" if base is not None else "config (no stable identified model)",
    }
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
    e_unc = uncertainty_model_residuals(data)
    fit = embedding.with_noise_covariance(fit, e_unc)
    t0 = _stage(times, "embedding", t0)
    from gateway.analysis import recheck

    omega = recheck.frequency_grid(cfg, rate)
    g_cfg = recheck.arx_response(nominal.a1, nominal.a0, nominal.b0, rate, omega)
    b_cfg = fit.bound(omega, g_cfg, opts.k_sigma)
    db_id: dict[str, Any] = {}
    if chosen is not None:
        g_id = recheck.arx_response(chosen.a1, chosen.a0, chosen.b0, rate, omega)
        b_id = fit.bound(omega, g_id, opts.k_sigma)
        db_id = {
            "additive_bound_identified": [float(v) for v in b_id],
            "delta_identified": [float(v) for v in b_id / np.abs(g_id)],
        }
    b_ls = fit.bound(omega, None, opts.k_sigma)
    lags, ir_bound = fit.impulse_bound(opts.k_sigma)
    row["embedding"] = {
        **fit.as_dict(),
        "k_sigma": opts.k_sigma,
        "impulse_bound_lags": [int(v) for v in lags],
        "impulse_bound": [float(v) for v in ir_bound],
        "noise_term": "the larger of sigma_v^2 (Phi^T Phi)^-1 and the HAC covariance",
        "residual_tests": uncertainty_model_residual_tests(
            e_unc, u_runs, opts.m, rate, row["arx"].get("residual_tests", {})
        ).as_dict(),
    }
    row["delta_bound"] = {
        "omega_rad_s": [float(v) for v in omega],
        "additive_bound_ls": [float(v) for v in b_ls],
        **db_id,
        "additive_bound_config": [float(v) for v in b_cfg],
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

    if chosen is None:
        # Said so, with the bound the data give around the config's model; nothing to re-tune.
        row["status"] = "no_stable_model"
        row["reason"] = "; ".join(row["arx"]["warnings"][:1])
        row["recheck"] = {"status": "skipped", "reason": "no stable identified boom model"}
        return

    # ---- Eq 18 re-check and re-tune
    note("recheck")
    rc = recheck.recheck(cfg, row, opts)
    row["recheck"] = rc
    _stage(times, "recheck", t0)


VALIDATION_FRACTION = 1.0 / 3.0
"""The last third of the usable samples validates; the first two thirds estimate."""


def uncertainty_model_residuals(data: embedding.EmbeddingData) -> Any:
    """The rows' errors once the nominal Laguerre model (Eq 24) *and* the embedding's
    undermodelling FIR (``Psi eta``) are fitted by least squares (deg/s)."""
    x = np.hstack([data.phi, data.psi])
    theta, *_ = np.linalg.lstsq(x, data.y, rcond=None)
    return np.asarray(data.y - x @ theta, dtype=float)


def uncertainty_model_residual_tests(
    e: Any,
    u_runs: list[Any],
    m: int,
    rate_hz: float,
    nominal_tests: dict[str, Any],
) -> arxmod.ResidualTests:
    """Residual tests of the model the robust design relies on: the nominal Laguerre model
    plus the embedding's undermodelling FIR (Eq 24 plus ``Psi eta``, both fitted by least
    squares on the embedding's rows), over the lags of the nominal model's tests.

    Its independence of the input says whether the nominal model plus Delta explain how the
    current moves the boom; that, not the whiteness of the ARX(2,1) residuals, decides whether
    the bound can be trusted. Its whiteness says whether the noise is white (coloured noise:
    the bound's noise term and the standard errors are the HAC ones, and the
    cross-correlation band is Bartlett's). ``e``: :func:`uncertainty_model_residuals`.
    """
    # The rows of embedding.build: each run longer than 2 m, its first m rows dropped.
    uu = np.concatenate([r[m:] for r in u_runs if r.size > 2 * m])
    max_lag = int(nominal_tests.get("max_lag", 25))
    reason = str(nominal_tests.get("lag_reason", ""))
    return arxmod.correlation_tests(e, uu, rate_hz, max_lag, reason)


def split_estimation_validation(mask: Any) -> tuple[Any, Any]:
    """``(estimation, validation)`` masks: the first 2/3 and the last 1/3 of the usable
    samples (in time order, as MATLAB users split with ``z(1:2N/3)`` / ``z(2N/3+1:end)``)."""
    m = np.asarray(mask, dtype=bool)
    idx = np.nonzero(m)[0]
    cut = idx[int(len(idx) * (1.0 - VALIDATION_FRACTION))] if len(idx) else 0
    est = m.copy()
    est[cut:] = False
    val = m.copy()
    val[:cut] = False
    return est, val


FIT_TIE_PERCENT = 0.5
"""Validation fits closer than this (percentage points) to LS's are a tie, resolved to LS
(unless LS and IV disagree, the sign of output-error noise that biases LS)."""

_ESTIMATOR_ERRORS = (NotIdentifiableError, np.linalg.LinAlgError, ValueError, FloatingPointError)


def _boom(
    rec: Recording,
    cfg: GatewayConfig,
    opts: AnalysisOptions,
    row: dict[str, Any],
    arrays: dict[str, Any],
    nominal: Any,
) -> tuple[arxmod.ArxEstimate | None, Any, Any, Any]:
    """The boom model section of :func:`_analyze`: data (:func:`boom.boom_data`), LS, IV and OE
    on the estimation part, each judged by its simulation fit on the validation part, the best
    stable one refitted on all usable samples; a failing or unstable estimator is reported and
    the others go on. Fills ``row["arx"]`` and ``arrays``; returns ``(chosen or None, y, u,
    mask)``.

    Raises:
        NotIdentifiableError: no excitation (constant input, collinear regressors, too few
            samples): the only reason the boom model is not identifiable.
    """
    rate = float(cfg.plant.arx.sample_rate_hz)
    data = boom.boom_data(rec, cfg, rate)
    y, u, mask = data.y, data.u, data.mask
    arrays["ident"] = data.grid
    arrays["ident_mask"] = mask
    ls_all = arxmod.arx_ls(y, u, mask, rate)  # raises NotIdentifiableError: no excitation
    est_mask, val_mask = split_estimation_validation(mask)
    estimates: dict[str, arxmod.ArxEstimate] = {}
    failures: dict[str, str] = {}

    def attempt(name: str, make: Callable[[], arxmod.ArxEstimate]) -> arxmod.ArxEstimate | None:
        try:
            est = make()
        except _ESTIMATOR_ERRORS as e:
            failures[name] = str(e)
            return None
        if not np.all(np.isfinite(est.theta)):
            failures[name] = "the estimate is not finite"
            return None
        estimates[name] = est
        if not est.stable:
            failures[name] = f"unstable (poles {np.round(est.poles(), 4).tolist()})"
        return est

    ls_e = attempt("ls", lambda: arxmod.arx_ls(y, u, est_mask, rate))
    iv_e = attempt("iv", lambda: arxmod.arx_iv(y, u, est_mask, rate))
    start = next((e for e in (iv_e, ls_e) if e is not None and e.stable), None)
    if start is not None:
        attempt("oe", lambda: arxmod.arx_oe(y, u, est_mask, rate, start))
    else:
        failures["oe"] = "no stable LS or IV estimate to start the output-error fit from"
    # The native-rate fit (no identification grid in it), where the file has faster samples.
    nd_all = nd_est = nd_val = None
    fine_hz = None if data.sampling == "rows" else native.native_rate_hz(rec, rate)
    if fine_hz is not None:
        try:
            nd_all = native.native_data(rec, fine_hz)
            t_val = float(data.grid.time_s[np.nonzero(val_mask)[0][0]])
            nd_est = native.restrict(nd_all, nd_all.grid.time_s < t_val)
            nd_val = native.restrict(nd_all, nd_all.grid.time_s >= t_val)
        except (NotIdentifiableError, IndexError) as e:
            failures["native"] = f"no native-rate data: {e}"
            nd_all = nd_est = nd_val = None
    if nd_est is not None:
        first = next((e for e in (start, ls_e) if e is not None and e.stable), None)
        theta0 = (
            first.theta if first is not None else np.array([nominal.a1, nominal.a0, nominal.b0])
        )
        fit_est = nd_est
        attempt("native", lambda: native.fit_native(fit_est, rate, theta0))
    validation: dict[str, dict[str, float]] = {}
    for name, est in estimates.items():
        if not est.stable:
            continue
        validation[name] = {
            "estimation_simulation_fit_percent": arxmod.fit_percent(
                np.where(est_mask, y, np.nan), arxmod.simulate(est.theta, y, u, est_mask)
            ),
            "validation_simulation_fit_percent": arxmod.fit_percent(
                np.where(val_mask, y, np.nan), arxmod.simulate(est.theta, y, u, val_mask)
            ),
            "validation_one_step_fit_percent": arxmod.fit_percent(
                np.where(val_mask, y, np.nan), arxmod.one_step(est, y, u, val_mask)
            ),
        }
        if nd_val is not None:
            validation[name]["validation_native_simulation_fit_percent"] = native.fine_fit_percent(
                est.theta, rate, nd_val, nd_val.mask
            )
    # With native-rate data every candidate is judged there (the judge no grid moves).
    judge_key = (
        "validation_native_simulation_fit_percent"
        if nd_val is not None
        else "validation_simulation_fit_percent"
    )
    iv_est = estimates.get("iv")
    bias: dict[str, Any] = (
        arxmod.oe_bias_check(estimates["ls"], iv_est)
        if "ls" in estimates and iv_est is not None
        else {"suspected": False, "reason": "IV failed: no LS/IV comparison"}
    )
    ranked = sorted(
        (n for n, v in validation.items() if math.isfinite(v[judge_key])),
        key=lambda n: -validation[n][judge_key],
    )
    chosen_name = ranked[0] if ranked else None
    if chosen_name is None and "ls" in validation:
        chosen_name = "ls"  # stable, but the validation part has no variation to judge by
    if (
        chosen_name not in (None, "ls")
        and "ls" in validation
        and not bias.get("suspected", False)
        and chosen_name != "native"
        and validation[chosen_name][judge_key] - validation["ls"][judge_key] < FIT_TIE_PERCENT
    ):
        chosen_name = "ls"  # a tie: the simplest estimator, consistent under equation error
    chosen: arxmod.ArxEstimate | None = None
    if chosen_name is not None:
        pick = chosen_name

        def refit() -> arxmod.ArxEstimate:
            if pick == "ls":
                return ls_all
            if pick == "iv":
                return arxmod.arx_iv(y, u, mask, rate)
            if pick == "native" and nd_all is not None:
                return native.fit_native(nd_all, rate, estimates[pick].theta)
            return arxmod.arx_oe(y, u, mask, rate, estimates[pick])

        try:
            chosen = refit()
        except _ESTIMATOR_ERRORS as e:
            failures[f"{chosen_name}_all_data"] = str(e)
        if chosen is None or not chosen.stable:
            if chosen is not None:
                failures[f"{chosen_name}_all_data"] = "unstable on all the data"
            chosen = estimates[chosen_name]  # the estimation-part fit, which validated
    rls1 = arxmod.arx_rls(y, u, mask, rate, 1.0)
    rlsf = arxmod.arx_rls(y, u, mask, rate, opts.forgetting)
    fits: dict[str, dict[str, float]] = {}
    for name, est in {**estimates, "ls_all_data": ls_all}.items():
        fits[name] = {
            "one_step_fit_percent": arxmod.fit_percent(y, arxmod.one_step(est, y, u, mask)),
            "simulation_fit_percent": arxmod.fit_percent(y, arxmod.simulate(est.theta, y, u, mask))
            if est.stable
            else math.nan,
        }
    d = row.get("delay", {})
    delay_s = float(d.get("delay_s", cfg.plant.delay_s))
    period_s = arxmod.excitation_period_s(u, mask, rate)
    n_rows = int(arxmod.rows_mask(mask).sum())
    max_lag, why = arxmod.residual_lags(rate, n_rows, delay_s=delay_s, period_s=period_s)
    judged = chosen if chosen is not None else ls_all
    resid = arxmod.residual_tests(judged, y, u, mask, max_lag, lag_reason=why)
    struct = structure.search(y, u, est_mask, val_mask)
    freq: dict[str, Any]
    try:
        fr = spectral.etfe(y, u, mask, rate)
        g_model = spectral.arx_frequency_response(judged.theta, rate, fr.freq_hz)
        freq = {"status": "ok", **fr.as_dict(g_model)}
        arrays["frequency_response"] = fr
    except NotIdentifiableError as e:
        freq = {"status": "not_computed", "reason": str(e)}
    warnings: list[str] = []
    if chosen is None:
        warnings.append(
            "every estimator failed or is unstable: "
            + "; ".join(f"{k.upper()}: {v}" for k, v in failures.items())
        )
    if struct.get("warning"):
        warnings.append(str(struct["warning"]))
    if not resid.white or not resid.independent:
        warnings.append(
            f"the residual tests fail over {max_lag} lags ({why}): white {resid.white}, "
            f"independent of the input {resid.independent}"
        )
    arx_row: dict[str, Any] = judged.as_dict() if chosen is not None else {}
    arx_row.update(
        {
            "chosen": chosen_name,
            "chosen_by": (
                "validation simulation fit at the native rate "
                f"({fine_hz:g} Hz) among the stable estimators"
                if nd_val is not None
                else "validation simulation fit among the stable estimators"
            ),
            "input": data.as_dict(),
            "estimates": {k: v.as_dict() for k, v in estimates.items()},
            "estimator_failures": failures,
            "ls_all_data": ls_all.as_dict(),
            "validation": {
                "split": "first 2/3 of the usable samples estimate, the last 1/3 validates",
                "estimation_samples": int(est_mask.sum()),
                "validation_samples": int(val_mask.sum()),
                "fits": validation,
            },
            "fits": fits,
            "one_step_fit_percent": arxmod.fit_percent(y, arxmod.one_step(judged, y, u, mask))
            if chosen is not None
            else math.nan,
            "simulation_fit_percent": arxmod.fit_percent(
                y, arxmod.simulate(chosen.theta, y, u, mask)
            )
            if chosen is not None
            else math.nan,
            "rls_forgetting_1": rls1.estimate.as_dict(),
            "rls_forgetting": {
                **rlsf.estimate.as_dict(),
                "forgetting": opts.forgetting,
                "a1_range": [float(rlsf.history[:, 0].min()), float(rlsf.history[:, 0].max())],
            },
            "ls_rls_max_abs_difference": float(np.max(np.abs(ls_all.theta - rls1.estimate.theta))),
            "output_error_check": bias,
            "residual_tests": resid.as_dict(),
            "structure": struct,
            "frequency_response": freq,
            "continuous": chosen.continuous()
            if chosen is not None
            else {"available": False, "reason": "no stable model"},
            "nominal": {"a1": nominal.a1, "a0": nominal.a0, "b0": nominal.b0},
            "usable_samples": int(mask.sum()),
            "warnings": warnings,
        }
    )
    row["arx"] = arx_row
    row["warnings"].extend(warnings)
    arrays["arx"] = {
        "chosen": judged,
        "ls": ls_all,
        "rls": rlsf,
        "resid": resid,
        "y": y,
        "u": u,
        "data": data,
    }
    return chosen, y, u, mask


__all__ = [
    "AnalysisOptions",
    "analyze_file",
    "identification_mask",
    "identify_boom",
    "split_estimation_validation",
    "uncertainty_model_residual_tests",
    "uncertainty_model_residuals",
]
