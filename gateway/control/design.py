"""Design tools: the robust Smith-predictor criterion (paper Eq 18) and an ITAE tuner for K_o.

Units: frequency omega in rad/s, current in mA, rate in t/h, time in s; |T_o|, |Delta| are
dimensionless.

Nominal primary loop
    ``P_o(z) = k(theta_op) G_o(z)`` at the loop period (ZOH, no delay; t/h per mA) closed by the
    discrete PID of :mod:`gateway.control.pid` (linear, limits inactive)::

        u = C_r(z) r - C_y(z) y,
        C_y = kp + ki h z^-1/(1 - z^-1) + kd/(Tf+h) (1 - z^-1)/(1 - a z^-1),   a = Tf/(Tf+h)
        C_r = b kp + ki h z^-1/(1 - z^-1)

    ``T_o = P_o C_y / (1 + P_o C_y)`` (complementary sensitivity of the feedback path, the
    left side of Eq 18), evaluated at ``z = exp(j omega h)``.

Robust criterion (Eq 18)
    ``|T_o(j omega)| |Delta(j omega)| < 1`` for all omega; :func:`robust_check` returns the
    product per frequency, the slack ``1/|Delta| - |T_o|`` and the worst value with its
    frequency. The tuner requires ``max |T_o Delta| <= margin`` (default 0.5).

Uncertainty Delta
    ``Delta = exp(-j omega dT) (1 + Delta_G) - 1`` where ``dT`` is the delay mismatch (true
    minus nominal delay; the paper assumes 0, but the delay varies from 5 to 10 s) and
    ``Delta_G = G_Delta / G_o`` is the multiplicative uncertainty of the boom dynamics. By
    default (:func:`default_uncertainty`) ``G_Delta`` is the paper's additive uncertainty
    Eq 32 at 15 Hz, read with exponents ``z^{+k}``; the printed ``z^{-k}`` reading is unstable
    (all poles outside the unit circle, see :func:`eq32_polynomials`). With the ``z^{+k}``
    reading the denominator is Eq 28's ``z^2 - 0.2592 z + 0.2166`` times a second-order factor
    and the numerator coefficients sum to zero (no DC error: the gain of Eq 28 is exact), so
    ``Delta_G = N_32(z) / (b0 z F(z))``. The default takes the larger of ``+dT`` and ``-dT``
    at each frequency. Eq 32 says nothing above its Nyquist frequency (15/2 Hz, 47.1 rad/s), so
    the criterion is evaluated on ``(1e-3, 47.1)`` rad/s (or the loop's Nyquist if lower).

Tuner
    :func:`tune` minimises the ITAE of the nominal (delay-free primary) loop's response to a
    set-point step of ``step_t_h`` subject to closed-loop stability, ``max |T_o Delta| <= margin``
    and ``max u <= current_limit_ma`` during that step (linear response, no saturation), the
    response settling (2 %) within the horizon. It
    searches ``log10`` of ``kp, ki, kd, Tf`` within bounds scaled by the plant's static gain
    (the lowest half decade of the kp and kd ranges means exactly 0, so "no P" or "no D" can
    be chosen), with ``scipy.optimize.differential_evolution`` (fixed seed) and a Nelder-Mead
    polish.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from gateway.control.model import NominalModel
from gateway.control.pid import PidGains, PidParams
from gateway.errors import ControlError

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

#: Paper Eq 32 numerator as printed, coefficients of (z^-3, z^-2, z^-1, z^0).
EQ32_NUMERATOR = (-0.0334, -0.1726, 0.2284, -0.0224)
#: Paper Eq 32 denominator as printed, coefficients of (z^-4, z^-3, z^-2, z^-1, z^0).
EQ32_DENOMINATOR = (1.0, -0.6567, 0.4550, -0.1212, 0.0293)
#: Sample rate of Eq 32 (the identification rate of the paper), Hz.
EQ32_SAMPLE_RATE_HZ = 15.0
#: Paper Eq 31 gains, read as kp mA per t/h, ki mA per (t/h s), kd mA s per t/h.
EQ31_GAINS = (10.3, 0.17, 20.2)
#: Lowest frequency of the default design grid, rad/s.
OMEGA_MIN_RAD_S = 1e-3


# ----------------------------------------------------------------------------- Eq 32


def eq32_polynomials(literal: bool = False) -> tuple[FloatArray, FloatArray]:
    """``(num, den)`` of the paper's Eq 32 in descending powers of z (15 Hz, deg/s per mA).

    Args:
        literal: False (default) reads the printed exponents as ``z^{+k}``:
            ``(-0.0334 z^3 - 0.1726 z^2 + 0.2284 z - 0.0224) / (z^4 - 0.6567 z^3 + ...)``.
            True reads them as printed, ``z^{-k}``; multiplied through by ``z^4`` that is
            ``(-0.0224 z^4 + 0.2284 z^3 - 0.1726 z^2 - 0.0334 z) / (0.0293 z^4 - 0.1212 z^3
            + ...)``, whose poles are the reciprocals of the other reading's: unstable.
    """
    if literal:
        num = np.array(
            [EQ32_NUMERATOR[3], EQ32_NUMERATOR[2], EQ32_NUMERATOR[1], EQ32_NUMERATOR[0], 0.0]
        )
        den = np.array(EQ32_DENOMINATOR[::-1])
        return num, den
    return np.array(EQ32_NUMERATOR, dtype=float), np.array(EQ32_DENOMINATOR, dtype=float)


def design_frequencies(rate_hz: float, n: int = 300) -> FloatArray:
    """Log-spaced design grid in rad/s from 1e-3 to the lower of the loop's and Eq 32's
    Nyquist frequencies."""
    top = min(math.pi * rate_hz, math.pi * EQ32_SAMPLE_RATE_HZ)
    return np.logspace(math.log10(OMEGA_MIN_RAD_S), math.log10(top), n)


def eq32_multiplicative_uncertainty(model: NominalModel, omega_rad_s: FloatArray) -> ComplexArray:
    """``Delta_G(j omega) = G_Delta / G_o`` with Eq 32 (z^{+k}) and G_o at 15 Hz (ZOH)."""
    h = 1.0 / EQ32_SAMPLE_RATE_HZ
    z = np.exp(1j * omega_rad_s * h)
    num_d, den_d = eq32_polynomials()
    g_delta = np.polyval(num_d, z) / np.polyval(den_d, z)
    num_o, den_o = model.discretise(EQ32_SAMPLE_RATE_HZ).transfer_function()
    g_o = np.polyval(num_o, z) / np.polyval(den_o, z)
    return np.asarray(g_delta / g_o, dtype=np.complex128)


def delay_mismatch_uncertainty(
    delta_g: ComplexArray, omega_rad_s: FloatArray, delay_mismatch_s: float
) -> FloatArray:
    """``|exp(-j omega dT)(1 + Delta_G) - 1|`` for a delay mismatch ``dT`` in s (signed)."""
    return np.asarray(
        np.abs(np.exp(-1j * omega_rad_s * delay_mismatch_s) * (1.0 + delta_g) - 1.0),
        dtype=float,
    )


def default_uncertainty(
    model: NominalModel, omega_rad_s: FloatArray, delay_mismatch_s: float
) -> FloatArray:
    """|Delta(j omega)| from Eq 32 and a delay mismatch of +-``delay_mismatch_s`` (s)."""
    dg = eq32_multiplicative_uncertainty(model, omega_rad_s)
    return np.maximum(
        delay_mismatch_uncertainty(dg, omega_rad_s, delay_mismatch_s),
        delay_mismatch_uncertainty(dg, omega_rad_s, -delay_mismatch_s),
    )


# ----------------------------------------------------------------------------- loop algebra


@dataclass(frozen=True, eq=False)
class LoopPolynomials:
    """The linear nominal primary loop as polynomials in ``q = z^-1`` (ascending powers).

    ``plant_num/plant_den``: P_o (t/h per mA); ``ctrl_y``, ``ctrl_r``, ``ctrl_den``: C_y, C_r
    (mA per t/h); ``char``: ``plant_den ctrl_den + plant_num ctrl_y``; ``period_s``: h in s.
    """

    plant_num: FloatArray
    plant_den: FloatArray
    ctrl_y: FloatArray
    ctrl_r: FloatArray
    ctrl_den: FloatArray
    char: FloatArray
    period_s: float

    def poles(self) -> ComplexArray:
        """Closed-loop poles in the z plane."""
        c = np.trim_zeros(self.char, "b")
        return np.asarray(np.roots(c), dtype=np.complex128)

    def spectral_radius(self) -> float:
        """Largest closed-loop pole magnitude (< 1: stable)."""
        p = self.poles()
        return float(np.max(np.abs(p))) if p.size else 0.0

    def _eval(self, coeffs: npt.ArrayLike, omega_rad_s: FloatArray) -> ComplexArray:
        q = np.exp(-1j * omega_rad_s * self.period_s)
        c = np.asarray(coeffs, dtype=float)
        return np.asarray(np.polynomial.polynomial.polyval(q, c), dtype=np.complex128)

    def complementary_sensitivity(self, omega_rad_s: FloatArray) -> ComplexArray:
        """T_o(e^{j omega h}) = P_o C_y / (1 + P_o C_y)."""
        num = np.polynomial.polynomial.polymul(self.plant_num, self.ctrl_y)
        return self._eval(num, omega_rad_s) / self._eval(self.char, omega_rad_s)

    def loop_gain(self, omega_rad_s: FloatArray) -> ComplexArray:
        """L = P_o C_y at e^{j omega h}."""
        num = np.polynomial.polynomial.polymul(self.plant_num, self.ctrl_y)
        den = np.polynomial.polynomial.polymul(self.plant_den, self.ctrl_den)
        return self._eval(num, omega_rad_s) / self._eval(den, omega_rad_s)


def pid_polynomials(params: PidParams) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(C_y, C_r, den)`` of the discrete PID as polynomials in ``q = z^-1`` (ascending)."""
    g, h = params.gains, params.period_s
    a, bd = params.derivative_pole, params.derivative_gain
    P = np.polynomial.polynomial
    one_minus_q = np.array([1.0, -1.0])
    one_minus_aq = np.array([1.0, -a])
    den = P.polymul(one_minus_q, one_minus_aq)
    integ = P.polymul(np.array([0.0, g.ki_ma_per_t_h_s * h]), one_minus_aq)
    ctrl_y = P.polyadd(
        P.polyadd(g.kp_ma_per_t_h * den, integ), bd * P.polymul(one_minus_q, one_minus_q)
    )
    ctrl_r = P.polyadd(params.setpoint_weight * g.kp_ma_per_t_h * den, integ)
    return (
        np.asarray(ctrl_y, dtype=float),
        np.asarray(ctrl_r, dtype=float),
        np.asarray(den, dtype=float),
    )


