"""Control benchmark (paper Sec 5, Fig 7, issue 12 s2) -> logs/bench/control.json, the figures
logs/bench/control_fig7.png (scenarios) and logs/bench/control_sweep.png (robustness sweep).

Units: rate in t/h, current in mA, angle in deg, speed in deg/s, time in s (simulated unless
named wall), frequency in rad/s, IAE in (t/h) s; |T Delta| is dimensionless.

Plant
    Every closed loop runs in simulated time against the nonlinear simulator
    (:class:`gateway.sim.plant.SimulatedReclaimer`: hydraulic slew drive, pile, belt, load
    cell, encoder) through :func:`gateway.sim.closedloop.run_closed_loop` at the shipped
    loop rate, the load cell read at its 20 Hz frame rate (with its noise). The true belt
    delay is 5 % longer than the nominal one (``sim.belt.delay_s = 1.05 plant.delay_s``, the
    *nominal point*); the belt's spreading lag and the transmitter filter come on top, as on
    the machine. "+eq32": the step again with Eq 32 inserted additively on the slew speed
    (``speed_perturbation`` of :func:`~gateway.sim.closedloop.run_closed_loop`, the exact ZOH
    continuous equivalent of Eq 32: ``G_* = G_o + G_Delta``).

Rows (the same plant knowledge for all: the nominal model ``k(theta) G_o`` with the 0.7 s
measurement lag, the nominal delay, and the angle schedule k(theta) where it can be used)
    1. ``pid``: the best PID without a predictor, ITAE-tuned with <= 10 % overshoot on
       ``k(45 deg) G_o(z) z^-d L(z)`` (the nominal delay, the lag L; differential evolution
       over kp, ki, kd, Tf plus a Nelder-Mead polish, responses by ``lfilter``), no
       robustness constraint, gain-scheduled on the measured angle with the same k(theta)
       (:class:`~gateway.sim.closedloop.GainScheduledPidAdapter`); it runs as the daemon's
       controller with a null prediction model (same limits, anti-windup, bumpless transfer,
       sequencer).
    2. ``pid_eq18``: the same tuning also under ``max|T Delta| <= controller.design_margin``
       (Eq 18 / Eq 16 of its whole delayed loop against the shipped tuner's uncertainty: Eq 32,
       every delay error in +-``design_delay_mismatch_s``, the lag split), scheduled alike.
    3. ``paper_sp``: the paper's Smith predictor: the fixed nominal model (with the lag),
       time-based nominal delay, no gain or delay adaptation, the shipped robust primary.
    4. ``shipped_sp``: the shipped predictor as the daemon runs it (distance-based delay line
       with its belt-length trim, gain adaptation, the robust primary).
    5. ``ideal_sp``: the shipped primary on a perfect model: the simulator's drive linearised
       at the operating point (hydraulics + amplifier current loop), the true delay, the true
       k(theta), the exact belt and transmitter lags on the delayed branch
       (:class:`~gateway.sim.closedloop.LaggedPredictionAdapter`), no adaptation. Re-built
       on each sweep point's own truth: the practical limit.
    Floors (computed from the true delay and lags, not typed): ``pure_delay_s``, nothing
    reaches the scale before the delay (no causal controller settles sooner);
    ``delay_plus_lag_s``, a perfect step of the cut rate at the event settles (in the step's
    2 % band) after the delay plus the lags' own settling.

Scenarios (the set-point ramp limiter is off in the first three so that a step is a step,
the pass uses the shipped settings, limiter included)
    ``step``: running at 1500 t/h slewing towards the centre from ~42 deg, set-point step to
    2000 t/h; homogeneous pile. ``ramp``: 1500 -> 2500 t/h at 20 t/h/s. ``density``: at 2000
    t/h the density steps by +15 % (``DensityStep``). ``pass``: from rest beyond the low soft
    limit, a full slew pass to the high end, the reversal with the advance pause and the start
    of the next pass at 2000 t/h on the shipped random (+-3 %) pile.

Robustness sweep (the step)
    True delay error (``sim.belt.delay_s = (1 + e_d) plant.delay_s``, i.e. the belt length)
    in ``DELAY_ERRORS`` x true output-gain error (``sim.pile.density_t_m3`` scaled by
    ``1 + e_k``: the true k(theta); the pre-roll current scaled by ``1/(1 + e_k)``) in
    ``GAIN_ERRORS``; settling, overshoot, IAE and stability of every row at every point.

Metrics per run (on the noise-free delivered rate, from the event on)
    10-90 % rise time; 2 % settling time (until the rate stays within 2 % of the final
    set-point; null if it never does); overshoot as a fraction of the change (density step:
    peak deviation over the disturbance); IAE against the set-point; peak |command|;
    ``stable``: over the last 30 s the rate's peak-to-peak <= 10 % of the set-point, the
    current's <= 0.5 mA and the valve never at its limit (pass: rms error while cutting <= 5 %
    of the set-point, current ripple about its 5 s mean <= 0.5 mA, valve never at its limit).

Targets (issues 12 s2 and 19; measured values, verdicts and reasons in ``targets`` of the JSON)
    shipped settling <= 1.05x the ideal's at the nominal point; <= 1.5x at every point of
    +-10 % delay error x +-20 % gain error; <= 2x and stable over the full grid (beside it,
    the grid before issue 19, ``bench/control_sweep_before.json``, also drawn in the sweep
    figure); shipped beats both fair PIDs (rows 1 and 2) in settling *and* IAE in every
    scenario and at every sweep point; the density step's IAE over its floor (``delta x true
    delay``, a report); the equal-Ms comparison of :mod:`bench._equal_ms` (PID and predictor
    tuned to the same peak sensitivity, linear, nominal plant: ``equal_ms.json`` and
    ``equal_ms_pareto.png``) at three Ms values; the paper's predictor beside the shipped one
    (a report, no verdict).

Run: ``python -m bench.control`` (two worker processes; the wall time is in the JSON);
``--feedforward``: the same with the set-point feedforward on (``controller.setpoint_feedforward``,
off in the shipped config), into ``control_feedforward.json`` and its figures.
"""

from __future__ import annotations

import itertools
import json
import math
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from gateway.control.design import (
    CHECK_POINTS,
    GRID_MARGIN_REL,
    LoopPolynomials,
    RobustCheck,
    design_frequencies,
    loop_polynomials,
    robust_check_bound,
    robust_check_pid,
    uncertainty_bound,
)
from gateway.control.model import DelaySpec, DiscreteBoomModel, NominalModel
from gateway.control.pid import PidGains, PidParams
from gateway.control.reclaim import ReclaimController, ReclaimParams
from gateway.control.smith import SmithParams
from gateway.sim.closedloop import (
    ClosedLoopTrace,
    Eq32Plant,
    GainScheduledPidAdapter,
    LaggedPredictionAdapter,
    ReclaimAdapter,
    Sample,
    eq32_plant,
    first_order_lags,
    run_closed_loop,
    with_params,
    without_predictor,
)
from gateway.sim.composed import SimGatewayConfig, load_sim_config, parse_sim_config
from gateway.sim.config import SimConfig
from gateway.sim.faults import DensityStep, FaultSchedule
from gateway.sim.plant import SimulatedReclaimer

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

OUT_JSON = Path("logs/bench/control.json")
OUT_PNG = Path("logs/bench/control_fig7.png")
OUT_SWEEP_PNG = Path("logs/bench/control_sweep.png")
#: The sweep before issue 19's predictor changes (main 429d6b5), drawn beside the current one.
BEFORE_JSON = Path(__file__).with_name("control_sweep_before.json")

TRUE_DELAY_FACTOR = 1.05
THETA_OP_DEG = 45.0
RATE_LOW_T_H = 1500.0
RATE_HIGH_T_H = 2500.0
PID_MAX_OVERSHOOT = 0.10
PID_TUNE_STEP_T_H = 500.0
PID_TUNE_HORIZON_S = 150.0
BAND = 0.02
TAIL_S = 30.0
TAIL_PTP_REL = 0.10
TAIL_CURRENT_PTP_MA = 0.5
DENSITY_FACTOR = 1.15
EVENT_S = 60.0
RAMP_T_H_S = 20.0
PASS_STEADY_FROM_S = 120.0
PASS_RMS_REL = 0.05

# ------------------------------------------------------------------------------------------
# configuration variants


def _variant(cfg: SimGatewayConfig, edit: Callable[[dict[str, Any]], None]) -> SimGatewayConfig:
    data = cfg.model_dump(mode="json")
    edit(data)
    return parse_sim_config(data, base_dir=cfg.base_dir)


def bench_config(cfg: SimGatewayConfig) -> SimGatewayConfig:
    """``cfg`` with the true belt delay ``TRUE_DELAY_FACTOR`` times the nominal one."""

    def edit(d: dict[str, Any]) -> None:
        d["sim"]["belt"]["delay_s"] = TRUE_DELAY_FACTOR * cfg.plant.delay_s

    return _variant(cfg, edit)


def sim_variant(cfg: SimGatewayConfig, *, initial_angle_deg: float, random_pile: bool) -> SimConfig:
    """The bench's ``sim`` section starting at ``initial_angle_deg`` (deg), at rest; without
    ``random_pile`` the density and bench height do not vary along the pile."""

    def edit(d: dict[str, Any]) -> None:
        d["sim"]["geometry"]["initial_angle_deg"] = initial_angle_deg
        if not random_pile:
            d["sim"]["pile"]["density_variation_rel"] = 0.0
            d["sim"]["pile"]["bench_height_variation_rel"] = 0.0

    return _variant(cfg, edit).sim


# ------------------------------------------------------------------------------------------
# linear analysis


def delayed_plant(
    model: NominalModel, rate_hz: float, theta_op_deg: float, delay_s: float
) -> tuple[FloatArray, FloatArray]:
    """``k(theta_op) G_o(z) z^-d`` at ``rate_hz`` (Hz) in ``q = z^-1`` (ascending), t/h per mA;
    the delay ``delay_s`` (s) in whole ticks plus a linearly interpolated fraction."""
    from gateway.control.design import plant_polynomials

    num, den = plant_polynomials(model, rate_hz, theta_op_deg)
    d = DelaySpec.from_seconds(delay_s, 1.0 / rate_hz)
    P = np.polynomial.polynomial
    out = (1.0 - d.fraction) * np.concatenate([np.zeros(d.ticks), num])
    if d.fraction:
        out = np.asarray(
            P.polyadd(out, d.fraction * np.concatenate([np.zeros(d.ticks + 1), num])),
            dtype=float,
        )
    return np.asarray(out, dtype=float), den


def with_lag(
    num: FloatArray, den: FloatArray, lag_s: float, rate_hz: float
) -> tuple[FloatArray, FloatArray]:
    """``num/den`` (in ``q = z^-1``) times a unit-gain first-order lag ``lag_s`` (s, ZOH at
    ``rate_hz``); unchanged for ``lag_s = 0``."""
    if not lag_s > 0.0:
        return num, den
    a = math.exp(-1.0 / (rate_hz * lag_s))
    P = np.polynomial.polynomial
    return (
        np.asarray(P.polymul(num, [0.0, 1.0 - a]), dtype=float),
        np.asarray(P.polymul(den, [1.0, -a]), dtype=float),
    )


