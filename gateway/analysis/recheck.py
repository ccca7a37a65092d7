"""Eq 18 re-check of the controller in use against the uncertainty in force and the one found
from data, a re-tune that is never less robust, the closed loop of the controller that runs,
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

Three uncertainties, each around the nominal of the design it checks (the config's for the
old gains, the identified one for the new):

* **in force**: Eq 32 (``1 + Delta = e^{-j omega dT} (1 + Delta_G32) L_*/L``) for every delay
  mismatch in ``+-controller.design_delay_mismatch_s`` and the splits of the nominal lag
  (``design.default_true_lags``): what ``tune`` designs and checks against
  (``design.robust_check_pid``);
* **data**: the bound above with the data's delay interval, lags, gain ratio and
  stochastic-embedding bound;
* **wider**: every delay mismatch in ``+-D``, the smallest symmetric interval that holds both
  (:func:`wider_interval`), every lag case of both,
  and at each frequency the larger of the Eq 32 and the data's bound
  (:func:`wider_uncertainty`).

The re-tune designs over the wider one with ``margin = min(design_margin, old gains' max|T_o
Delta| in force)``, so it is never less robust than the config in force; its design delay
mismatch is the wider interval's half-width, never below the one in force. Every check is
the linear Eq 18 of the *fixed* part (Smith predictor with fixed gain and delay, no limits),
reported as ``eq18_fixed_linear_part`` (``in_force``, ``data``, ``wider``) for the old and the
new gains side by side (``side_by_side``); ``eq18`` keeps the data-bound check with its curves.

The controller that runs (adaptation, distance-based line, limits) is checked in closed loop
on the identified plant (:mod:`gateway.analysis.closedloop_check`) for a set-point step, at the
identified delay and the ends of the wider delay interval, for the old and the new gains
(``closed_loop``; ``step_on_identified`` is its run at the identified delay).
:func:`smith_step` (the linear Smith-predictor step) is kept for comparison.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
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


def sup_delay_term_arg(
    r: ComplexArray, omega: FloatArray, dt_lo: float, dt_hi: float
) -> tuple[FloatArray, FloatArray]:
    """:func:`sup_delay_term` and the delay mismatch (s) where the supremum is reached."""
    w = np.asarray(omega, dtype=float)
    r = np.asarray(r, dtype=np.complex128)
    lo, hi = min(dt_lo, dt_hi), max(dt_lo, dt_hi)
    v_lo = np.abs(r * np.exp(-1j * w * lo) - 1.0)
    v_hi = np.abs(r * np.exp(-1j * w * hi) - 1.0)
    target = np.angle(r) + math.pi
    k = np.ceil((w * lo - target) / (2 * math.pi))
    phi = target + 2 * math.pi * k
    hit = phi <= w * hi + 1e-15
    with np.errstate(divide="ignore", invalid="ignore"):
        dt_hit = np.where(w > 0, phi / np.where(w > 0, w, 1.0), lo)
    value = np.where(hit, np.abs(r) + 1.0, np.maximum(v_lo, v_hi))
    dt = np.where(hit, dt_hit, np.where(v_hi >= v_lo, hi, lo))
    return np.asarray(value, dtype=float), np.asarray(dt, dtype=float)


@dataclass(frozen=True, eq=False)
class Uncertainty:
    """A set of true plants around one nominal, as |Delta| per frequency.

    ``delta_mag`` (dimensionless) on ``omega_rad_s`` (rad/s); ``delay_s`` the delay mismatch
    (true minus nominal, s) and ``true_lags_s`` the lag structure (s) where each frequency's
    bound is reached; ``dt_interval_s`` the delay-mismatch interval covered (s).
    """

    omega_rad_s: FloatArray
    delta_mag: FloatArray
    delay_s: FloatArray
    true_lags_s: tuple[tuple[float, ...], ...]
    dt_interval_s: tuple[float, float]

    def check(self, t: ComplexArray) -> dict[str, Any]:
        """Eq 18 of the complementary sensitivity ``t`` (on this grid) against this bound."""
        c = design.robust_check(t, self.delta_mag, self.omega_rad_s)
        i = int(np.argmax(c.t_delta))
        return {
            "worst_t_delta": c.worst,
            "worst_at_rad_s": c.omega_worst_rad_s,
            "worst_at_delay_mismatch_s": float(self.delay_s[i]),
            "worst_at_true_lags_s": [float(v) for v in self.true_lags_s[i]],
            "satisfied": c.satisfied,
            "delay_mismatch_interval_s": list(self.dt_interval_s),
        }


def _lag_cases(
    nominal_lag_s: float, data_lags_s: tuple[float, ...] | None
) -> tuple[tuple[float, ...], ...]:
    cases = list(design.default_true_lags(nominal_lag_s))
    if data_lags_s is not None and tuple(data_lags_s) not in cases:
        cases.append(tuple(data_lags_s))
    return tuple(cases)


def wider_uncertainty(
    model: NominalModel,
    nominal_lag_s: float,
    omega: FloatArray,
    dt_interval_s: tuple[float, float],
    lag_cases_s: tuple[tuple[float, ...], ...],
    additive_over_g: FloatArray | None,
    gain_ratio: float,
) -> Uncertainty:
    """|Delta| around ``model`` (its lag ``nominal_lag_s``, s) for every delay mismatch in
    ``dt_interval_s`` (s) and every lag structure of ``lag_cases_s`` (s), the larger of the
    Eq 32 uncertainty in force (``(1 + Delta_G32) L_*/L``) and the data's (``R L_*/L`` with the
    gain ratio ``gain_ratio`` and the additive bound ``additive_over_g`` = b/|G_o| on
    ``omega``; None: no data bound). Each supremum over the delay interval is exact."""
    w = np.asarray(omega, dtype=float)
    one_plus = 1.0 + design.eq32_multiplicative_uncertainty(model, w)
    l_nom = lag_response((nominal_lag_s,) if nominal_lag_s > 0 else (), w)
    best = np.full(w.shape, -1.0)
    best_dt = np.zeros(w.shape)
    best_case = np.zeros(w.shape, dtype=int)
    lo, hi = dt_interval_s
    for i, case in enumerate(lag_cases_s):
        ratio = lag_response(case, w) / l_nom
        parts = [sup_delay_term_arg(one_plus * ratio, w, lo, hi)]
        if additive_over_g is not None:
            r = gain_ratio * ratio
            v, dt = sup_delay_term_arg(r, w, lo, hi)
            parts.append((v + np.abs(r) * additive_over_g, dt))
        for v, dt in parts:
            better = v > best
            best = np.where(better, v, best)
            best_dt = np.where(better, dt, best_dt)
            best_case = np.where(better, i, best_case)
    return Uncertainty(
        omega_rad_s=w,
        delta_mag=np.asarray(best, dtype=float),
        delay_s=np.asarray(best_dt, dtype=float),
        true_lags_s=tuple(lag_cases_s[int(i)] for i in best_case),
        dt_interval_s=(float(lo), float(hi)),
    )


def data_terms(cfg: GatewayConfig, row: dict[str, Any], which: str) -> dict[str, Any]:
    """What the data say about the plant, around the nominal ``which`` (``config`` or
    ``identified``): the true-delay interval (s, None without a delay estimate), the identified
    lags (s, None without), the gain ratio true/nominal and the nominal's delay and lag (s)."""
    d = row.get("delay", {})
    has = "delay_interval_s" in d
    lags = tuple(float(v) for v in d["lag_time_constants_s"]) if has else None
    ratio = float(d.get("gain_ratio", 1.0)) if has else 1.0
    if which == "config":
        t_nom, lag_nom = float(cfg.plant.delay_s), float(cfg.plant.measurement_lag_s)
    else:
        t_nom = float(d.get("delay_s", cfg.plant.delay_s))
        lag_nom = float(sum(lags)) if lags else float(cfg.plant.measurement_lag_s)
        g = row.get("gain", {})
        if "ratio_measured_to_nominal" in g:
            ratio = ratio / float(g["ratio_measured_to_nominal"])
    interval = tuple(float(v) for v in d["delay_interval_s"]) if has else None
    return {
        "true_delay_interval_s": interval,
        "lags_s": lags,
        "gain_ratio": ratio,
        "nominal_delay_s": t_nom,
        "nominal_lag_s": lag_nom,
    }


