"""Discrete Smith predictor (paper Eq 14) with the PID primary K_o and a scheduled output gain.

Control law, one tick ``k`` at the loop period ``h``::

    omega_hat[k]  = G_o model output (deg/s) for the currents applied up to k-1
    yhat_u[k]     = k(theta_meas[k]) * |omega_hat[k]|            (undelayed prediction, t/h)
    yhat_d[k]     = yhat_u delayed by the nominal delay (whole ticks + interpolated fraction),
                    then through the nominal measurement lag (belt spreading + transmitter
                    filter, first order, step-invariant), so it has the measurement's shape
    e_p[k]        = y_meas[k] - yhat_d[k]                        (prediction error, t/h)
    y_fb[k]       = yhat_u[k] + F(e_p)[k]                        (fed back, t/h)

Optionally (``gain_adaptation_s`` > 0) both predictions are scaled by an adapted model gain
``g`` that follows ``y_meas / yhat_d`` in steady reclaiming: the rate map's gain error
(density, bench height, valve gain) is multiplicative, and an additive prediction error alone
forgets it whenever the flow stops (every reversal) and acts on it only one delay after a
step, so each step would overshoot by the gain error first. The estimate learns only while
the delayed prediction has been still for ``gain_quiet_s`` (the delay range plus the
measurement lag): there the ratio is the gain whatever the delay error, and in a transient a
delay error would read as a gain error. It holds through transients, so the delay regression
below sees a constant gain error there; as ``g`` learns, the regression's nuisance term
relaxes to 0 at the same rate, so that the two never count the same error twice.

Optionally (``delay_adaptation_range_s`` > 0) the delay is estimated online: when the true
delay is longer by beta, the prediction error during a rate transient is about
``-beta g dyhat_d/dt``, which an integrating primary would integrate into an overshoot of
about the step times ``ki K beta``. A two-parameter recursive least-squares fit of the error
on ``(g yhat_d, -g dyhat_d/dt)`` (the first a nuisance term for the gain error) gives beta;
the delay line (sized for the nominal delay plus the range) is read at the estimate, which
moves on every tick by a fraction of the residual beta (so that a short transient's
evidence is used in full) and stays within the range. The regression's ``b`` is
``(1 + alpha) beta`` (the measurement's gain scales its lag), so the move is
``b / (1 + alpha)``; ``b`` is bounded by the range (a sharp edge can throw the linearised
regression far out), and between transients beta's variance grows back towards its start,
so that each transient is weighed as news.

Learning only from the free slew (``SmithInputs.free_slew``)
    Eq 10's ``q = k(theta) |omega|`` holds while the wheel cuts in free slew. Through the
    sequencer's decelerations, advance holds and restarts it does not: the boom stops against
    the cutting force and starts from standstill unlike the linear model, and the wheel leaves
    and re-enters the face, so the prediction error there is a shape error of hundreds of t/h.
    Learnt from, the regression reads it as a delay error (measured on simulated plants whose
    drive or lags differ from the model: the belt length trimmed by 6-8 m, a quarter of the
    belt, at one reversal, and the hold after it oscillating) and the gain estimate as a gain
    error; fed back, the PID answers it with an overshoot after every reversal. So while the
    material cut outside free slew passes the scale (``blackout_window_s``: from one delay
    less the adaptation range after the first such tick, until one delay plus the range plus
    ``LAG_SETTLED_TIME_CONSTANTS`` measurement lags after the last one), neither estimate
    learns, the delay estimate moves on only towards the residual it had, and the prediction
    error holds its last value: the primary acts on the model, as it does through the gap.
    u[k]          = K_o(r - y_fb)                                 (PID, mA, >= 0, limited)

Set-point feedforward (``setpoint_feedforward``; a two-degree-of-freedom primary)
    With an integrating primary the undelayed loop follows a ramp ``a`` with a lag of
    ``1 / (ki K)``, on top of the delay (shipped: about 0.95 s). The feedforward current is
    the ramped set-point, led by the lags' mean time ``T_l`` (``feedforward_lead_s``, default
    the measurement lag), over the model's static gain,
    ``u_ff = (r + T_l dr/dt) / (g k(theta) G_o(1))`` (within the current limit, the
    sequencer's cap and the slew limit: a step is not led, a ramp is), and a copy of the
    model driven by ``u_ff`` alone (the reference model) gives the response the model would
    make to it, ``r_m = g k(theta) |G_o u_ff|``; the PID regulates the model's prediction to
    ``r_m`` instead of ``r``, so on the nominal model it has nothing to correct and only the
    prediction error and the model's errors reach it. The feedback loop (and so Eq 18's
    ``max|T_o Delta|``) is unchanged: this only shapes the response to the set-point. In
    MANUAL and during a hold the reference model tracks the predictor's model and ``u_ff``
    the applied current, so that the next AUTO tick is bumpless.

Distance-based delay (``belt_length_m`` > 0)
    The transport delay is the belt's length over its speed, and the belt scale reports the
    speed. With a valid speed each tick advances the belt position by ``v h``; the delayed
    prediction is the material cut where the belt has since travelled the belt length: the
    sample at position ``x_now - L`` (interpolated), scaled by ``v_now / v_cut`` (the load per
    metre passes the scale at today's speed). So the delay is exact whatever the speed does;
    the delay estimate becomes a slow trim of ``L`` (``beta v`` per transient). When the speed
    is missing, stale, implausible (below ``belt_speed_min_m_s``, above
    ``BELT_SPEED_MAX_FACTOR`` x nominal), or a sample within the last belt length had no
    measured speed, the time-based line is read at the last distance-equivalent delay and
    ``belt_speed_fallback`` is raised (an alarm); the position then advances at the speed the
    delay estimate implies. The line is a ring buffer: O(1) per tick either way.

Belt-speed plausibility (``belt_check``, :mod:`gateway.control.beltcheck`)
    Within its range the speed is judged too: it may not change faster than the belt can
    accelerate, it must agree with the frame's own rate / load, and the delay it implies must
    agree with the delay the data show (the delay the line is read at plus the regression's
    residual). A failure latches the time-based fallback (``belt_speed_fallback``, with the
    failing check in ``belt_speed_fault``) until ``hold_s`` of plausible data.

Conservative mode (``SmithInputs.conservative``; the supervisor's ``fallback`` action)
    The time-based line is read whatever the speed says, and the primary's gains are scaled by
    ``conservative_factor`` (the design's delay error over the one the fallback may meet, see
    :meth:`SmithParams.from_config`).

which is ``u = K_o(r - (y_meas - yhat_delayed + yhat_undelayed))`` for ``F = 1`` (classic
Smith predictor). With ``predictor = "filtered_smith"`` (Normey-Rico et al.)
``F`` is the first-order low-pass ``1/(1 + Tr s)``, ``Tr = prediction_filter_s``, discretised
step-invariantly: ``F[k] = a F[k-1] + (1 - a) e_p[k]``, ``a = exp(-h/Tr)``; it trades some
disturbance-rejection speed for robustness to delay and model error.

The rate map is Eq 10's ``q = k(theta) |omega|``: the absolute value keeps the prediction
equal to the plant's rate when the underdamped model speed dips below zero after a fast stop.
``k(theta)`` is the static gain dq/d|omega| scheduled on the measured angle (see
:mod:`gateway.control.model` for why the paper's theta-integrator term is left out). The value
stored in the delay line is ``k(theta[k]) |omega_hat[k]|``, so the delayed prediction uses the gain
at the angle where the material was cut.

The internal model is always driven by the current *actually applied* (after the PID's limits,
the sequencer's cap and hold), so through decelerations, reversals and advance pauses (current
0, speed 0) the prediction stays consistent with the plant and the fed-back ``y_fb`` tells the
PID at once what its limited output does; together with the back-calculation in the PID this
keeps the integrator from winding up. The controller regulates the *magnitude* of the slew
speed: ``current_ma >= 0``; the sequencer applies the sign.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

from gateway.control import beltcheck
from gateway.control.beltcheck import BeltCheckParams, BeltCheckState, BeltSpeedFault
from gateway.control.model import (
    BeltTrack,
    DelayLineState,
    DelaySpec,
    DiscreteBoomModel,
    NominalModel,
    delay_line_init,
    delay_line_step,
)
from gateway.control.pid import (
    Pid,
    PidGains,
    PidInputs,
    PidOutputs,
    PidParams,
    PidState,
    ramp_setpoint,
)
from gateway.errors import ControlError

if TYPE_CHECKING:
    from gateway.config import GatewayConfig

SMITH = "smith"
FILTERED_SMITH = "filtered_smith"

#: The gain estimate adapts only while the delayed prediction is at least this fraction of
#: the set-point (not in reversal gaps, not at standstill).
GAIN_ADAPT_MIN_FRACTION = 0.5
#: Bounds of the gain estimate (dimensionless): beyond them the model is wrong, not its gain.
GAIN_ADAPT_LIMITS = (0.5, 2.0)

#: Delay estimation: recursive least squares on e = alpha g y_d - beta g dy_d/dt, with
#: forgetting DELAY_RLS_FORGET per updating tick; it updates only while the delayed
#: prediction moves by at least DELAY_EXCITATION_FRACTION of the set-point per second, and
#: moves the delay estimate by DELAY_STEP_FRACTION of the residual beta (s) on every tick.
DELAY_RLS_FORGET = 0.995
DELAY_EXCITATION_FRACTION = 0.05
DELAY_STEP_FRACTION = 0.02
#: RLS state (alpha, beta, P11, P12, P22) at start: no knowledge, P0 = diag(0.01, 1 s^2).
DELAY_RLS_INIT = (0.0, 0.0, 0.01, 0.0, 1.0)
#: A first-order lag has passed its input after this many time constants (e^-5 < 1 %).
LAG_SETTLED_TIME_CONSTANTS = 5.0
#: A reported belt speed above this multiple of the nominal one is implausible.
BELT_SPEED_MAX_FACTOR = 4.0
#: A fallback latched by these checks restarts the time-based line (an acceleration fault is a
#: jump: the history before it is kept): a frame fault at the nominal delay (the speed has been
#: lying for a while, so the belt age computed from it is wrong too), a delay fault at the
#: delay the data show (the evidence that latched it).
RESET_DELAY_FAULTS = (BeltSpeedFault.FRAME, BeltSpeedFault.DELAY)


def _adapt_delay(
    rls: tuple[float, ...], error_t_h: float, y_d: float, slope_t_h_s: float
) -> tuple[tuple[float, ...], float]:
    """One RLS step of the delay-error regression; returns (state, beta in s).

    With the true delay longer than the model's by beta, the measurement lags the delayed
    prediction: ``e = y_meas - g y_d ~ alpha g y_d - beta g dy_d/dt``; ``alpha`` (the gain
    error, left to the gain estimate) is a nuisance regressor so that it does not bias
    ``beta``. Arguments are already scaled by the gain estimate.
    """
    a, b, p11, p12, p22 = rls
    f1, f2 = y_d, -slope_t_h_s
    pf1 = p11 * f1 + p12 * f2
    pf2 = p12 * f1 + p22 * f2
    denom = DELAY_RLS_FORGET + f1 * pf1 + f2 * pf2
    k1, k2 = pf1 / denom, pf2 / denom
    innovation = error_t_h - (a * f1 + b * f2)
    a, b = a + k1 * innovation, b + k2 * innovation
    lam = DELAY_RLS_FORGET
    p11, p12, p22 = (p11 - k1 * pf1) / lam, (p12 - k1 * pf2) / lam, (p22 - k2 * pf2) / lam
    return (a, b, p11, p12, p22), b


def _residual_scale(rls: tuple[float, ...]) -> float:
    """``1 + alpha`` of the delay regression (at least ``GAIN_ADAPT_LIMITS[0]``): its ``b``
    estimates ``(1 + alpha) beta``, the measurement's gain times its extra lag."""
    return max(1.0 + rls[0], GAIN_ADAPT_LIMITS[0])