def boom_polynomials(boom: DiscreteBoomModel, gain: float) -> tuple[FloatArray, FloatArray]:
    """``gain * G(z)`` of a discrete boom model in ``q = z^-1`` (ascending)."""
    num, den = boom.transfer_function()
    num = np.concatenate([np.zeros(len(den) - len(num)), num])
    return gain * num, den


@dataclass(frozen=True)
class LinearStep:
    """Linear step response figures: ITAE (s^2, unit step), overshoot (fraction), rise and
    2 % settling time (s, inf if not settled), peak current (mA) for the tuning step."""

    itae_norm_s2: float
    overshoot: float
    rise_s: float
    settling_s: float
    peak_current_ma: float


def linear_step(loop: LoopPolynomials, step_t_h: float, horizon_s: float) -> LinearStep:
    """Step response of the linear loop (no pole computation: ``lfilter`` only)."""
    import scipy.signal

    h = loop.period_s
    n = round(horizon_s / h) + 1
    t = np.arange(n) * h
    r = np.full(n, step_t_h)
    P = np.polynomial.polynomial
    with np.errstate(all="ignore"):
        y = scipy.signal.lfilter(P.polymul(loop.plant_num, loop.ctrl_r), loop.char, r)
        u = scipy.signal.lfilter(P.polymul(loop.plant_den, loop.ctrl_r), loop.char, r)
    if not (np.all(np.isfinite(y)) and np.max(np.abs(y)) < 1e3 * step_t_h):
        return LinearStep(math.inf, math.inf, math.inf, math.inf, math.inf)
    yn = y / step_t_h
    itae = float(np.sum(t * np.abs(1.0 - yn)) * h)
    outside = np.nonzero(np.abs(yn - 1.0) > BAND)[0]
    if not outside.size:
        settling = 0.0
    elif outside[-1] >= n - 1:
        settling = math.inf
    else:
        settling = float(t[outside[-1] + 1])
    i10, i90 = np.nonzero(yn >= 0.1)[0], np.nonzero(yn >= 0.9)[0]
    rise = float(t[i90[0]] - t[i10[0]]) if i10.size and i90.size else math.inf
    return LinearStep(
        itae_norm_s2=itae,
        overshoot=max(0.0, float(np.max(yn)) - 1.0),
        rise_s=rise,
        settling_s=settling,
        peak_current_ma=float(np.max(np.abs(u))),
    )


def noise_to_current_gain(loop: LoopPolynomials, horizon_s: float = PID_TUNE_HORIZON_S) -> float:
    """rms valve current (mA) per t/h rms of white measurement noise at the loop rate: the
    H2 norm ``sqrt(sum h_k^2)`` of ``u/n = -C_y P_den / char`` (``lfilter`` impulse response
    over ``horizon_s``, s). For a Smith predictor with a perfect model the noise reaches the
    primary as it would a PID around the *undelayed* model, so pass that loop."""
    import scipy.signal

    n = round(horizon_s / loop.period_s) + 1
    imp = np.zeros(n)
    imp[0] = 1.0
    P = np.polynomial.polynomial
    with np.errstate(all="ignore"):
        h = scipy.signal.lfilter(P.polymul(loop.ctrl_y, loop.plant_den), loop.char, imp)
    return float(np.sqrt(np.sum(h**2))) if np.all(np.isfinite(h)) else math.inf


@dataclass(frozen=True)
class PidTuning:
    """The benchmark's PID without predictor: parameters, nominal linear step, spectral radius
    of the nominal delayed loop (< 1: stable), Eq 18 of its whole delayed loop against the
    shipped design uncertainty, the bound it was tuned under (None: none), objective
    evaluations, wall time (s)."""

    params: PidParams
    step: LinearStep
    spectral_radius: float
    robust: RobustCheck
    margin: float | None
    evaluations: int
    wall_s: float


def pid_robust_check(
    loop: LoopPolynomials,
    model: NominalModel,
    delay_mismatch_s: float,
    lag_s: float,
    w: FloatArray | None = None,
) -> RobustCheck:
    """Eq 18 (Eq 16 for a loop without predictor) of ``loop`` - the *whole* delayed loop, so
    ``T = P C / (1 + P C)`` with P the nominal delayed, lagged plant - against the shipped
    tuner's uncertainty: Eq 32, every delay error in +-``delay_mismatch_s`` (s) and the split
    of the modelled ``lag_s`` (s) into two lags (:func:`gateway.control.design.uncertainty_bound`).
    Without ``w`` (rad/s) the design grid is refined around its worst point."""

    def at(freq: FloatArray) -> RobustCheck:
        bound = uncertainty_bound(model, freq, delay_mismatch_s, measurement_lag_s=lag_s)
        return robust_check_bound(loop.complementary_sensitivity(freq), bound)

    if w is not None:
        return at(w)
    grid = design_frequencies(1.0 / loop.period_s, CHECK_POINTS)
    coarse = at(grid)
    i = int(np.argmax(coarse.t_delta))
    local = np.linspace(grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)], 201)
    return at(np.unique(np.concatenate([grid, local])))


def tune_pid_without_predictor(
    model: NominalModel,
    template: PidParams,
    theta_op_deg: float,
    *,
    lag_s: float = 0.0,
    margin: float | None = None,
    delay_mismatch_s: float = 0.0,
) -> PidTuning:
    """Min ITAE of a ``PID_TUNE_STEP_T_H`` step on the nominal delayed loop subject to
    overshoot <= ``PID_MAX_OVERSHOOT``, peak current <= the limit, settling in the horizon,
    and, with ``margin``, ``max|T Delta| <= margin`` (Eq 18 of the whole delayed loop against
    :func:`pid_robust_check`'s uncertainty, ``delay_mismatch_s`` in s, as the shipped tuner
    bounds the predictor's primary). ``lag_s`` (s): the nominal measurement lag after the delay
    (first order, ZOH), so that the PID is tuned on the same model the predictor uses (0 =
    none)."""
    import scipy.optimize

    t_wall = time.perf_counter()
    rate = 1.0 / template.period_s
    num, den = with_lag(*delayed_plant(model, rate, theta_op_deg, model.delay_s), lag_s, rate)
    k_static = float(np.sum(num) / np.sum(den))
    tau = model.delay_s
    lo_kp, lo_kd = math.log10(1e-3 / k_static), math.log10(1e-3 * tau / k_static)
    bounds = [
        (lo_kp, math.log10(3.0 / k_static)),  # kp, mA per t/h
        (math.log10(1e-3 / (k_static * tau)), math.log10(10.0 / (k_static * tau))),  # ki
        (lo_kd, math.log10(1.0 * tau / k_static)),  # kd, mA s per t/h
        (math.log10(template.period_s), math.log10(10.0)),  # Tf, s
    ]
    w = design_frequencies(rate, CHECK_POINTS)
    delta = (
        uncertainty_bound(model, w, delay_mismatch_s, measurement_lag_s=lag_s).delta_mag
        if margin is not None
        else None
    )
    grid_margin = None if margin is None else margin * (1.0 - GRID_MARGIN_REL)
    count = 0

    def params_of(x: Sequence[float] | FloatArray) -> PidParams:
        kp, ki, kd, tf = (10.0 ** float(v) for v in x)
        # The lowest half decade of kp and kd means "off".
        kp = 0.0 if x[0] < lo_kp + 0.5 else kp
        kd = 0.0 if x[2] < lo_kd + 0.5 else kd
        return template.with_gains(PidGains(kp, ki, kd, tf))

    def objective(x: FloatArray) -> float:
        nonlocal count
        count += 1
        loop = loop_polynomials(params_of(x), num, den)
        s = linear_step(loop, PID_TUNE_STEP_T_H, PID_TUNE_HORIZON_S)
        if not math.isfinite(s.itae_norm_s2):
            return 1e9
        penalty = max(0.0, s.overshoot - PID_MAX_OVERSHOOT) * 10.0
        penalty += max(0.0, s.peak_current_ma / template.current_limit_ma - 1.0)
        penalty += 0.0 if math.isfinite(s.settling_s) else 1.0
        if delta is not None and grid_margin is not None:
            worst = float(np.max(np.abs(loop.complementary_sensitivity(w)) * delta))
            penalty += max(0.0, worst / grid_margin - 1.0)
        return 1e6 * (1.0 + penalty) if penalty > 0 else s.itae_norm_s2

    de = scipy.optimize.differential_evolution(
        objective, bounds, seed=0, maxiter=40, popsize=10, tol=1e-8, polish=False, init="sobol"
    )
    nm = scipy.optimize.minimize(
        objective, de.x, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-6}
    )
    best = nm.x if nm.fun <= de.fun else de.x
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    params = params_of(np.clip(best, lo, hi))
    loop = loop_polynomials(params, num, den)
    step = linear_step(loop, PID_TUNE_STEP_T_H, PID_TUNE_HORIZON_S)
    return PidTuning(
        params=params,
        step=step,
        spectral_radius=loop.spectral_radius(),
        robust=pid_robust_check(loop, model, delay_mismatch_s, lag_s),
        margin=margin,
        evaluations=count,
        wall_s=time.perf_counter() - t_wall,
    )


# ------------------------------------------------------------------------------------------
# the linearised truth


@dataclass(frozen=True, eq=False)
class Truth:
    """The simulator linearised at the operating point.

    ``boom_s``: current -> speed (deg/s per mA), continuous, amplifier current loop included;
    ``boom``: the same at the loop rate (ZOH); ``current_ma``, ``speed_deg_s``: the operating
    point; ``k_t_h_per_deg_s``: k(theta_op); ``delay_s``: true belt delay; ``lags_s``: belt
    spreading and transmitter time constants (s); ``nominal``: geometry and true delay.
    """

    boom_s: Any
    boom: DiscreteBoomModel
    current_ma: float
    speed_deg_s: float
    k_t_h_per_deg_s: float
    delay_s: float
    lags_s: tuple[float, float]
    nominal: NominalModel
    dc_gain_deg_s_per_ma: float
    natural_frequency_rad_s: float
    damping: float


