"""Eq 18 re-check of the controller in use against the uncertainty found from data, re-tune,
and the proposed config. Uses :mod:`gateway.control.design` (Eq 18, the loop algebra, the
tuner); it writes no second one.

Units: omega in rad/s, delays in s, gains as in the config.

Uncertainty. For a nominal (model ``G_o``, output gain ``k``, lag ``L``, delay ``T_o``) and the
data (``G_*`` within the additive bound ``b(omega)`` of ``G_o``, gain ratio ``K`` measured /
nominal, lags ``L_*``, delay ``T_*`` anywhere in the estimated interval ``[T_lo, T_hi]``)::

    1 + Delta = (1 + Delta_G) R e^{-j omega dT},   R = K L_* / L,   |Delta_G| <= b / |G_o|

    |Delta| <= sup_{dT in [T_lo - T_o, T_hi - T_o]} |R e^{-j omega dT} - 1| + |R| b / |G_o|

The supremum over the *whole* interval is exact: ``|R e^{-j phi} - 1|`` is largest (``|R|+1``)
at ``phi = arg R + pi (mod 2 pi)``; if the interval of ``phi = omega dT`` contains such a
point that is the value, else the larger end.

Step responses: the linear Smith predictor (Eq 14: ``y_fb = q + P_o u - L z^-d P_o u``, the PID
of :mod:`gateway.control.pid` without limits) around the *identified* plant, for the old
(config model, config gains) and the new (identified model, tuned gains) designs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from gateway.control import design
from gateway.control.model import NominalModel
from gateway.control.pid import PidGains, PidParams
from gateway.errors import ControlError

if TYPE_CHECKING:
    from gateway.analysis.pipeline import AnalysisOptions
    from gateway.config import GatewayConfig

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

THETA_OP_DEG = 45.0
"""Linearisation angle of the design (the tuner's default), deg."""


def frequency_grid(cfg: GatewayConfig, ident_rate_hz: float, n: int = 300) -> FloatArray:
    """The design grid of the loop (``design.design_frequencies``) below the identification
    Nyquist frequency (rad/s)."""
    w = design.design_frequencies(cfg.loop.rate_hz, n)
    return np.asarray(w[w < 0.999 * math.pi * ident_rate_hz], dtype=float)


def arx_response(
    a1: float, a0: float, b0: float, rate_hz: float, omega: FloatArray
) -> ComplexArray:
    """``b0 q / (1 + a1 q + a0 q^2)`` at ``q = e^{-j omega h}``."""
    q = np.exp(-1j * np.asarray(omega, dtype=float) / rate_hz)
    return np.asarray(b0 * q / (1.0 + a1 * q + a0 * q * q), dtype=np.complex128)


def lag_response(taus_s: tuple[float, ...], omega: FloatArray) -> ComplexArray:
    """``prod 1/(tau s + 1)`` at ``s = j omega``."""
    s = 1j * np.asarray(omega, dtype=float)
    out = np.ones(s.shape, dtype=np.complex128)
    for tau in taus_s:
        out = out / (tau * s + 1.0)
    return out


def sup_delay_term(r: ComplexArray, omega: FloatArray, dt_lo: float, dt_hi: float) -> FloatArray:
    """``sup_{dT in [dt_lo, dt_hi]} |r e^{-j omega dT} - 1|`` per frequency, exactly."""
    w = np.asarray(omega, dtype=float)
    r = np.asarray(r, dtype=np.complex128)
    lo, hi = min(dt_lo, dt_hi), max(dt_lo, dt_hi)
    ends = np.maximum(
        np.abs(r * np.exp(-1j * w * lo) - 1.0), np.abs(r * np.exp(-1j * w * hi) - 1.0)
    )
    # phi = omega dT in [w lo, w hi]; worst phi* = arg(r) - pi ... (e^{-j phi}) : r e^{-j phi}
    # = -|r| when phi = arg(r) + pi (mod 2 pi).
    target = np.angle(r) + math.pi
    p_lo, p_hi = w * lo, w * hi
    k = np.ceil((p_lo - target) / (2 * math.pi))
    hit = target + 2 * math.pi * k <= p_hi + 1e-15
    return np.asarray(np.where(hit, np.abs(r) + 1.0, ends), dtype=float)


def delta_bound(
    omega: FloatArray,
    additive_over_g: FloatArray,
    gain_ratio: float,
    lag_true_s: tuple[float, ...],
    lag_nominal_s: float,
    dt_interval_s: tuple[float, float],
) -> FloatArray:
    """|Delta| bound per frequency (see the module doc)."""
    r = gain_ratio * lag_response(lag_true_s, omega) / lag_response((lag_nominal_s,), omega)
    return np.asarray(
        sup_delay_term(r, omega, *dt_interval_s) + np.abs(r) * additive_over_g, dtype=float
    )


# ----------------------------------------------------------------------------- Smith loop


def _discrete_lag(tau_s: float, h: float) -> tuple[float, float]:
    if tau_s <= 0:
        return 0.0, 1.0
    a = math.exp(-h / tau_s)
    return a, 1.0 - a


def smith_step(
    params: PidParams,
    plant: NominalModel,
    plant_gain: float,
    plant_lags_s: tuple[float, ...],
    plant_delay_s: float,
    model: NominalModel,
    model_lag_s: float,
    step_t_h: float = 500.0,
    horizon_s: float = 120.0,
) -> dict[str, Any]:
    """Linear Smith-predictor response to a set-point step of ``step_t_h`` (t/h).

    ``plant``: the true boom model; ``plant_gain`` its output gain (t/h per deg/s);
    ``plant_lags_s`` / ``plant_delay_s`` its lags and delay (s). ``model``/``model_lag_s``:
    the predictor's nominal (its own output gain at 45 deg and delay). Returns the time
    series and 2 % settling time (s, inf if never), overshoot (fraction), rise 10-90 % (s),
    peak current (mA) and whether the response stays bounded.
    """
    h = params.period_s
    n = round(horizon_s / h) + 1
    dp = plant.discretise(1.0 / h)
    dm = model.discretise(1.0 / h)
    km = model.output_gain(THETA_OP_DEG)
    d_p = round(plant_delay_s / h)
    d_m = round(model.delay_s / h)
    lp = [_discrete_lag(t, h) for t in plant_lags_s]
    lm = _discrete_lag(model_lag_s, h)
    cy, cr, cden = design.pid_polynomials(params)
    xp = np.zeros(dp.order)
    xm = np.zeros(dm.order)
    ap, bp, cp = np.array(dp.A), np.array(dp.B), np.array(dp.C)
    am, bm, cm = np.array(dm.A), np.array(dm.B), np.array(dm.C)
    wheel = np.zeros(n + d_p + 2)
    pred = np.zeros(n + d_m + 2)
    lag_state = [0.0] * len(lp)
    lag_m = 0.0
    u_hist = np.zeros(len(cden))
    e_hist_y = np.zeros(len(cy))
    e_hist_r = np.zeros(len(cr))
    y = np.zeros(n)
    u_out = np.zeros(n)
    r = step_t_h
    for k in range(n):
        # plant output this tick (strictly proper boom; delay then lags)
        omega = float(cp @ xp)
        wheel[k] = plant_gain * omega
        v = wheel[k - d_p] if k - d_p >= 0 else 0.0
        for i, (a, b) in enumerate(lp):
            lag_state[i] = a * lag_state[i] + b * v
            v = lag_state[i]
        y[k] = v
        # predictor
        yo = km * float(cm @ xm)
        pred[k] = yo
        pd = pred[k - d_m] if k - d_m >= 0 else 0.0
        a, b = lm
        lag_m = a * lag_m + b * pd
        fb = y[k] + yo - lag_m
        # PID: cden(q) u = cr(q) r - cy(q) fb
        e_hist_y = np.roll(e_hist_y, 1)
        e_hist_y[0] = fb
        e_hist_r = np.roll(e_hist_r, 1)
        e_hist_r[0] = r
        acc = float(cr @ e_hist_r - cy @ e_hist_y)
        acc -= float(cden[1:] @ u_hist[: len(cden) - 1])
        uk = acc / cden[0]
        u_hist = np.roll(u_hist, 1)
        u_hist[0] = uk
        u_out[k] = uk
        if not (math.isfinite(uk) and abs(uk) < 1e9):
            break
        xp = ap @ xp + bp * uk
        xm = am @ xm + bm * uk
    t = np.arange(n) * h
    bounded = bool(np.all(np.isfinite(y)) and np.max(np.abs(y)) < 1e3 * abs(step_t_h))
    yn = y / step_t_h
    overshoot = max(0.0, float(np.max(yn)) - 1.0) if bounded else math.inf
    outside = np.nonzero(np.abs(yn - 1.0) > 0.02)[0]
    if not bounded or (outside.size and outside[-1] == n - 1):
        settling = math.inf
    else:
        settling = float(t[outside[-1] + 1]) if outside.size else 0.0
    a10 = np.nonzero(yn >= 0.1)[0]
    a90 = np.nonzero(yn >= 0.9)[0]
    rise = float(t[a90[0]] - t[a10[0]]) if a10.size and a90.size else math.inf
    return {
        "time_s": t,
        "rate_t_h": y,
        "current_ma": u_out,
        "settling_2pct_s": settling,
        "overshoot_percent": 100.0 * overshoot,
        "rise_10_90_s": rise,
        "peak_current_ma": float(np.max(np.abs(u_out))) if bounded else math.inf,
        "bounded": bounded,
        "step_t_h": step_t_h,
    }


# ----------------------------------------------------------------------------- re-check


def _jsonable_check(check: design.RobustCheck) -> dict[str, Any]:
    return {
        "omega_rad_s": [float(v) for v in check.omega_rad_s],
        "t_mag": [float(v) for v in check.t_mag],
        "delta_mag": [float(v) for v in check.delta_mag],
        "one_over_delta": [float(1.0 / v) if v > 0 else None for v in check.delta_mag],
        "t_delta": [float(v) for v in check.t_delta],
        "margin": [float(v) if math.isfinite(v) else None for v in check.slack],
        "worst_t_delta": check.worst,
        "worst_at_rad_s": check.omega_worst_rad_s,
        "satisfied": check.satisfied,
    }


def identified_model(cfg: GatewayConfig, row: dict[str, Any]) -> NominalModel:
    """The config's model with the identified ARX, delay and output-gain product."""
    nominal = NominalModel.from_config(cfg)
    a = row["arx"]
    dens = nominal.density_t_m3
    g = row.get("gain", {})
    if "ratio_measured_to_nominal" in g:
        dens *= float(g["ratio_measured_to_nominal"])
    d = row.get("delay", {})
    return NominalModel(
        a1=float(a["a1"]),
        a0=float(a["a0"]),
        b0=float(a["b0"]),
        sample_rate_hz=float(a["sample_rate_hz"]),
        boom_length_m=nominal.boom_length_m,
        advance_m=nominal.advance_m,
        bench_height_m=nominal.bench_height_m,
        density_t_m3=dens,
        delay_s=float(d.get("delay_s", nominal.delay_s)),
    )


def delta_for(
    cfg: GatewayConfig, row: dict[str, Any], which: str, omega: FloatArray
) -> tuple[FloatArray, tuple[float, float]]:
    """|Delta| on ``omega`` for the nominal ``which`` = ``config`` or ``identified``, and the
    delay-mismatch interval (s) it covers."""
    db = row["delta_bound"]
    w0 = np.asarray(db["omega_rad_s"], dtype=float)
    add = np.interp(np.log(omega), np.log(w0), np.asarray(db[f"delta_{which}"], dtype=float))
    d = row.get("delay", {})
    if "delay_interval_s" in d:
        lo, hi = (float(v) for v in d["delay_interval_s"])
        lags = tuple(float(v) for v in d["lag_time_constants_s"])
        ratio = float(d.get("gain_ratio", 1.0))
    else:
        lo = hi = cfg.plant.delay_s
        lags = (cfg.plant.measurement_lag_s,)
        ratio = 1.0
    if which == "config":
        t_nom, lag_nom = cfg.plant.delay_s, cfg.plant.measurement_lag_s
    else:
        t_nom = float(d.get("delay_s", cfg.plant.delay_s))
        lag_nom = float(sum(lags))
        g = row.get("gain", {})
        if "ratio_measured_to_nominal" in g:
            ratio = ratio / float(g["ratio_measured_to_nominal"])
    dt = (lo - t_nom, hi - t_nom)
    return delta_bound(omega, add, ratio, lags, lag_nom, dt), dt


def _sig_down(x: float, digits: int = 4) -> float:
    if x <= 0.0:
        return 0.0
    scale = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    return float(f"{math.floor(x / scale * (1 + 1e-12)) * scale:.{digits}g}")


def recheck(cfg: GatewayConfig, row: dict[str, Any], opts: AnalysisOptions) -> dict[str, Any]:
    """Eq 18 for the controller in use, the re-tune, old/new step responses (see module doc)."""
    params = PidParams.from_config(cfg)
    model_cfg = NominalModel.from_config(cfg)
    w = design.design_frequencies(cfg.loop.rate_hz)
    w = w[w < float(np.max(row["delta_bound"]["omega_rad_s"])) * 1.0000001]
    delta_old, dt_old = delta_for(cfg, row, "config", w)
    loop_old = design.nominal_loop(params, model_cfg, THETA_OP_DEG)
    check_old = design.robust_check(loop_old.complementary_sensitivity(w), delta_old, w)
    out: dict[str, Any] = {
        "theta_op_deg": THETA_OP_DEG,
        "old": {
            "gains": {
                "kp_ma_per_t_h": params.gains.kp_ma_per_t_h,
                "ki_ma_per_t_h_s": params.gains.ki_ma_per_t_h_s,
                "kd_ma_s_per_t_h": params.gains.kd_ma_s_per_t_h,
                "derivative_filter_s": params.gains.derivative_filter_s,
            },
            "delay_mismatch_interval_s": list(dt_old),
            "eq18": _jsonable_check(check_old),
        },
    }
    model_new = identified_model(cfg, row)
    d = row.get("delay", {})
    lags = tuple(float(v) for v in d.get("lag_time_constants_s", [cfg.plant.measurement_lag_s]))
    plant_gain = model_new.output_gain(THETA_OP_DEG)
    out["old"]["step_on_identified"] = _step_summary(
        smith_step(
            params,
            model_new,
            plant_gain,
            lags,
            model_new.delay_s,
            model_cfg,
            cfg.plant.measurement_lag_s,
        )
    )
    if not opts.retune:
        return out
    delta_new, dt_new = delta_for(cfg, row, "identified", w)

    def unc(grid: FloatArray) -> FloatArray:
        return np.asarray(np.interp(np.log(grid), np.log(w), delta_new), dtype=float)

    try:
        res = design.tune(
            model_new,
            params,
            theta_op_deg=THETA_OP_DEG,
            margin=cfg.controller.design_margin,
            delay_mismatch_s=max(abs(dt_new[0]), abs(dt_new[1])),
            seed=opts.seed,
            maxiter=opts.tune_maxiter,
            uncertainty=unc,
        )
    except ControlError as e:
        out["new"] = {"status": "failed", "reason": str(e)}
        return out
    g = res.gains
    rounded = PidParams(
        gains=PidGains(
            kp_ma_per_t_h=_sig_down(g.kp_ma_per_t_h),
            ki_ma_per_t_h_s=_sig_down(g.ki_ma_per_t_h_s),
            kd_ma_s_per_t_h=_sig_down(g.kd_ma_s_per_t_h),
            derivative_filter_s=float(f"{g.derivative_filter_s:.4g}"),
        ),
        period_s=params.period_s,
        setpoint_weight=params.setpoint_weight,
        antiwindup_tracking_s=float(f"{res.recommended_tracking_s:.4g}"),
        setpoint_ramp_t_h_s=params.setpoint_ramp_t_h_s,
        current_limit_ma=params.current_limit_ma,
        current_slew_ma_s=params.current_slew_ma_s,
    )
    loop_new = design.nominal_loop(rounded, model_new, THETA_OP_DEG)
    check_new = design.robust_check(loop_new.complementary_sensitivity(w), delta_new, w)
    lag_new = float(sum(lags))
    out["new"] = {
        "status": "ok",
        "gains": {
            "kp_ma_per_t_h": rounded.gains.kp_ma_per_t_h,
            "ki_ma_per_t_h_s": rounded.gains.ki_ma_per_t_h_s,
            "kd_ma_s_per_t_h": rounded.gains.kd_ma_s_per_t_h,
            "derivative_filter_s": rounded.gains.derivative_filter_s,
            "antiwindup_tracking_s": rounded.antiwindup_tracking_s,
        },
        "model": {
            "a1": model_new.a1,
            "a0": model_new.a0,
            "b0": model_new.b0,
            "sample_rate_hz": model_new.sample_rate_hz,
            "delay_s": model_new.delay_s,
            "measurement_lag_s": lag_new,
            "density_t_m3": model_new.density_t_m3,
        },
        "delay_mismatch_interval_s": list(dt_new),
        "design_margin": cfg.controller.design_margin,
        "eq18": _jsonable_check(check_new),
        "step_on_identified": _step_summary(
            smith_step(rounded, model_new, plant_gain, lags, model_new.delay_s, model_new, lag_new)
        ),
    }
    return out


def _step_summary(s: dict[str, Any]) -> dict[str, Any]:
    keep = ("settling_2pct_s", "overshoot_percent", "rise_10_90_s", "peak_current_ma")
    out: dict[str, Any] = {k: (s[k] if math.isfinite(s[k]) else None) for k in keep}
    out["bounded"] = s["bounded"]
    out["step_t_h"] = s["step_t_h"]
    stride = max(1, len(s["time_s"]) // 600)
    out["time_s"] = [float(v) for v in s["time_s"][::stride]]
    out["rate_t_h"] = [float(v) for v in s["rate_t_h"][::stride]]
    return out


def proposed_config(cfg: GatewayConfig, row: dict[str, Any]) -> dict[str, Any]:
    """The config in use with the new model, delay, lag, density and gains (a plain dict).

    Raises:
        ControlError: the re-tune failed, so there is nothing to propose.
    """
    rc = row.get("recheck", {})
    new = rc.get("new")
    if not new or new.get("status") != "ok":
        reason = new.get("reason", "no re-tune") if new else "no re-tune"
        raise ControlError(f"no proposal: {reason}")
    data = cfg.model_dump(mode="json")
    m, g = new["model"], new["gains"]
    data["plant"]["arx"].update(
        {
            "a1": _r(m["a1"]),
            "a0": _r(m["a0"]),
            "b0": _r(m["b0"]),
            "sample_rate_hz": m["sample_rate_hz"],
        }
    )
    data["plant"]["delay_s"] = _r(m["delay_s"])
    data["plant"]["measurement_lag_s"] = _r(m["measurement_lag_s"])
    data["plant"]["density_t_m3"] = _r(m["density_t_m3"])
    for k, v in g.items():
        data["controller"][k] = v
    lo, hi = new["delay_mismatch_interval_s"]
    data["controller"]["design_delay_mismatch_s"] = _r(max(abs(lo), abs(hi)))
    return data


def _r(x: float) -> float:
    return float(f"{x:.5g}")


def config_diff(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """``path: old -> new`` for every changed leaf (readable diff)."""
    lines: list[str] = []
    for k in new:
        key = f"{prefix}{k}"
        a, b = old.get(k), new[k]
        if isinstance(a, dict) and isinstance(b, dict):
            lines.extend(config_diff(a, b, key + "."))
        elif a != b:
            lines.append(f"{key}: {a} -> {b}")
    return lines


def delta_from_result(
    result: dict[str, Any], cfg: GatewayConfig
) -> Callable[[FloatArray], FloatArray]:
    """|Delta| on any grid from a ``result.json`` (its pooled row, else its first ok file)
    for the nominal of ``cfg`` (``tune --delta-from``).

    Raises:
        ControlError: the result holds no usable bound.
    """
    rows = [result.get("pooled"), *list(result.get("files", []))]
    row = next((r for r in rows if r and r.get("status") == "ok" and "delta_bound" in r), None)
    if row is None:
        raise ControlError("result.json holds no file with a delta bound")

    def f(w: FloatArray) -> FloatArray:
        top = float(np.max(row["delta_bound"]["omega_rad_s"]))
        inside = np.minimum(np.asarray(w, dtype=float), top)
        return delta_for(cfg, row, "config", inside)[0]

    return f


__all__ = [
    "arx_response",
    "config_diff",
    "delta_bound",
    "delta_for",
    "delta_from_result",
    "frequency_grid",
    "identified_model",
    "lag_response",
    "proposed_config",
    "recheck",
    "smith_step",
    "sup_delay_term",
]
