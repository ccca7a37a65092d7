"""PID against Smith predictor at equal peak sensitivity (Grimholt & Skogestad, "Should we
forget the Smith Predictor?", IFAC PID 2018) for this plant -> logs/bench/equal_ms.json and
logs/bench/equal_ms_pareto.png. Part of the control benchmark (``python -m bench.control``
runs it and puts its verdict among its targets); alone: ``python -m bench._equal_ms``.

Units: rate in t/h, current in mA, time in s, frequency in rad/s, IAE in (t/h) s; Ms, J and
the IAE ratios are dimensionless.

Time base
    Everything is in **discrete time at the loop rate** (``cfg.loop.rate_hz``, 50 Hz): the
    plant ``P = P0 z^-d`` with ``P0 = k(theta_op) G_o(z) L(z)`` (:func:`~gateway.control.design.
    plant_polynomials`, ZOH; the 0.7 s measurement lag ``L`` step-invariant as in
    :func:`bench.control.with_lag`), ``d`` the nominal delay ``cfg.plant.delay_s`` in ticks
    (a fractional tick is interpolated linearly, as the daemon's delay line does), and the
    daemon's discrete PID (:func:`~gateway.control.design.pid_polynomials`: parallel form,
    derivative on the measurement with a backward-Euler filter Tf, set-point weight from
    ``cfg.controller``). Frequency responses are evaluated at ``z = exp(j omega h)`` up to
    the Nyquist frequency; time responses by ``scipy.signal.lfilter`` of the closed loop.

Plant knowledge (as ``bench.control``'s rows): ``NominalModel.from_config`` of
``bench_config(load_sim_config())``, k(theta) at ``THETA_OP_DEG`` = 45 deg, the nominal delay
and the nominal lag. All loops here are linear and on that nominal plant (no limits, no noise,
no gain schedule); delay errors change only the plant's delay.

Controllers
    ``pid`` (PID without predictor: kp, ki, kd, Tf), ``pi`` (the same with kd = 0), ``sp_pid``
    and ``sp_pi`` (Smith predictor: ``u = K(r - y - (P0 - P0 z^-d) u)`` with a PID / PI primary
    K on the delay-free model ``P0``; the internal model is exact at the nominal delay).
    ``shipped``: the shipped primary gains of ``cfg.controller`` in the SP structure, not
    retuned ("where this plant stands").

Peak sensitivity
    ``Ms = max_omega |1/(1 + L)|``, ``L = K P`` (PID) or ``L = C_eq P`` with the equivalent
    controller ``C_eq = K/(1 + K P0 (1 - z^-d))`` (SP), on a grid of spacing <= 0.02 rad/s
    (the delay's ripple period is 2 pi/7.8 = 0.8 rad/s) refined around the largest peaks.

Tuning (G&S's cost)
    ``J = (IAE_sp/IAE_sp_ref + IAE_di/IAE_di_ref)/2`` for a set-point step of
    ``STEP_T_H`` and an input (valve-current) step of ``INPUT_STEP_MA`` over ``HORIZON_S``.
    Reference: the SIMC integral controller for a delay-dominant plant with ``tau_c =
    theta_eff``: ``ki = 1/(2 k theta_eff)``, kp = kd = 0, no predictor, with ``k`` the static
    gain (t/h per mA) and ``theta_eff`` = delay + lag (s); its own Ms is reported. Minimised
    subject to ``Ms <= Ms_target`` by making the constraint active: the gains are a shape
    ``(kp/ki, kd/ki, Tf)`` times a scale ``ki`` that is solved (bracketing + Brent) for
    ``Ms = Ms_target`` exactly (on the grid, then on the refined peak), and Nelder-Mead
    searches the shape (log10; from the best of a coarse grid and from the previous Ms's
    shape). A response not settled by the end of the horizon is penalised. Where a *lower* Ms
    costs less (a lower scale of the shape, or a lower target's design) the constraint is
    inactive: that design is kept and flagged (``constraint_active: false``, its Ms below the
    target). Delay margins are not constrained (as in G&S): they are an outcome.

Reported for ``REPORT_MS`` (1.4, 1.6, 2.0) and the shipped point
    IAE of the set-point step, the input step and a density step (``+(DENSITY_FACTOR - 1)``
    times the set-point rate added to the cut rate, entering before the delay and the lag);
    the set-point and input IAE with the true delay off by ``DELAY_ERRORS`` (controller
    unchanged), stability there (from the delay margins, cross-checked by the simulated tail),
    and the delay margins: the largest increase (s) and, where finite within the nominal delay,
    the largest decrease (s) before a closed-loop pole reaches the unit circle (from the
    crossings ``|L| = 1``: ``L exp(-j omega dT) = -1``).

Density floor
    No causal controller sees the density step before it reaches the scale (one delay) and its
    correction needs another delay to arrive: even the perfect correction (the cut rate
    restored exactly when the step is first seen) leaves ``Delta`` for one delay at the cut,
    which the unit-gain lag only spreads: IAE ``Delta theta`` (computed numerically through
    the lag). The part no causal controller can touch at all, the response between one and
    two delays, is reported beside it.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from bench.control import (
    DENSITY_FACTOR,
    PID_TUNE_HORIZON_S,
    PID_TUNE_STEP_T_H,
    THETA_OP_DEG,
    ComplexArray,
    FloatArray,
    bench_config,
    with_lag,
)
from gateway.control.design import pid_polynomials, plant_polynomials
from gateway.control.model import DelaySpec, NominalModel
from gateway.control.pid import PidGains, PidParams
from gateway.sim.composed import SimGatewayConfig, load_sim_config

Structure = Literal["pid", "sp"]
Kind = Literal["pid", "pi", "sp_pid", "sp_pi"]

OUT_JSON = Path("logs/bench/equal_ms.json")
OUT_PNG = Path("logs/bench/equal_ms_pareto.png")

#: Ms targets of the sweep (dimensionless).
MS_TARGETS = (1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8, 2.0, 2.2)
#: Ms values reported in full (IAEs, delay errors, margins).
REPORT_MS = (1.4, 1.6, 2.0)
#: Set-point step, t/h.
STEP_T_H = PID_TUNE_STEP_T_H
#: Input (valve current) disturbance step, mA.
INPUT_STEP_MA = 0.5
#: Response horizon, s.
HORIZON_S = PID_TUNE_HORIZON_S
#: Relative true-delay errors of the robustness check.
DELAY_ERRORS = (-0.20, -0.10, 0.10, 0.20)
#: A delay margin below this fraction of the delay counts as fragile (summary only).
FRAGILE_REL = 0.2
#: Kinds tuned, and their structure.
KINDS: tuple[Kind, ...] = ("pid", "pi", "sp_pid", "sp_pi")
STRUCTURE: dict[Kind, Structure] = {"pid": "pid", "pi": "pid", "sp_pid": "sp", "sp_pi": "sp"}
#: Settled: the last ``TAIL_S`` (s) of an error stay within ``TAIL_REL`` of its peak.
TAIL_S = 15.0
TAIL_REL = 0.02
#: Frequency grid spacing (rad/s) and the low-frequency log part's lower end (rad/s).
GRID_STEP_RAD_S = 0.02
OMEGA_LOW_RAD_S = 1e-3
#: Search box of the shape, log10: kp/ki (s), kd/ki (s^2), Tf (s; lower end: the period).
LOG_KP_KI = (-2.0, 2.0)
LOG_KD_KI = (-3.0, 2.0)
MAX_FILTER_S = 10.0
#: Step of the scale bracket (dimensionless).
SCALE_STEP = 1.15


# ------------------------------------------------------------------------------------------
# plant and controllers


@dataclass(frozen=True, eq=False)
class Plant:
    """The nominal knowledge at the loop period, as polynomials in ``q = z^-1`` (ascending).

    ``boom_num/boom_den``: ``k(theta_op) G_o`` (t/h per mA); ``lag_num/lag_den``: the
    unit-gain measurement lag ``lag_s`` (s); ``delay_s``: the nominal delay (s);
    ``period_s``: the loop period h (s).
    """

    boom_num: FloatArray
    boom_den: FloatArray
    lag_num: FloatArray
    lag_den: FloatArray
    lag_s: float
    delay_s: float
    period_s: float

    @property
    def num(self) -> FloatArray:
        """Numerator of the delay-free ``P0 = k G_o L`` (t/h per mA)."""
        return np.asarray(np.polynomial.polynomial.polymul(self.boom_num, self.lag_num))

    @property
    def den(self) -> FloatArray:
        """Denominator of ``P0``."""
        return np.asarray(np.polynomial.polynomial.polymul(self.boom_den, self.lag_den))

    @property
    def static_gain_t_h_per_ma(self) -> float:
        """Static gain of ``P0``, t/h per mA."""
        return float(np.sum(self.num) / np.sum(self.den))


def plant_from_model(
    model: NominalModel, rate_hz: float, lag_s: float, theta_op_deg: float = THETA_OP_DEG
) -> Plant:
    """``k(theta_op) G_o`` of ``model`` at ``rate_hz`` (Hz) with a first-order lag ``lag_s``
    (s) and the model's delay (s)."""
    num, den = plant_polynomials(model, rate_hz, theta_op_deg)
    lnum, lden = with_lag(np.array([1.0]), np.array([1.0]), lag_s, rate_hz)
    return Plant(num, den, lnum, lden, float(lag_s), float(model.delay_s), 1.0 / rate_hz)


