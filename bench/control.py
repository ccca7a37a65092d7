"""Control benchmark (paper Sec 5, Fig 7) -> logs/bench/control.json, logs/bench/control_fig7.png.

Units: rate in t/h, current in mA, angle in deg, speed in deg/s, time in s (simulated unless
named wall), frequency in rad/s, IAE in (t/h) s; |T_o Delta| is dimensionless.

Plant
    Every closed loop runs in simulated time against the nonlinear simulator
    (:class:`gateway.sim.plant.SimulatedReclaimer`: hydraulic slew drive, pile, belt, load
    cell, encoder) through :func:`gateway.sim.closedloop.run_closed_loop` at the shipped
    loop rate, the load cell read at its 20 Hz frame rate. The true belt delay is 5 % longer
    than the nominal one (``sim.belt.delay_s = 1.05 plant.delay_s``); the belt's spreading lag
    and the transmitter filter come on top, as on the machine.

Eq 32 inserted into the plant (controllers "+eq32")
    Additively on the slew speed: ``omega + G_Delta(s) i``, ``G_Delta(s)`` being the exact ZOH
    continuous equivalent of Eq 32 (read ``z^{+k}``; sampled at 15 Hz it *is* Eq 32), i the
    valve current (``speed_perturbation`` of :func:`~gateway.sim.closedloop.run_closed_loop`).
    The encoder reads the perturbed speed and angle, and the rate cut at the perturbed speed
    reaches the load cell through the belt and the transmitter (superposition through copies
    of those linear parts); the hydraulics and the pile do not see it. So the current -> speed
    dynamics become ``G_sim + G_Delta`` (``G_sim`` identifies as Eq 28's ``G_o``), the paper's
    ``G_* = G_o + G_Delta``. Not on the measured speed alone: that would not change the rate,
    the angle or the belt. Not as a filter ``G_*/G_o`` at the valve either: where the
    simulator's drive departs from ``G_o`` (lightly damped above ~10 rad/s) the two model
    errors would multiply instead of adding.

Plant settings
    ``benchmark``: as above. ``paper``: the paper's own setting (Eq 12: the measurement is the
    delayed cut rate, nothing else) - belt spreading and transmitter filter off, load cell read
    every tick, the predictors' models without a measurement lag; the true delay is still 5 %
    long. Used for the step only, to show the paper's point (below).

Scenarios (``benchmark`` setting; the set-point ramp limiter is off in the first three so
that a step is a step, the pass uses the shipped settings, limiter included)
    ``step``: running at 1500 t/h near 45 deg (the paper's operating point), slewing towards
    the centre, set-point step to 2000 t/h; homogeneous pile. ``ramp``: 1500 -> 2500 t/h at
    20 t/h/s. ``density``: at 2000 t/h the density steps by +15 % (``DensityStep``: the cut
    rate jumps 300 t/h, the load cell sees it one delay later). ``pass``: from rest beyond the
    low soft limit, a full slew pass to the high end, the reversal with the advance pause and
    the start of the next pass at 2000 t/h on the shipped random (+-3 %) pile.

Controllers
    ``pid`` (the same-run baseline): the best-tuned PID *without* a predictor, tuned here on
    the linear nominal model with the delay and the predictor's 0.7 s measurement lag
    (``k(45 deg) G_o(z) z^-390 L(z)`` at 50 Hz) for minimum
    ITAE with <= 10 % overshoot (differential evolution over kp, ki, kd, Tf plus a Nelder-Mead
    polish; responses by ``lfilter``); it runs as the daemon's controller with a null
    prediction model (:func:`~gateway.sim.closedloop.without_predictor`: same limits,
    anti-windup, bumpless transfer and sequencer). ``ideal_sp``: the shipped primary on the
    linearised truth - the simulator's drive linearised at 2000 t/h and 45 deg (Jacobian of
    the full hydraulic model plus the amplifier's current loop, 5 states), the true delay, the
    true k(theta) and the exact belt and transmitter lags on the delayed branch
    (:class:`~gateway.sim.closedloop.LaggedPredictionAdapter`). ``robust_sp``: the shipped
    configuration as the daemon runs it. Step only: two diagnostics (the shipped predictor
    with the true delay, with the linearised drive), and a sweep of primaries tuned by
    :func:`gateway.control.design.tune` on the nominal model with ``max|T_o Delta| <= 1, 2``
    and with the criterion off (``sp_itae_only``: ITAE only), each with and without Eq 32,
    in both settings.

Metrics per run (on the noise-free delivered rate, from the event on)
    10-90 % rise time of the change; 2 % settling time (Ogata: until the rate stays within
    2 % of the final set-point; null if it never does); overshoot as a fraction of the change
    (density step: the peak deviation over the disturbance); IAE against the set-point; peak
    |command|; ``stable``: over the last 30 s the rate's peak-to-peak <= 10 % of the set-point,
    the current's <= 0.5 mA and the valve never at its limit (pass: rms error while cutting
    <= 5 % of the set-point, current ripple about its 5 s mean <= 0.5 mA, valve never at its
    limit); ``max_t_delta``: max |T_o Delta| against the *default* Delta of
    :mod:`gateway.control.design` (Eq 32 and the design delay mismatch) at 45 deg, T_o being
    the primary loop of a predictor (on its own model) and the whole delayed loop for the
    plain PID (Eq 16); ``max_t_delta_actual``: the same against the Delta the loop meets
    (linearised simulator, true delay, the setting's lags, plus Eq 32 for "+eq32", relative to
    the controller's own model). Ratios to the PID of the same run are in ``ratios_to_pid``.

Run: ``python -m bench.control`` (about 2 minutes on 2 cores).
"""