def linearised_truth(cfg: SimGatewayConfig, rate_t_h: float, theta_op_deg: float) -> Truth:
    """Linearise ``cfg.sim`` at ``rate_t_h`` (t/h) and ``theta_op_deg`` (deg)."""
    import control
    from scipy.optimize import brentq

    from gateway.sim.hydraulics import DEG, SlewParams, linearise, steady_state
    from gateway.sim.pile import delta_m

    s = cfg.sim
    g = s.geometry
    p = SlewParams.from_config(
        s.hydraulics,
        arc_min_deg=g.arc_min_deg,
        arc_max_deg=g.arc_max_deg,
        coulomb_smoothing_deg_s=s.pile.cutting_smoothing_deg_s,
    )
    delta = delta_m(theta_op_deg * DEG, g.boom_length_m, g.advance_m)
    coulomb = s.pile.cutting_resistance_pa * s.pile.bench_height_m * delta * g.boom_length_m
    nominal = NominalModel(
        a1=cfg.plant.arx.a1,
        a0=cfg.plant.arx.a0,
        b0=cfg.plant.arx.b0,
        sample_rate_hz=cfg.plant.arx.sample_rate_hz,
        boom_length_m=g.boom_length_m,
        advance_m=g.advance_m,
        bench_height_m=s.pile.bench_height_m,
        density_t_m3=s.pile.density_t_m3,
        delay_s=s.belt.delay_s,
    )
    k = nominal.output_gain(theta_op_deg)
    w = rate_t_h / k

    def speed_error(i: float) -> float:
        return float(steady_state(p, i, coulomb).omega_rad_s / DEG - w)

    i0 = float(brentq(speed_error, 0.2, 0.95 * p.rated_current_ma, xtol=1e-9))
    lin = linearise(p, i0, coulomb)
    tau_amp = s.valve_amp.current_loop_time_constant_s
    drive = control.ss(lin.a, lin.b, lin.c, np.zeros((1, 1)))
    boom_s = control.series(control.tf([1.0], [tau_amp, 1.0]), drive) if tau_amp > 0 else drive
    boom_s = control.ss(boom_s)
    sd = control.c2d(boom_s, 1.0 / cfg.loop.rate_hz, "zoh")
    boom = DiscreteBoomModel(
        period_s=1.0 / cfg.loop.rate_hz,
        A=tuple(tuple(float(v) for v in row) for row in np.asarray(sd.A)),
        B=tuple(float(v) for v in np.asarray(sd.B).reshape(-1)),
        C=tuple(float(v) for v in np.asarray(sd.C).reshape(-1)),
        D=float(np.asarray(sd.D).reshape(-1)[0]),
    )
    wn, zeta = lin.dominant_mode()
    return Truth(
        boom_s=boom_s,
        boom=boom,
        current_ma=i0,
        speed_deg_s=w,
        k_t_h_per_deg_s=k,
        delay_s=s.belt.delay_s,
        lags_s=(s.belt.spreading_time_constant_s, s.loadcell.filter_time_constant_s),
        nominal=nominal,
        dc_gain_deg_s_per_ma=lin.dc_gain_deg_s_per_ma,
        natural_frequency_rad_s=wn,
        damping=zeta,
    )


def _freq(sys: Any, omega: FloatArray) -> ComplexArray:
    """Continuous frequency response of a SISO python-control system at ``omega`` (rad/s)."""
    import control

    tf = control.tf(sys)
    num = np.asarray(tf.num[0][0], dtype=float)
    den = np.asarray(tf.den[0][0], dtype=float)
    s = 1j * omega
    return np.asarray(np.polyval(num, s) / np.polyval(den, s), dtype=np.complex128)


# ------------------------------------------------------------------------------------------
# controllers


@dataclass(frozen=True, eq=False)
class ControllerSpec:
    """One row of the benchmark.

    ``smith``: its Smith-predictor parameters (a null model for the plain PIDs);
    ``scheduled``: a plain PID gain-scheduled on the angle
    (:class:`~gateway.sim.closedloop.GainScheduledPidAdapter`); ``lags``: time constants (s)
    of the exact lags on the predictor's delayed branch (ideal model), or (); ``robust``: Eq
    18 of the loop the criterion applies to, against the shipped design uncertainty; ``info``:
    a JSON-able summary.
    """

    name: str
    row: int
    description: str
    smith: SmithParams
    scheduled: bool
    lags: tuple[float, ...]
    robust: RobustCheck | None
    info: dict[str, Any]


def ideal_spec(ship: SmithParams, truth: Truth) -> ControllerSpec:
    """Row 5: the shipped primary on a perfect model of ``truth`` (the linearised simulator's
    drive and amplifier, the true delay, the true k(theta), the exact belt and transmitter lags
    on the delayed branch); a perfect model needs no adaptation, so it is off."""
    h = ship.pid.period_s
    smith = replace(
        ship,
        nominal=truth.nominal,
        boom=truth.boom,
        delay=DelaySpec.from_seconds(truth.delay_s, h),
        measurement_lag_s=0.0,  # the exact lags go on the delayed branch (LaggedPredictionAdapter)
        belt_length_m=0.0,  # the true delay, time-based (the belt speed is constant here)
        gain_adaptation_s=0.0,
        delay_adaptation_range_s=0.0,
        feedforward_lead_s=sum(truth.lags_s),  # the exact lags' mean time
    )
    return ControllerSpec(
        name="ideal_sp",
        row=5,
        description="ideal Smith predictor (the practical limit): shipped primary, model = "
        "the linearised simulator (drive + amplifier), true delay, true k(theta), exact belt "
        "and transmitter lags on the delayed branch, no adaptation",
        smith=smith,
        scheduled=False,
        lags=truth.lags_s,
        robust=None,
        info={**_pid_info(ship.pid), "model_delay_s": round(truth.delay_s, 4)},
    )


def make_step(
    spec: ControllerSpec,
    base: ReclaimController,
    *,
    auto_from_s: float,
    manual_current_ma: float,
    ramp_limit: bool,
    angle_deg: float,
) -> tuple[Callable[[Any, Sample], tuple[Any, float]], Any]:
    """The controller step function and its initial state for one run."""
    smith = spec.smith
    if not ramp_limit:
        smith = replace(smith, pid=replace(smith.pid, setpoint_ramp_t_h_s=math.inf))
    adapter = ReclaimAdapter(
        with_params(base, smith), auto_from_s=auto_from_s, manual_current_ma=manual_current_ma
    )
    if spec.scheduled:
        sched = GainScheduledPidAdapter(adapter, base.params.smith.nominal, THETA_OP_DEG)
        return sched.step, sched.initial_state(angle_deg)
    if spec.lags:
        lagged = LaggedPredictionAdapter(adapter, first_order_lags(spec.lags, smith.pid.period_s))
        return lagged.step, lagged.initial_state(angle_deg)
    return adapter.step, adapter.initial_state(angle_deg)


# ------------------------------------------------------------------------------------------
# scenarios


@dataclass(frozen=True)
class Setpoint:
    """Piecewise-linear set-point (t/h) through ``points`` (time s, value t/h); two points at
    the same time make a step; constant beyond the ends."""

    points: tuple[tuple[float, float], ...]

    def __call__(self, t_s: float) -> float:
        """The set-point at ``t_s`` (s), t/h."""
        pts = self.points
        if t_s < pts[0][0]:
            return pts[0][1]
        for (t0, v0), (t1, v1) in itertools.pairwise(pts):
            if t0 <= t_s < t1:
                return v0 + (v1 - v0) * (t_s - t0) / (t1 - t0)
        return pts[-1][1]


@dataclass(frozen=True)
class Scenario:
    """One benchmark scenario.

    ``kind``: "step", "ramp", "density" or "pass"; ``duration_s``; ``initial_angle_deg``;
    ``auto_from_s`` and ``manual_current_ma`` (signed: it sets the slew direction) of the
    pre-roll; ``setpoint``; ``event_s``: when the step, ramp or density step happens (s);
    ``r0``/``r1``: the set-point before and after (t/h); ``random_pile``; ``ramp_limit``: the
    shipped set-point ramp limiter on.
    """

    name: str
    kind: str
    description: str
    duration_s: float
    initial_angle_deg: float
    auto_from_s: float
    manual_current_ma: float
    setpoint: Setpoint
    event_s: float
    r0: float
    r1: float
    random_pile: bool
    ramp_limit: bool


def scenarios(setpoint_t_h: float) -> dict[str, Scenario]:
    """The four scenarios (see the module docstring)."""
    ramp_s = (RATE_HIGH_T_H - RATE_LOW_T_H) / RAMP_T_H_S
    out = [
        Scenario(
            name="step",
            kind="step",
            description=f"set-point step {RATE_LOW_T_H:g} -> {setpoint_t_h:g} t/h at "
            f"{EVENT_S:g} s, boom at ~42 deg slewing towards the centre, homogeneous pile",
            duration_s=EVENT_S + 90.0,
            initial_angle_deg=57.0,
            auto_from_s=2.0,
            manual_current_ma=-1.6,
            setpoint=Setpoint(
                ((0.0, RATE_LOW_T_H), (EVENT_S, RATE_LOW_T_H), (EVENT_S, setpoint_t_h))
            ),
            event_s=EVENT_S,
            r0=RATE_LOW_T_H,
            r1=setpoint_t_h,
            random_pile=False,
            ramp_limit=False,
        ),
        Scenario(
            name="ramp",
            kind="ramp",
            description=f"set-point ramp {RATE_LOW_T_H:g} -> {RATE_HIGH_T_H:g} t/h at "
            f"{RAMP_T_H_S:g} t/h/s from {EVENT_S:g} s, homogeneous pile",
            duration_s=EVENT_S + ramp_s + 90.0,
            initial_angle_deg=57.0,
            auto_from_s=2.0,
            manual_current_ma=-1.6,
            setpoint=Setpoint(
                ((0.0, RATE_LOW_T_H), (EVENT_S, RATE_LOW_T_H), (EVENT_S + ramp_s, RATE_HIGH_T_H))
            ),
            event_s=EVENT_S,
            r0=RATE_LOW_T_H,
            r1=RATE_HIGH_T_H,
            random_pile=False,
            ramp_limit=False,
        ),
        Scenario(
            name="density",
            kind="density",
            description=f"density step x{DENSITY_FACTOR:g} (DensityStep fault) at {EVENT_S:g} s "
            f"at {setpoint_t_h:g} t/h, homogeneous pile",
            duration_s=EVENT_S + 90.0,
            initial_angle_deg=57.0,
            auto_from_s=2.0,
            manual_current_ma=-2.1,
            setpoint=Setpoint(((0.0, setpoint_t_h),)),
            event_s=EVENT_S,
            r0=setpoint_t_h,
            r1=setpoint_t_h,
            random_pile=False,
            ramp_limit=False,
        ),
        Scenario(
            name="pass",
            kind="pass",
            description=f"from rest at -55.5 deg (beyond the soft limit), {setpoint_t_h:g} t/h "
            "with the shipped set-point ramp limiter: hold, a full slew pass to +55 deg, the "
            "reversal with the advance pause, the next pass; random pile (+-3 %)",
            duration_s=520.0,
            initial_angle_deg=-55.5,
            auto_from_s=0.0,
            manual_current_ma=0.0,
            setpoint=Setpoint(((0.0, setpoint_t_h),)),
            event_s=0.0,
            r0=0.0,
            r1=setpoint_t_h,
            random_pile=True,
            ramp_limit=True,
        ),
    ]
    return {sc.name: sc for sc in out}


# ------------------------------------------------------------------------------------------
# metrics