def _residual_s(rls: tuple[float, ...]) -> float:
    """The delay error (s) the regression still sees beyond the delay the line is read at."""
    return rls[1] / _residual_scale(rls)


def _age_delay_rls(rls: tuple[float, ...]) -> tuple[float, ...]:
    """One tick without a regression update: beta's variance grows by ``1/DELAY_RLS_FORGET``
    back towards its start (never beyond), so that the next transient is weighed as news and
    not against a confidence the linearised regression never earned."""
    a, b, p11, p12, p22 = rls
    s = min(1.0 / DELAY_RLS_FORGET, DELAY_RLS_INIT[4] / p22)
    if s <= 1.0:
        return rls
    # P <- D P D with D = diag(1, sqrt(s)): beta's variance grows, alpha's stays (the gain
    # estimate keeps alpha near 0 at steady state), P stays positive definite.
    return (a, b, p11, p12 * math.sqrt(s), p22 * s)


@dataclass(frozen=True, eq=False)
class SmithParams:
    """Parameters of the Smith predictor.

    Args:
        pid: the primary controller K_o (its ``period_s`` is the loop period, s).
        nominal: the nominal plant (geometry for k(theta), delay).
        boom: G_o discretised at the loop period (deg/s per mA).
        delay: the nominal delay at the loop period.
        predictor: ``"smith"`` or ``"filtered_smith"``.
        prediction_filter_s: time constant Tr of the prediction-error filter, s
            (``filtered_smith`` only).
        measurement_lag_s: first-order lag between the delayed cut and the measurement
            (belt spreading + transmitter filter), s; the delayed prediction passes through
            it so that it has the measurement's shape, not only its delay (0 = none).
        gain_adaptation_s: time constant of the model-gain estimate, s (0 = fixed gain). The
            estimate g follows measured / delayed prediction while the delayed prediction is
            at least ``GAIN_ADAPT_MIN_FRACTION`` of the set-point and has been still for
            :attr:`gain_quiet_s`, clipped to ``GAIN_ADAPT_LIMITS``; both predictions are
            scaled by it.
        delay_adaptation_range_s: how far the delay estimate may move from the nominal
            delay, s (0 = fixed delay). See :func:`_adapt_delay`. With a distance-based
            line the belt-length trim may move ``L`` by this times the nominal speed.
        belt_length_m: belt length from the bucket wheel to the scale, m (0 = time-based
            line only); the nominal belt speed is ``belt_length_m / delay.delay_s``.
        belt_speed_min_m_s: slowest plausible belt speed, m/s; the line holds
            ``belt_length_m / belt_speed_min_m_s`` (plus the adaptation range).
        belt_check: the belt-speed plausibility checks (None = range check only).
        conservative_factor: the primary's gains are scaled by this in conservative mode
            (dimensionless, 0 < f <= 1).
        setpoint_feedforward: the set-point feedforward through a reference model (see the
            module docstring; needs a model with a positive static gain).
        feedforward_lead_s: the lead of the feedforward over the set-point, s (the mean time
            of the lags between the cut and the measured rate; None = ``measurement_lag_s``).
    """

    pid: PidParams
    nominal: NominalModel
    boom: DiscreteBoomModel
    delay: DelaySpec
    predictor: str = SMITH
    prediction_filter_s: float = 2.0
    measurement_lag_s: float = 0.0
    gain_adaptation_s: float = 0.0
    delay_adaptation_range_s: float = 0.0
    belt_length_m: float = 0.0
    belt_speed_min_m_s: float = 1.0
    belt_check: BeltCheckParams | None = None
    conservative_factor: float = 1.0
    setpoint_feedforward: bool = False
    feedforward_lead_s: float | None = None

    def __post_init__(self) -> None:
        if self.predictor not in (SMITH, FILTERED_SMITH):
            raise ControlError(
                f"predictor must be {SMITH!r} or {FILTERED_SMITH!r} (got {self.predictor!r})"
            )
        if not self.prediction_filter_s > 0:
            raise ControlError("prediction_filter_s must be > 0")
        if not math.isclose(self.boom.period_s, self.pid.period_s, rel_tol=1e-9):
            raise ControlError("boom model and PID must share the loop period")
        if not math.isclose(self.delay.period_s, self.pid.period_s, rel_tol=1e-9):
            raise ControlError("delay line and PID must share the loop period")
        if not 0.0 < self.conservative_factor <= 1.0:
            raise ControlError("conservative_factor must be in (0, 1]")
        if not (self.belt_length_m >= 0.0 and math.isfinite(self.belt_length_m)):
            raise ControlError("belt_length_m must be finite and >= 0")
        if self.belt_length_m > 0.0:
            if not self.delay.delay_s > 0.0:
                raise ControlError("a distance-based delay needs a nominal delay > 0 s")
            if not 0.0 < self.belt_speed_min_m_s < self.nominal_belt_speed_m_s:
                raise ControlError(
                    f"belt_speed_min_m_s must be in (0, {self.nominal_belt_speed_m_s:g}) m/s "
                    "(the nominal speed)"
                )

    @staticmethod
    def build(
        nominal: NominalModel,
        pid: PidParams,
        *,
        predictor: str = SMITH,
        prediction_filter_s: float = 2.0,
        delay_s: float | None = None,
        measurement_lag_s: float = 0.0,
        gain_adaptation_s: float = 0.0,
        delay_adaptation_range_s: float = 0.0,
        belt_length_m: float = 0.0,
        belt_speed_min_m_s: float = 1.0,
        belt_check: BeltCheckParams | None = None,
        conservative_factor: float = 1.0,
        setpoint_feedforward: bool = False,
    ) -> SmithParams:
        """Discretise ``nominal`` at ``pid.period_s``; ``delay_s`` (s) defaults to the nominal."""
        rate = 1.0 / pid.period_s
        return SmithParams(
            pid=pid,
            nominal=nominal,
            boom=nominal.discretise(rate),
            delay=nominal.delay(rate, delay_s),
            predictor=predictor,
            prediction_filter_s=prediction_filter_s,
            measurement_lag_s=measurement_lag_s,
            gain_adaptation_s=gain_adaptation_s,
            delay_adaptation_range_s=delay_adaptation_range_s,
            belt_length_m=belt_length_m,
            belt_speed_min_m_s=belt_speed_min_m_s,
            belt_check=belt_check,
            conservative_factor=conservative_factor,
            setpoint_feedforward=setpoint_feedforward,
        )

    @staticmethod
    def from_config(cfg: GatewayConfig) -> SmithParams:
        """Parameters from ``cfg.plant``, ``cfg.controller``, ``cfg.safety`` and ``cfg.loop``.

        The conservative factor is ``design_delay_mismatch_s / delay_adaptation_range_s``
        (at most 1): the primary was designed (Eq 18, ``max|T Delta| <= design_margin``) for
        delay errors up to ``design_delay_mismatch_s``; at low frequency ``|Delta| ~ w dT``
        and ``|T|`` rolls off above a bandwidth proportional to the loop gain, so gains
        scaled by ``f`` keep the same bound for delay errors up to ``dT / f``: the whole
        range the delay estimate may sit in (shipped: 0.39 / 2 = 0.195).
        """
        c = cfg.controller
        length = float(cfg.plant.delay_s * cfg.plant.belt_speed_m_s)
        span = float(c.delay_adaptation_range_s)
        mismatch = float(c.design_delay_mismatch_s)
        factor = min(1.0, mismatch / span) if span > 0.0 and mismatch > 0.0 else 1.0
        check = BeltCheckParams(
            period_s=1.0 / float(cfg.loop.rate_hz),
            belt_length_m=length,
            accel_max_m_s2=float(cfg.plant.belt_accel_max_m_s2),
            window_s=float(cfg.safety.loadcell_stale_s),
            delay_tolerance_rel=float(c.belt_delay_tolerance_rel),
            delay_mismatch_s=float(c.belt_delay_mismatch_s),
            rate_tolerance_rel=float(c.belt_rate_tolerance_rel),
            hold_s=float(c.belt_speed_hold_s),
        )
        return SmithParams.build(
            NominalModel.from_config(cfg),
            PidParams.from_config(cfg),
            predictor=str(cfg.controller.predictor),
            prediction_filter_s=float(cfg.controller.prediction_filter_s),
            measurement_lag_s=float(cfg.plant.measurement_lag_s),
            gain_adaptation_s=float(cfg.controller.gain_adaptation_s),
            delay_adaptation_range_s=float(cfg.controller.delay_adaptation_range_s),
            belt_length_m=length,
            belt_speed_min_m_s=float(cfg.plant.belt_speed_min_m_s),
            belt_check=check if check.enabled else None,
            conservative_factor=factor,
            setpoint_feedforward=bool(c.setpoint_feedforward),
        )

    @property
    def lead_s(self) -> float:
        """The set-point feedforward's lead, s (``feedforward_lead_s`` or the lag)."""
        lead = self.feedforward_lead_s
        return self.measurement_lag_s if lead is None else lead

    @cached_property
    def model_dc_gain(self) -> float:
        """The model's static gain G_o(1), deg/s per mA."""
        return self.boom.dc_gain()

    @property
    def conservative_pid(self) -> PidParams:
        """The primary with its gains scaled by ``conservative_factor`` (same filter)."""
        g, f = self.pid.gains, self.conservative_factor
        return self.pid.with_gains(
            PidGains(
                kp_ma_per_t_h=g.kp_ma_per_t_h * f,
                ki_ma_per_t_h_s=g.ki_ma_per_t_h_s * f,
                kd_ma_s_per_t_h=g.kd_ma_s_per_t_h * f,
                derivative_filter_s=g.derivative_filter_s,
            )
        )

    @property
    def filter_pole(self) -> float:
        """``exp(-h/Tr)`` for the filtered predictor, 0 for the classic one (dimensionless)."""
        if self.predictor == FILTERED_SMITH:
            return math.exp(-self.pid.period_s / self.prediction_filter_s)
        return 0.0

    @property
    def distance_based(self) -> bool:
        """True if the delay line is read by belt distance (``belt_length_m`` > 0)."""
        return self.belt_length_m > 0.0

    @property
    def nominal_belt_speed_m_s(self) -> float:
        """Belt speed at which the nominal delay holds, m/s (0 for a time-based line)."""
        if self.belt_length_m > 0.0 and self.delay.delay_s > 0.0:
            return self.belt_length_m / self.delay.delay_s
        return 0.0

    @property
    def belt_length_range_m(self) -> tuple[float, float]:
        """Bounds of the belt-length trim, m."""
        d = self.delay_adaptation_range_s * self.nominal_belt_speed_m_s
        return max(self.belt_length_m - d, 0.0), self.belt_length_m + d

    @property
    def longest_delay(self) -> DelaySpec:
        """The delay line's length: the nominal delay plus the adaptation range, or for a
        distance-based line the longest belt over the slowest plausible speed."""
        longest = self.delay.delay_s + self.delay_adaptation_range_s
        if self.distance_based:
            longest = max(longest, self.belt_length_range_m[1] / self.belt_speed_min_m_s)
        return DelaySpec.from_seconds(longest, self.pid.period_s)

    @property
    def adaptation_rate(self) -> float:
        """``h / T_g`` per tick of the gain estimate, 0 when it is off (dimensionless)."""
        if self.gain_adaptation_s > 0.0:
            return min(1.0, self.pid.period_s / self.gain_adaptation_s)
        return 0.0

    @property
    def gain_quiet_s(self) -> float:
        """How long the delayed prediction must have been still before the gain estimate
        learns, s: the delay range plus the measurement lag, so that the measurement, late by
        up to the range, has arrived (a delay error then cannot read as a gain error)."""
        return self.delay_adaptation_range_s + self.measurement_lag_s

    @property
    def lag_pole(self) -> float:
        """``exp(-h/tau)`` of the measurement lag, 0 without one (dimensionless)."""
        if self.measurement_lag_s > 0.0:
            return math.exp(-self.pid.period_s / self.measurement_lag_s)
        return 0.0