def plant_from_config(cfg: SimGatewayConfig) -> Plant:
    """The bench's nominal plant of ``cfg`` (the knowledge ``bench.control``'s rows get)."""
    return plant_from_model(
        NominalModel.from_config(cfg),
        float(cfg.loop.rate_hz),
        float(cfg.plant.measurement_lag_s),
    )


@dataclass(frozen=True, eq=False)
class Controller:
    """A PID (``structure = "pid"``) or a Smith predictor with the PID primary (``"sp"``)."""

    structure: Structure
    params: PidParams


def delay_polynomial(delay_s: float, period_s: float) -> FloatArray:
    """``(1 - f) q^n + f q^(n+1)`` for a delay of ``n + f`` periods (s, s)."""
    d = DelaySpec.from_seconds(delay_s, period_s)
    out = np.zeros(d.ticks + 2)
    out[d.ticks] = 1.0 - d.fraction
    out[d.ticks + 1] = d.fraction
    return np.trim_zeros(out, "b")


def delay_response(delay_s: float, period_s: float, omega_rad_s: FloatArray) -> ComplexArray:
    """Frequency response of :func:`delay_polynomial` at ``omega`` (rad/s)."""
    d = DelaySpec.from_seconds(delay_s, period_s)
    q = np.exp(-1j * omega_rad_s * period_s)
    return np.asarray((1.0 - d.fraction) * q**d.ticks + d.fraction * q ** (d.ticks + 1))


def _pm(*ps: npt.ArrayLike) -> FloatArray:
    """Product of polynomials in q (ascending)."""
    out: FloatArray = np.array([1.0])
    for p in ps:
        out = np.asarray(np.convolve(out, np.asarray(p, dtype=np.float64)), dtype=np.float64)
    return out