from __future__ import annotations

import itertools
import json
import math
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from gateway.control.design import (
    LoopPolynomials,
    default_uncertainty,
    design_frequencies,
    loop_polynomials,
    tune,
)
from gateway.control.model import DelaySpec, DiscreteBoomModel, NominalModel
from gateway.control.pid import PidGains, PidParams
from gateway.control.reclaim import ReclaimController, ReclaimParams
from gateway.control.smith import SmithParams
from gateway.sim.closedloop import (
    ClosedLoopTrace,
    Eq32Plant,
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
TARGET_SETTLING_RATIO = 0.25
EVENT_S = 60.0
RAMP_T_H_S = 20.0
PASS_STEADY_FROM_S = 120.0
PASS_RMS_REL = 0.05
MAIN_CONTROLLERS = ("pid", "ideal_sp", "robust_sp")
DIAGNOSTICS = ("robust_sp_true_delay", "robust_sp_truth_boom")
SWEEP_MARGINS: tuple[float | None, ...] = (1.0, 2.0, None)  # None: criterion off (ITAE only)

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


@dataclass(frozen=True)
class PidTuning:
    """The benchmark's PID without predictor: parameters, nominal linear step, spectral radius
    of the nominal delayed loop (< 1: stable), objective evaluations, wall time (s)."""

    params: PidParams
    step: LinearStep
    spectral_radius: float
    evaluations: int
    wall_s: float


def tune_pid_without_predictor(
    model: NominalModel, template: PidParams, theta_op_deg: float, *, lag_s: float = 0.0
) -> PidTuning:
    """Min ITAE of a ``PID_TUNE_STEP_T_H`` step on the nominal delayed loop subject to
    overshoot <= ``PID_MAX_OVERSHOOT``, peak current <= the limit, settling in the horizon.
    ``lag_s`` (s): the nominal measurement lag after the delay (first order, ZOH), so that the
    PID is tuned on the same model the predictor uses (0 = none)."""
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
        s = linear_step(
            loop_polynomials(params_of(x), num, den), PID_TUNE_STEP_T_H, PID_TUNE_HORIZON_S
        )
        if not math.isfinite(s.itae_norm_s2):
            return 1e9
        penalty = max(0.0, s.overshoot - PID_MAX_OVERSHOOT) * 10.0
        penalty += max(0.0, s.peak_current_ma / template.current_limit_ma - 1.0)
        penalty += 0.0 if math.isfinite(s.settling_s) else 1.0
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
# plant settings and controllers


@dataclass(frozen=True, eq=False)
class Setting:
    """A plant setting: the config whose ``sim`` section is the plant, the load-cell rate the
    controller reads at (Hz; None = the device rate) and the measurement lags (s)."""

    name: str
    description: str
    cfg: SimGatewayConfig
    loadcell_rate_hz: float | None
    lags_s: tuple[float, ...]


def settings(cfg: SimGatewayConfig) -> dict[str, Setting]:
    """The benchmark plant and the paper's setting (no measurement lags)."""

    def no_lags(d: dict[str, Any]) -> None:
        d["sim"]["belt"]["spreading_time_constant_s"] = 0.0
        d["sim"]["loadcell"]["filter_time_constant_s"] = 0.0

    lags = (cfg.sim.belt.spreading_time_constant_s, cfg.sim.loadcell.filter_time_constant_s)
    return {
        "benchmark": Setting(
            name="benchmark",
            description="the simulator with the true delay 1.05 x nominal, belt spreading and "
            "transmitter lags, load cell at its 20 Hz frame rate",
            cfg=cfg,
            loadcell_rate_hz=None,
            lags_s=tuple(x for x in lags if x > 0),
        ),
        "paper": Setting(
            name="paper",
            description="the paper's setting (Eq 12: the measurement is the delayed cut "
            "rate, nothing else): belt spreading and transmitter filter off, load cell read "
            "every tick; true delay 1.05 x nominal as in the benchmark",
            cfg=_variant(cfg, no_lags),
            loadcell_rate_hz=float(cfg.loop.rate_hz),
            lags_s=(),
        ),
    }


@dataclass(frozen=True, eq=False)
class ControllerSpec:
    """One controller of the benchmark.

    ``smith``: its Smith-predictor parameters (a null model for the plain PID); ``lags``:
    time constants (s) of the exact lags on its predictor's delayed branch (ideal model), or
    (); ``model_boom_s``/``model_delay_s``/``model_lags_s``: its model of the plant
    (continuous G in deg/s per mA, delay s, lags s) for the actual-Delta criterion; ``loop``:
    the loop whose T_o enters the criterion; ``gains``: a JSON-able summary.
    """

    name: str
    description: str
    smith: SmithParams
    lags: tuple[float, ...]
    model_boom_s: Any
    model_delay_s: float
    model_lags_s: tuple[float, ...]
    loop: LoopPolynomials
    info: dict[str, Any]


def for_setting(spec: ControllerSpec, setting: Setting) -> ControllerSpec:
    """``spec`` as used in ``setting``: without measurement lags in the plant (the paper's
    setting) the predictors' models have none either (the paper's P = C_o G_o e^{-Ts}), and
    they are the paper's fixed LTI Smith predictor, which Eq 18 is about: no online gain or
    delay adaptation."""
    if setting.lags_s:
        return spec
    paper_smith = replace(
        spec.smith, measurement_lag_s=0.0, gain_adaptation_s=0.0, delay_adaptation_range_s=0.0
    )
    return replace(spec, smith=paper_smith, lags=(), model_lags_s=())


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
# criteria


def criterion(
    spec: ControllerSpec,
    w: FloatArray,
    delta_default: FloatArray,
    truth: Truth,
    g_delta: ComplexArray,
    setting: Setting,
) -> dict[str, Any]:
    """max |T_o Delta| against the default Delta and against the Delta the loop meets in
    ``setting`` (linearised simulator, true delay, the setting's measurement lags, with and
    without Eq 32, relative to the controller's own model)."""
    t_o = spec.loop.complementary_sensitivity(w)
    p_model = (
        _freq(spec.model_boom_s, w)
        * np.exp(-1j * w * spec.model_delay_s)
        * _lags(w, spec.model_lags_s)
    )
    g_true = _freq(truth.boom_s, w)
    out: dict[str, Any] = {}
    v = np.abs(t_o) * delta_default
    out["max_t_delta"] = round(float(np.max(v)), 4)
    out["omega_worst_rad_s"] = round(float(w[int(np.argmax(v))]), 4)
    for tag, g in (("", g_true), ("_eq32", g_true + g_delta)):
        p_star = g * np.exp(-1j * w * truth.delay_s) * _lags(w, setting.lags_s)
        v = np.abs(t_o) * np.abs(p_star / p_model - 1.0)
        out[f"max_t_delta_actual{tag}"] = round(float(np.max(v)), 4)
        out[f"omega_worst_actual{tag}_rad_s"] = round(float(w[int(np.argmax(v))]), 4)
    return out


def _lags(w: FloatArray, taus: Sequence[float]) -> ComplexArray:
    out = np.ones_like(w, dtype=np.complex128)
    for tau in taus:
        out = out / (1.0 + 1j * w * tau)
    return out


# ------------------------------------------------------------------------------------------
# main


@dataclass
class Run:
    """One closed-loop run and its metrics."""

    setting: str
    scenario: str
    controller: str
    eq32: bool
    trace: ClosedLoopTrace
    metrics: dict[str, Any]
    wall_s: float

    @property
    def label(self) -> str:
        """``controller`` or ``controller+eq32``."""
        return self.controller + ("+eq32" if self.eq32 else "")


def _pid_info(p: PidParams) -> dict[str, float]:
    g = p.gains
    return {
        "kp_ma_per_t_h": g.kp_ma_per_t_h,
        "ki_ma_per_t_h_s": g.ki_ma_per_t_h_s,
        "kd_ma_s_per_t_h": g.kd_ma_s_per_t_h,
        "derivative_filter_s": g.derivative_filter_s,
        "antiwindup_tracking_s": p.antiwindup_tracking_s,
    }


def build_specs(
    cfg: SimGatewayConfig, shipped: ReclaimController, truth: Truth
) -> tuple[dict[str, ControllerSpec], dict[str, Any]]:
    """Tune and build every controller (see the module docstring); also the tuning record."""
    rate_hz = float(cfg.loop.rate_hz)
    h = 1.0 / rate_hz
    nominal = NominalModel.from_config(cfg)
    ship = shipped.params.smith
    truth_smith = replace(
        ship,
        nominal=truth.nominal,
        boom=truth.boom,
        delay=DelaySpec.from_seconds(truth.delay_s, h),
        measurement_lag_s=0.0,  # the exact lags go on the delayed branch (LaggedPredictionAdapter)
        belt_length_m=0.0,  # the true delay, time-based (the belt speed is constant here)
    )
    print("tuning the PID without predictor ...", flush=True)
    # Same plant knowledge as the predictor: the nominal model *with* the measurement lag.
    pid = tune_pid_without_predictor(nominal, ship.pid, THETA_OP_DEG, lag_s=ship.measurement_lag_s)
    print(
        f"  {_pid_info(pid.params)}: nominal settling {pid.step.settling_s:.2f} s, "
        f"overshoot {pid.step.overshoot:.3f} ({pid.wall_s:.1f} s wall)",
        flush=True,
    )
    k_op = nominal.output_gain(THETA_OP_DEG)
    nom_num, nom_den = boom_polynomials(nominal.discretise(rate_hz), k_op)
    truth_num, truth_den = boom_polynomials(truth.boom, truth.k_t_h_per_deg_s)
    pid_num, pid_den = with_lag(
        *delayed_plant(nominal, rate_hz, THETA_OP_DEG, nominal.delay_s),
        ship.measurement_lag_s,
        rate_hz,
    )
    g_o_s = nominal.continuous()
    ship_lags = (ship.measurement_lag_s,) if ship.measurement_lag_s > 0 else ()
    specs = {
        "pid": ControllerSpec(
            name="pid",
            description="best-tuned PID without predictor (this benchmark's ITAE tuning with "
            "<= 10 % overshoot on the nominal delayed model with the measurement lag at 45 deg)",
            smith=without_predictor(replace(ship, pid=pid.params)),
            lags=(),
            model_boom_s=g_o_s,
            model_delay_s=nominal.delay_s,
            model_lags_s=(),
            loop=loop_polynomials(pid.params, pid_num, pid_den),
            info={
                **_pid_info(pid.params),
                "nominal_linear_step": {
                    "itae_norm_s2": round(pid.step.itae_norm_s2, 3),
                    "overshoot": round(pid.step.overshoot, 4),
                    "rise_s": round(pid.step.rise_s, 3),
                    "settling_s": round(pid.step.settling_s, 3),
                },
                "nominal_loop_spectral_radius": round(pid.spectral_radius, 6),
                "tuner_evaluations": pid.evaluations,
                "tuner_wall_s": round(pid.wall_s, 2),
            },
        ),
        "ideal_sp": ControllerSpec(
            name="ideal_sp",
            description="ideal Smith predictor: shipped primary, model = the linearised "
            "simulator (drive + amplifier), true delay, true k(theta), exact belt and "
            "transmitter lags on the delayed branch",
            smith=truth_smith,
            lags=truth.lags_s,
            model_boom_s=truth.boom_s,
            model_delay_s=truth.delay_s,
            model_lags_s=truth.lags_s,
            loop=loop_polynomials(ship.pid, truth_num, truth_den),
            info=_pid_info(ship.pid),
        ),
        "robust_sp": ControllerSpec(
            name="robust_sp",
            description="robust Smith predictor, the shipped configuration as the daemon runs it",
            smith=ship,
            lags=(),
            model_boom_s=g_o_s,
            model_delay_s=nominal.delay_s,
            model_lags_s=ship_lags,
            loop=loop_polynomials(ship.pid, nom_num, nom_den),
            info={
                **_pid_info(ship.pid),
                "predictor": ship.predictor,
                "measurement_lag_s": ship.measurement_lag_s,
            },
        ),
    }
    # Diagnostics: the shipped predictor with one of its model errors removed.
    specs["robust_sp_true_delay"] = replace(
        specs["robust_sp"],
        name="robust_sp_true_delay",
        description="diagnostic: the shipped predictor with the true delay instead of the "
        "nominal one (everything else shipped)",
        smith=replace(
            ship,
            delay=DelaySpec.from_seconds(truth.delay_s, h),
            belt_length_m=truth.delay_s * ship.nominal_belt_speed_m_s,
        ),
        model_delay_s=truth.delay_s,
    )
    specs["robust_sp_truth_boom"] = replace(
        specs["robust_sp"],
        name="robust_sp_truth_boom",
        description="diagnostic: the shipped predictor with the linearised simulator's drive "
        "instead of G_o (nominal delay and lag)",
        smith=replace(ship, boom=truth.boom),
        model_boom_s=truth.boom_s,
        loop=loop_polynomials(ship.pid, truth_num, truth_den),
    )
    for margin in SWEEP_MARGINS:
        name = "sp_itae_only" if margin is None else f"sp_margin_{margin:g}"
        print(f"tuning a primary: {name} ...", flush=True)
        res = tune(nominal, ship.pid, theta_op_deg=THETA_OP_DEG, margin=margin or 1e6)
        specs[name] = ControllerSpec(
            name=name,
            description=(
                "Smith predictor whose primary is tuned for ITAE only (design.tune with the "
                "Eq 18 constraint off), nominal model like the shipped one"
                if margin is None
                else f"Smith predictor whose primary is tuned with max|T_o Delta| <= {margin:g}"
                " (design.tune), nominal model like the shipped one"
            ),
            smith=replace(ship, pid=res.params),
            lags=(),
            model_boom_s=g_o_s,
            model_delay_s=nominal.delay_s,
            model_lags_s=ship_lags,
            loop=loop_polynomials(res.params, nom_num, nom_den),
            info={
                **_pid_info(res.params),
                "design_margin": margin,
                "tuner_worst_t_delta": round(float(res.robust.worst), 4),
                "nominal_settling_s": round(float(res.step.settling_s), 4),
            },
        )
    tuning = {"theta_op_deg": THETA_OP_DEG, "pid_tuning_step_t_h": PID_TUNE_STEP_T_H}
    return specs, tuning


def main() -> None:
    """Run the benchmark and write the JSON and the PNG."""
    t_start = time.perf_counter()
    cfg = bench_config(load_sim_config())
    rate_hz = float(cfg.loop.rate_hz)
    nominal = NominalModel.from_config(cfg)
    shipped = ReclaimController(ReclaimParams.from_config(cfg))
    setpoint = float(cfg.controller.setpoint_t_h)
    limit = float(cfg.controller.current_limit_ma)
    eq32 = eq32_plant(nominal)
    w = design_frequencies(rate_hz)
    delta_default = default_uncertainty(nominal, w, float(cfg.controller.design_delay_mismatch_s))
    g_delta = _freq(eq32.g_delta_s, w)

    truth = linearised_truth(cfg, setpoint, THETA_OP_DEG)
    specs, tuning = build_specs(cfg, shipped, truth)
    sets = settings(cfg)
    crit = {
        (sname, name): criterion(for_setting(spec, st), w, delta_default, truth, g_delta, st)
        for sname, st in sets.items()
        for name, spec in specs.items()
    }
    scs = scenarios(setpoint)

    main_matrix = [(c, False) for c in MAIN_CONTROLLERS] + [
        (c, True) for c in MAIN_CONTROLLERS if c != "pid"
    ]
    sweep = [n for n in specs if n.startswith("sp_")]
    plan: list[tuple[str, str, str, bool]] = []
    for sc in scs.values():
        plan += [("benchmark", sc.name, c, e) for c, e in main_matrix]
        if sc.kind == "step":
            plan += [("benchmark", sc.name, c, False) for c in DIAGNOSTICS]
            plan += [("benchmark", sc.name, c, e) for c in sweep for e in (False, True)]
            plan += [("paper", sc.name, c, e) for c in ("robust_sp", *sweep) for e in (False, True)]

    runs: list[Run] = []
    for sname, scname, name, with_eq32 in plan:
        st, sc = sets[sname], scs[scname]
        spec = for_setting(specs[name], st)
        t_run = time.perf_counter()
        sim_cfg = sim_variant(
            st.cfg, initial_angle_deg=sc.initial_angle_deg, random_pile=sc.random_pile
        )
        faults = FaultSchedule()
        if sc.kind == "density":
            faults.add(DensityStep(at_s=sc.event_s, factor=DENSITY_FACTOR))
        step, state = make_step(
            spec,
            shipped,
            auto_from_s=sc.auto_from_s,
            manual_current_ma=sc.manual_current_ma,
            ramp_limit=sc.ramp_limit,
            angle_deg=sc.initial_angle_deg,
        )
        _, tr = run_closed_loop(
            SimulatedReclaimer(sim_cfg, faults),
            step,
            state,
            rate_hz=rate_hz,
            duration_s=sc.duration_s,
            setpoint=sc.setpoint,
            speed_perturbation=eq32.g_delta_s if with_eq32 else None,
            loadcell_rate_hz=st.loadcell_rate_hz,
        )
        if sc.kind == "pass":
            m = pass_metrics(tr, sc, cfg, truth.delay_s)
        else:
            m = response_metrics(
                tr,
                t_from=sc.event_s,
                t_to=sc.duration_s,
                r0=sc.r0,
                r1=sc.r1,
                disturbance=(DENSITY_FACTOR - 1.0) * sc.r1 if sc.kind == "density" else None,
                current_limit_ma=limit,
                rate_hz=rate_hz,
            )
        c = crit[(sname, name)]
        m["max_t_delta"] = c["max_t_delta"]
        m["max_t_delta_actual"] = c[
            "max_t_delta_actual_eq32" if with_eq32 else "max_t_delta_actual"
        ]
        run = Run(sname, scname, name, with_eq32, tr, m, time.perf_counter() - t_run)
        runs.append(run)
        print(
            f"  {sname:9s} {scname:8s} {run.label:22s} settle {m['settling_s']!s:>8} "
            f"rise {m['rise_s']!s:>7} os {m['overshoot']:7.3f} IAE {m['iae_t_h_s']:9.0f} "
            f"peak {m['peak_current_ma']:5.2f} stable {m['stable']!s:5} ({run.wall_s:.1f} s)",
            flush=True,
        )

    report = build_report(
        cfg=cfg,
        truth=truth,
        eq32=eq32,
        specs=specs,
        tuning=tuning,
        crit=crit,
        sets=sets,
        scs=scs,
        runs=runs,
        wall_s=time.perf_counter() - t_start,
    )
    OUT_JSON.parent.mkdir(parents=True, exist_ok=True)
    OUT_JSON.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    plot(runs, specs, w, delta_default, g_delta, truth, scs, OUT_PNG)
    for tgt in report["targets"]:
        print(f"target {tgt['name']}: {'PASS' if tgt['passed'] else 'FAIL'} ({tgt['value']})")
    print(f"wrote {OUT_JSON} and {OUT_PNG} in {time.perf_counter() - t_start:.1f} s wall")


def _find(runs: list[Run], setting: str, scenario: str, controller: str, eq32: bool) -> Run:
    for r in runs:
        if (r.setting, r.scenario, r.controller, r.eq32) == (setting, scenario, controller, eq32):
            return r
    raise KeyError((setting, scenario, controller, eq32))


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return round(a / b, 4)


def _settling_note(runs: list[Run], truth: Truth) -> str:
    """Why the robust predictor settles when it does (figures from this run)."""
    step = {
        r.controller: r.metrics
        for r in runs
        if (r.setting, r.scenario) == ("benchmark", "step") and not r.eq32
    }
    rob, ideal = step["robust_sp"], step["ideal_sp"]
    return (
        f"no causal controller settles before the true delay ({truth.delay_s:.2f} s); the "
        f"ideal SP settles in {ideal['settling_s']} s. The robust SP overshoots "
        f"{100 * rob['overshoot']:.0f} % of the step on its first pass (the band is +-"
        f"{100 * BAND:.0f} % of the set-point), so it settles only after a second "
        "correction one delay later. Its model errors: the 5 % delay error (with the true "
        f"delay its overshoot is {100 * step['robust_sp_true_delay']['overshoot']:.0f} %) and "
        f"G_o against the simulator's drive (DC {truth.dc_gain_deg_s_per_ma:.3f} vs "
        f"{NominalModel().dc_gain_deg_s_per_ma():.3f} deg/s per mA, "
        f"wn {truth.natural_frequency_rad_s:.1f} rad/s, zeta {truth.damping:.2f}; with the "
        "linearised drive its overshoot is "
        f"{100 * step['robust_sp_truth_boom']['overshoot']:.0f} %)"
    )


def _delta_g_peak(nominal: NominalModel, eq32: Eq32Plant) -> tuple[float, float]:
    """(max |Delta_G(j omega)| of Eq 32, its frequency in rad/s) on the design band."""
    d = np.abs(_freq(eq32.g_delta_s, _W) / _freq(nominal.continuous(), _W))
    i = int(np.argmax(d))
    return float(d[i]), float(_W[i])


def _criterion_free_note(truth: Truth, peak: tuple[float, float], stable_with: bool) -> str:
    """Why the criterion-free predictor does (not) go unstable with Eq 32 on the benchmark."""
    lag = float(np.abs(_lags(np.array([peak[1]]), truth.lags_s))[0])
    lags = ", ".join(f"{x:g}" for x in truth.lags_s)
    if not stable_with:
        return "unstable with Eq 32 inserted, as the paper says"
    return (
        f"stays stable: the inserted |G_Delta(s)/G_o(s)| peaks at {peak[0]:.2f} near "
        f"{peak[1]:.0f} rad/s, "
        f"where the belt spreading and transmitter lags ({lags} s) pass only {lag:.3f} of "
        "the rate to the load cell, so the model error Eq 32 describes hardly reaches the "
        "loop (Eq 18 leaves the measurement lags out and is very conservative here). In the "
        "paper's setting without those lags the criterion does predict the instability: see "
        "the supplementary target."
    )


def build_report(
    *,
    cfg: SimGatewayConfig,
    truth: Truth,
    eq32: Eq32Plant,
    specs: dict[str, ControllerSpec],
    tuning: dict[str, Any],
    crit: dict[tuple[str, str], dict[str, Any]],
    sets: dict[str, Setting],
    scs: dict[str, Scenario],
    runs: list[Run],
    wall_s: float,
) -> dict[str, Any]:
    """The JSON report: plant, truth, uncertainty, controllers, runs, ratios, targets."""
    import control

    nominal = NominalModel.from_config(cfg)
    results: dict[str, Any] = {}
    for r in runs:
        key = "scenarios" if r.setting == "benchmark" else f"{r.setting}_setting"
        results.setdefault(key, {}).setdefault(r.scenario, {})[r.label] = r.metrics
    ratios: dict[str, Any] = {}
    for scname in scs:
        base = _find(runs, "benchmark", scname, "pid", False).metrics
        ratios[scname] = {
            r.label: {
                "settling": _ratio(r.metrics["settling_s"], base["settling_s"]),
                "rise": _ratio(r.metrics["rise_s"], base["rise_s"]),
                "iae": _ratio(r.metrics["iae_t_h_s"], base["iae_t_h_s"]),
                "peak_current": _ratio(r.metrics["peak_current_ma"], base["peak_current_ma"]),
            }
            for r in runs
            if r.setting == "benchmark" and r.scenario == scname and r.label != "pid"
        }

    # ----- targets
    pid_step = _find(runs, "benchmark", "step", "pid", False).metrics
    rob_step = _find(runs, "benchmark", "step", "robust_sp", False).metrics
    ideal_step = _find(runs, "benchmark", "step", "ideal_sp", False).metrics
    settle_ratio = _ratio(rob_step["settling_s"], pid_step["settling_s"])
    bound = _ratio(truth.delay_s, pid_step["settling_s"])
    targets: list[dict[str, Any]] = [
        {
            "name": "robust_sp_settling_le_0.25x_pid_on_step",
            "value": settle_ratio,
            "threshold": TARGET_SETTLING_RATIO,
            "passed": settle_ratio is not None and settle_ratio <= TARGET_SETTLING_RATIO,
            "robust_sp_settling_s": rob_step["settling_s"],
            "pid_settling_s": pid_step["settling_s"],
            "ideal_sp_settling_ratio": _ratio(ideal_step["settling_s"], pid_step["settling_s"]),
            "lower_bound_ratio_true_delay_over_pid_settling": bound,
            "note": _settling_note(runs, truth),
        }
    ]
    stab = {
        scname: _find(runs, "benchmark", scname, "robust_sp", True).metrics["stable"]
        for scname in scs
    }
    targets.append(
        {
            "name": "robust_sp_stable_with_eq32",
            "value": stab,
            "passed": all(stab.values()),
        }
    )
    worst = crit[("benchmark", "robust_sp")]["max_t_delta"]
    targets.append(
        {
            "name": "robust_sp_max_t_delta_lt_1",
            "value": worst,
            "threshold": 1.0,
            "passed": worst < 1.0,
            "omega_worst_rad_s": crit[("benchmark", "robust_sp")]["omega_worst_rad_s"],
        }
    )
    free = "sp_itae_only"
    g_delta_peak = _delta_g_peak(nominal, eq32)
    without = _find(runs, "benchmark", "step", free, False).metrics["stable"]
    with_ = _find(runs, "benchmark", "step", free, True).metrics["stable"]
    targets.append(
        {
            "name": "criterion_free_sp_unstable_with_eq32",
            "value": {
                "controller": free,
                "max_t_delta": crit[("benchmark", free)]["max_t_delta"],
                "stable_without_eq32": without,
                "stable_with_eq32": with_,
                "max_t_delta_actual_eq32": crit[("benchmark", free)]["max_t_delta_actual_eq32"],
            },
            "passed": not with_,
            "plant": "benchmark",
            "note": _criterion_free_note(truth, g_delta_peak, with_),
        }
    )
    paper = {
        name: {
            "max_t_delta": crit[("paper", name)]["max_t_delta"],
            "max_t_delta_actual_eq32": crit[("paper", name)]["max_t_delta_actual_eq32"],
            "stable_without_eq32": _find(runs, "paper", "step", name, False).metrics["stable"],
            "stable_with_eq32": _find(runs, "paper", "step", name, True).metrics["stable"],
        }
        for name in ("robust_sp", *(n for n in specs if n.startswith("sp_")))
    }
    boundary = [
        n for n, v in paper.items() if v["stable_without_eq32"] and not v["stable_with_eq32"]
    ]
    targets.append(
        {
            "name": "supplementary_paper_setting_criterion_predicts_eq32_instability",
            "value": paper,
            "passed": paper["robust_sp"]["stable_with_eq32"]
            and not paper[free]["stable_with_eq32"],
            "destabilised_by_eq32_alone": boundary,
            "plant": "paper",
        }
    )

    g_d = control.tf(eq32.g_delta_s)
    return {
        "benchmark": "control",
        "description": __doc__.split("\n\n")[0] if __doc__ else "",
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "wall_s": round(wall_s, 1),
        "plant": {
            "loop_rate_hz": cfg.loop.rate_hz,
            "nominal_delay_s": cfg.plant.delay_s,
            "true_delay_s": truth.delay_s,
            "true_delay_factor": TRUE_DELAY_FACTOR,
            "belt_spreading_s": cfg.sim.belt.spreading_time_constant_s,
            "transmitter_filter_s": cfg.sim.loadcell.filter_time_constant_s,
            "loadcell_rate_hz": cfg.sim.devices.loadcell_rate_hz,
            "loadcell_noise_std_t_h": cfg.sim.loadcell.noise_std_t_h,
            "theta_op_deg": THETA_OP_DEG,
            "settings": {k: v.description for k, v in sets.items()},
        },
        "linearised_truth": {
            "operating_point": {
                "rate_t_h": cfg.controller.setpoint_t_h,
                "theta_deg": THETA_OP_DEG,
                "current_ma": round(truth.current_ma, 4),
                "speed_deg_s": round(truth.speed_deg_s, 5),
            },
            "k_t_h_per_deg_s": round(truth.k_t_h_per_deg_s, 2),
            "dc_gain_deg_s_per_ma": round(truth.dc_gain_deg_s_per_ma, 5),
            "natural_frequency_rad_s": round(truth.natural_frequency_rad_s, 3),
            "damping": round(truth.damping, 4),
            "nominal_dc_gain_deg_s_per_ma": round(nominal.dc_gain_deg_s_per_ma(), 5),
            "secant_gain_deg_s_per_ma": round(truth.speed_deg_s / truth.current_ma, 5),
        },
        "uncertainty": {
            "insertion": "additive on the slew speed: omega + G_Delta(s) i, G_Delta(s) the "
            "exact ZOH continuous equivalent of Eq 32 (z^{+k}); encoder, cut rate, belt and "
            "load cell see the perturbed speed (superposition through copies of the belt and "
            "transmitter), the hydraulics and pile do not",
            "g_delta_s": {
                "num": [float(v) for v in np.asarray(g_d.num[0][0])],
                "den": [float(v) for v in np.asarray(g_d.den[0][0])],
            },
            "g_delta_dc_gain": float(g_d.dcgain()),
            "max_abs_g_delta_over_g_o_continuous": round(
                float(np.max(np.abs(_freq(g_d, _W) / _freq(nominal.continuous(), _W)))), 3
            ),
        },
        "controllers": {
            name: {
                "description": spec.description,
                **spec.info,
                "criterion_benchmark": crit[("benchmark", name)],
                "criterion_paper_setting": crit[("paper", name)],
            }
            for name, spec in specs.items()
        },
        "tuning": tuning,
        "scenarios_description": {k: v.description for k, v in scs.items()},
        **results,
        "ratios_to_pid": ratios,
        "targets": targets,
    }


_W = np.logspace(-3, math.log10(math.pi * 15.0), 400)


# ------------------------------------------------------------------------------------------
# figure

COLOURS = {
    "setpoint": "0.35",
    "pid": "tab:red",
    "ideal_sp": "tab:green",
    "robust_sp": "tab:blue",
    "sp_margin_1": "tab:orange",
    "sp_margin_2": "tab:brown",
    "sp_itae_only": "tab:purple",
}


def plot(
    runs: list[Run],
    specs: dict[str, ControllerSpec],
    w: FloatArray,
    delta_default: FloatArray,
    g_delta: ComplexArray,
    truth: Truth,
    scs: dict[str, Scenario],
    out: Path,
) -> None:
    """The Fig 7 style figure (4 x 2 panels, see the titles)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(4, 2, figsize=(14, 17))

    def trace(ax: Any, run: Run, t0: float, **kw: Any) -> None:
        tr = run.trace
        kw.setdefault("lw", 1.3)
        kw.setdefault("color", COLOURS[run.controller])
        ax.plot(tr.t_s - t0, tr.rate_t_h, **kw)

    def setpoint(ax: Any, run: Run, t0: float) -> None:
        tr = run.trace
        ax.plot(
            tr.t_s - t0,
            tr.setpoint_t_h,
            color=COLOURS["setpoint"],
            lw=1,
            ls="--",
            label="set-point",
        )

    def label(run: Run) -> str:
        m = run.metrics
        s = m["settling_s"]
        tag = f"settles {s:.1f} s" if s is not None else "never settles"
        if run.scenario == "density":
            tag += f", IAE {m['iae_t_h_s'] / 3600:.2f} t"
        else:
            tag += f", OS {100 * m['overshoot']:.0f} %"
        return f"{run.label}: {tag}" + ("" if m["stable"] else " (UNSTABLE)")

    step = scs["step"]
    # (a) Fig 7
    ax = axs[0, 0]
    for name in ("pid", "ideal_sp", "robust_sp"):
        r = _find(runs, "benchmark", "step", name, False)
        trace(ax, r, step.event_s, label=label(r))
    setpoint(ax, r, step.event_s)
    ax.set_title("(a) set-point step (Fig 7): PID vs ideal SP vs robust SP")
    # (b) with Eq 32
    ax = axs[0, 1]
    for name, e, ls in (
        ("ideal_sp", True, "-"),
        ("robust_sp", True, "-"),
        ("sp_itae_only", False, ":"),
        ("sp_itae_only", True, "-"),
    ):
        r = _find(runs, "benchmark", "step", name, e)
        trace(ax, r, step.event_s, label=label(r), ls=ls)
    setpoint(ax, r, step.event_s)
    ax.set_title("(b) the same with Eq 32 inserted (+eq32), and an ITAE-only primary")
    # (c) paper setting
    ax = axs[1, 0]
    for name, e, style in (
        ("sp_margin_1", True, {"lw": 0.6, "alpha": 0.5}),
        ("sp_margin_1", False, {"lw": 1.4, "color": "k", "ls": "--"}),
        ("robust_sp", False, {"lw": 1.4, "ls": ":"}),
        ("robust_sp", True, {"lw": 1.6}),
    ):
        r = _find(runs, "paper", "step", name, e)
        trace(ax, r, step.event_s, label=label(r), **style)
    setpoint(ax, r, step.event_s)
    ax.set_ylim(0, 4000)
    ax.set_title(
        "(c) paper's setting (no belt/transmitter lags): primary at max|T_o Delta| = 1\n"
        "is stable without Eq 32 and goes unstable with it; the robust one stays stable"
    )
    # (d) Eq 18
    ax = axs[1, 1]
    ax.loglog(w, 1.0 / delta_default, color="k", lw=2, label="1/|Delta| (Eq 32 + 0.39 s)")
    for name in ("robust_sp", "sp_margin_1", "sp_itae_only", "ideal_sp"):
        t = np.abs(specs[name].loop.complementary_sensitivity(w))
        ax.loglog(w, t, color=COLOURS[name], label=f"|T_o| {name}")
    lag = np.abs(_lags(w, truth.lags_s))
    ax.loglog(w, lag, color="0.6", ls="--", label="|belt+transmitter lags|")
    ax.set_ylim(1e-3, 30)
    ax.set_xlabel("omega, rad/s")
    ax.set_title("(d) robust criterion Eq 18: |T_o| < 1/|Delta|")
    # (e) ramp, (f) density, (g) pass, (h) current on the step
    for ax, scname, title in (
        (axs[2, 0], "ramp", "(e) set-point ramp 20 t/h/s"),
        (axs[2, 1], "density", "(f) density step +15 % (disturbance)"),
    ):
        sc = scs[scname]
        for name, e in (
            ("pid", False),
            ("ideal_sp", False),
            ("robust_sp", False),
            ("robust_sp", True),
        ):
            r = _find(runs, "benchmark", scname, name, e)
            trace(ax, r, sc.event_s, label=label(r), ls="--" if e else "-")
        setpoint(ax, r, sc.event_s)
        ax.set_title(title)
    ax = axs[3, 0]
    for name, e in (("pid", False), ("ideal_sp", False), ("robust_sp", False), ("robust_sp", True)):
        r = _find(runs, "benchmark", "pass", name, e)
        trace(ax, r, 0.0, label=label(r), ls="--" if e else "-")
    setpoint(ax, r, 0.0)
    ax2 = ax.twinx()
    ax2.plot(r.trace.t_s, r.trace.angle_deg, color="0.7", lw=0.8)
    ax2.set_ylabel("slew angle, deg (grey)")
    ax.set_title("(g) full slew pass with a reversal (random pile)")
    ax = axs[3, 1]
    for name in ("pid", "ideal_sp", "robust_sp"):
        r = _find(runs, "benchmark", "step", name, False)
        ax.plot(
            r.trace.t_s - step.event_s,
            np.abs(r.trace.command_ma),
            color=COLOURS[name],
            lw=1,
            label=name,
        )
    ax.set_ylabel("|valve current|, mA")
    ax.set_title("(h) valve current on the set-point step")
    for ax in axs.flat:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7.5, loc="best")
    axs[1, 0].legend(fontsize=7.5, loc="lower right", framealpha=0.95)
    for ax in (axs[0, 0], axs[0, 1], axs[1, 0], axs[2, 0], axs[2, 1], axs[3, 0]):
        ax.set_ylabel("delivered rate (noise-free), t/h")
    for ax in (axs[0, 0], axs[0, 1], axs[1, 0], axs[2, 0], axs[2, 1], axs[3, 1]):
        ax.set_xlabel("time after the event, s")
        ax.set_xlim(-10, 90)
    axs[2, 0].set_xlim(-10, 140)
    axs[3, 0].set_xlabel("time, s")
    fig.suptitle(
        "Reclaim-rate control on the nonlinear simulator, true delay 1.05 x nominal "
        f"({truth.delay_s:.2f} s)",
        fontsize=13,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
