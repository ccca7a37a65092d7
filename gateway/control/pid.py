"""Primary controller K_o: a discrete PID in the parallel form of paper Eq 31.

Continuous law (error ``e = r - y`` in t/h, output ``u`` in mA)::

    u = kp (b r - y) + ki * integral(r - y) dt + D + u_ff,   D = -kd s / (1 + Tf s) y

i.e. the parallel form ``u = kp e + ki int e + kd de/dt`` of Eq 31 with set-point weight ``b``
on the proportional term, weight 0 on the derivative term (derivative on the measurement) and a
first-order derivative filter of time constant ``Tf``. ``u_ff`` is an optional feedforward
current (mA) from the caller (the Smith predictor's set-point feedforward, a 2-DOF primary);
it is 0 unless given, and it is inside the limits and the anti-windup like the other terms.
Behind a reference model (``reference_model``: ``r`` is the model's response to ``u_ff``)
both weights are 1, ``u = kp e + ki int e + kd s/(1 + Tf s) e + u_ff``.

Discretisation at the loop period ``h`` (Astrom & Hagglund form):

* proportional: ``P[k] = kp (b r[k] - y[k])``;
* derivative, **backward Euler** (stable for every ``Tf >= 0``, no ringing):
  ``D[k] = Tf/(Tf+h) D[k-1] - kd/(Tf+h) (y[k] - y[k-1])``;
* integral, forward Euler with **back-calculation** anti-windup:
  ``I[k+1] = I[k] + h ki e[k] + min(1, h/Tt) (u[k] - v[k])`` where ``v = P + I + D + u_ff``
  is the unlimited output and ``u`` the output *actually applied* after the current limit,
  the caller's current cap and the slew-rate limit (``Tt`` = tracking time constant).

Limits, in this order: the set-point ramp (``|r[k] - r[k-1]| <= ramp h``), the magnitude
``0 <= u <= min(current_limit, cap)`` (the controller regulates the *magnitude* of the slew
speed; the sequencer applies the sign), then the slew rate ``|u[k] - u[k-1]| <= slew h``.
The slew limit has priority over a falling cap (the command ramps down to it) but the result
never leaves ``[0, current_limit]``.

Modes: in MANUAL the applied current is the manual current (through the same limits), the
ramped set-point tracks the feedback and the integrator tracks ``I = u - P - D``; at the first
AUTO tick the integrator is re-initialised so that ``v`` equals the last applied current
(bumpless MANUAL -> AUTO). During a sequencer *hold* the command goes to 0 (slew-limited) and
the integrator is frozen, so an advance pause cannot wind it up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from gateway.errors import ControlError

if TYPE_CHECKING:
    from gateway.config import GatewayConfig


@dataclass(frozen=True)
class PidGains:
    """The tunable part of K_o.

    Args:
        kp_ma_per_t_h: proportional gain, mA per t/h.
        ki_ma_per_t_h_s: integral gain, mA per (t/h s).
        kd_ma_s_per_t_h: derivative gain, mA s per t/h.
        derivative_filter_s: derivative filter time constant Tf, s (0 = unfiltered).
    """

    kp_ma_per_t_h: float
    ki_ma_per_t_h_s: float
    kd_ma_s_per_t_h: float
    derivative_filter_s: float


@dataclass(frozen=True)
class PidParams:
    """All parameters of the discrete PID.

    Args:
        gains: kp (mA per t/h), ki (mA per t/h s), kd (mA s per t/h), Tf (s).
        period_s: loop period h, s.
        setpoint_weight: b on the proportional term (dimensionless, 0..1).
        antiwindup_tracking_s: back-calculation time constant Tt, s (``inf`` disables
            anti-windup, for comparison only).
        setpoint_ramp_t_h_s: maximum rate of the set-point, t/h per s (``inf`` = no ramp).
        current_limit_ma: upper limit of the current magnitude, mA.
        current_slew_ma_s: maximum rate of change of the applied current, mA/s
            (``inf`` = none).
    """

    gains: PidGains
    period_s: float
    setpoint_weight: float = 1.0
    antiwindup_tracking_s: float = 1.0
    setpoint_ramp_t_h_s: float = math.inf
    current_limit_ma: float = 10.0
    current_slew_ma_s: float = math.inf

    def __post_init__(self) -> None:
        g = self.gains
        problems = []
        if not (self.period_s > 0 and math.isfinite(self.period_s)):
            problems.append(f"period_s must be > 0 (got {self.period_s!r})")
        for name in ("kp_ma_per_t_h", "ki_ma_per_t_h_s", "kd_ma_s_per_t_h", "derivative_filter_s"):
            v = getattr(g, name)
            if not (v >= 0 and math.isfinite(v)):
                problems.append(f"{name} must be finite and >= 0 (got {v!r})")
        if not 0.0 <= self.setpoint_weight <= 1.0:
            problems.append("setpoint_weight must be in [0, 1]")
        if not self.antiwindup_tracking_s > 0:
            problems.append("antiwindup_tracking_s must be > 0")
        if not self.setpoint_ramp_t_h_s > 0:
            problems.append("setpoint_ramp_t_h_s must be > 0")
        if not (self.current_limit_ma > 0 and math.isfinite(self.current_limit_ma)):
            problems.append("current_limit_ma must be finite and > 0")
        if not self.current_slew_ma_s > 0:
            problems.append("current_slew_ma_s must be > 0")
        if problems:
            raise ControlError("; ".join(problems))

    @staticmethod
    def from_config(cfg: GatewayConfig) -> PidParams:
        """PID parameters from ``cfg.controller`` at the loop period ``1/cfg.loop.rate_hz``."""
        c = cfg.controller
        return PidParams(
            gains=PidGains(
                kp_ma_per_t_h=float(c.kp_ma_per_t_h),
                ki_ma_per_t_h_s=float(c.ki_ma_per_t_h_s),
                kd_ma_s_per_t_h=float(c.kd_ma_s_per_t_h),
                derivative_filter_s=float(c.derivative_filter_s),
            ),
            period_s=1.0 / float(cfg.loop.rate_hz),
            setpoint_weight=float(c.setpoint_weight),
            antiwindup_tracking_s=float(c.antiwindup_tracking_s),
            setpoint_ramp_t_h_s=float(c.setpoint_ramp_t_h_s),
            current_limit_ma=float(c.current_limit_ma),
            current_slew_ma_s=float(c.current_slew_ma_s),
        )

    def with_gains(self, gains: PidGains) -> PidParams:
        """The same parameters with other gains."""
        return replace(self, gains=gains)

    @property
    def derivative_pole(self) -> float:
        """``Tf/(Tf+h)``: pole of the backward-Euler derivative filter (dimensionless)."""
        tf = self.gains.derivative_filter_s
        return tf / (tf + self.period_s)

    @property
    def derivative_gain(self) -> float:
        """``kd/(Tf+h)``, mA per t/h: gain on the measurement increment."""
        return self.gains.kd_ma_s_per_t_h / (self.gains.derivative_filter_s + self.period_s)

    @property
    def tracking_gain(self) -> float:
        """``min(1, h/Tt)`` (dimensionless): back-calculation gain per tick."""
        return min(1.0, self.period_s / self.antiwindup_tracking_s)


@dataclass(frozen=True)
class PidState:
    """Internal state between ticks.

    ``integral_ma`` (mA) is I[k]; ``derivative_ma`` (mA) is D[k-1]; ``feedback_prev_t_h`` (t/h)
    is y[k-1]; ``setpoint_ramped_t_h`` (t/h) is r[k-1]; ``current_ma`` (mA) is the last applied
    current u[k-1]; ``tracking`` is True if the last tick was not AUTO (next AUTO tick
    re-initialises the integrator).
    """

    integral_ma: float
    derivative_ma: float
    feedback_prev_t_h: float
    setpoint_ramped_t_h: float
    current_ma: float
    tracking: bool


@dataclass(frozen=True)
class PidInputs:
    """Inputs of one tick.

    Args:
        setpoint_t_h: target rate, t/h (the ramp limits how fast the controller follows it).
        feedback_t_h: fed-back rate y, t/h (for the Smith predictor its predicted output).
        auto: True = AUTO (closed loop), False = MANUAL (track ``manual_current_ma``).
        manual_current_ma: manual current magnitude, mA (MANUAL only).
        current_cap_ma: extra upper limit on the current this tick, mA (e.g. from the
            sequencer's deceleration profile; ``inf`` = none).
        hold: True = command 0 and freeze the integrator (sequencer advance pause).
        integrate: False = conditional integration: the output follows P + I + D but the
            integral term only back-calculates (e.g. while the boom accelerates again after
            a hold, so the transient error is not integrated into an overshoot).
        feedforward_ma: feedforward current added to P + I + D before the limits, mA (AUTO
            only; ignored in MANUAL and during a hold).
        reference_model: the set-point is a reference model's output (smooth and reachable,
            with ``feedforward_ma`` its input): P and D act on the whole error ``r - y``
            (set-point weights 1), so that the PID sees only the deviation from the
            reference and the feedforward alone shapes the set-point response.
    """

    setpoint_t_h: float
    feedback_t_h: float
    auto: bool = True
    manual_current_ma: float = 0.0
    current_cap_ma: float = math.inf
    hold: bool = False
    integrate: bool = True
    feedforward_ma: float = 0.0
    reference_model: bool = False


@dataclass(frozen=True)
class PidOutputs:
    """Outputs of one tick.

    ``current_ma`` (mA) is the applied current magnitude u[k] (>= 0); ``unlimited_ma`` (mA) is
    v[k] = P + I + D; ``proportional_ma``, ``integral_ma``, ``derivative_ma`` (mA) are its terms;
    ``setpoint_ramped_t_h`` (t/h) is r[k]; ``error_t_h`` (t/h) is r[k] - y[k]; ``limited`` is
    True when u != v.
    """

    current_ma: float
    unlimited_ma: float
    proportional_ma: float
    integral_ma: float
    derivative_ma: float
    setpoint_ramped_t_h: float
    error_t_h: float
    limited: bool
    feedforward_ma: float = 0.0


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def ramp_setpoint(params: PidParams, previous_t_h: float, setpoint_t_h: float) -> float:
    """The ramped set-point one tick on (t/h): ``previous_t_h`` moved towards ``setpoint_t_h``
    by at most ``setpoint_ramp_t_h_s`` times the period."""
    step_max = params.setpoint_ramp_t_h_s * params.period_s
    return previous_t_h + _clamp(setpoint_t_h - previous_t_h, -step_max, step_max)


@dataclass(frozen=True)
class Pid:
    """The discrete PID of this module; pure ``step(state, inputs) -> (state, outputs)``."""

    params: PidParams

    def initial_state(
        self,
        *,
        current_ma: float = 0.0,
        feedback_t_h: float = 0.0,
        setpoint_t_h: float | None = None,
    ) -> PidState:
        """A state at rest: applied ``current_ma`` (mA), feedback ``feedback_t_h`` (t/h).

        The ramped set-point starts at ``setpoint_t_h`` (default: the feedback) and the first
        AUTO tick starts bumplessly from ``current_ma``.
        """
        return PidState(
            integral_ma=current_ma,
            derivative_ma=0.0,
            feedback_prev_t_h=feedback_t_h,
            setpoint_ramped_t_h=feedback_t_h if setpoint_t_h is None else setpoint_t_h,
            current_ma=current_ma,
            tracking=True,
        )

    def step(self, state: PidState, inputs: PidInputs) -> tuple[PidState, PidOutputs]:
        """One tick of the PID (see the module docstring for the discretisation)."""
        p = self.params
        g = p.gains
        h = p.period_s
        y = inputs.feedback_t_h

        # Set-point ramp (tracks the feedback outside AUTO for a bumpless start).
        r = ramp_setpoint(p, state.setpoint_ramped_t_h, inputs.setpoint_t_h) if inputs.auto else y
        e = r - y
        # Derivative on the measurement (on the error behind a reference model), backward
        # Euler.
        dy = y - state.feedback_prev_t_h
        if inputs.reference_model and inputs.auto:
            dy -= r - state.setpoint_ramped_t_h
        d = p.derivative_pole * state.derivative_ma - p.derivative_gain * dy
        weight = 1.0 if inputs.reference_model else p.setpoint_weight
        prop = g.kp_ma_per_t_h * (weight * r - y)

        ff = inputs.feedforward_ma if inputs.auto and not inputs.hold else 0.0
        integral = state.integral_ma
        if inputs.auto and state.tracking and not inputs.hold:
            # Bumpless MANUAL -> AUTO: start from the current actually applied.
            integral = state.current_ma - prop - d - ff
        v = prop + integral + d + ff

        upper = min(p.current_limit_ma, max(0.0, inputs.current_cap_ma))
        if inputs.hold:
            target = 0.0
        elif inputs.auto:
            target = _clamp(v, 0.0, upper)
        else:
            target = _clamp(inputs.manual_current_ma, 0.0, upper)
        slew = p.current_slew_ma_s * h
        u = _clamp(target, state.current_ma - slew, state.current_ma + slew)
        u = _clamp(u, 0.0, p.current_limit_ma)

        if inputs.hold:
            integral_next = integral
            tracking = state.tracking or not inputs.auto
        elif inputs.auto:
            gain = h * g.ki_ma_per_t_h_s if inputs.integrate else 0.0
            integral_next = integral + gain * e + p.tracking_gain * (u - v)
            tracking = False
        else:
            integral_next = u - prop - d
            tracking = True

        new_state = PidState(
            integral_ma=integral_next,
            derivative_ma=d,
            feedback_prev_t_h=y,
            setpoint_ramped_t_h=r,
            current_ma=u,
            tracking=tracking,
        )
        out = PidOutputs(
            current_ma=u,
            unlimited_ma=v,
            proportional_ma=prop,
            integral_ma=integral,
            derivative_ma=d,
            setpoint_ramped_t_h=r,
            error_t_h=e,
            limited=u != v,
            feedforward_ma=ff,
        )
        return new_state, out


__all__ = [
    "Pid",
    "PidGains",
    "PidInputs",
    "PidOutputs",
    "PidParams",
    "PidState",
    "ramp_setpoint",
]