def _settling(t: FloatArray, y: FloatArray, target: float, band: float) -> float | None:
    """Time (s, on ``t``) from which ``|y - target| <= band`` to the end; None if never."""
    outside = np.nonzero(np.abs(y - target) > band)[0]
    if not outside.size:
        return float(t[0])
    if outside[-1] >= y.size - 1:
        return None
    return float(t[outside[-1] + 1])


def _round(x: float | None, digits: int) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, digits)


def response_metrics(
    tr: ClosedLoopTrace,
    *,
    t_from: float,
    t_to: float,
    r0: float,
    r1: float,
    disturbance: float | None,
    current_limit_ma: float,
    rate_hz: float,
) -> dict[str, Any]:
    """Rise, settling, overshoot, IAE, peak current and stability over ``[t_from, t_to]`` (s).

    ``r0``/``r1``: set-point before/after (t/h); ``disturbance``: size of an output
    disturbance (t/h) for a disturbance scenario (rise is then None and overshoot is the peak
    deviation over it), else None.
    """
    sel = (tr.t_s >= t_from - 1e-9) & (tr.t_s <= t_to + 1e-9)
    t = tr.t_s[sel] - t_from
    y = tr.rate_t_h[sel]
    r = tr.setpoint_t_h[sel]
    h = 1.0 / rate_hz
    settling = _settling(t, y, r1, BAND * abs(r1))
    rise: float | None = None
    if disturbance is None:
        yn = (y - r0) / (r1 - r0)
        i10, i90 = np.nonzero(yn >= 0.1)[0], np.nonzero(yn >= 0.9)[0]
        if i10.size and i90.size:
            rise = float(t[i90[0]] - t[i10[0]])
        overshoot = max(0.0, float(np.max(yn)) - 1.0)
    else:
        overshoot = float(np.max(np.abs(y - r1))) / disturbance
    tail = t >= t[-1] - TAIL_S
    tail_ptp = float(np.ptp(y[tail]))
    tail_cmd_ptp = float(np.ptp(tr.command_ma[sel][tail]))
    at_limit = bool(np.any(np.abs(tr.coil_ma[sel][tail]) >= 0.99 * current_limit_ma))
    return {
        "rise_s": _round(rise, 3),
        "settling_s": _round(settling, 3),
        "overshoot": round(overshoot, 4),
        "iae_t_h_s": round(float(np.sum(np.abs(r - y)) * h), 1),
        "peak_current_ma": round(float(np.max(np.abs(tr.command_ma[sel]))), 4),
        "peak_deviation_t_h": round(float(np.max(np.abs(y - r1))), 1),
        "tail_ptp_t_h": round(tail_ptp, 1),
        "tail_current_ptp_ma": round(tail_cmd_ptp, 4),
        "valve_at_limit_in_tail": at_limit,
        "stable": bool(
            tail_ptp <= TAIL_PTP_REL * abs(r1)
            and tail_cmd_ptp <= TAIL_CURRENT_PTP_MA
            and not at_limit
        ),
    }


def pass_metrics(
    tr: ClosedLoopTrace, sc: Scenario, cfg: SimGatewayConfig, delay_s: float
) -> dict[str, Any]:
    """Metrics of the slew pass: start-up (rise, settling, overshoot, stability up to the end
    of the pass), IAE over the whole run, rms error while cutting, the reversal (gap, recovery,
    overshoot after it) and the hard limits."""
    seq = cfg.controller.sequencer
    hi = cfg.safety.soft_limit_max_deg
    rate_hz = cfg.loop.rate_hz
    h = 1.0 / rate_hz
    decel = np.nonzero(tr.angle_deg >= hi - seq.decel_zone_deg)[0]
    t_decel = float(tr.t_s[decel[0]]) if decel.size else math.inf
    end = min(t_decel + delay_s, float(tr.t_s[-1]))
    m = response_metrics(
        tr,
        t_from=0.0,
        t_to=end,
        r0=0.0,
        r1=sc.r1,
        disturbance=None,
        current_limit_ma=cfg.controller.current_limit_ma,
        rate_hz=rate_hz,
    )
    m["iae_t_h_s"] = round(float(np.sum(np.abs(tr.setpoint_t_h - tr.rate_t_h)) * h), 1)
    m["peak_current_ma"] = round(float(np.max(np.abs(tr.command_ma))), 4)
    extra: dict[str, Any] = {"t_decel_s": _round(t_decel, 2)}
    steady = (tr.t_s >= PASS_STEADY_FROM_S) & (tr.t_s <= end)
    if np.any(steady):
        err = tr.rate_t_h[steady] - tr.setpoint_t_h[steady]
        extra["rms_error_cutting_t_h"] = round(float(np.sqrt(np.mean(err**2))), 1)
    back = np.nonzero((tr.t_s > t_decel) & (tr.speed_deg_s < -seq.reversal_speed_deg_s))[0]
    t_rev = float(tr.t_s[back[0]]) if back.size else math.inf
    extra["t_reversal_s"] = _round(t_rev, 2)
    if math.isfinite(t_rev):
        gap = (tr.t_s >= t_decel + delay_s) & (tr.rate_t_h < 0.5 * sc.r1)
        extra["reversal_gap_s"] = round(float(np.sum(gap)) * h, 2)
        after = tr.t_s >= t_rev + delay_s
        if np.any(after):
            rec = _settling(tr.t_s[after], tr.rate_t_h[after], sc.r1, BAND * sc.r1)
            extra["recovery_after_reversal_s"] = _round(
                None if rec is None else rec - (t_rev + delay_s), 2
            )
            extra["overshoot_after_reversal"] = round(
                max(0.0, float(np.max(tr.rate_t_h[after])) / sc.r1 - 1.0), 4
            )
    extra["max_abs_angle_deg"] = round(float(np.max(np.abs(tr.angle_deg))), 3)
    extra["hard_stop_hits"] = tr.final.stop_hits
    extra["reversals"] = tr.final.reversals
    # Stability while cutting: no limit cycle in the current (ripple about its 5 s moving
    # average), tracking within PASS_RMS_REL, valve never at its limit. (The tail criterion of
    # the other scenarios does not apply: the rate and the current follow the pile and k(theta).)
    cutting = (tr.t_s >= PASS_STEADY_FROM_S) & (tr.t_s <= t_decel)
    n_avg = max(1, round(5.0 * rate_hz))
    smooth = np.convolve(tr.command_ma, np.ones(n_avg) / n_avg, mode="same")
    ripple = float(np.ptp((tr.command_ma - smooth)[cutting])) if np.any(cutting) else math.inf
    at_limit = bool(np.any(np.abs(tr.coil_ma) >= 0.99 * cfg.controller.current_limit_ma))
    rms = extra.get("rms_error_cutting_t_h", math.inf)
    for key in ("tail_ptp_t_h", "tail_current_ptp_ma", "valve_at_limit_in_tail"):
        m.pop(key, None)
    extra["current_ripple_cutting_ma"] = _round(ripple, 4)
    extra["valve_at_limit"] = at_limit
    m["stable"] = bool(
        rms <= PASS_RMS_REL * sc.r1 and ripple <= TAIL_CURRENT_PTP_MA and not at_limit
    )
    m["pass"] = extra
    return m


# ------------------------------------------------------------------------------------------
# the rows


def _pid_info(p: PidParams) -> dict[str, float]:
    g = p.gains
    return {
        "kp_ma_per_t_h": g.kp_ma_per_t_h,
        "ki_ma_per_t_h_s": g.ki_ma_per_t_h_s,
        "kd_ma_s_per_t_h": g.kd_ma_s_per_t_h,
        "derivative_filter_s": g.derivative_filter_s,
        "antiwindup_tracking_s": p.antiwindup_tracking_s,
    }


def _robust_info(r: RobustCheck | None) -> dict[str, Any]:
    if r is None:
        return {}
    return {
        "max_t_delta": round(r.worst, 4),
        "omega_worst_rad_s": round(r.omega_worst_rad_s, 4),
        "delay_worst_s": round(r.delay_worst_s, 4),
    }


def _pid_spec(
    name: str, row: int, description: str, ship: SmithParams, t: PidTuning
) -> ControllerSpec:
    return ControllerSpec(
        name=name,
        row=row,
        description=description,
        smith=without_predictor(replace(ship, pid=t.params)),
        scheduled=True,
        lags=(),
        robust=t.robust,
        info={
            **_pid_info(t.params),
            "design_margin": t.margin,
            "nominal_linear_step": {
                "itae_norm_s2": round(t.step.itae_norm_s2, 3),
                "overshoot": round(t.step.overshoot, 4),
                "rise_s": round(t.step.rise_s, 3),
                "settling_s": round(t.step.settling_s, 3),
            },
            "nominal_loop_spectral_radius": round(t.spectral_radius, 6),
            "tuner_evaluations": t.evaluations,
            "tuner_wall_s": round(t.wall_s, 2),
        },
    )


def build_pid_specs(cfg: SimGatewayConfig, ship: SmithParams) -> dict[str, ControllerSpec]:
    """Tune and build rows 1 (``pid``) and 2 (``pid_eq18``): the gain-scheduled PID without
    predictor, ITAE-tuned on the nominal model of ``cfg`` with the measurement lag of ``ship``
    and the nominal delay at ``THETA_OP_DEG``, row 2 also under ``controller.design_margin``
    over +-``controller.design_delay_mismatch_s`` (s). The other benchmarks reuse it (the belt
    benchmark's PID baselines)."""
    nominal = NominalModel.from_config(cfg)
    lag = ship.measurement_lag_s
    dT = float(cfg.controller.design_delay_mismatch_s)
    margin = float(cfg.controller.design_margin)
    tunings: dict[str, PidTuning] = {}
    for name, m in (("pid", None), ("pid_eq18", margin)):
        print(f"tuning {name} (margin {m}) ...", flush=True)
        t = tune_pid_without_predictor(
            nominal, ship.pid, THETA_OP_DEG, lag_s=lag, margin=m, delay_mismatch_s=dT
        )
        print(
            f"  {_pid_info(t.params)}: nominal settling {t.step.settling_s:.2f} s, overshoot "
            f"{t.step.overshoot:.3f}, max|T Delta| {t.robust.worst:.3f} ({t.wall_s:.1f} s wall)",
            flush=True,
        )
        tunings[name] = t
    return {
        "pid": _pid_spec(
            "pid",
            1,
            "best PID without predictor, gain-scheduled on theta with the predictor's k(theta), "
            "ITAE-tuned with <= 10 % overshoot on the nominal model with the 0.7 s measurement "
            "lag and the nominal delay at 45 deg (no robustness constraint)",
            ship,
            tunings["pid"],
        ),
        "pid_eq18": _pid_spec(
            "pid_eq18",
            2,
            f"the same PID tuned also under max|T Delta| <= {margin:g} (Eq 18 of its whole "
            f"delayed loop, the shipped tuner's uncertainty: Eq 32, every delay error in "
            f"+-{dT:g} s, the lag split)",
            ship,
            tunings["pid_eq18"],
        ),
    }