@dataclass(frozen=True)
class SmithState:
    """State between ticks: PID state, model state (deg/s units), delay line of predicted
    rates (t/h) and the filtered prediction error (t/h); ``quiet_s`` how long the delayed
    prediction has been still (s); ``blackout_window_s`` the (start, end) from now (s) of
    the window in which the scale sees material cut outside free slew (learning stops and the
    prediction error holds; (0, 0): none); the set-point feedforward's reference-model state
    ``reference_x`` (None: start from the model's), its last current ``feedforward_ma`` (mA)
    and its ramped set-point ``feedforward_setpoint_t_h`` (t/h; None: start from the
    feedback)."""

    pid: PidState
    model_x: tuple[float, ...]
    delay: DelayLineState
    prediction_error_t_h: float
    delayed_lagged_t_h: float = 0.0
    gain_estimate: float = 1.0
    delay_estimate_s: float | None = None
    delay_rls: tuple[float, ...] = DELAY_RLS_INIT
    belt_length_estimate_m: float | None = None
    belt_check: BeltCheckState = field(default_factory=BeltCheckState)
    quiet_s: float = 0.0
    blackout_window_s: tuple[float, float] = (0.0, 0.0)
    reference_x: tuple[float, ...] | None = None
    feedforward_ma: float = 0.0
    feedforward_setpoint_t_h: float | None = None