def plant_polynomials(
    model: NominalModel, rate_hz: float, theta_op_deg: float
) -> tuple[FloatArray, FloatArray]:
    """``(num, den)`` of P_o = k(theta_op) G_o at ``rate_hz`` in ``q = z^-1`` (t/h per mA)."""
    num, den = model.discretise(rate_hz).transfer_function()
    num = np.concatenate([np.zeros(len(den) - len(num)), num])
    return model.output_gain(theta_op_deg) * num, den


def loop_polynomials(
    params: PidParams, plant_num: FloatArray, plant_den: FloatArray
) -> LoopPolynomials:
    """The closed nominal primary loop of ``params`` around ``plant_num/plant_den`` (in q)."""
    ctrl_y, ctrl_r, ctrl_den = pid_polynomials(params)
    P = np.polynomial.polynomial
    char = P.polyadd(P.polymul(plant_den, ctrl_den), P.polymul(plant_num, ctrl_y))
    return LoopPolynomials(
        plant_num=plant_num,
        plant_den=plant_den,
        ctrl_y=ctrl_y,
        ctrl_r=ctrl_r,
        ctrl_den=ctrl_den,
        char=np.asarray(char, dtype=float),
        period_s=params.period_s,
    )


def nominal_loop(params: PidParams, model: NominalModel, theta_op_deg: float) -> LoopPolynomials:
    """The nominal primary loop K_o P_o at the PID's period, P_o linearised at theta_op."""
    num, den = plant_polynomials(model, 1.0 / params.period_s, theta_op_deg)
    return loop_polynomials(params, num, den)