def _pa(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Sum of polynomials in q (ascending)."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    out = np.zeros(max(x.size, y.size))
    out[: x.size] += x
    out[: y.size] += y
    return out


def controller_polynomials(
    ctrl: Controller, plant: Plant
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(N_r, N_y, D)``: ``u = (N_r r - N_y y)/D`` in ``q``.

    PID: ``(C_r, C_y, C_den)``. SP (exact model at the nominal delay): from
    ``u C_den = C_r r - C_y (y + (P0 - P0 q^d) u)``: ``N_r = A0 C_r``, ``N_y = A0 C_y``,
    ``D = A0 C_den + B0 C_y (1 - q^d)``.
    """
    cy, cr, cd = pid_polynomials(ctrl.params)
    if ctrl.structure == "pid":
        return cr, cy, cd
    b0, a0 = plant.num, plant.den
    one_minus = _pa([1.0], -delay_polynomial(plant.delay_s, plant.period_s))
    return _pm(a0, cr), _pm(a0, cy), _pa(_pm(a0, cd), _pm(b0, cy, one_minus))


@dataclass(frozen=True)
class Errors:
    """Error responses (t/h; ``e = r - y``) sampled at the loop period: set-point step of
    ``STEP_T_H``, input step of ``INPUT_STEP_MA`` and density (cut-rate) step of
    ``density_t_h``; ``period_s`` in s."""

    setpoint: FloatArray
    input: FloatArray
    density: FloatArray
    period_s: float

    def iae(self, e: FloatArray) -> float:
        """``sum |e| h`` in (t/h) s; inf if not finite."""
        v = float(np.sum(np.abs(e)) * self.period_s)
        return v if math.isfinite(v) else math.inf


def simulate(
    ctrl: Controller,
    plant: Plant,
    *,
    true_delay_s: float | None = None,
    density_t_h: float = 0.0,
    horizon_s: float = HORIZON_S,
    density: bool = True,
) -> Errors:
    """Linear closed-loop error responses with the true delay ``true_delay_s`` (s; default the
    nominal); the density step ``density_t_h`` (t/h) enters at the cut, before delay and lag.

    ``y = [B_t N_r r + B_t D du] / chi + W A0 D / chi dq``, ``chi = A0 D + B_t N_y``,
    ``B_t = B0 q^d_true``, ``W = q^d_true L``.
    """
    import scipy.signal

    h = plant.period_s
    n = round(horizon_s / h) + 1
    nr, ny, dd = controller_polynomials(ctrl, plant)
    dq = delay_polynomial(plant.delay_s if true_delay_s is None else true_delay_s, h)
    bt = _pm(plant.num, dq)
    chi = _pa(_pm(plant.den, dd), _pm(bt, ny))
    step = np.ones(n)
    with np.errstate(all="ignore"):
        y_r = scipy.signal.lfilter(_pm(bt, nr), chi, STEP_T_H * step)
        y_u = scipy.signal.lfilter(_pm(bt, dd), chi, INPUT_STEP_MA * step)
        if density:
            w_num = _pm(dq, plant.lag_num, plant.boom_den, dd)
            y_q = scipy.signal.lfilter(w_num, chi, density_t_h * step)
        else:
            y_q = np.zeros(n)
    return Errors(
        setpoint=np.asarray(STEP_T_H - y_r, dtype=float),
        input=np.asarray(-y_u, dtype=float),
        density=np.asarray(-y_q, dtype=float),
        period_s=h,
    )


def settled(e: FloatArray, period_s: float, tail_s: float = TAIL_S) -> bool:
    """True if ``e`` is finite and its last ``tail_s`` (s) stay within ``TAIL_REL`` of its
    peak (and not larger than before the tail)."""
    if not np.all(np.isfinite(e)):
        return False
    k = max(1, round(tail_s / period_s))
    peak = float(np.max(np.abs(e)))
    return peak == 0.0 or float(np.max(np.abs(e[-k:]))) <= TAIL_REL * peak


# ------------------------------------------------------------------------------------------
# frequency domain


def frequency_grid(period_s: float) -> FloatArray:
    """Log points from ``OMEGA_LOW_RAD_S`` to 0.05 rad/s, then spacing ``GRID_STEP_RAD_S`` up
    to the Nyquist frequency (rad/s)."""
    top = math.pi / period_s
    low = np.logspace(math.log10(OMEGA_LOW_RAD_S), math.log10(0.05), 60, endpoint=False)
    return np.concatenate([low, np.arange(0.05, top, GRID_STEP_RAD_S), [top * (1 - 1e-9)]])


@dataclass(frozen=True, eq=False)
class FrequencyData:
    """A grid ``omega`` (rad/s) with ``q = e^{-j omega h}``, ``P0`` and the nominal delay's
    response there (precomputed: the tuner evaluates Ms thousands of times)."""

    omega_rad_s: FloatArray
    q: ComplexArray
    p0: ComplexArray
    delay: ComplexArray


def frequency_data(plant: Plant, omega_rad_s: FloatArray | None = None) -> FrequencyData:
    """:class:`FrequencyData` of ``plant`` on ``omega_rad_s`` (default
    :func:`frequency_grid`)."""
    w = frequency_grid(plant.period_s) if omega_rad_s is None else np.asarray(omega_rad_s)
    q = np.exp(-1j * w * plant.period_s)
    pv = np.polynomial.polynomial.polyval
    p0 = np.asarray(pv(q, plant.num) / pv(q, plant.den), dtype=np.complex128)
    return FrequencyData(w, q, p0, delay_response(plant.delay_s, plant.period_s, w))


def _loop_gain(ctrl: Controller, fd: FrequencyData, true_delay: ComplexArray) -> ComplexArray:
    pv = np.polynomial.polynomial.polyval
    cy, _, cd = pid_polynomials(ctrl.params)
    k = pv(fd.q, cy) / pv(fd.q, cd)
    if ctrl.structure == "sp":
        k = k / (1.0 + k * fd.p0 * (1.0 - fd.delay))
    return np.asarray(k * fd.p0 * true_delay, dtype=np.complex128)


def loop_gain(
    ctrl: Controller, plant: Plant, omega_rad_s: FloatArray, true_delay_s: float | None = None
) -> ComplexArray:
    """``L(e^{j omega h})``: ``K P`` (PID) or ``C_eq P`` (SP, ``C_eq = K/(1 + K P0 (1 -
    z^-d))`` with the nominal d), P with the true delay (s; default nominal)."""
    fd = frequency_data(plant, np.asarray(omega_rad_s, dtype=float))
    dt = (
        fd.delay
        if true_delay_s is None
        else delay_response(true_delay_s, plant.period_s, fd.omega_rad_s)
    )
    return _loop_gain(ctrl, fd, dt)


def grid_peak_sensitivity(ctrl: Controller, fd: FrequencyData) -> float:
    """``max |1/(1+L)|`` on the grid of ``fd`` (no refinement; inf if not finite)."""
    s = float(np.max(np.abs(1.0 / (1.0 + _loop_gain(ctrl, fd, fd.delay)))))
    return s if math.isfinite(s) else math.inf


def peak_sensitivity(
    ctrl: Controller, plant: Plant, *, refine: bool = True, grid: FloatArray | None = None
) -> tuple[float, float]:
    """``(Ms, omega_peak)``: ``max |1/(1+L)|`` (dimensionless) and where (rad/s); refined
    around the three largest grid peaks with a bounded scalar search."""
    import scipy.optimize

    w = frequency_grid(plant.period_s) if grid is None else grid
    s = np.abs(1.0 / (1.0 + loop_gain(ctrl, plant, w)))
    if not np.all(np.isfinite(s)):
        return math.inf, math.nan
    i = int(np.argmax(s))
    best, where = float(s[i]), float(w[i])
    if not refine:
        return best, where
    inner = np.nonzero((s[1:-1] >= s[:-2]) & (s[1:-1] >= s[2:]))[0] + 1
    for j in inner[np.argsort(s[inner])[::-1][:3]]:

        def neg(x: float) -> float:
            v = loop_gain(ctrl, plant, np.array([x]))[0]
            return -float(abs(1.0 / (1.0 + v)))

        r = scipy.optimize.minimize_scalar(
            neg,
            bounds=(float(w[j - 1]), float(w[j + 1])),
            method="bounded",
            options={"xatol": 1e-7},
        )
        if -float(r.fun) > best:
            best, where = -float(r.fun), float(r.x)
    return best, where


@dataclass(frozen=True)
class DelayMargins:
    """Largest true-delay increase ``increase_s`` and decrease ``decrease_s`` (s) before a
    closed-loop pole reaches the unit circle; ``decrease_s`` None if none within the nominal
    delay (the true delay cannot go below 0). ``omega_*_rad_s``: the crossing frequency."""

    increase_s: float
    decrease_s: float | None
    omega_increase_rad_s: float
    omega_decrease_rad_s: float | None


def delay_margins(ctrl: Controller, plant: Plant) -> DelayMargins:
    """Delay margins from every crossing ``|L(omega)| = 1`` (Brent-refined): at a crossing
    of phase phi, ``L e^{-j omega dT} = -1`` for ``dT = psi/omega`` (increase) or
    ``-(2 pi - psi)/omega`` (decrease), ``psi = (phi - pi) mod 2 pi``. Assumes the nominal loop
    is stable (the first such dT is then where stability is lost)."""
    import scipy.optimize

    w = frequency_grid(plant.period_s)
    mag = np.log(np.abs(loop_gain(ctrl, plant, w)))
    idx = np.nonzero(np.sign(mag[:-1]) != np.sign(mag[1:]))[0]

    def f(x: float) -> float:
        return float(np.log(np.abs(loop_gain(ctrl, plant, np.array([x]))[0])))

    inc, dec = math.inf, math.inf
    w_inc, w_dec = math.nan, math.nan
    for i in idx:
        wc = float(scipy.optimize.brentq(f, float(w[i]), float(w[i + 1]), xtol=1e-10))
        phi = float(np.angle(loop_gain(ctrl, plant, np.array([wc]))[0]))
        psi = (phi - math.pi) % (2.0 * math.pi)
        if psi / wc < inc:
            inc, w_inc = psi / wc, wc
        if (2.0 * math.pi - psi) / wc < dec:
            dec, w_dec = (2.0 * math.pi - psi) / wc, wc
    finite_dec = dec < plant.delay_s
    return DelayMargins(
        increase_s=inc,
        decrease_s=dec if finite_dec else None,
        omega_increase_rad_s=w_inc,
        omega_decrease_rad_s=w_dec if finite_dec else None,
    )


# ------------------------------------------------------------------------------------------
# tuning


@dataclass(frozen=True)
class Reference:
    """The normalising controller and its IAEs ((t/h) s) of the set-point and input steps."""

    controller: Controller
    iae_setpoint: float
    iae_input: float
    ms: float


def reference(plant: Plant, template: PidParams) -> Reference:
    """SIMC integral control of the delay-dominant plant, ``tau_c = theta_eff``:
    ``ki = 1/(2 k theta_eff)`` (mA per (t/h s)), ``theta_eff`` = delay + lag (s)."""
    theta_eff = plant.delay_s + plant.lag_s
    ki = 1.0 / (2.0 * plant.static_gain_t_h_per_ma * theta_eff)
    ctrl = Controller("pid", template.with_gains(PidGains(0.0, ki, 0.0, 0.0)))
    e = simulate(ctrl, plant, density=False)
    return Reference(ctrl, e.iae(e.setpoint), e.iae(e.input), peak_sensitivity(ctrl, plant)[0])


def cost(ctrl: Controller, plant: Plant, ref: Reference) -> tuple[float, Errors]:
    """``J = (IAE_sp/IAE_sp_ref + IAE_di/IAE_di_ref)/2`` and the responses; a response not
    settled within the horizon adds a penalty of 10 plus its tail."""
    e = simulate(ctrl, plant, density=False)
    j = 0.5 * (e.iae(e.setpoint) / ref.iae_setpoint + e.iae(e.input) / ref.iae_input)
    for x in (e.setpoint, e.input):
        if not settled(x, e.period_s):
            j = 10.0 + (j if math.isfinite(j) else 1e6)
    return j, e


def gains_of(kind: Kind, x: Sequence[float] | FloatArray, ki: float, period_s: float) -> PidGains:
    """Gains from the shape ``x`` (log10 kp/ki in s, [log10 kd/ki in s^2, log10 Tf in s]) and
    the scale ``ki`` (mA per (t/h s)); PI kinds use only ``x[0]``."""
    kp = ki * 10.0 ** float(x[0])
    if kind in ("pi", "sp_pi"):
        return PidGains(kp, ki, 0.0, 0.0)
    return PidGains(kp, ki, ki * 10.0 ** float(x[1]), 10.0 ** float(x[2]))


def shape_bounds(kind: Kind, period_s: float) -> list[tuple[float, float]]:
    """Search box of the shape (log10)."""
    if kind in ("pi", "sp_pi"):
        return [LOG_KP_KI]
    return [LOG_KP_KI, LOG_KD_KI, (math.log10(period_s), math.log10(MAX_FILTER_S))]


def solve_scale(
    kind: Kind,
    x: Sequence[float] | FloatArray,
    template: PidParams,
    target_ms: float,
    ki_start: float,
    fd: FrequencyData,
) -> float | None:
    """The ``ki`` (mA per (t/h s)) at which the shape ``x`` has ``Ms = target_ms`` on the grid
    of ``fd``: from ``ki_start`` (lowered by 2x until Ms < target) up in steps of
    ``SCALE_STEP`` until Ms >= target, then Brent. A step below Ms/(Ms - 1) (>= 1.8 for
    Ms <= 2.2: the gain margin at that Ms) cannot jump over the unstable region of a PID.
    None if not found."""
    import scipy.optimize

    structure = STRUCTURE[kind]
    h = template.period_s

    def ms(ki: float) -> float:
        c = Controller(structure, template.with_gains(gains_of(kind, x, ki, h)))
        return grid_peak_sensitivity(c, fd) - target_ms

    lo = ki_start
    for _ in range(80):
        if ms(lo) < 0:
            break
        lo /= 2.0
    else:
        return None
    hi = lo
    for _ in range(200):
        hi = lo * SCALE_STEP
        if ms(hi) >= 0:
            break
        lo = hi
    else:
        return None
    return float(scipy.optimize.brentq(ms, lo, hi, rtol=1e-5))


@dataclass(frozen=True, eq=False)
class Design:
    """A tuned design: ``kind``, ``target_ms``, the controller, its refined ``ms``, ``j``
    (the cost), the IAEs ((t/h) s) of the set-point and input steps, the shape ``x`` (log10),
    objective ``evaluations``, wall time ``wall_s`` (s), and ``constraint_active``: False if
    a design of lower Ms was cheaper (a lower scale of the shape, or the design of a lower
    target carried over), so ``ms < target_ms``."""

    kind: Kind
    target_ms: float
    controller: Controller
    ms: float
    j: float
    iae_setpoint: float
    iae_input: float
    x: tuple[float, ...]
    evaluations: int
    wall_s: float
    constraint_active: bool = True


def coarse_starts(kind: Kind, period_s: float) -> list[tuple[float, ...]]:
    """A small grid of starting shapes (log10)."""
    kp = (-1.5, -0.5, 0.3, 1.0)
    if kind in ("pi", "sp_pi"):
        return [(a,) for a in kp]
    return [(a, b, t) for a in kp for b in (-2.0, 0.0, 1.0) for t in (-1.0, 0.0)]


def _exact_scale(
    kind: Kind,
    x: FloatArray,
    ctrl: Controller,
    plant: Plant,
    template: PidParams,
    target_ms: float,
) -> Controller:
    """``ctrl``'s scale corrected so that the *refined* Ms (:func:`peak_sensitivity`) equals
    the target (the grid's peak can only be lower); unchanged if not bracketed in -5 %."""
    import scipy.optimize

    ki = ctrl.params.gains.ki_ma_per_t_h_s
    h = template.period_s

    def make(k: float) -> Controller:
        return Controller(STRUCTURE[kind], template.with_gains(gains_of(kind, x, k, h)))

    def f(k: float) -> float:
        return peak_sensitivity(make(k), plant)[0] - target_ms

    hi = f(ki)
    if hi <= 0:
        return ctrl
    lo_k = 0.95 * ki
    if f(lo_k) >= 0:
        return ctrl
    return make(float(scipy.optimize.brentq(f, lo_k, ki, rtol=1e-7)))


def tune_equal_ms(
    kind: Kind,
    plant: Plant,
    template: PidParams,
    target_ms: float,
    ref: Reference,
    start: Sequence[float] | None = None,
    *,
    maxiter: int = 200,
) -> Design:
    """Minimise J over the shape with the scale solved for ``Ms = target_ms`` (the constraint
    made active), Nelder-Mead from the best of :func:`coarse_starts` and from ``start`` (a
    warm start, log10 shape) if given, keeping the better; the scale is then corrected to the
    refined Ms, and a lower scale of the found shape is tried (the constraint may be inactive:
    then the design's Ms is below the target)."""
    import scipy.optimize

    t0 = time.perf_counter()
    bounds = shape_bounds(kind, plant.period_s)
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    ki_guess = [0.5 * ref.controller.params.gains.ki_ma_per_t_h_s]
    count = 0
    structure = STRUCTURE[kind]
    fd = frequency_data(plant)

    def controller_at(x: FloatArray) -> Controller | None:
        ki = solve_scale(kind, x, template, target_ms, ki_guess[0], fd)
        if ki is None:
            return None
        ki_guess[0] = 0.9 * ki
        return Controller(structure, template.with_gains(gains_of(kind, x, ki, plant.period_s)))

    def objective(x: FloatArray) -> float:
        nonlocal count
        count += 1
        xc = np.clip(x, lo, hi)
        out = float(np.sum(np.abs(x - xc)))  # outside the box: penalised, evaluated on it
        c = controller_at(xc)
        return 1e3 + out if c is None else cost(c, plant, ref)[0] + 10.0 * out

    cands = [np.array(c, dtype=float) for c in coarse_starts(kind, plant.period_s)]
    vals = [objective(c) for c in cands]
    starts = [cands[int(np.argmin(vals))]]
    if start is not None:
        starts.insert(0, np.clip(np.array(start, dtype=float), lo, hi))
    best, best_j = starts[0], math.inf
    for x0 in starts:
        n = x0.size
        simplex = np.vstack([x0] + [x0 + 0.4 * np.eye(n)[i] for i in range(n)])
        res = scipy.optimize.minimize(
            objective,
            x0,
            method="Nelder-Mead",
            options={"initial_simplex": simplex, "xatol": 3e-3, "fatol": 1e-4, "maxiter": maxiter},
        )
        if float(res.fun) < best_j:
            best, best_j = np.clip(np.asarray(res.x, dtype=float), lo, hi), float(res.fun)
    ctrl = controller_at(best)
    if ctrl is None:  # pragma: no cover - the search starts from feasible shapes
        raise RuntimeError(f"{kind}: no scale meets Ms = {target_ms}")
    ctrl = _exact_scale(kind, best, ctrl, plant, template, target_ms)
    j, e = cost(ctrl, plant, ref)
    # Is the constraint active? A lower scale (lower Ms) of the same shape may cost less.
    ki = ctrl.params.gains.ki_ma_per_t_h_s

    def j_of(f: float) -> float:
        c = Controller(structure, template.with_gains(gains_of(kind, best, f * ki, plant.period_s)))
        return cost(c, plant, ref)[0]

    r = scipy.optimize.minimize_scalar(
        j_of, bounds=(0.5, 1.0), method="bounded", options={"xatol": 1e-4}
    )
    active = not float(r.fun) < j * (1.0 - 1e-4)
    if not active:
        ctrl = Controller(
            structure, template.with_gains(gains_of(kind, best, float(r.x) * ki, plant.period_s))
        )
        j, e = cost(ctrl, plant, ref)
    return Design(
        kind=kind,
        target_ms=target_ms,
        controller=ctrl,
        ms=peak_sensitivity(ctrl, plant)[0],
        j=j,
        iae_setpoint=e.iae(e.setpoint),
        iae_input=e.iae(e.input),
        x=tuple(float(v) for v in best),
        evaluations=count,
        wall_s=time.perf_counter() - t0,
        constraint_active=active,
    )


# ------------------------------------------------------------------------------------------
# evaluation


def density_floor(plant: Plant, delta_t_h: float, horizon_s: float = HORIZON_S) -> dict[str, float]:
    """The density step's IAE floors ((t/h) s), computed through the lag: ``perfect``, the
    cut rate restored exactly one delay after the step (when the scale first sees it), so the
    scale sees ``Delta`` for one delay spread by the lag (``Delta theta`` for a unit-gain lag);
    ``untouchable``, the response between one and two delays, which no causal controller can
    change; ``delta_theta``: ``Delta theta``."""
    import scipy.signal

    h = plant.period_s
    n = round(horizon_s / h) + 1
    d = DelaySpec.from_seconds(plant.delay_s, h)
    cut = np.zeros(n)
    cut[: d.ticks] = delta_t_h
    if d.fraction:
        cut[d.ticks] = delta_t_h * d.fraction
    dq = delay_polynomial(plant.delay_s, h)
    y = scipy.signal.lfilter(_pm(dq, plant.lag_num), plant.lag_den, cut)
    y_open = scipy.signal.lfilter(_pm(dq, plant.lag_num), plant.lag_den, np.full(n, delta_t_h))
    k2 = min(n, 2 * d.ticks)
    return {
        "perfect": float(np.sum(np.abs(y)) * h),
        "untouchable": float(np.sum(np.abs(y_open[:k2])) * h),
        "delta_theta": delta_t_h * plant.delay_s,
    }


def _r(x: float | None, digits: int = 4) -> float | None:
    """``x`` rounded for the JSON; None for None or a non-finite value."""
    if x is None or not math.isfinite(x):
        return None
    return round(x, digits)


def evaluate(
    ctrl: Controller, plant: Plant, ref: Reference, density_t_h: float, floor: float
) -> dict[str, Any]:
    """IAEs (nominal, delay errors), margins and stability of ``ctrl`` (a JSON dict)."""
    e = simulate(ctrl, plant, density_t_h=density_t_h)
    ms, w_ms = peak_sensitivity(ctrl, plant)
    dm = delay_margins(ctrl, plant)
    g = ctrl.params.gains
    out: dict[str, Any] = {
        "structure": ctrl.structure,
        "gains": {
            "kp_ma_per_t_h": g.kp_ma_per_t_h,
            "ki_ma_per_t_h_s": g.ki_ma_per_t_h_s,
            "kd_ma_s_per_t_h": g.kd_ma_s_per_t_h,
            "derivative_filter_s": g.derivative_filter_s,
        },
        "ms": _r(ms),
        "omega_ms_rad_s": _r(w_ms),
        "j": _r(0.5 * (e.iae(e.setpoint) / ref.iae_setpoint + e.iae(e.input) / ref.iae_input)),
        "iae_setpoint_t_h_s": _r(e.iae(e.setpoint), 1),
        "iae_input_t_h_s": _r(e.iae(e.input), 1),
        "iae_density_t_h_s": _r(e.iae(e.density), 1),
        "density_over_floor": _r(e.iae(e.density) / floor),
        "delay_margin_increase_s": _r(dm.increase_s, 3),
        "delay_margin_decrease_s": _r(dm.decrease_s, 3),
        "delay_margin_increase_rel": _r(dm.increase_s / plant.delay_s),
        "delay_margin_decrease_rel": _r(
            None if dm.decrease_s is None else dm.decrease_s / plant.delay_s
        ),
    }
    rows: list[dict[str, Any]] = []
    worst: list[float] = []
    for err in DELAY_ERRORS:
        dt = err * plant.delay_s
        ee = simulate(ctrl, plant, true_delay_s=plant.delay_s + dt, density=False)
        # stable iff the error is inside the margins (the nominal loop is stable)
        inside_decrease = dm.decrease_s is None or -dt < dm.decrease_s
        stable = dt < dm.increase_s if dt > 0 else inside_decrease
        tails = settled(ee.setpoint, ee.period_s) and settled(ee.input, ee.period_s)
        sp, di = ee.iae(ee.setpoint), ee.iae(ee.input)
        if stable:
            worst.append(max(sp / e.iae(e.setpoint), di / e.iae(e.input)))
        rows.append(
            {
                "delay_error_rel": err,
                "true_delay_s": round(plant.delay_s + dt, 4),
                "stable": stable,
                "settled_in_horizon": tails,
                "iae_setpoint_t_h_s": _r(sp, 1) if stable else None,
                "iae_input_t_h_s": _r(di, 1) if stable else None,
                "iae_setpoint_ratio": _r(sp / e.iae(e.setpoint)) if stable else None,
                "iae_input_ratio": _r(di / e.iae(e.input)) if stable else None,
            }
        )
    out["delay_errors"] = rows
    out["stability_simulation_agrees"] = all(r["stable"] == r["settled_in_horizon"] for r in rows)
    out["worst_iae_ratio_pm20"] = _r(max(worst)) if len(worst) == len(rows) else None
    return out


def _design_info(d: Design, plant: Plant) -> dict[str, Any]:
    g = d.controller.params.gains
    dm = delay_margins(d.controller, plant)
    return {
        "target_ms": d.target_ms,
        "ms": _r(d.ms),
        "ms_error_rel": _r(d.ms / d.target_ms - 1.0, 5),
        "constraint_active": d.constraint_active,
        "j": _r(d.j),
        "iae_setpoint_t_h_s": _r(d.iae_setpoint, 1),
        "iae_input_t_h_s": _r(d.iae_input, 1),
        "kp_ma_per_t_h": g.kp_ma_per_t_h,
        "ki_ma_per_t_h_s": g.ki_ma_per_t_h_s,
        "kd_ma_s_per_t_h": g.kd_ma_s_per_t_h,
        "derivative_filter_s": g.derivative_filter_s,
        "delay_margin_increase_s": _r(dm.increase_s, 3),
        "delay_margin_decrease_s": _r(dm.decrease_s, 3),
        "evaluations": d.evaluations,
        "wall_s": round(d.wall_s, 2),
    }


def sweep(
    plant: Plant,
    template: PidParams,
    ref: Reference,
    targets: Sequence[float] = MS_TARGETS,
    kinds: Sequence[Kind] = KINDS,
    log: Callable[[str], None] | None = None,
) -> dict[Kind, list[Design]]:
    """Tune every kind at every Ms target (ascending, warm-started from the previous)."""
    out: dict[Kind, list[Design]] = {}
    for kind in kinds:
        designs: list[Design] = []
        start: tuple[float, ...] | None = None
        for ms in sorted(targets):
            d = tune_equal_ms(kind, plant, template, ms, ref, start)
            if designs and designs[-1].j < d.j:  # Ms <= target: a lower target's design is
                d = replace(designs[-1], target_ms=ms, constraint_active=False)  # feasible
            designs.append(d)
            start = d.x
            if log is not None:
                log(
                    f"  {kind:7s} Ms {ms:.2f}: J {d.j:.4f} ({d.evaluations} evals, "
                    f"{d.wall_s:.1f} s)"
                )
        out[kind] = designs
    return out


def summary(designs: dict[Kind, list[Design]], evals: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Computed comparison: per Ms the lower J of PID vs SP-PID (and PI vs SP-PI), the SP's
    advantage ``(J_pid - J_sp)/J_pid`` in %, and per reported Ms which is more sensitive to
    delay error (worst IAE ratio over +-20 %, relative delay margins)."""
    rows = []
    for i, d_pid in enumerate(designs["pid"]):
        row: dict[str, Any] = {"ms": d_pid.target_ms}
        pairs: tuple[tuple[Kind, Kind], ...] = (("pid", "sp_pid"), ("pi", "sp_pi"))
        for a, b in pairs:
            ja, jb = designs[a][i].j, designs[b][i].j
            row[f"{a}_vs_{b}"] = {
                "lower_j": b if jb < ja else a,
                "sp_advantage_pct": round(100.0 * (ja - jb) / ja, 2),
            }
        rows.append(row)
    sens = []
    for ms in REPORT_MS:
        ea, eb = evals.get(f"pid@{ms}"), evals.get(f"sp_pid@{ms}")
        if ea is None or eb is None:
            continue
        wa, wb = ea["worst_iae_ratio_pm20"], eb["worst_iae_ratio_pm20"]
        ia, ib = ea["delay_margin_increase_rel"], eb["delay_margin_increase_rel"]
        da = ea["delay_margin_decrease_rel"]
        db = eb["delay_margin_decrease_rel"]
        if wa is None or wb is None:
            more = (
                "sp_pid"
                if wb is None and wa is not None
                else ("pid" if wa is None and wb is not None else "both unstable somewhere")
            )
        else:
            more = "sp_pid" if wb > wa else "pid"
        sens.append(
            {
                "ms": ms,
                "more_sensitive_by_iae_pm20": more,
                "worst_iae_ratio_pm20": {"pid": wa, "sp_pid": wb},
                "delay_margin_increase_rel": {"pid": ia, "sp_pid": ib},
                "delay_margin_decrease_rel": {"pid": da, "sp_pid": db},
                "smaller_increase_margin": "sp_pid" if (ib or 0) < (ia or 0) else "pid",
            }
        )
    return {"per_ms": rows, "delay_sensitivity": sens}


# ------------------------------------------------------------------------------------------
# plot and main

COLOURS: dict[str, str] = {
    "pid": "tab:blue",
    "pi": "tab:cyan",
    "sp_pid": "tab:red",
    "sp_pi": "tab:orange",
}


def plot(
    designs: dict[str, list[dict[str, Any]]],
    shipped: dict[str, Any],
    out: Path,
    floor_sp: float | None = None,
) -> None:
    """J, IAE_sp, IAE_di and the delay margin (increase, s) against Ms per kind (the JSON's
    design rows), the reported Ms marked, the shipped point starred, the set-point step's
    floor ``floor_sp`` ((t/h) s: step x delay) dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(19, 4.6))
    keys = (
        ("j", "J (1 = SIMC I-control)"),
        ("iae_setpoint_t_h_s", "IAE, set-point step 500 t/h, (t/h) s"),
        ("iae_input_t_h_s", "IAE, input step +0.5 mA, (t/h) s"),
        ("delay_margin_increase_s", "delay margin (increase), s"),
    )
    for ax, (key, label) in zip(axes, keys, strict=True):
        for kind, rows in designs.items():
            pts = [(r["ms"], r[key]) for r in rows if r["ms"] is not None and r[key] is not None]
            ax.plot(*zip(*pts, strict=True), "o-", ms=4, color=COLOURS[kind], label=kind)
        for m in REPORT_MS:
            ax.axvline(m, color="0.75", lw=0.8, ls=":")
        if shipped.get(key) is not None and shipped["ms"] is not None:
            ax.plot(
                [shipped["ms"]],
                [shipped[key]],
                "k*",
                ms=13,
                label="shipped primary in the SP: where this plant stands",
            )
        ax.set_xlabel("Ms")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    if floor_sp is not None:
        axes[1].axhline(floor_sp, color="k", lw=0.8, ls="--", label="step x delay (floor)")
        axes[1].legend(fontsize=8)
    axes[3].set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.suptitle(
        "PID vs Smith predictor at equal Ms (Grimholt & Skogestad 2018), nominal linear plant; "
        "dotted: Ms 1.4, 1.6, 2.0"
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def run_comparison(log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the comparison, write the JSON and the figure; returns the report."""
    t_start = time.perf_counter()
    cfg = bench_config(load_sim_config())
    plant = plant_from_config(cfg)
    template = PidParams.from_config(cfg)
    density_t_h = (DENSITY_FACTOR - 1.0) * float(cfg.controller.setpoint_t_h)
    ref = reference(plant, template)
    floor = density_floor(plant, density_t_h)
    log(
        f"reference (SIMC I): ki {ref.controller.params.gains.ki_ma_per_t_h_s:.3e}, "
        f"Ms {ref.ms:.3f}, IAE sp {ref.iae_setpoint:.0f}, di {ref.iae_input:.0f}"
    )
    designs = sweep(plant, template, ref, log=log)
    evals: dict[str, dict[str, Any]] = {}
    for kind in KINDS:
        for d in designs[kind]:
            if any(abs(d.target_ms - m) < 1e-9 for m in REPORT_MS):
                evals[f"{kind}@{d.target_ms}"] = evaluate(
                    d.controller, plant, ref, density_t_h, floor["perfect"]
                )
    shipped_ctrl = Controller("sp", template)
    shipped = evaluate(shipped_ctrl, plant, ref, density_t_h, floor["perfect"])
    report: dict[str, Any] = {
        "config": {
            "file": str(cfg.base_dir / "reclaimer.yaml") if hasattr(cfg, "base_dir") else None,
            "bench_config": "bench.control.bench_config(load_sim_config())",
            "loop_rate_hz": float(cfg.loop.rate_hz),
            "delay_s": plant.delay_s,
            "measurement_lag_s": plant.lag_s,
            "theta_op_deg": THETA_OP_DEG,
            "static_gain_t_h_per_ma": round(plant.static_gain_t_h_per_ma, 3),
            "setpoint_weight": template.setpoint_weight,
            "setpoint_step_t_h": STEP_T_H,
            "input_step_ma": INPUT_STEP_MA,
            "density_step_t_h": density_t_h,
            "horizon_s": HORIZON_S,
            "time_base": "discrete, loop rate",
        },
        "reference": {
            "what": "SIMC integral control, tau_c = theta_eff = delay + lag, no predictor",
            "ki_ma_per_t_h_s": ref.controller.params.gains.ki_ma_per_t_h_s,
            "ms": _r(ref.ms),
            "iae_setpoint_t_h_s": _r(ref.iae_setpoint, 1),
            "iae_input_t_h_s": _r(ref.iae_input, 1),
        },
        "density_floor_t_h_s": {k: round(v, 1) for k, v in floor.items()},
        "designs": {k: [_design_info(d, plant) for d in ds] for k, ds in designs.items()},
        "evaluated": evals,
        "shipped": shipped,
        "summary": summary(designs, evals),
    }
    report["summary"]["fragile_from_ms"] = {
        "what": f"lowest Ms target whose design's delay margin (increase) is below "
        f"{FRAGILE_REL:g} x the delay (None: none)",
        **{
            k: next(
                (
                    r["target_ms"]
                    for r in rows
                    if (r["delay_margin_increase_s"] or 0.0) < FRAGILE_REL * plant.delay_s
                ),
                None,
            )
            for k, rows in report["designs"].items()
        },
    }
    plot(report["designs"], shipped, OUT_PNG, STEP_T_H * plant.delay_s)
    report["wall_s"] = round(time.perf_counter() - t_start, 1)
    OUT_JSON.parent.mkdir(parents=True, exist_ok=True)
    OUT_JSON.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report


def main() -> None:
    """Run the comparison, write the JSON and the figure, print a short table."""
    report = run_comparison()
    _print_table(report)
    print(f"wrote {OUT_JSON}, {OUT_PNG} in {report['wall_s']:.1f} s wall")


def _fmt(x: Any, spec: str) -> str:
    """``x`` formatted, "-" for None."""
    return "-" if x is None else format(x, spec)


def _print_table(report: dict[str, Any]) -> None:
    """J per Ms (SP advantage in %), then per reported row: Ms, IAEs ((t/h) s), density IAE
    over its floor, delay margins (s) and the worst IAE ratio over +-10/20 % delay error
    ("unstable": some error of the four destabilises it)."""
    print(f"{'Ms':>5} {'J pid':>7} {'J sp':>7} {'SP adv':>7} {'J pi':>7} {'J sp_pi':>7}")
    d = report["designs"]
    for i, row in enumerate(report["summary"]["per_ms"]):
        print(
            f"{row['ms']:5.2f} {d['pid'][i]['j']:7.4f} {d['sp_pid'][i]['j']:7.4f} "
            f"{row['pid_vs_sp_pid']['sp_advantage_pct']:6.1f}% {d['pi'][i]['j']:7.4f} "
            f"{d['sp_pi'][i]['j']:7.4f}"
        )
    print(
        f"{'row':>14} {'Ms':>6} {'IAE sp':>7} {'IAE di':>7} {'IAE dens':>8} {'/floor':>6} "
        f"{'DM+ s':>6} {'DM- s':>6} {'worst+-20%':>10}"
    )
    rows = dict(report["evaluated"])
    rows["shipped"] = report["shipped"]
    for name, r in rows.items():
        w = r["worst_iae_ratio_pm20"]
        worst = "unstable" if w is None else format(w, ".2f")
        print(
            f"{name:>14} {_fmt(r['ms'], '6.3f')} {_fmt(r['iae_setpoint_t_h_s'], '7.0f')} "
            f"{_fmt(r['iae_input_t_h_s'], '7.0f')} {_fmt(r['iae_density_t_h_s'], '8.0f')} "
            f"{_fmt(r['density_over_floor'], '6.2f')} "
            f"{_fmt(r['delay_margin_increase_s'], '6.2f')} "
            f"{_fmt(r['delay_margin_decrease_s'], '6.2f')} "
            f"{worst:>10}"
        )


__all__ = [
    "Controller",
    "DelayMargins",
    "Design",
    "Errors",
    "Plant",
    "Reference",
    "controller_polynomials",
    "cost",
    "delay_margins",
    "delay_polynomial",
    "density_floor",
    "evaluate",
    "loop_gain",
    "peak_sensitivity",
    "plant_from_config",
    "plant_from_model",
    "reference",
    "run_comparison",
    "settled",
    "simulate",
    "solve_scale",
    "tune_equal_ms",
]


if __name__ == "__main__":
    main()