def add_noise_to_current(
    specs: dict[str, ControllerSpec], nominal: NominalModel, ship: SmithParams
) -> None:
    """Write ``noise_to_current_ma_per_t_h`` (mA per t/h, the l2 gain from measurement noise
    to the current) into each spec's info, on its nominal linear loop: the scheduled PIDs on
    the delayed, lagged plant; the predictors on the primary around the undelayed model it
    predicts with."""
    from gateway.control.design import plant_polynomials

    rate = 1.0 / ship.pid.period_s
    lag = ship.measurement_lag_s
    pid_plant = with_lag(*delayed_plant(nominal, rate, THETA_OP_DEG, nominal.delay_s), lag, rate)
    undelayed = plant_polynomials(nominal, rate, THETA_OP_DEG)
    for spec in specs.values():
        plant = pid_plant if spec.scheduled else undelayed
        params = spec.smith.pid
        spec.info["noise_to_current_ma_per_t_h"] = round(
            noise_to_current_gain(loop_polynomials(params, *plant)), 7
        )


def build_specs(
    cfg: SimGatewayConfig, shipped: ReclaimController, truth: Truth
) -> dict[str, ControllerSpec]:
    """Tune and build the five rows (see the module docstring)."""
    nominal = NominalModel.from_config(cfg)
    ship = shipped.params.smith
    lag = ship.measurement_lag_s
    dT = float(cfg.controller.design_delay_mismatch_s)
    specs = build_pid_specs(cfg, ship)
    primary = robust_check_pid(ship.pid, nominal, THETA_OP_DEG, dT, measurement_lag_s=lag)
    paper = replace(
        ship,
        gain_adaptation_s=0.0,
        delay_adaptation_range_s=0.0,
        belt_length_m=0.0,
        setpoint_feedforward=False,  # the paper's primary is one degree of freedom
    )
    specs.update(
        {
            "paper_sp": ControllerSpec(
                name="paper_sp",
                row=3,
                description="the paper's Smith predictor: fixed nominal model (with the 0.7 s "
                "lag), time-based nominal delay, no gain or delay adaptation, no set-point "
                "feedforward, the shipped robust primary",
                smith=paper,
                scheduled=False,
                lags=(),
                robust=primary,
                info={**_pid_info(ship.pid), "measurement_lag_s": lag},
            ),
            "shipped_sp": ControllerSpec(
                name="shipped_sp",
                row=4,
                description="the shipped predictor as the daemon runs it: distance-based delay "
                "line with the belt-length trim, gain adaptation, the set-point feedforward "
                "through the model, the robust primary",
                smith=ship,
                scheduled=False,
                lags=(),
                robust=primary,
                info={
                    **_pid_info(ship.pid),
                    "measurement_lag_s": lag,
                    "gain_adaptation_s": ship.gain_adaptation_s,
                    "delay_adaptation_range_s": ship.delay_adaptation_range_s,
                    "belt_length_m": ship.belt_length_m,
                    "setpoint_feedforward": ship.setpoint_feedforward,
                },
            ),
            "ideal_sp": ideal_spec(ship, truth),
        }
    )
    add_noise_to_current(specs, nominal, ship)
    return specs


ROWS = ("pid", "pid_eq18", "paper_sp", "shipped_sp", "ideal_sp")


def lag_settling_s(lags_s: Sequence[float], band: float, step_s: float = 1e-3) -> float:
    """2 % (``band``) settling time (s) of the unit step through the cascade of first-order
    lags ``lags_s`` (s): the least a perfect step of the cut rate needs after the delay."""
    taus = [t for t in lags_s if t > 0.0]
    if not taus:
        return 0.0
    f = first_order_lags(taus, step_s)
    x = f.steady_state(0.0)
    n = round(20.0 * sum(taus) / step_s) + 1
    last_out = 0
    for k in range(n):
        if abs(f.output(x, 1.0) - 1.0) > band:
            last_out = k + 1
        x = f.advance(x, 1.0)
    return last_out * step_s


def step_band_rel(sc: Scenario) -> float:
    """The settling band of scenario ``sc`` relative to its change: ``BAND r1 / |r1 - r0|``
    (the 2 % band is of the final set-point, not of the step)."""
    return BAND * abs(sc.r1) / abs(sc.r1 - sc.r0)


def floor_of(delay_s: float, lags_s: Sequence[float], band_rel: float) -> dict[str, float]:
    """The settling floors at a true delay ``delay_s`` (s): nothing reaches the scale before
    the delay (``pure_delay_s``); a perfect step of the cut rate settles within ``band_rel``
    (of the change) after the delay plus the lags' own settling (``delay_plus_lag_s``)."""
    return {
        "pure_delay_s": round(delay_s, 3),
        "delay_plus_lag_s": round(delay_s + lag_settling_s(lags_s, band_rel), 3),
        "band_of_change": round(band_rel, 4),
    }


# ------------------------------------------------------------------------------------------
# runs (two worker processes)


DELAY_ERRORS = (-0.20, -0.10, 0.0, TRUE_DELAY_FACTOR - 1.0, 0.10, 0.20)
GAIN_ERRORS = (-0.30, -0.20, -0.10, 0.0, 0.10, 0.20, 0.30)
GRID_NOTE = "full grid: every delay error x every gain error, the step at each point"
NOMINAL_POINT = (TRUE_DELAY_FACTOR - 1.0, 0.0)
WORKERS = 2


def point_config(base: SimGatewayConfig, delay_error: float, gain_error: float) -> SimGatewayConfig:
    """``base`` with the true belt delay ``(1 + delay_error)`` times the nominal one and the
    true output gain ``(1 + gain_error)`` times the nominal one (the pile density scales the
    cut rate ``q = rho h' L delta |omega|`` and nothing else: the cutting force depends on the
    bench height, not on the density)."""

    def edit(d: dict[str, Any]) -> None:
        d["sim"]["belt"]["delay_s"] = (1.0 + delay_error) * base.plant.delay_s
        d["sim"]["pile"]["density_t_m3"] = (1.0 + gain_error) * base.sim.pile.density_t_m3

    return _variant(base, edit)


@dataclass(frozen=True)
class Task:
    """One closed-loop run: scenario, row, Eq 32 inserted, the plant point (delay and gain
    errors, fractions) and whether to return the trace."""

    scenario: str
    controller: str
    eq32: bool
    delay_error: float
    gain_error: float
    keep_trace: bool


@dataclass
class Run:
    """One closed-loop run and its metrics."""

    task: Task
    trace: ClosedLoopTrace | None
    metrics: dict[str, Any]
    wall_s: float


@dataclass(frozen=True, eq=False)
class Context:
    """What every worker needs (inherited through fork)."""

    base: SimGatewayConfig
    shipped: ReclaimController
    specs: dict[str, ControllerSpec]
    scenarios: dict[str, Scenario]
    eq32: Eq32Plant


_CTX: Context | None = None


def run_task(task: Task) -> Run:
    """Run one :class:`Task` against the nonlinear simulator."""
    ctx = _CTX
    assert ctx is not None, "the context is set before the workers fork"
    t_run = time.perf_counter()
    cfg = point_config(ctx.base, task.delay_error, task.gain_error)
    sc = ctx.scenarios[task.scenario]
    setpoint = float(cfg.controller.setpoint_t_h)
    if task.controller == "ideal_sp":
        spec = ideal_spec(ctx.shipped.params.smith, linearised_truth(cfg, setpoint, THETA_OP_DEG))
    else:
        spec = ctx.specs[task.controller]
    sim_cfg = sim_variant(cfg, initial_angle_deg=sc.initial_angle_deg, random_pile=sc.random_pile)
    faults = FaultSchedule()
    if sc.kind == "density":
        faults.add(DensityStep(at_s=sc.event_s, factor=DENSITY_FACTOR))
    step, state = make_step(
        spec,
        ctx.shipped,
        auto_from_s=sc.auto_from_s,
        # The pre-roll delivers about the same rate whatever the gain error.
        manual_current_ma=sc.manual_current_ma / (1.0 + task.gain_error),
        ramp_limit=sc.ramp_limit,
        angle_deg=sc.initial_angle_deg,
    )
    _, tr = run_closed_loop(
        SimulatedReclaimer(sim_cfg, faults),
        step,
        state,
        rate_hz=float(cfg.loop.rate_hz),
        duration_s=sc.duration_s,
        setpoint=sc.setpoint,
        speed_perturbation=ctx.eq32.g_delta_s if task.eq32 else None,
    )
    if sc.kind == "pass":
        m = pass_metrics(tr, sc, cfg, cfg.sim.belt.delay_s)
    else:
        m = response_metrics(
            tr,
            t_from=sc.event_s,
            t_to=sc.duration_s,
            r0=sc.r0,
            r1=sc.r1,
            disturbance=(DENSITY_FACTOR - 1.0) * sc.r1 if sc.kind == "density" else None,
            current_limit_ma=float(cfg.controller.current_limit_ma),
            rate_hz=float(cfg.loop.rate_hz),
        )
    return Run(task, tr if task.keep_trace else None, m, time.perf_counter() - t_run)


def plan(scs: dict[str, Scenario]) -> list[Task]:
    """Every run: the four scenarios at the nominal point, the step with Eq 32 inserted, and
    the step over the sweep grid (the nominal point's step is the scenario run)."""
    de0, ge0 = NOMINAL_POINT
    tasks = [Task(sc, c, False, de0, ge0, True) for sc in scs for c in ROWS]
    tasks += [Task("step", c, True, de0, ge0, True) for c in ROWS]
    for de, ge in itertools.product(DELAY_ERRORS, GAIN_ERRORS):
        if (de, ge) != NOMINAL_POINT:
            tasks += [Task("step", c, False, de, ge, False) for c in ROWS]
    # Longest first, so the two workers finish together.
    return sorted(tasks, key=lambda t: -scs[t.scenario].duration_s)


def run_all(ctx: Context, tasks: list[Task], workers: int = WORKERS) -> list[Run]:
    """Run ``tasks`` on ``workers`` forked processes (the context is inherited)."""
    import multiprocessing

    global _CTX
    _CTX = ctx
    runs: list[Run] = []
    with multiprocessing.get_context("fork").Pool(workers) as pool:
        for r in pool.imap_unordered(run_task, tasks):
            runs.append(r)
            m, t = r.metrics, r.task
            if t.keep_trace:
                print(
                    f"  {t.scenario:8s} {t.controller + ('+eq32' if t.eq32 else ''):16s} "
                    f"settle {m['settling_s']!s:>8} os {m['overshoot']:7.3f} "
                    f"IAE {m['iae_t_h_s']:9.0f} stable {m['stable']!s:5} ({r.wall_s:.1f} s)",
                    flush=True,
                )
            elif len(runs) % 25 == 0:
                print(f"  ... {len(runs)}/{len(tasks)} runs", flush=True)
    return runs