# ----------------------------------------------------------------------------- Eq 18


@dataclass(frozen=True, eq=False)
class RobustCheck:
    """Eq 18 per frequency.

    ``omega_rad_s`` (rad/s), ``t_mag`` = |T_o|, ``delta_mag`` = |Delta|, ``t_delta`` =
    |T_o||Delta| (< 1 required), ``slack`` = 1/|Delta| - |T_o| (> 0 required; +inf where
    Delta = 0); ``worst`` = max t_delta at ``omega_worst_rad_s``.
    """

    omega_rad_s: FloatArray
    t_mag: FloatArray
    delta_mag: FloatArray
    t_delta: FloatArray
    slack: FloatArray
    worst: float
    omega_worst_rad_s: float

    @property
    def satisfied(self) -> bool:
        """True if Eq 18 holds at every frequency of the grid."""
        return self.worst < 1.0


def robust_check(
    t: ComplexArray | FloatArray, delta_mag: FloatArray, omega_rad_s: FloatArray
) -> RobustCheck:
    """Check Eq 18, ``|T_o| < 1/|Delta|``, on a frequency grid (rad/s)."""
    t_mag = np.abs(np.asarray(t))
    d = np.abs(np.asarray(delta_mag, dtype=float))
    if t_mag.shape != d.shape or d.shape != np.shape(omega_rad_s):
        raise ControlError("T_o, |Delta| and omega must have the same shape")
    prod = t_mag * d
    with np.errstate(divide="ignore"):
        slack = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0) - t_mag, np.inf)
    i = int(np.argmax(prod))
    return RobustCheck(
        omega_rad_s=np.asarray(omega_rad_s, dtype=float),
        t_mag=t_mag,
        delta_mag=d,
        t_delta=prod,
        slack=slack,
        worst=float(prod[i]),
        omega_worst_rad_s=float(np.asarray(omega_rad_s)[i]),
    )