def wider_interval(
    force_mismatch_s: float, nominal_delay_s: float, true_interval_s: tuple[float, ...] | None
) -> tuple[float, float]:
    """The delay-mismatch interval ``(-D, D)`` (s) around ``nominal_delay_s`` that holds both
    the one in force (``+-force_mismatch_s``) and the data's true-delay interval (absolute, s).

    Symmetric, as ``controller.design_delay_mismatch_s`` is: the proposal's ``D`` is then the
    interval its gains were designed over, and the next re-check's "in force".
    """
    d = abs(force_mismatch_s)
    if true_interval_s is not None:
        d = max(
            d, abs(true_interval_s[0] - nominal_delay_s), abs(true_interval_s[1] - nominal_delay_s)
        )
    return -float(d), float(d)


def _gains_dict(p: PidParams) -> dict[str, float]:
    return {
        "kp_ma_per_t_h": p.gains.kp_ma_per_t_h,
        "ki_ma_per_t_h_s": p.gains.ki_ma_per_t_h_s,
        "kd_ma_s_per_t_h": p.gains.kd_ma_s_per_t_h,
        "derivative_filter_s": p.gains.derivative_filter_s,
    }


def _force_check(check: design.RobustCheck) -> dict[str, Any]:
    return {
        "worst_t_delta": check.worst,
        "worst_at_rad_s": check.omega_worst_rad_s,
        "worst_at_delay_mismatch_s": check.delay_worst_s,
        "worst_at_true_lags_s": [float(v) for v in check.true_lags_worst_s],
        "satisfied": check.satisfied,
        "delay_mismatch_interval_s": [-check.delay_mismatch_s, check.delay_mismatch_s],
    }