@dataclass(frozen=True)
class SmithInputs:
    """Inputs of one tick.

    Args:
        setpoint_t_h: target reclaiming rate, t/h.
        measured_rate_t_h: load-cell rate (delayed by the transport), t/h.
        angle_deg: measured slew angle, deg (schedules k(theta)).
        auto: AUTO (True) or MANUAL (False).
        manual_current_ma: manual current magnitude, mA.
        current_cap_ma: upper limit on the current magnitude this tick, mA (sequencer).
        hold: command 0 and freeze the integrator (sequencer advance pause).
        integrate: False suspends integration (conditional integration, see PidInputs).
        belt_speed_m_s: belt speed reported with the load-cell reading, m/s; None when it
            is missing, stale or flagged faulty (the distance-based line falls back).
        belt_load_kg_m: belt load reported in the same frame, kg/m (None: not reported);
            the belt-speed check compares the speed with rate / (3.6 load).
        conservative: read the time-based line whatever the speed, with the primary's gains
            scaled by ``conservative_factor`` (the supervisor's fallback action).
        free_slew: the wheel cuts in free slew (the sequencer's SLEW phase, no restart), where
            the output equation holds; False (decelerating, holding, restarting): while that
            cut passes the scale the gain and delay estimates do not learn and the prediction
            error holds.
    """

    setpoint_t_h: float
    measured_rate_t_h: float
    angle_deg: float
    auto: bool = True
    manual_current_ma: float = 0.0
    current_cap_ma: float = math.inf
    hold: bool = False
    integrate: bool = True
    belt_speed_m_s: float | None = None
    belt_load_kg_m: float | None = None
    conservative: bool = False
    free_slew: bool = True