def robust_check_pid(
    params: PidParams,
    model: NominalModel,
    theta_op_deg: float,
    delay_mismatch_s: float,
    omega_rad_s: FloatArray | None = None,
) -> RobustCheck:
    """Eq 18 for the PID ``params`` on the nominal loop against the default uncertainty."""
    w = design_frequencies(1.0 / params.period_s) if omega_rad_s is None else omega_rad_s
    loop = nominal_loop(params, model, theta_op_deg)
    return robust_check(
        loop.complementary_sensitivity(w), default_uncertainty(model, w, delay_mismatch_s), w
    )


# ----------------------------------------------------------------------------- step response


@dataclass(frozen=True, eq=False)
class StepMetrics:
    """Linear response of the nominal primary loop to a set-point step of ``step_t_h``.

    ``time_s`` (s), ``rate_t_h`` (t/h), ``current_ma`` (mA) are the sampled responses;
    ``itae_t_h_s2`` = sum t |e| h in (t/h) s^2; ``itae_norm_s2`` the same for a unit step (s^2);
    ``peak_current_ma`` = max u (mA); ``overshoot`` = max(y)/step - 1 (fraction, >= 0);
    ``rise_s`` the 10-90 % rise time, ``settling_s`` the 2 % settling time (s; inf if not
    settled within the horizon); ``stable`` = all closed-loop poles inside the unit circle.
    """

    time_s: FloatArray
    rate_t_h: FloatArray
    current_ma: FloatArray
    itae_t_h_s2: float
    itae_norm_s2: float
    peak_current_ma: float
    overshoot: float
    rise_s: float
    settling_s: float
    stable: bool


def step_metrics(
    loop: LoopPolynomials, step_t_h: float = 500.0, horizon_s: float = 60.0
) -> StepMetrics:
    """Simulate the linear loop for a set-point step (t/h) over ``horizon_s`` (s)."""
    import scipy.signal

    h = loop.period_s
    n = round(horizon_s / h) + 1
    t = np.arange(n, dtype=float) * h
    r = np.full(n, step_t_h)
    P = np.polynomial.polynomial
    y = scipy.signal.lfilter(P.polymul(loop.plant_num, loop.ctrl_r), loop.char, r)
    u = scipy.signal.lfilter(P.polymul(loop.plant_den, loop.ctrl_r), loop.char, r)
    stable = loop.spectral_radius() < 1.0
    e = np.abs(step_t_h - y)
    itae = float(np.sum(t * e) * h)
    norm = itae / abs(step_t_h) if step_t_h else float("nan")
    yn = y / step_t_h
    overshoot = max(0.0, float(np.max(yn)) - 1.0)
    above10 = np.nonzero(yn >= 0.1)[0]
    above90 = np.nonzero(yn >= 0.9)[0]
    rise = float(t[above90[0]] - t[above10[0]]) if above90.size and above10.size else math.inf
    outside = np.nonzero(np.abs(yn - 1.0) > 0.02)[0]
    if not outside.size:
        settling = 0.0
    elif outside[-1] == n - 1:
        settling = math.inf
    else:
        settling = float(t[outside[-1] + 1])
    if not (stable and np.all(np.isfinite(y))):
        itae, norm, settling = math.inf, math.inf, math.inf
    return StepMetrics(
        time_s=t,
        rate_t_h=np.asarray(y, dtype=float),
        current_ma=np.asarray(u, dtype=float),
        itae_t_h_s2=itae,
        itae_norm_s2=norm,
        peak_current_ma=float(np.max(np.abs(u))) if np.all(np.isfinite(u)) else math.inf,
        overshoot=overshoot,
        rise_s=rise,
        settling_s=settling,
        stable=stable,
    )