def _rounded(g: PidGains, digits: int, template: PidParams, tracking_s: float) -> PidParams:
    return replace(
        template,
        gains=PidGains(
            kp_ma_per_t_h=_sig_down(g.kp_ma_per_t_h, digits),
            ki_ma_per_t_h_s=_sig_down(g.ki_ma_per_t_h_s, digits),
            kd_ma_s_per_t_h=_sig_down(g.kd_ma_s_per_t_h, digits),
            derivative_filter_s=float(f"{g.derivative_filter_s:.{digits}g}"),
        ),
        antiwindup_tracking_s=float(f"{tracking_s:.4g}"),
    )


ROUNDING_DIGITS = (4, 5, 6)
"""Significant digits tried for the proposed gains (rounded down): the fewest that keep the
design's bounds."""


def _closed_loop_part(closed: dict[str, Any] | None) -> dict[str, Any]:
    """The closed-loop runs of one gain set and its run at the identified delay (the
    ``step_on_identified`` figures), or nothing when the recheck was not run."""
    if closed is None:
        return {}
    return {"closed_loop": closed, "step_on_identified": closed["identified_delay"]}


def recheck(cfg: GatewayConfig, row: dict[str, Any], opts: AnalysisOptions) -> dict[str, Any]:
    """Eq 18 of the fixed linear part for the controller in use and the re-tune over the
    uncertainty in force, the data's and the wider of the two; the controller that runs in
    closed loop on the identified plant (see the module doc)."""
    from gateway.analysis import closedloop_check as clc

    params = PidParams.from_config(cfg)
    model_cfg = NominalModel.from_config(cfg)
    margin = float(cfg.controller.design_margin)
    force_dt = float(cfg.controller.design_delay_mismatch_s)
    w_data = design.design_frequencies(cfg.loop.rate_hz)
    w_data = w_data[w_data < float(np.max(row["delta_bound"]["omega_rad_s"])) * 1.0000001]
    w = design.design_frequencies(cfg.loop.rate_hz, design.CHECK_POINTS)
    db = row["delta_bound"]
    w0 = np.asarray(db["omega_rad_s"], dtype=float)

    def additive(which: str, grid: FloatArray) -> FloatArray:
        top = np.minimum(grid, float(np.max(w0)))
        return np.asarray(
            np.interp(np.log(top), np.log(w0), np.asarray(db[f"delta_{which}"], dtype=float)),
            dtype=float,
        )

    def wider(which: str, model: NominalModel, grid: FloatArray) -> Uncertainty:
        t = data_terms(cfg, row, which)
        dt = wider_interval(force_dt, t["nominal_delay_s"], t["true_delay_interval_s"])
        cases = _lag_cases(t["nominal_lag_s"], t["lags_s"])
        return wider_uncertainty(
            model, t["nominal_lag_s"], grid, dt, cases, additive(which, grid), t["gain_ratio"]
        )

    terms_cfg = data_terms(cfg, row, "config")
    terms_new = data_terms(cfg, row, "identified")
    model_new = identified_model(cfg, row)
    lag_new = float(terms_new["nominal_lag_s"])
    dt_new = wider_interval(force_dt, model_new.delay_s, terms_new["true_delay_interval_s"])
    new_mismatch = max(abs(dt_new[0]), abs(dt_new[1]))

    # The plant the closed loops run on, at the identified delay and the wider interval's ends.
    plant_lags = terms_new["lags_s"] or (float(cfg.plant.measurement_lag_s),)
    spec = clc.PlantSpec(
        model=model_new,
        delay_s=model_new.delay_s,
        lags_s=tuple(plant_lags),
        belt_speed_m_s=float(cfg.plant.belt_speed_m_s),
        loadcell_rate_hz=clc.loadcell_rate_hz(
            row.get("_arrays", {}).get("recording"), _default_loadcell_rate_hz()
        ),
    )
    delays = [
        ("identified_delay", model_new.delay_s),
        ("delay_interval_low", model_new.delay_s + dt_new[0]),
        ("delay_interval_high", model_new.delay_s + dt_new[1]),
    ]

    delta_old_data, dt_old = delta_for(cfg, row, "config", w_data)
    loop_old = design.nominal_loop(params, model_cfg, THETA_OP_DEG)
    check_old_data = design.robust_check(
        loop_old.complementary_sensitivity(w_data), delta_old_data, w_data
    )
    old_force = design.robust_check_pid(
        params,
        model_cfg,
        THETA_OP_DEG,
        force_dt,
        measurement_lag_s=float(cfg.plant.measurement_lag_s),
    )
    unc_old = wider("config", model_cfg, w)
    old_wide = unc_old.check(loop_old.complementary_sensitivity(w))
    old_closed = (
        clc.closed_loop_set(
            cfg,
            clc.controller_for(cfg, model_cfg, float(cfg.plant.measurement_lag_s), params),
            spec,
            delays,
            THETA_OP_DEG,
        )
        if opts.closed_loop
        else None
    )
    out: dict[str, Any] = {
        "theta_op_deg": THETA_OP_DEG,
        "design_margin": margin,
        "uncertainty": {
            "in_force": {
                "design_delay_mismatch_s": force_dt,
                "lag_cases": "the splits of each nominal's lag (design.default_true_lags)",
                "delta_g": "Eq 32 (z^+k) around the nominal",
            },
            "data": {
                "true_delay_interval_s": terms_new["true_delay_interval_s"],
                "lag_time_constants_s": terms_new["lags_s"],
                "gain_ratio_to_config": terms_cfg["gain_ratio"],
                "delta_g": f"stochastic-embedding bound ({db.get('k_sigma', '?')} sigma)",
            },
            "wider": {
                "delay_mismatch_interval_s": list(dt_new),
                "design_delay_mismatch_s": new_mismatch,
                "lag_cases_s": [list(c) for c in _lag_cases(lag_new, terms_new["lags_s"])],
            },
            "note": (
                "wider = every delay mismatch in +-D, the smallest interval that holds "
                "+-design_delay_mismatch_s and the data's delay interval, every lag case of "
                "both, and the larger of Eq 32 "
                "and the data's bound at each frequency; each design is checked around its "
                "own nominal. eq18_fixed_linear_part is the linear Smith predictor with fixed "
                "gain and delay: the adaptation and limits are in closed_loop."
            ),
        },
        "old": {
            "gains": {
                **_gains_dict(params),
            },
            "delay_mismatch_interval_s": list(dt_old),
            "eq18": _jsonable_check(check_old_data),
            "eq18_fixed_linear_part": {
                "in_force": _force_check(old_force),
                "data": _short(check_old_data, dt_old),
                "wider": old_wide,
            },
        },
    }
    out["old"].update(_closed_loop_part(old_closed))
    if old_closed is None:
        out["closed_loop_skipped"] = True
    if not opts.retune:
        return out
    target = min(margin, old_force.worst)
    delta_new_data, dt_new_data = delta_for(cfg, row, "identified", w_data)
    try:
        unc_new = wider("identified", model_new, w)
        res = design.tune(
            model_new,
            params,
            theta_op_deg=THETA_OP_DEG,
            margin=target,
            delay_mismatch_s=new_mismatch,
            seed=opts.seed,
            maxiter=opts.tune_maxiter,
            measurement_lag_s=lag_new,
            uncertainty=lambda grid: wider("identified", model_new, grid).delta_mag,
        )
        for digits in ROUNDING_DIGITS:
            rounded = _rounded(res.gains, digits, params, res.recommended_tracking_s)
            loop_new = design.nominal_loop(rounded, model_new, THETA_OP_DEG)
            new_force = design.robust_check_pid(
                rounded, model_new, THETA_OP_DEG, force_dt, measurement_lag_s=lag_new
            )
            new_wide = unc_new.check(loop_new.complementary_sensitivity(w))
            if new_force.worst <= target and new_wide["worst_t_delta"] <= target:
                break
    except ControlError as e:
        out["new"] = {"status": "failed", "reason": str(e)}
        return out
    check_new_data = design.robust_check(
        loop_new.complementary_sensitivity(w_data), delta_new_data, w_data
    )
    new_closed = (
        clc.closed_loop_set(
            cfg, clc.controller_for(cfg, model_new, lag_new, rounded), spec, delays, THETA_OP_DEG
        )
        if opts.closed_loop
        else None
    )
    out["new"] = {
        "status": "ok",
        "gains": {
            **_gains_dict(rounded),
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
        "delay_mismatch_interval_s": list(dt_new_data),
        "design_delay_mismatch_s": new_mismatch,
        "design_margin": margin,
        "design_target": target,
        "eq18": _jsonable_check(check_new_data),
        "eq18_fixed_linear_part": {
            "in_force": _force_check(new_force),
            "data": _short(check_new_data, dt_new_data),
            "wider": new_wide,
        },
    }
    out["new"].update(_closed_loop_part(new_closed))
    out["side_by_side"] = {
        k: {
            "old": out["old"]["eq18_fixed_linear_part"][k]["worst_t_delta"],
            "new": out["new"]["eq18_fixed_linear_part"][k]["worst_t_delta"],
        }
        for k in ("in_force", "data", "wider")
    }
    return out


def _default_loadcell_rate_hz() -> float:
    """The simulated load cell's default frame rate (Hz), for a recording without a rate."""
    from gateway.sim.config import DeviceRatesConfig

    return float(DeviceRatesConfig().loadcell_rate_hz)


def _short(check: design.RobustCheck, dt: tuple[float, float]) -> dict[str, Any]:
    return {
        "worst_t_delta": check.worst,
        "worst_at_rad_s": check.omega_worst_rad_s,
        "satisfied": check.satisfied,
        "delay_mismatch_interval_s": list(dt),
    }


def proposed_config(cfg: GatewayConfig, row: dict[str, Any]) -> dict[str, Any]:
    """The config in use with the new model, delay, lag, density, gains and design delay
    mismatch (a plain dict of every section the config has, ``sim:`` included when the
    recorded config text or ``cfg`` carries one).

    Raises:
        ControlError: the re-tune failed, so there is nothing to propose.
    """
    rc = row.get("recheck", {})
    new = rc.get("new")
    if not new or new.get("status") != "ok":
        reason = new.get("reason", "no re-tune") if new else "no re-tune"
        raise ControlError(f"no proposal: {reason}")
    data = base_document(cfg, row)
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
    # Never below the mismatch in force (rounded up, so the rounding does not narrow it).
    data["controller"]["design_delay_mismatch_s"] = _r_up(
        max(new["design_delay_mismatch_s"], cfg.controller.design_delay_mismatch_s)
    )
    return data


def base_document(cfg: GatewayConfig, row: dict[str, Any]) -> dict[str, Any]:
    """Every value of the config in use as a plain dict: ``cfg``'s sections, plus any section
    the recorded config text holds that ``cfg``'s schema left out (the ``sim:`` of a simulated
    run), so a proposal keeps them."""
    data = cfg.model_dump(mode="json")
    rec = row.get("_arrays", {}).get("recording")
    text = getattr(rec, "config_yaml", None) if row.get("config_source") == "recording" else None
    if text:
        import yaml

        try:
            raw = yaml.safe_load(text)
        except yaml.YAMLError:
            raw = None
        if isinstance(raw, dict):
            for k, v in raw.items():
                if k not in data:
                    data[k] = v
    return data


def _r_up(x: float) -> float:
    """``x`` > 0 rounded *up* to 5 significant digits."""
    if x <= 0.0:
        return 0.0
    scale = 10.0 ** (math.floor(math.log10(x)) - 4)
    return float(f"{math.ceil(x / scale * (1 - 1e-12)) * scale:.5g}")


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


def uncertainty_from_result(
    result: dict[str, Any], cfg: GatewayConfig, force_mismatch_s: float
) -> Callable[[FloatArray], Uncertainty]:
    """The wider uncertainty (see :func:`recheck`) around the nominal of ``cfg`` from a
    ``result.json`` (its pooled row, else its first ok file): every delay mismatch in the
    smallest symmetric interval that holds ``+-force_mismatch_s`` (s) and the data's delay
    interval (:func:`wider_interval`), every lag case of both,
    the larger of Eq 32 and the data's bound. For ``tune --delta-from``.

    Raises:
        ControlError: the result holds no usable bound.
    """
    row = _result_row(result)
    model = NominalModel.from_config(cfg)
    t = data_terms(cfg, row, "config")
    dt = wider_interval(force_mismatch_s, t["nominal_delay_s"], t["true_delay_interval_s"])
    cases = _lag_cases(t["nominal_lag_s"], t["lags_s"])
    db = row["delta_bound"]
    w0 = np.asarray(db["omega_rad_s"], dtype=float)
    add0 = np.asarray(db["delta_config"], dtype=float)

    def f(w: FloatArray) -> Uncertainty:
        grid = np.asarray(w, dtype=float)
        inside = np.minimum(grid, float(np.max(w0)))
        add = np.asarray(np.interp(np.log(inside), np.log(w0), add0), dtype=float)
        return wider_uncertainty(model, t["nominal_lag_s"], grid, dt, cases, add, t["gain_ratio"])

    return f


def _result_row(result: dict[str, Any]) -> dict[str, Any]:
    rows: list[dict[str, Any] | None] = [result.get("pooled"), *list(result.get("files", []))]
    for r in rows:
        if isinstance(r, dict) and r.get("status") == "ok" and "delta_bound" in r:
            return r
    raise ControlError("result.json holds no file with a delta bound")


def delta_from_result(
    result: dict[str, Any], cfg: GatewayConfig
) -> Callable[[FloatArray], FloatArray]:
    """|Delta| on any grid from a ``result.json`` (its pooled row, else its first ok file)
    for the nominal of ``cfg`` (``tune --delta-from``).

    Raises:
        ControlError: the result holds no usable bound.
    """
    row = _result_row(result)

    def f(w: FloatArray) -> FloatArray:
        top = float(np.max(row["delta_bound"]["omega_rad_s"]))
        inside = np.minimum(np.asarray(w, dtype=float), top)
        return delta_for(cfg, row, "config", inside)[0]

    return f


__all__ = [
    "Uncertainty",
    "arx_response",
    "base_document",
    "config_diff",
    "data_terms",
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
    "sup_delay_term_arg",
    "uncertainty_from_result",
    "wider_interval",
    "wider_uncertainty",
]