# ------------------------------------------------------------------------------------------
# report


def _find(
    runs: list[Run],
    scenario: str,
    controller: str,
    *,
    eq32: bool = False,
    point: tuple[float, float] = NOMINAL_POINT,
) -> Run:
    for r in runs:
        t = r.task
        if (
            (t.scenario, t.controller, t.eq32) == (scenario, controller, eq32)
            and math.isclose(t.delay_error, point[0], abs_tol=1e-9)
            and math.isclose(t.gain_error, point[1], abs_tol=1e-9)
        ):
            return r
    raise KeyError((scenario, controller, eq32, point))


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return round(a / b, 4)


def _beats(a: dict[str, Any], b: dict[str, Any]) -> tuple[bool, bool]:
    """(settles sooner, smaller IAE) of metrics ``a`` against ``b``; never settling is worst."""
    sa = math.inf if a["settling_s"] is None else a["settling_s"]
    sb = math.inf if b["settling_s"] is None else b["settling_s"]
    return bool(sa < sb), bool(a["iae_t_h_s"] < b["iae_t_h_s"])


def _where(loss: dict[str, Any]) -> str:
    """A loss's place: its scenario, or its sweep point."""
    if "scenario" in loss:
        return str(loss["scenario"])
    return f"delay {_pct(loss['delay_error'])} gain {_pct(loss['gain_error'])}"


def _pct(x: float) -> str:
    return f"{100 * x:+.0f} %"


def sweep_table(
    runs: list[Run], truth_lags: Sequence[float], base: SimGatewayConfig, step: Scenario
) -> list[dict[str, Any]]:
    """Per grid point: the floor and each row's settling, overshoot, IAE, stable."""
    out = []
    band_rel = step_band_rel(step)
    for de, ge in itertools.product(DELAY_ERRORS, GAIN_ERRORS):
        row: dict[str, Any] = {
            "delay_error": round(de, 4),
            "gain_error": round(ge, 4),
            "true_delay_s": round((1.0 + de) * base.plant.delay_s, 4),
            "floor": floor_of((1.0 + de) * base.plant.delay_s, truth_lags, band_rel),
        }
        for c in ROWS:
            m = _find(runs, "step", c, point=(de, ge)).metrics
            row[c] = {k: m[k] for k in ("settling_s", "overshoot", "iae_t_h_s", "stable")}
        out.append(row)
    return out


def _losses(
    runs: list[Run], sweep: list[dict[str, Any]], scs: dict[str, Scenario], pid: str
) -> list[dict[str, Any]]:
    """The scenarios and sweep points where the shipped predictor does not beat row ``pid``
    in both settling and IAE."""
    pairs: list[tuple[dict[str, Any], dict[str, Any], dict[str, Any]]] = []
    for scname in scs:
        a = _find(runs, scname, "shipped_sp").metrics
        pairs.append(({"scenario": scname}, a, _find(runs, scname, pid).metrics))
    for p in sweep:
        where = {"delay_error": p["delay_error"], "gain_error": p["gain_error"]}
        pairs.append((where, p["shipped_sp"], p[pid]))
    losses = []
    for where, a, b in pairs:
        s_ok, i_ok = _beats(a, b)
        if not (s_ok and i_ok):
            losses.append(
                {
                    **where,
                    "settling": s_ok,
                    "iae": i_ok,
                    "shipped": {k: a[k] for k in ("settling_s", "iae_t_h_s")},
                    pid: {k: b[k] for k in ("settling_s", "iae_t_h_s")},
                }
            )
    return losses


def _sweep_ratios(
    sweep: list[dict[str, Any]], inside: Callable[[dict[str, Any]], bool]
) -> list[tuple[float, dict[str, Any]]]:
    """(shipped settling / ideal settling, point) for the sweep points ``inside`` selects;
    never settling counts as infinity."""
    out = []
    for p in sweep:
        if inside(p):
            r = _ratio(p["shipped_sp"]["settling_s"], p["ideal_sp"]["settling_s"])
            out.append((math.inf if r is None else r, p))
    return out


def _ratio_target(
    name: str, ratios: list[tuple[float, dict[str, Any]]], limit: float, note: str
) -> dict[str, Any]:
    """A settling-ratio target over sweep points: the worst ratio, where, the failing points."""
    worst, wp = max(ratios, key=lambda x: x[0])
    failing = [
        {
            "delay_error": p["delay_error"],
            "gain_error": p["gain_error"],
            "ratio": None if not math.isfinite(r) else r,
            "shipped_settling_s": p["shipped_sp"]["settling_s"],
            "shipped_overshoot": p["shipped_sp"]["overshoot"],
        }
        for r, p in ratios
        if not r <= limit
    ]
    t: dict[str, Any] = {
        "name": name,
        "measured": {
            "worst_ratio": None if not math.isfinite(worst) else worst,
            "worst_at": {
                "delay_error": wp["delay_error"],
                "gain_error": wp["gain_error"],
                "shipped_settling_s": wp["shipped_sp"]["settling_s"],
                "ideal_settling_s": wp["ideal_sp"]["settling_s"],
            },
            "points": len(ratios),
            "failing_points": failing,
            "note": note,
        },
        "limit": limit,
        "passed": not failing,
    }
    if failing:
        t["reason"] = (
            f"{len(failing)} of {len(ratios)} points above {limit:g}x the ideal; worst "
            f"{t['measured']['worst_ratio']} at delay {_pct(wp['delay_error'])}, gain "
            f"{_pct(wp['gain_error'])}"
        )
    return t


def density_iae_floor_t_h_s(delta_t_h: float, delay_s: float) -> float:
    """The least IAE ((t/h) s) any causal controller leaves after a step of ``delta_t_h``
    (t/h) in the rate cut at the wheel (a density step), the true delay ``delay_s`` (s) ahead
    of the scale: the step reaches the scale one delay later, and a correction made at once
    from then on reaches it another delay later; through unit-gain lags the error between the
    two arrivals integrates to ``delta * delay`` whatever the lags (perfect knowledge, no
    current or slew limit)."""
    return abs(delta_t_h) * delay_s