# ----------------------------------------------------------------------------- tuner


@dataclass(frozen=True, eq=False)
class TuneResult:
    """Result of :func:`tune`.

    ``params``: the PID with the tuned gains (kp mA per t/h, ki mA per (t/h s), kd mA s per
    t/h, Tf s); ``robust``: Eq 18 check against the design uncertainty; ``step``: the nominal
    step response; ``margin``: the bound on max|T_o Delta| used; ``delay_mismatch_s``: the
    design delay mismatch (s); ``theta_op_deg``: linearisation angle (deg);
    ``plant_gain_t_h_per_ma``: static gain of P_o (t/h per mA); ``evaluations``: objective
    evaluations. ``params.antiwindup_tracking_s`` is set to :attr:`recommended_tracking_s`.
    """

    params: PidParams
    robust: RobustCheck
    step: StepMetrics
    margin: float
    delay_mismatch_s: float
    theta_op_deg: float
    plant_gain_t_h_per_ma: float
    evaluations: int

    @property
    def gains(self) -> PidGains:
        """The tuned gains."""
        return self.params.gains

    @property
    def recommended_tracking_s(self) -> float:
        """Back-calculation time constant Tt in s: a quarter of ``1/(ki K)``.

        In saturation the back-calculation settles at ``v - u = Tt ki e``; on release the
        output jumps to ``v``, which overshoots the current the set-point needs iff
        ``Tt ki K > 1`` (K = plant static gain, t/h per mA) for an integral-dominated K_o. A
        quarter of that bound leaves room for a plant gain 4x the model's. Never below the
        loop period.
        """
        return recommended_tracking_s(self.params, self.plant_gain_t_h_per_ma)


def recommended_tracking_s(params: PidParams, plant_gain_t_h_per_ma: float) -> float:
    """Back-calculation time constant in s: ``max(h, 0.25 / (ki K))`` (see
    :attr:`TuneResult.recommended_tracking_s`)."""
    ki = params.gains.ki_ma_per_t_h_s
    if ki <= 0 or plant_gain_t_h_per_ma <= 0:
        return params.antiwindup_tracking_s
    return max(params.period_s, 0.25 / (ki * plant_gain_t_h_per_ma))


def _gains_from_x(x: FloatArray, off_below: tuple[float, float]) -> PidGains:
    """Gains from log10 values; kp (kd) is exactly 0 when x[0] (x[2]) < off_below[0] ([1])."""
    kp, ki, kd, tf = (10.0 ** float(v) for v in x)
    if x[0] < off_below[0]:
        kp = 0.0
    if x[2] < off_below[1]:
        kd = 0.0
    return PidGains(
        kp_ma_per_t_h=kp, ki_ma_per_t_h_s=ki, kd_ma_s_per_t_h=kd, derivative_filter_s=tf
    )