@dataclass(frozen=True)
class SmithOutputs:
    """Outputs of one tick.

    ``current_ma`` (mA, >= 0) is the applied current magnitude; ``model_speed_deg_s`` the model
    slew speed (deg/s); ``output_gain`` k(theta) (t/h per deg/s); ``predicted_rate_t_h`` the
    undelayed prediction, ``predicted_delayed_t_h`` the delayed one, ``prediction_error_t_h`` the
    (filtered) prediction error and ``feedback_t_h`` what the PID sees, all in t/h.
    ``delay_s`` is the delay the delayed prediction was read at (s; distance-based: the age
    of the material now at the scale); ``belt_speed_fallback`` is True when a distance-based
    line had to fall back to the time-based one (no valid belt speed: an alarm), and
    ``belt_speed_fault`` names the plausibility check that latched it ("" if none did).
    """

    current_ma: float
    model_speed_deg_s: float
    output_gain: float
    predicted_rate_t_h: float
    predicted_delayed_t_h: float
    prediction_error_t_h: float
    feedback_t_h: float
    pid: PidOutputs
    delay_s: float = math.nan
    belt_speed_fallback: bool = False
    belt_speed_fault: str = ""


@dataclass(frozen=True, eq=False)
class SmithPredictor:
    """The Smith predictor of this module; pure ``step(state, inputs) -> (state, outputs)``."""

    params: SmithParams

    @property
    def pid(self) -> Pid:
        """The primary controller."""
        return Pid(self.params.pid)

    def initial_state(
        self,
        *,
        current_ma: float = 0.0,
        angle_deg: float = 0.0,
        setpoint_t_h: float | None = None,
    ) -> SmithState:
        """A state at rest under a constant ``current_ma`` (mA) at ``angle_deg`` (deg).

        The model and delay line are in steady state, so ``measured ~ predicted`` if the
        plant has been running at that current; the PID starts bumplessly from ``current_ma``.
        """
        p = self.params
        x = p.boom.steady_state(current_ma)
        y = p.nominal.output_gain(angle_deg) * abs(p.boom.output(x, current_ma))
        return SmithState(
            pid=Pid(p.pid).initial_state(
                current_ma=current_ma, feedback_t_h=y, setpoint_t_h=setpoint_t_h
            ),
            model_x=x,
            delay=self._initial_line(y),
            prediction_error_t_h=0.0,
            delayed_lagged_t_h=y,
            belt_length_estimate_m=p.belt_length_m if p.distance_based else None,
        )

    def _initial_line(self, fill_t_h: float) -> DelayLineState:
        p = self.params
        line = delay_line_init(p.longest_delay, fill_t_h)
        if not p.distance_based:
            return line
        track = BeltTrack(line.ring.size, p.nominal_belt_speed_m_s, p.pid.period_s)
        return DelayLineState(ring=line.ring, version=line.version, track=track)

    def step(self, state: SmithState, inputs: SmithInputs) -> tuple[SmithState, SmithOutputs]:
        """One tick (see the module docstring)."""
        p = self.params
        omega_hat = p.boom.output(state.model_x)
        gain = p.nominal.output_gain(inputs.angle_deg)
        y0 = gain * abs(omega_hat)  # nominal-gain prediction; the delay line stores it
        delay_s = p.delay.delay_s if state.delay_estimate_s is None else state.delay_estimate_s
        rls = state.delay_rls
        length = state.belt_length_estimate_m
        fallback = False
        check_state = state.belt_check
        speed = inputs.belt_speed_m_s
        fault = BeltSpeedFault.NONE
        restart = False
        if p.belt_check is not None and length is not None:
            # The delay the data show: the delay the line was read at + the residual. The
            # delay the speed implies: on the distance line, the age it read (the reported
            # speeds' history) rescaled from the trimmed to the configured belt length; on
            # the time-based line, belt length / speed.
            implied = None
            if not state.belt_check.fallback and state.delay_estimate_s is not None:
                implied = state.delay_estimate_s * p.belt_length_m / length
            check_state, verdict = beltcheck.step(
                check_state,
                beltcheck.BeltCheckInputs(
                    speed_m_s=speed,
                    rate_t_h=inputs.measured_rate_t_h,
                    load_kg_m=inputs.belt_load_kg_m,
                    data_delay_s=delay_s + _residual_s(rls),
                    implied_delay_s=implied,
                ),
                p.belt_check,
            )
            fault = verdict.latched_fault
            if not verdict.use_speed:
                speed = None
            if (
                verdict.fault in RESET_DELAY_FAULTS
                and state.belt_check.fault is BeltSpeedFault.NONE
            ):
                # The speed's recent history was a lie: so is the belt's age computed from it.
                # The time-based line restarts (see RESET_DELAY_FAULTS), with a fresh residual.
                if verdict.fault is BeltSpeedFault.DELAY:
                    longest = p.longest_delay.delay_s - p.pid.period_s
                    delay_s = min(max(delay_s + _residual_s(rls), 0.0), longest)
                else:
                    delay_s = p.delay.delay_s
                rls = (rls[0], 0.0, *rls[2:])
                restart = True
        spec = (
            p.delay
            if state.delay_estimate_s is None and delay_s == p.delay.delay_s
            else DelaySpec.from_seconds(delay_s, p.pid.period_s)
        )
        delay_state, y0_line = delay_line_step(spec, state.delay, y0)
        if inputs.conservative:
            speed = None
        if length is not None and delay_state.track is not None:
            y0_line, delay_s, fallback = self._distance_read(
                delay_state, y0_line, delay_s, length, speed
            )
            if inputs.conservative and fault is BeltSpeedFault.NONE:
                # The supervisor chose the time-based line; the speed itself may be fine.
                fallback = inputs.belt_speed_m_s is None
        b = p.lag_pole
        lagged = state.delayed_lagged_t_h
        g = state.gain_estimate
        if restart and min(y0_line, lagged) >= GAIN_ADAPT_MIN_FRACTION * max(
            inputs.setpoint_t_h, 1.0
        ):
            # Bumpless: the gain estimate had absorbed the lie's v_now / v_cut scaling of the
            # distance read; hand the delayed prediction g y_d over unchanged to the new read.
            lo, hi = GAIN_ADAPT_LIMITS
            ratio = y0_line / lagged
            g = min(hi, max(lo, g / ratio))
            lagged *= ratio
        y0_d = b * lagged + (1.0 - b) * y0_line
        sp = max(inputs.setpoint_t_h, 1.0)
        slope = (y0_d - lagged) / p.pid.period_s
        excited = abs(slope) >= DELAY_EXCITATION_FRACTION * sp
        quiet_s = 0.0 if excited else state.quiet_s + p.pid.period_s
        starts_s, ends_s = state.blackout_window_s
        starts_s, ends_s = starts_s - p.pid.period_s, ends_s - p.pid.period_s
        if not inputs.free_slew:
            # This tick's cut reaches the scale one delay later, give or take the range, and
            # has passed it after the lags too.
            first = max(0.0, delay_s - p.delay_adaptation_range_s)
            last = (
                delay_s
                + p.delay_adaptation_range_s
                + LAG_SETTLED_TIME_CONSTANTS * p.measurement_lag_s
            )
            starts_s, ends_s = (first, last) if ends_s <= 0.0 else (min(starts_s, first), last)
        blocked = starts_s <= 0.0 < ends_s
        if p.delay_adaptation_range_s > 0.0:
            if excited and not blocked:
                rls, _ = _adapt_delay(rls, inputs.measured_rate_t_h - g * y0_d, g * y0_d, g * slope)
                # No delay error beyond the range is believed (the linearised regression can
                # overshoot wildly on a sharp edge).
                bound = p.delay_adaptation_range_s * _residual_scale(rls)
                rls = (rls[0], min(bound, max(-bound, rls[1])), *rls[2:])
            else:
                rls = _age_delay_rls(rls)
            # The estimate moves towards the regression's residual on every tick, so that a
            # short transient's evidence is used in full (the residual holds in between).
            # The regression's b is (1 + alpha) beta: the measurement's gain scales its lag.
            scale = _residual_scale(rls)
            move = DELAY_STEP_FRACTION * rls[1] / scale
            if move == 0.0:
                pass
            elif length is not None and not fallback and speed is not None:
                # Distance-based: trim the belt length by the delay error times the speed.
                lo_m, hi_m = p.belt_length_range_m
                new_length = min(hi_m, max(lo_m, length + move * speed))
                rls = (rls[0], rls[1] - scale * (new_length - length) / speed, *rls[2:])
                length = new_length
            else:
                nominal_s = p.delay.delay_s
                # Never jump: a fallback may start outside the range.
                lo = min(max(nominal_s - p.delay_adaptation_range_s, 0.0), delay_s)
                hi = max(nominal_s + p.delay_adaptation_range_s, delay_s)
                new_delay = min(hi, max(lo, delay_s + move))
                rls = (rls[0], rls[1] - scale * (new_delay - delay_s), *rls[2:])
                delay_s = new_delay
        rate = p.adaptation_rate
        if (
            rate > 0.0
            and not blocked
            and quiet_s >= p.gain_quiet_s
            and y0_d >= GAIN_ADAPT_MIN_FRACTION * sp
        ):
            lo, hi = GAIN_ADAPT_LIMITS
            g += rate * (min(hi, max(lo, inputs.measured_rate_t_h / y0_d)) - g)
            # The regression's nuisance alpha is the gain error beyond g seen in transients:
            # as g learns the gain at steady state, alpha relaxes to 0 at the same rate, so
            # that the next transient does not see the learnt error twice.
            rls = (rls[0] * (1.0 - rate), *rls[1:])
        yhat_u = g * y0
        yhat_d = g * y0_d
        raw_error = inputs.measured_rate_t_h - yhat_d
        a = p.filter_pole
        if blocked and p.model_dc_gain != 0.0:
            # The cut reaching the scale now was made outside free slew: its error is the
            # model's shape error there, not news about the plant (see the module doc). A
            # null model (a plain PID) has no shape to be wrong: its "error" is the measurement.
            err = state.prediction_error_t_h
        else:
            err = a * state.prediction_error_t_h + (1.0 - a) * raw_error
        y_fb = yhat_u + err
        pid_params = p.conservative_pid if inputs.conservative else p.pid
        setpoint = inputs.setpoint_t_h
        ff = 0.0
        ref_x = state.reference_x
        ref_r = state.feedforward_setpoint_t_h
        # The feedforward's gain, t/h per mA (0: not feeding; computed only when it is on).
        on = p.setpoint_feedforward and inputs.auto and not inputs.hold
        k_ff = g * gain * p.model_dc_gain if on else 0.0
        feeding = k_ff > 0.0 and math.isfinite(k_ff)
        if feeding:
            ref_x = state.model_x if ref_x is None else ref_x
            ref_r_prev = y_fb if ref_r is None else ref_r
            ref_r = ramp_setpoint(pid_params, ref_r_prev, inputs.setpoint_t_h)
            limit = pid_params.current_limit_ma
            upper = min(limit, max(0.0, inputs.current_cap_ma))
            slew = pid_params.current_slew_ma_s * pid_params.period_s
            # The lead: the ramped set-point's slope times the lags' mean time, so that the
            # measured rate follows a ramp one delay late but not one lag later.
            rise = 0.0 if state.feedforward_setpoint_t_h is None else ref_r - ref_r_prev
            ff = min(max((ref_r + p.lead_s * rise / pid_params.period_s) / k_ff, 0.0), upper)
            # From the applied current on the first tick (a start, or after a switch-off).
            last = state.pid.current_ma if state.reference_x is None else state.feedforward_ma
            ff = min(max(ff, last - slew, 0.0), last + slew, limit)
            setpoint = g * gain * abs(p.boom.output(ref_x))  # as y_fb: no feedthrough
        pid_state, pid_out = Pid(pid_params).step(
            state.pid,
            PidInputs(
                setpoint_t_h=setpoint,
                feedback_t_h=y_fb,
                auto=inputs.auto,
                manual_current_ma=inputs.manual_current_ma,
                current_cap_ma=inputs.current_cap_ma,
                hold=inputs.hold,
                integrate=inputs.integrate,
                feedforward_ma=ff,
                reference_model=feeding,
            ),
        )
        u = pid_out.current_ma
        model_next = p.boom.advance(state.model_x, u)
        if not p.setpoint_feedforward:
            ref_next, ff_next, ref_r_next = None, 0.0, None
        elif feeding:
            assert ref_x is not None
            ref_next, ff_next, ref_r_next = p.boom.advance(ref_x, ff), ff, ref_r
        else:
            # MANUAL or hold: the reference model tracks the model and the feedforward the
            # applied current (a bumpless next AUTO tick); the ramped set-point tracks the
            # feedback in MANUAL and ramps on through a hold, as the PID's does.
            ref_r_next = (
                ramp_setpoint(pid_params, y_fb if ref_r is None else ref_r, inputs.setpoint_t_h)
                if inputs.auto
                else y_fb
            )
            ref_next, ff_next = model_next, u
        new_state = SmithState(
            pid=pid_state,
            model_x=model_next,
            delay=delay_state,
            prediction_error_t_h=err,
            delayed_lagged_t_h=y0_d,
            gain_estimate=g,
            delay_estimate_s=(
                delay_s if (p.delay_adaptation_range_s > 0.0 or p.distance_based) else None
            ),
            delay_rls=rls,
            belt_length_estimate_m=length,
            belt_check=check_state,
            quiet_s=quiet_s,
            blackout_window_s=(max(starts_s, 0.0), max(ends_s, 0.0)),
            reference_x=ref_next,
            feedforward_ma=ff_next,
            feedforward_setpoint_t_h=ref_r_next,
        )
        out = SmithOutputs(
            current_ma=u,
            model_speed_deg_s=omega_hat,
            output_gain=gain,
            predicted_rate_t_h=yhat_u,
            predicted_delayed_t_h=yhat_d,
            prediction_error_t_h=err,
            feedback_t_h=y_fb,
            pid=pid_out,
            delay_s=delay_s,
            belt_speed_fallback=fallback,
            belt_speed_fault=str(fault),
        )
        return new_state, out

    def _distance_read(
        self,
        line: DelayLineState,
        time_read_t_h: float,
        delay_s: float,
        length_m: float,
        speed_m_s: float | None,
    ) -> tuple[float, float, bool]:
        """Advance the belt track by this tick and read the line by distance.

        Returns ``(delayed nominal prediction t/h, delay s, fallback)``: with a valid speed and
        a measured belt over the last belt length, the sample a belt length back scaled by
        ``v_now / v_cut`` and its age; else the time-based read ``time_read_t_h`` at
        ``delay_s`` (the belt then advances at ``length / delay_s``) and True.
        """
        p = self.params
        track = line.track
        assert track is not None
        h = p.pid.period_s
        count = line.ring.version
        valid = (
            speed_m_s is not None
            and math.isfinite(speed_m_s)
            and p.belt_speed_min_m_s
            <= speed_m_s
            <= BELT_SPEED_MAX_FACTOR * p.nominal_belt_speed_m_s
        )
        if valid:
            assert speed_m_s is not None
            v = speed_m_s
        else:
            v = length_m / delay_s if delay_s > 0.0 else p.nominal_belt_speed_m_s
        track.push(count, v * h, v, valid)
        if not valid:
            return time_read_t_h, delay_s, True
        found = track.locate(count, length_m)
        if found is None:
            return time_read_t_h, delay_s, True
        j, frac = found
        ring = line.ring
        size = ring.size
        load = ring.data[j % size] / track.speed[j % size]
        if frac > 0.0:
            nxt = (j + 1) % size
            load += frac * (ring.data[nxt] / track.speed[nxt] - load)
        return load * v, (count - j - frac) * h, False


__all__ = [
    "FILTERED_SMITH",
    "SMITH",
    "SmithInputs",
    "SmithOutputs",
    "SmithParams",
    "SmithPredictor",
    "SmithState",
]