def targets(
    runs: list[Run],
    sweep: list[dict[str, Any]],
    scs: dict[str, Scenario],
    *,
    true_delay_s: float,
    before: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """The targets of issues 12 and 19, measured, with their verdicts; ``before``: the
    sweep before issue 19 (``bench/control_sweep_before.json``), put beside the grid."""
    out: list[dict[str, Any]] = []
    # 1. nominal: shipped within 1.05x the ideal
    nom_ship = _find(runs, "step", "shipped_sp").metrics["settling_s"]
    nom_ideal = _find(runs, "step", "ideal_sp").metrics["settling_s"]
    nominal_ratio = _ratio(nom_ship, nom_ideal)
    t0: dict[str, Any] = {
        "name": "shipped_settling_within_1.05x_ideal_at_the_nominal_point",
        "measured": {
            "ratio": nominal_ratio,
            "shipped_settling_s": nom_ship,
            "ideal_settling_s": nom_ideal,
        },
        "limit": 1.05,
        "passed": nominal_ratio is not None and nominal_ratio <= 1.05,
    }
    if not t0["passed"]:
        t0["reason"] = f"nominal ratio {nominal_ratio} > 1.05"
    out.append(t0)
    # 2. +-10 % delay x +-20 % gain: within 1.5x the ideal at every point
    out.append(
        _ratio_target(
            "shipped_settling_within_1.5x_ideal_over_10pct_delay_20pct_gain",
            _sweep_ratios(
                sweep,
                lambda p: (
                    abs(p["delay_error"]) <= 0.10 + 1e-9 and abs(p["gain_error"]) <= 0.20 + 1e-9
                ),
            ),
            1.5,
            "every point with |delay error| <= 10 % and |gain error| <= 20 %",
        )
    )
    # 3. the full grid: within 2x the ideal and stable everywhere
    t_grid = _ratio_target(
        "shipped_settling_within_2x_ideal_and_stable_over_the_full_grid",
        _sweep_ratios(sweep, lambda p: True),
        2.0,
        GRID_NOTE,
    )
    unstable = [
        {"delay_error": p["delay_error"], "gain_error": p["gain_error"]}
        for p in sweep
        if not p["shipped_sp"]["stable"]
    ]
    t_grid["measured"]["unstable_points"] = unstable
    if unstable:
        t_grid["passed"] = False
        t_grid["reason"] = "; ".join(
            x for x in (t_grid.get("reason"), f"{len(unstable)} points not stable") if x
        )
    if before is not None:
        old = _sweep_ratios(before["points"], lambda p: True)
        old_inner = [
            r
            for r, p in old
            if abs(p["delay_error"]) <= 0.10 + 1e-9 and abs(p["gain_error"]) <= 0.20 + 1e-9
        ]
        new = [r for r, _ in _sweep_ratios(sweep, lambda p: True)]
        t_grid["measured"]["before_issue_19"] = {
            "commit": before.get("commit"),
            "worst_ratio": max(r for r, _ in old),
            "points_above_1.5x": sum(1 for r, _ in old if r > 1.5),
            "inner_points_above_1.5x": sum(1 for r in old_inner if r > 1.5),
            "now_points_above_1.5x": sum(1 for r in new if r > 1.5),
        }
    out.append(t_grid)
    # 4. shipped beats both fair PIDs (rows 1 and 2) in settling and IAE everywhere
    comparisons = len(scs) + len(sweep)
    measured: dict[str, Any] = {"comparisons_per_row": comparisons}
    reasons = []
    for row in ("pid", "pid_eq18"):
        losses = _losses(runs, sweep, scs, row)
        measured[row] = {"won": comparisons - len(losses), "lost": losses}
        if losses:
            reasons.append(
                f"{len(losses)} of {comparisons} not won against {row} "
                f"({', '.join(_where(x) for x in losses)})"
            )
    t2: dict[str, Any] = {
        "name": "shipped_beats_both_fair_pids_in_settling_and_iae_in_every_scenario_and_the_sweep",
        "measured": measured,
        "limit": "every comparison won against rows 1 and 2 (settling and IAE)",
        "passed": not reasons,
    }
    if reasons:
        t2["reason"] = "; ".join(reasons)
    out.append(t2)
    # 5. load-disturbance rejection against its floor (a report)
    dens = scs["density"]
    delta = (DENSITY_FACTOR - 1.0) * dens.r1
    floor_iae = density_iae_floor_t_h_s(delta, true_delay_s)
    rows_iae = {c: _find(runs, "density", c).metrics["iae_t_h_s"] for c in ROWS}
    out.append(
        {
            "name": "density_step_iae_over_its_floor",
            "measured": {
                "density_step_t_h": delta,
                "true_delay_s": true_delay_s,
                "floor_iae_t_h_s": round(floor_iae, 1),
                "floor_is": "delta x true delay: the step reaches the scale one delay late and "
                "a correction made at once another delay later (perfect knowledge, no limits)",
                "iae_t_h_s": rows_iae,
                "iae_over_floor": {c: _ratio(v, floor_iae) for c, v in rows_iae.items()},
            },
            "limit": None,
            "passed": None,
            "verdict": "reported, no pass/fail (the issue asks for the ratio)",
        }
    )
    # 3. the paper's predictor reported beside the shipped one
    beside: dict[str, Any] = {}
    for scname in scs:
        a = _find(runs, scname, "shipped_sp").metrics
        b = _find(runs, scname, "paper_sp").metrics
        beside[scname] = {
            "shipped_settling_s": a["settling_s"],
            "paper_settling_s": b["settling_s"],
            "shipped_overshoot": a["overshoot"],
            "paper_overshoot": b["overshoot"],
            "shipped_iae_t_h_s": a["iae_t_h_s"],
            "paper_iae_t_h_s": b["iae_t_h_s"],
            "iae_ratio_shipped_over_paper": _ratio(a["iae_t_h_s"], b["iae_t_h_s"]),
        }
    sweep_iae = [
        (_ratio(p["shipped_sp"]["iae_t_h_s"], p["paper_sp"]["iae_t_h_s"]), p) for p in sweep
    ]
    beside["sweep_iae_ratio_shipped_over_paper"] = {
        "min": min(r for r, _ in sweep_iae if r is not None),
        "max": max(r for r, _ in sweep_iae if r is not None),
    }
    beside["sweep_points_paper_never_settles"] = sum(
        1 for p in sweep if p["paper_sp"]["settling_s"] is None
    )
    beside["sweep_points_shipped_never_settles"] = sum(
        1 for p in sweep if p["shipped_sp"]["settling_s"] is None
    )
    t3: dict[str, Any] = {
        "name": "paper_sp_reported_beside_shipped",
        "measured": beside,
        "limit": None,
        "passed": None,
        "verdict": "reported, no pass/fail: the gain from the adaptation is the difference",
    }
    out.append(t3)
    return out


def build_report(
    *,
    cfg: SimGatewayConfig,
    truth: Truth,
    specs: dict[str, ControllerSpec],
    scs: dict[str, Scenario],
    runs: list[Run],
    sweep: list[dict[str, Any]],
    wall_s: float,
    runs_wall_s: float,
    before: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON report: plant, rows, the table, the Eq 32 step, the sweep, targets;
    ``before``: the sweep before issue 19, for the targets' comparison."""
    table: dict[str, Any] = {}
    for c in ROWS:
        table[c] = {}
        for scname in scs:
            m = _find(runs, scname, c).metrics
            table[c][scname] = m
    eq32_step = {c: _find(runs, "step", c, eq32=True).metrics for c in ROWS}
    floor = floor_of(truth.delay_s, truth.lags_s, step_band_rel(scs["step"]))
    ideal_settle = table["ideal_sp"]["step"]["settling_s"]
    pid_settle = table["pid"]["step"]["settling_s"]
    summary = {
        c: {
            "settling_s": table[c]["step"]["settling_s"],
            "overshoot": table[c]["step"]["overshoot"],
            "iae_t_h_s": table[c]["step"]["iae_t_h_s"],
            "settling_over_ideal": _ratio(table[c]["step"]["settling_s"], ideal_settle),
            "settling_over_pure_delay": _ratio(
                table[c]["step"]["settling_s"], floor["pure_delay_s"]
            ),
            "settling_over_pid": _ratio(table[c]["step"]["settling_s"], pid_settle),
            "iae_over_pid": _ratio(
                table[c]["step"]["iae_t_h_s"], table["pid"]["step"]["iae_t_h_s"]
            ),
        }
        for c in ROWS
    }
    report_targets = targets(runs, sweep, scs, true_delay_s=truth.delay_s, before=before)
    return {
        "benchmark": "control",
        "description": __doc__.split("\n\n")[0] if __doc__ else "",
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "workers": WORKERS,
        },
        "wall_s": round(wall_s, 1),
        "runs_wall_s": round(runs_wall_s, 1),
        "closed_loop_runs": len(runs),
        "plant": {
            "loop_rate_hz": cfg.loop.rate_hz,
            "nominal_delay_s": cfg.plant.delay_s,
            "true_delay_s": truth.delay_s,
            "true_delay_factor": TRUE_DELAY_FACTOR,
            "belt_spreading_s": cfg.sim.belt.spreading_time_constant_s,
            "transmitter_filter_s": cfg.sim.loadcell.filter_time_constant_s,
            "model_measurement_lag_s": cfg.plant.measurement_lag_s,
            "loadcell_rate_hz": cfg.sim.devices.loadcell_rate_hz,
            "loadcell_noise_std_t_h": cfg.sim.loadcell.noise_std_t_h,
            "theta_op_deg": THETA_OP_DEG,
        },
        "floor_nominal": floor,
        "step_nominal_summary": summary,
        "linearised_truth": {
            "operating_point": {
                "rate_t_h": cfg.controller.setpoint_t_h,
                "theta_deg": THETA_OP_DEG,
                "current_ma": round(truth.current_ma, 4),
                "speed_deg_s": round(truth.speed_deg_s, 5),
            },
            "k_t_h_per_deg_s": round(truth.k_t_h_per_deg_s, 2),
            "dc_gain_deg_s_per_ma": round(truth.dc_gain_deg_s_per_ma, 5),
            "nominal_dc_gain_deg_s_per_ma": round(
                NominalModel.from_config(cfg).dc_gain_deg_s_per_ma(), 5
            ),
            "natural_frequency_rad_s": round(truth.natural_frequency_rad_s, 3),
            "damping": round(truth.damping, 4),
        },
        "controllers": {
            name: {
                "row": spec.row,
                "description": spec.description,
                **spec.info,
                "eq18_shipped_uncertainty": _robust_info(spec.robust),
            }
            for name, spec in specs.items()
        },
        "scenarios_description": {k: v.description for k, v in scs.items()},
        "table": table,
        "step_with_eq32": eq32_step,
        "sweep": {
            "scenario": "step",
            "delay_errors": list(DELAY_ERRORS),
            "grid_note": GRID_NOTE,
            "gain_errors": list(GAIN_ERRORS),
            "gain_error_is": "sim.pile.density_t_m3 scaled by (1 + gain error): the true "
            "k(theta); the pre-roll current is scaled by 1/(1 + gain error)",
            "delay_error_is": "sim.belt.delay_s = (1 + delay error) plant.delay_s",
            "ideal_sp": "re-built at every point on that point's linearised truth",
            "points": sweep,
        },
        "targets": report_targets,
    }


# ------------------------------------------------------------------------------------------
# figures

COLOURS = {
    "setpoint": "0.35",
    "pid": "tab:red",
    "pid_eq18": "tab:orange",
    "paper_sp": "tab:purple",
    "shipped_sp": "tab:blue",
    "ideal_sp": "tab:green",
}


def _label(c: str, m: dict[str, Any], kind: str) -> str:
    s = m["settling_s"]
    tag = f"settles {s:.1f} s" if s is not None else "never settles"
    if kind == "density":
        tag += f", IAE {m['iae_t_h_s'] / 3600:.2f} t"
    else:
        tag += f", OS {100 * m['overshoot']:.0f} %"
    return f"{c}: {tag}" + ("" if m["stable"] else " (UNSTABLE)")


def plot_fig7(
    runs: list[Run], scs: dict[str, Scenario], floor: dict[str, float], out: Path
) -> None:
    """The Fig 7 style figure: the four scenarios, the step with Eq 32, the step's current."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(3, 2, figsize=(14, 14))
    panels = (
        (axs[0, 0], "step", False, "(a) set-point step 1500 -> 2000 t/h (Fig 7)"),
        (axs[0, 1], "step", True, "(b) the same with Eq 32 inserted in the plant"),
        (axs[1, 0], "ramp", False, "(c) set-point ramp 20 t/h/s"),
        (axs[1, 1], "density", False, "(d) density step +15 % (disturbance)"),
        (axs[2, 0], "pass", False, "(e) full slew pass with a reversal (random pile)"),
    )
    for ax, scname, e, title in panels:
        sc = scs[scname]
        t0 = sc.event_s
        last = None
        for c in ROWS:
            r = _find(runs, scname, c, eq32=e)
            assert r.trace is not None
            ax.plot(
                r.trace.t_s - t0,
                r.trace.rate_t_h,
                color=COLOURS[c],
                lw=1.2,
                label=_label(c, r.metrics, sc.kind),
            )
            last = r
        assert last is not None and last.trace is not None
        ax.plot(
            last.trace.t_s - t0,
            last.trace.setpoint_t_h,
            color=COLOURS["setpoint"],
            lw=1,
            ls="--",
            label="set-point",
        )
        if scname == "step":
            for key, ls in (("pure_delay_s", ":"), ("delay_plus_lag_s", "-.")):
                ax.axvline(floor[key], color="k", lw=0.8, ls=ls, label=f"{key} {floor[key]:.2f} s")
        ax.set_title(title)
        ax.set_ylabel("delivered rate (noise-free), t/h")
        ax.set_xlabel("time after the event, s" if scname != "pass" else "time, s")
        if scname != "pass":
            ax.set_xlim(-10, 90 if scname != "ramp" else 140)
    r = _find(runs, "pass", "shipped_sp")
    assert r.trace is not None
    ax2 = axs[2, 0].twinx()
    ax2.plot(r.trace.t_s, r.trace.angle_deg, color="0.7", lw=0.8)
    ax2.set_ylabel("slew angle, deg (grey)")
    ax = axs[2, 1]
    for c in ROWS:
        r = _find(runs, "step", c)
        assert r.trace is not None
        ax.plot(
            r.trace.t_s - scs["step"].event_s,
            np.abs(r.trace.command_ma),
            color=COLOURS[c],
            lw=1,
            label=c,
        )
    ax.set_xlim(-10, 90)
    ax.set_ylabel("|valve current|, mA")
    ax.set_xlabel("time after the event, s")
    ax.set_title("(f) valve current on the set-point step")
    for a in axs.flat:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7.5, loc="best")
    fig.suptitle(
        "Reclaim-rate control on the nonlinear simulator, true delay "
        f"{TRUE_DELAY_FACTOR:g} x nominal: five rows with the same plant knowledge",
        fontsize=13,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def _ratio_grid(points: list[dict[str, Any]]) -> FloatArray:
    """Shipped settling over ideal settling on the (delay error x gain error) grid; NaN where
    a point is missing, inf where the shipped predictor never settles."""
    grid = np.full((len(DELAY_ERRORS), len(GAIN_ERRORS)), np.nan)
    for p in points:
        i = next(
            (
                k
                for k, d in enumerate(DELAY_ERRORS)
                if math.isclose(d, p["delay_error"], abs_tol=1e-6)
            ),
            None,
        )
        j = next(
            (
                k
                for k, g in enumerate(GAIN_ERRORS)
                if math.isclose(g, p["gain_error"], abs_tol=1e-6)
            ),
            None,
        )
        if i is not None and j is not None:
            r = _ratio(p["shipped_sp"]["settling_s"], p["ideal_sp"]["settling_s"])
            grid[i, j] = np.inf if r is None else r
    return grid


def _plot_ratio_grid(ax: Any, grid: FloatArray, title: str) -> Any:
    """One heat map of settling ratios, each cell labelled, the +-10 % x +-20 % box drawn."""
    shown = np.where(np.isinf(grid), 3.0, grid)
    im = ax.imshow(shown, cmap="RdYlGn_r", vmin=1.0, vmax=2.5, origin="lower", aspect="auto")
    for i in range(grid.shape[0]):
        for j in range(grid.shape[1]):
            v = grid[i, j]
            text = "-" if np.isnan(v) else ("never" if np.isinf(v) else f"{v:.2f}")
            ax.text(j, i, text, ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(GAIN_ERRORS)), [_pct(g) for g in GAIN_ERRORS])
    ax.set_yticks(range(len(DELAY_ERRORS)), [_pct(d) for d in DELAY_ERRORS])
    ax.set_xlabel("true output-gain error")
    ax.set_ylabel("true delay error")
    rows = [i for i, d in enumerate(DELAY_ERRORS) if abs(d) <= 0.10 + 1e-9]
    cols = [j for j, g in enumerate(GAIN_ERRORS) if abs(g) <= 0.20 + 1e-9]
    from matplotlib.patches import Rectangle

    ax.add_patch(
        Rectangle(
            (cols[0] - 0.5, rows[0] - 0.5),
            len(cols),
            len(rows),
            fill=False,
            lw=2,
            ec="k",
        )
    )
    ax.set_title(title, fontsize=10)
    return im


def plot_sweep(
    sweep: list[dict[str, Any]], out: Path, before: dict[str, Any] | None = None
) -> None:
    """Top: the shipped predictor's settling over the ideal's on the whole grid, before issue
    19 (``before``) and now (box: +-10 % delay x +-20 % gain, target 1.5x; elsewhere 2x).
    Below: settling time and IAE of each row along the delay-error axis (gain error 0) and the
    gain-error axis (the benchmark's delay error), with the floors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(13, 14))
    top = fig.subplots(1, 2, gridspec_kw={"bottom": 0.68, "top": 0.95})
    if before is not None:
        _plot_ratio_grid(
            top[0],
            _ratio_grid(before["points"]),
            f"before issue 19 ({before.get('commit', '?')}): shipped / ideal settling",
        )
    else:
        top[0].set_axis_off()
        top[0].text(0.5, 0.5, "no earlier sweep", ha="center")
    im = _plot_ratio_grid(top[1], _ratio_grid(sweep), "now: shipped / ideal settling")
    fig.colorbar(im, ax=list(top), shrink=0.8)
    axs = fig.subplots(2, 2, gridspec_kw={"bottom": 0.05, "top": 0.6})
    de0, ge0 = NOMINAL_POINT
    axes = (
        (
            "delay_error",
            [p for p in sweep if math.isclose(p["gain_error"], ge0, abs_tol=1e-9)],
            f"true delay error (gain error {_pct(ge0)})",
        ),
        (
            "gain_error",
            [p for p in sweep if math.isclose(p["delay_error"], de0, abs_tol=1e-9)],
            f"true output-gain error (delay error {_pct(de0)})",
        ),
    )
    for col, (key, pts, xlabel) in enumerate(axes):
        x = np.array([100 * p[key] for p in pts])
        for c in ROWS:
            settle = [p[c]["settling_s"] for p in pts]
            y = np.array([np.nan if v is None else v for v in settle], dtype=float)
            axs[0, col].plot(x, y, "o-", color=COLOURS[c], label=c)
            never = [xi for xi, v in zip(x, settle, strict=True) if v is None]
            if never:
                axs[0, col].plot(never, [145.0] * len(never), "x", color=COLOURS[c], ms=9)
            axs[1, col].plot(
                x, [p[c]["iae_t_h_s"] / 3600.0 for p in pts], "o-", color=COLOURS[c], label=c
            )
        for fkey, ls in (("pure_delay_s", ":"), ("delay_plus_lag_s", "-.")):
            axs[0, col].plot(x, [p["floor"][fkey] for p in pts], ls=ls, color="k", label=fkey)
        axs[0, col].set_ylabel("2 % settling time, s (x at top: never settles)")
        axs[1, col].set_ylabel("IAE after the step, t")
        for r in range(2):
            axs[r, col].set_xlabel(xlabel + ", %")
            axs[r, col].grid(True, alpha=0.3)
            axs[r, col].legend(fontsize=8)
        axs[0, col].set_ylim(0, 150)
    fig.suptitle("Robustness sweep: 500 t/h set-point step on the nonlinear simulator", fontsize=13)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


# ------------------------------------------------------------------------------------------
# main


def equal_ms_target(eq: dict[str, Any]) -> dict[str, Any]:
    """The equal-Ms comparison (:mod:`bench._equal_ms`, linear, nominal plant) as a target:
    reported at each of its three Ms values with the PID and the predictor each tuned to that
    Ms; passes when all three are there with the constraint active (Ms on target)."""
    designs = eq["designs"]
    per_ms = {round(r["ms"], 3): r for r in eq["summary"]["per_ms"]}
    sens = {round(r["ms"], 3): r for r in eq["summary"]["delay_sensitivity"]}
    rows: dict[str, Any] = {}
    missing = []
    for ms in eq_report_ms(eq):
        key = round(ms, 3)
        found = {
            k: next((d for d in designs[k] if math.isclose(d["target_ms"], ms)), None)
            for k in ("pid", "sp_pid")
        }
        pid, sp = found["pid"], found["sp_pid"]
        if pid is None or sp is None or key not in per_ms or key not in sens:
            missing.append(ms)
            continue
        on_target = all(
            d["constraint_active"] and abs(d["ms"] - ms) <= 0.01 * ms for d in (pid, sp)
        )
        if not on_target:
            missing.append(ms)
        rows[f"{ms:g}"] = {
            "j": {"pid": pid["j"], "sp_pid": sp["j"]},
            "lower_j": per_ms[key]["pid_vs_sp_pid"]["lower_j"],
            "sp_advantage_pct": per_ms[key]["pid_vs_sp_pid"]["sp_advantage_pct"],
            "more_sensitive_to_delay_error": sens[key]["more_sensitive_by_iae_pm20"],
            "delay_margin_increase_rel": sens[key]["delay_margin_increase_rel"],
            "ms_on_target": on_target,
        }
    t: dict[str, Any] = {
        "name": "equal_ms_comparison_reported_at_three_ms_values",
        "measured": {
            "per_ms": rows,
            "shipped_primary_in_sp": {
                k: eq["shipped"].get(k)
                for k in (
                    "ms",
                    "iae_setpoint_t_h_s",
                    "iae_input_t_h_s",
                    "density_over_floor",
                    "delay_margin_increase_s",
                    "delay_margin_decrease_s",
                )
            },
            "details": "logs/bench/equal_ms.json, logs/bench/equal_ms_pareto.png",
        },
        "limit": "PID and Smith predictor tuned to each Ms, the constraint active",
        "passed": not missing and len(rows) == 3,
    }
    if not t["passed"]:
        t["reason"] = f"not reported on target at Ms {missing or 'all'}"
    return t


def eq_report_ms(eq: dict[str, Any]) -> list[float]:
    """The Ms values the comparison reports in full (from its ``evaluated`` keys)."""
    out = sorted({float(k.split("@")[1]) for k in eq["evaluated"] if k.startswith("pid@")})
    return out


def load_before(path: Path = BEFORE_JSON) -> dict[str, Any] | None:
    """The sweep before issue 19 (None, with a line on stderr, if it cannot be read)."""
    try:
        data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data["points"], list):
            raise TypeError("points is not a list")
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"control: no earlier sweep to compare with ({path}: {e})", file=sys.stderr)
        return None
    return data