def tune(
    model: NominalModel,
    template: PidParams,
    *,
    theta_op_deg: float = 45.0,
    margin: float = 0.5,
    delay_mismatch_s: float | None = None,
    step_t_h: float = 500.0,
    horizon_s: float = 60.0,
    seed: int = 0,
    maxiter: int = 60,
    popsize: int = 12,
    max_filter_s: float = 10.0,
    uncertainty: Callable[[FloatArray], FloatArray] | None = None,
) -> TuneResult:
    """Tune kp, ki, kd, Tf of ``template`` (period, set-point weight, current limit kept).

    Minimises the ITAE of the nominal primary loop's response to a ``step_t_h`` (t/h) step
    over ``horizon_s`` (s) subject to stability, ``max |T_o Delta| <= margin`` (Delta from
    Eq 32 and a delay mismatch ``delay_mismatch_s``, default 5 % of the nominal delay, s)
    and peak current <= ``template.current_limit_ma`` (mA), and settling (2 %) within the
    horizon. Deterministic for a ``seed``. ``uncertainty``, if given, maps the design grid
    (rad/s) to |Delta| there and replaces the Eq 32 default (e.g. a bound found from data).

    Raises:
        ControlError: the step needs more than the current limit in steady state, or no
            gains in the search box meet the constraints.
    """
    import scipy.optimize

    if not margin > 0:
        raise ControlError("margin must be > 0")
    dT = 0.05 * model.delay_s if delay_mismatch_s is None else delay_mismatch_s
    rate = 1.0 / template.period_s
    w = design_frequencies(rate)
    delta = default_uncertainty(model, w, dT) if uncertainty is None else uncertainty(w)
    pnum, pden = plant_polynomials(model, rate, theta_op_deg)
    k_static = float(np.sum(pnum) / np.sum(pden))  # t/h per mA
    if not k_static > 0:
        raise ControlError("plant static gain must be > 0 t/h per mA")
    limit = template.current_limit_ma
    if abs(step_t_h) / k_static > limit:
        raise ControlError(
            f"a {step_t_h:g} t/h step needs {abs(step_t_h) / k_static:.3g} mA in steady state, "
            f"more than the current limit {limit:g} mA"
        )
    kg = math.log10(1.0 / k_static)
    h = template.period_s
    bounds = [
        (kg - 5.0, kg + 1.0),  # kp, mA per t/h
        (kg - 5.0, kg + 2.0),  # ki, mA per (t/h s)
        (kg - 6.0, kg + 0.0),  # kd, mA s per t/h
        (math.log10(h), math.log10(max_filter_s)),  # Tf, s
    ]
    # The lowest half decade of the kp and kd ranges means "off" (exactly 0).
    off_below = (bounds[0][0] + 0.5, bounds[2][0] + 0.5)
    count = 0

    def evaluate(x: FloatArray) -> tuple[float, PidParams, LoopPolynomials]:
        xc = np.clip(x, [b[0] for b in bounds], [b[1] for b in bounds])
        params = template.with_gains(_gains_from_x(xc, off_below))
        loop = loop_polynomials(params, pnum, pden)
        rho = loop.spectral_radius()
        if not rho < 1.0:
            return 1e9 * (1.0 + rho), params, loop
        worst = float(np.max(np.abs(loop.complementary_sensitivity(w)) * delta))
        m = step_metrics(loop, step_t_h, horizon_s)
        penalty = max(0.0, worst / margin - 1.0) + max(0.0, m.peak_current_ma / limit - 1.0)
        if not math.isfinite(m.settling_s):  # not settled within the horizon
            penalty += 1.0
        if penalty > 0:
            return 1e6 * (1.0 + penalty), params, loop
        return m.itae_norm_s2, params, loop

    def objective(x: FloatArray) -> float:
        nonlocal count
        count += 1
        return evaluate(x)[0]

    de = scipy.optimize.differential_evolution(
        objective,
        bounds,
        seed=seed,
        maxiter=maxiter,
        popsize=popsize,
        tol=1e-8,
        polish=False,
        init="sobol",
    )
    nm = scipy.optimize.minimize(
        objective,
        de.x,
        method="Nelder-Mead",
        options={"xatol": 1e-4, "fatol": 1e-6, "maxiter": 2000},
    )
    best = np.clip(
        np.asarray(nm.x if nm.fun <= de.fun else de.x, dtype=float),
        [b[0] for b in bounds],
        [b[1] for b in bounds],
    )
    value, params, loop = evaluate(best)
    if value >= 1e6:
        raise ControlError(
            f"no PID gains meet max|T_o Delta| <= {margin:g} and the current limit "
            f"{limit:g} mA for a {step_t_h:g} t/h step"
        )
    robust = robust_check(loop.complementary_sensitivity(w), delta, w)
    params = replace(params, antiwindup_tracking_s=recommended_tracking_s(params, k_static))
    return TuneResult(
        params=params,
        robust=robust,
        step=step_metrics(loop, step_t_h, horizon_s),
        margin=margin,
        delay_mismatch_s=dT,
        theta_op_deg=theta_op_deg,
        plant_gain_t_h_per_ma=k_static,
        evaluations=count,
    )


__all__ = [
    "EQ31_GAINS",
    "EQ32_DENOMINATOR",
    "EQ32_NUMERATOR",
    "EQ32_SAMPLE_RATE_HZ",
    "LoopPolynomials",
    "RobustCheck",
    "StepMetrics",
    "TuneResult",
    "default_uncertainty",
    "delay_mismatch_uncertainty",
    "design_frequencies",
    "eq32_multiplicative_uncertainty",
    "eq32_polynomials",
    "loop_polynomials",
    "nominal_loop",
    "pid_polynomials",
    "plant_polynomials",
    "recommended_tracking_s",
    "robust_check",
    "robust_check_pid",
    "step_metrics",
    "tune",
]