def _with_feedforward(d: dict[str, Any]) -> None:
    d["controller"]["setpoint_feedforward"] = True


def main(argv: Sequence[str] | None = None) -> None:
    """Run the benchmark and write the JSON and the two figures (``--feedforward``: the same
    with ``controller.setpoint_feedforward`` on, into ``*_feedforward.*`` beside them, without
    the equal-Ms comparison, which is linear and one degree of freedom)."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m bench.control", description=__doc__)
    parser.add_argument(
        "--feedforward",
        action="store_true",
        help="turn controller.setpoint_feedforward on (outputs *_feedforward.*)",
    )
    args = parser.parse_args(argv)
    t_start = time.perf_counter()
    base = load_sim_config()
    out_json, out_png, out_sweep = OUT_JSON, OUT_PNG, OUT_SWEEP_PNG
    if args.feedforward:
        base = _variant(base, _with_feedforward)
        out_json, out_png, out_sweep = (
            p.with_name(f"{p.stem}_feedforward{p.suffix}")
            for p in (OUT_JSON, OUT_PNG, OUT_SWEEP_PNG)
        )
    cfg = bench_config(base)
    nominal = NominalModel.from_config(cfg)
    shipped = ReclaimController(ReclaimParams.from_config(cfg))
    setpoint = float(cfg.controller.setpoint_t_h)
    truth = linearised_truth(cfg, setpoint, THETA_OP_DEG)
    specs = build_specs(cfg, shipped, truth)
    scs = scenarios(setpoint)
    ctx = Context(base=base, shipped=shipped, specs=specs, scenarios=scs, eq32=eq32_plant(nominal))
    tasks = plan(scs)
    print(f"{len(tasks)} closed-loop runs on {WORKERS} workers ...", flush=True)
    t_runs = time.perf_counter()
    runs = run_all(ctx, tasks)
    runs_wall = time.perf_counter() - t_runs
    sweep = sweep_table(runs, truth.lags_s, base, scs["step"])
    before = load_before()
    report = build_report(
        cfg=cfg,
        truth=truth,
        specs=specs,
        scs=scs,
        runs=runs,
        sweep=sweep,
        wall_s=0.0,
        runs_wall_s=runs_wall,
        before=before,
    )
    report["setpoint_feedforward"] = bool(cfg.controller.setpoint_feedforward)
    plot_fig7(runs, scs, report["floor_nominal"], out_png)
    plot_sweep(sweep, out_sweep, before)
    if not args.feedforward:
        from bench import _equal_ms  # it imports this module: here, not at the top

        print("equal-Ms comparison (linear, nominal plant) ...", flush=True)
        report["targets"].append(equal_ms_target(_equal_ms.run_comparison(log=lambda _: None)))
    report["wall_s"] = round(time.perf_counter() - t_start, 1)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    for tgt in report["targets"]:
        verdict = {True: "PASS", False: "FAIL", None: "REPORTED"}[tgt["passed"]]
        print(f"target {tgt['name']}: {verdict} {tgt.get('reason', '')}")
    print(f"wrote {out_json}, {out_png}, {out_sweep} in {report['wall_s']:.1f} s wall")


if __name__ == "__main__":
    main()
