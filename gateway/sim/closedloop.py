"""Closed-loop harness: a pure controller against the nonlinear simulator, in simulated time.

Units: current in mA, rate in t/h, angle in deg, speed in deg/s, time in s (simulated).

:func:`run_closed_loop` drives a :class:`~gateway.sim.plant.SimulatedReclaimer` with a
controller step function ``step(state, sample) -> (state, current_ma)`` at the loop rate.
Each tick ``k`` at ``t_k = t_0 + k h``:

1. the encoder is read (angle, speed; a dropout keeps the last reading);
2. the load cell is read if a frame is due at its own rate (``sim.devices.loadcell_rate_hz``,
   20 Hz by default): between frames the controller sees the last one, as the daemon does;
3. the controller computes the signed valve current from the :class:`Sample`;
4. the current is commanded (Enable set) and held until ``t_{k+1}`` (zero-order hold), through
   an optional input filter or speed perturbation for unmodelled plant dynamics (below).

Nothing sleeps and no clock is read: time is the simulator's step count. The noise-free
signals (transmitter output without noise, cut rate, true angle and speed) are recorded next to
what the controller saw, in a :class:`ClosedLoopTrace` of numpy arrays.

Plant uncertainty (paper Eq 32)
    The paper's additive uncertainty ``G_Delta(z)`` (Eq 32 at 15 Hz, exponents read as
    ``z^{+k}``, see :mod:`gateway.control.design`) says the true current -> speed dynamics are
    ``G_* = G_o + G_Delta``. :func:`eq32_plant` gives its exact ZOH continuous equivalent
    ``G_Delta(s) = G_*(s) - G_o(s)`` (the ZOH discretisation is linear, so this is exact:
    sampled at 15 Hz it *is* Eq 32) and ``F(s) = G_*(s)/G_o(s)``. Two ways to put it into the
    simulated plant:

    * ``speed_perturbation=G_Delta(s)`` (additive, the paper's form): the speed becomes
      ``omega + G_Delta i``. The encoder reads the perturbed speed and angle, and the cut rate
      ``rho h' L delta max(dir omega, 0)`` of the perturbed speed reaches the load cell: the
      difference it makes passes, by superposition, through copies of the simulator's (linear)
      belt and transmitter filter. The hydraulics and the pile do not see it.
    * ``input_filter=F(s)`` (multiplicative at the valve input): the simulator's own
      ``G_sim`` becomes ``G_sim F``, which is ``G_o + G_Delta`` only as far as
      ``G_sim = G_o``; where the simulator departs from Eq 28 (its lightly damped drive above
      ~10 rad/s) the two errors multiply.

    Filters and perturbations run at the physics step (the held loop command is constant
    over each physics step, so their ZOH discretisation there is exact).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, TypeVar

import numpy as np
import numpy.typing as npt

from gateway.control.model import (
    DelaySpec,
    DiscreteBoomModel,
    NominalModel,
    delay_line_peek,
)
from gateway.control.reclaim import (
    Mode,
    ReclaimController,
    ReclaimInputs,
    ReclaimParams,
    ReclaimState,
)
from gateway.control.smith import SmithParams
from gateway.errors import ControlError

if TYPE_CHECKING:
    import control

    from gateway.sim.plant import PlantState, SimulatedReclaimer

FloatArray = npt.NDArray[np.float64]
S = TypeVar("S")


# ----------------------------------------------------------------------------- LTI helpers


@dataclass(frozen=True, eq=False)
class DiscreteFilter:
    """A discrete SISO state space ``x+ = A x + B u``, ``y = C x + D u`` at ``period_s`` (s).

    The unit of ``y`` is that of ``u`` times the filter's gain unit (mA -> mA for the input
    filter, t/h -> t/h for an output lag).
    """

    A: tuple[tuple[float, ...], ...]
    B: tuple[float, ...]
    C: tuple[float, ...]
    D: float
    period_s: float

    @staticmethod
    def zoh(sys: control.StateSpace | control.TransferFunction, period_s: float) -> DiscreteFilter:
        """ZOH discretisation of the continuous SISO ``sys`` at ``period_s`` (s)."""
        import control

        sd = control.c2d(control.ss(sys), period_s, "zoh")
        a = np.asarray(sd.A, dtype=float)
        return DiscreteFilter(
            A=tuple(tuple(float(v) for v in row) for row in a),
            B=tuple(float(v) for v in np.asarray(sd.B, dtype=float).reshape(-1)),
            C=tuple(float(v) for v in np.asarray(sd.C, dtype=float).reshape(-1)),
            D=float(np.asarray(sd.D, dtype=float).reshape(-1)[0]),
            period_s=period_s,
        )

    @property
    def order(self) -> int:
        """Number of states."""
        return len(self.B)

    def steady_state(self, u: float) -> tuple[float, ...]:
        """State at rest under the constant input ``u``: ``(I - A)^-1 B u``."""
        if self.order == 0:
            return ()
        a = np.array(self.A, dtype=float)
        x = np.linalg.solve(np.eye(self.order) - a, np.array(self.B) * u)
        return tuple(float(v) for v in x)

    def output(self, x: Sequence[float], u: float) -> float:
        """``C x + D u``."""
        return sum(c * xi for c, xi in zip(self.C, x, strict=True)) + self.D * u

    def advance(self, x: Sequence[float], u: float) -> tuple[float, ...]:
        """``A x + B u``."""
        return tuple(
            sum(a * xi for a, xi in zip(row, x, strict=True)) + b * u
            for row, b in zip(self.A, self.B, strict=True)
        )


def zoh_continuous_equivalent(sys_d: control.StateSpace) -> control.StateSpace:
    """Exact ZOH continuous equivalent of the discrete SISO/MIMO state space ``sys_d``.

    ``[[A, B], [0, 0]] = logm([[A_d, B_d], [0, I]]) / h``; ``C`` and ``D`` are unchanged.

    Raises:
        ControlError: a pole on the non-positive real axis (no real equivalent) or a complex
            logarithm.
    """
    import control
    import scipy.linalg

    ad = np.asarray(sys_d.A, dtype=float)
    bd = np.asarray(sys_d.B, dtype=float)
    h = float(sys_d.dt)
    poles = np.linalg.eigvals(ad)
    if any(abs(p.imag) < 1e-12 and p.real <= 0.0 for p in poles):
        raise ControlError(f"poles {poles} include one on the non-positive real axis")
    n, m = ad.shape[0], bd.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = ad
    aug[:n, n:] = bd
    aug[n:, n:] = np.eye(m)
    log = scipy.linalg.logm(aug) / h
    if np.max(np.abs(np.imag(log))) > 1e-8 * max(1.0, float(np.max(np.abs(log)))):
        raise ControlError("logm of the ZOH augmented matrix is not real")
    log = np.real(log)
    return control.ss(log[:n, :n], log[:n, n:], np.asarray(sys_d.C), np.asarray(sys_d.D))


@dataclass(frozen=True, eq=False)
class Eq32Plant:
    """The paper's perturbed boom ``G_* = G_o + G_Delta`` (Eq 28 + Eq 32, 15 Hz) and its filter.

    ``g_star_z``: ``(num, den)`` of ``G_o + G_Delta`` in descending powers of z at 15 Hz
    (deg/s per mA); ``g_star_s``: its exact ZOH continuous equivalent (deg/s per mA);
    ``g_delta_s``: ``G_*(s) - G_o(s)``, the exact ZOH continuous equivalent of Eq 32 (ZOH
    discretisation is linear), deg/s per mA, DC gain 0; ``filter_s``: ``F(s) = G_*(s)/G_o(s)``
    (dimensionless, mA -> mA, DC gain 1).
    """

    g_star_z: tuple[FloatArray, FloatArray]
    g_star_s: control.TransferFunction
    g_delta_s: control.TransferFunction
    filter_s: control.TransferFunction


def eq32_plant(model: NominalModel) -> Eq32Plant:
    """Build ``G_o + G_Delta`` and the input filter ``F(s)`` for ``model``'s G_o (Eq 28).

    Eq 32's denominator is Eq 28's times a second-order factor ``F2`` to its printed precision
    (remainder ~2e-5); ``F2`` is taken from the polynomial division, so that ``G_o`` cancels
    exactly: ``G_o + G_Delta = (b0 z F2 + N32) / (D28 F2)``.

    Raises:
        ControlError: ``model`` is not identified at Eq 32's 15 Hz.
    """
    import control

    from gateway.control.design import EQ32_SAMPLE_RATE_HZ, eq32_polynomials

    if not math.isclose(model.sample_rate_hz, EQ32_SAMPLE_RATE_HZ):
        raise ControlError("Eq 32 is a 15 Hz model: the nominal ARX must be identified at 15 Hz")
    h = 1.0 / EQ32_SAMPLE_RATE_HZ
    n32, d32 = eq32_polynomials()
    num_o, den_o = model.arx_polynomials()  # b0 z, z^2 + a1 z + a0
    f2, _rem = np.polydiv(d32, den_o)
    num_star = np.polyadd(np.polymul(num_o, f2), n32)
    den_star = np.polymul(den_o, f2)
    g_star_s = control.tf(zoh_continuous_equivalent(control.ss(control.tf(num_star, den_star, h))))
    g_o_s = model.continuous_tf()
    n_s = np.asarray(g_star_s.num[0][0], dtype=float)
    d_s = np.asarray(g_star_s.den[0][0], dtype=float)
    n_o = np.asarray(g_o_s.num[0][0], dtype=float)
    d_o = np.asarray(g_o_s.den[0][0], dtype=float)
    # d_s = d_o * f2_s (G_*(s) keeps the poles of G_o(s)); F = n_s d_o / (d_s n_o) = n_s/(f2_s n_o)
    f2_s, rem = np.polydiv(d_s, d_o)
    if np.max(np.abs(rem)) > 1e-6 * np.max(np.abs(d_s)):
        raise ControlError("G_*(s) does not contain the poles of G_o(s)")
    n_s = np.trim_zeros(n_s, "f")
    n_o = np.trim_zeros(n_o, "f")
    filt = control.tf(n_s, np.polymul(f2_s, n_o))
    # G_Delta(s) = (n_s - n_o f2_s) / d_s
    g_delta = control.tf(np.polysub(n_s, np.polymul(n_o, f2_s)), d_s)
    return Eq32Plant(
        g_star_z=(np.asarray(num_star, dtype=float), np.asarray(den_star, dtype=float)),
        g_star_s=g_star_s,
        g_delta_s=g_delta,
        filter_s=filt,
    )


# ----------------------------------------------------------------------------- controllers


@dataclass(frozen=True)
class Sample:
    """What the controller sees at one tick.

    Args:
        t_s: simulated time, s.
        setpoint_t_h: rate set-point, t/h.
        measured_rate_t_h: last load-cell reading (noisy, transport-delayed), t/h.
        angle_deg: encoder angle, deg.
        speed_deg_s: encoder speed (signed), deg/s.
        belt_speed_m_s: belt speed of the last load-cell frame, m/s (None: not valid).
    """

    t_s: float
    setpoint_t_h: float
    measured_rate_t_h: float
    angle_deg: float
    speed_deg_s: float
    belt_speed_m_s: float | None = None


ControllerStep = Callable[[S, Sample], tuple[S, float]]
"""``step(state, sample) -> (state, signed valve current in mA)``."""


@dataclass(frozen=True, eq=False)
class ReclaimAdapter:
    """A :class:`ReclaimController` as a :data:`ControllerStep`: MANUAL with the constant signed
    current ``manual_current_ma`` (mA) before ``auto_from_s`` (s), AUTO from then on (the
    MANUAL -> AUTO transfer is bumpless)."""

    controller: ReclaimController
    auto_from_s: float = 0.0
    manual_current_ma: float = 0.0

    def initial_state(self, angle_deg: float) -> ReclaimState:
        """At rest at ``angle_deg`` (deg)."""
        return self.controller.initial_state(angle_deg)

    def step(self, state: ReclaimState, s: Sample) -> tuple[ReclaimState, float]:
        """One tick; returns the signed current in mA."""
        mode = Mode.AUTO if s.t_s >= self.auto_from_s - 1e-9 else Mode.MANUAL
        state, out = self.controller.step(
            state,
            ReclaimInputs(
                mode=mode,
                setpoint_t_h=s.setpoint_t_h,
                measured_rate_t_h=s.measured_rate_t_h,
                angle_deg=s.angle_deg,
                speed_deg_s=s.speed_deg_s,
                manual_current_ma=self.manual_current_ma,
                belt_speed_m_s=s.belt_speed_m_s,
            ),
        )
        return state, out.current_ma


def without_predictor(smith: SmithParams) -> SmithParams:
    """The same PID with a *null* prediction model: a plain PID on the measured rate.

    With a model whose output is always 0 the predictions are 0, so the fed-back signal
    ``y_fb = yhat_u + (y_meas - yhat_d)`` is ``y_meas`` exactly: the Smith predictor reduces to
    its primary PID, with the same limits, anti-windup, bumpless transfer and sequencing (and
    no set-point feedforward: there is no model to feed through).
    """
    h = smith.pid.period_s
    null = DiscreteBoomModel(period_s=h, A=((0.0,),), B=(0.0,), C=(0.0,), D=0.0)
    return replace(
        smith,
        boom=null,
        delay=DelaySpec(ticks=0, fraction=0.0, period_s=h),
        belt_length_m=0.0,
        setpoint_feedforward=False,
    )


def gain_schedule_factor(nominal: NominalModel, theta_op_deg: float, angle_deg: float) -> float:
    """``k(theta_op) / k(theta)`` (dimensionless) with k the predictor's output-gain schedule
    (:meth:`NominalModel.output_gain`, t/h per deg/s): the factor that maps a rate cut at
    ``angle_deg`` (deg) to the rate the same slew speed cuts at ``theta_op_deg`` (deg).

    Raises:
        ControlError: k is not positive at either angle.
    """
    k_op = nominal.output_gain(theta_op_deg)
    k = nominal.output_gain(angle_deg)
    if not (k_op > 0.0 and k > 0.0 and math.isfinite(k_op) and math.isfinite(k)):
        raise ControlError(
            f"output gain must be > 0 (k({theta_op_deg:g}) = {k_op!r}, k({angle_deg:g}) = {k!r})"
        )
    return k_op / k


@dataclass(frozen=True, eq=False)
class GainScheduledPidAdapter:
    """A plain PID (a :class:`ReclaimAdapter` around :func:`without_predictor` parameters)
    gain-scheduled on the measured angle with the predictor's k(theta) schedule.

    Each tick the PID's current is multiplied by ``f = k(theta_op) / k(theta_meas)``
    (:func:`gain_schedule_factor`), the inverse of the static output-gain nonlinearity at the
    actuator: the loop from the PID's current to the rate then has the design gain
    ``k(theta_op) G`` at every angle. Unlike scaling the PID's error, this also scales its
    integral state, so a constant PID output holds a constant rate while k(theta) drifts
    along the slew (a PI loop would otherwise meet that drift as a ramp disturbance and lag
    it by a constant error). In MANUAL the wrapped controller is given ``manual_current / f``,
    so the valve gets the manual current and the MANUAL -> AUTO transfer stays bumpless. The
    scaled current is clipped to the PID's current limit (the wrapped PID's anti-windup acts
    on its own, unscaled current: within ``1/f`` of the limit it does not see the clip). The
    state is the wrapped adapter's.
    """

    adapter: ReclaimAdapter
    nominal: NominalModel
    theta_op_deg: float

    def __post_init__(self) -> None:
        boom = self.adapter.controller.params.smith.boom
        if any(c != 0.0 for c in boom.C) or boom.D != 0.0:
            raise ControlError(
                "the wrapped controller must be a plain PID (without_predictor): a Smith "
                "predictor's model carries k(theta) already"
            )
        gain_schedule_factor(self.nominal, self.theta_op_deg, self.theta_op_deg)

    def initial_state(self, angle_deg: float) -> ReclaimState:
        """At rest at ``angle_deg`` (deg)."""
        return self.adapter.initial_state(angle_deg)

    def step(self, state: ReclaimState, s: Sample) -> tuple[ReclaimState, float]:
        """One tick; returns the signed current in mA."""
        f = gain_schedule_factor(self.nominal, self.theta_op_deg, s.angle_deg)
        inner = replace(self.adapter, manual_current_ma=self.adapter.manual_current_ma / f)
        state, current = inner.step(state, s)
        limit = self.adapter.controller.params.smith.pid.current_limit_ma
        return state, min(max(f * current, -limit), limit)


def with_params(controller: ReclaimController, smith: SmithParams) -> ReclaimController:
    """``controller`` with other Smith-predictor parameters (same sequencer)."""
    return ReclaimController(ReclaimParams(smith=smith, sequencer=controller.params.sequencer))


@dataclass(frozen=True, eq=False)
class LaggedPredictionAdapter:
    """A :class:`ReclaimAdapter` whose predictor's *delayed* branch is filtered by ``lag``.

    The Smith predictor models ``y = k(theta) |G u|`` delayed; a plant whose measurement also
    passes lags after the delay (belt spreading, transmitter filter) is modelled exactly by
    ``yhat_d' = L(z) yhat_d``. This adapter feeds the wrapped predictor the measurement
    ``y_meas - L yhat_d + yhat_d``, so that its fed-back signal becomes
    ``yhat_u + y_meas - L yhat_d`` (the prediction error against the lagged prediction), with
    the primary loop unchanged. ``lag`` runs at the loop period, t/h -> t/h, unit DC gain.
    The state is ``(wrapped state, lag state)``.
    """

    adapter: ReclaimAdapter
    lag: DiscreteFilter

    def __post_init__(self) -> None:
        if self.adapter.controller.params.smith.distance_based:
            raise ControlError("the wrapped predictor must use a time-based delay line")
        if self.adapter.controller.params.smith.measurement_lag_s != 0.0:
            raise ControlError(
                "the wrapped predictor must have no measurement lag of its own "
                "(measurement_lag_s = 0): this adapter supplies the lag"
            )
        if not math.isclose(self.lag.period_s, self.adapter.controller.params.smith.pid.period_s):
            raise ControlError("the lag must run at the loop period")

    def initial_state(self, angle_deg: float) -> tuple[ReclaimState, tuple[float, ...]]:
        """At rest at ``angle_deg`` (deg), the lag at 0 t/h."""
        return self.adapter.initial_state(angle_deg), self.lag.steady_state(0.0)

    def step(
        self, state: tuple[ReclaimState, tuple[float, ...]], s: Sample
    ) -> tuple[tuple[ReclaimState, tuple[float, ...]], float]:
        """One tick; returns the signed current in mA."""
        inner, lag_x = state
        sp = self.adapter.controller.params.smith
        # The delayed prediction the wrapped predictor will compute this tick.
        omega_hat = sp.boom.output(inner.smith.model_x)
        yhat_u = sp.nominal.output_gain(s.angle_deg) * abs(omega_hat)
        yhat_d = delay_line_peek(sp.delay, inner.smith.delay, yhat_u)
        lagged = self.lag.output(lag_x, yhat_d)
        lag_x = self.lag.advance(lag_x, yhat_d)
        corrected = replace(s, measured_rate_t_h=s.measured_rate_t_h - lagged + yhat_d)
        inner, current = self.adapter.step(inner, corrected)
        return (inner, lag_x), current


def first_order_lags(time_constants_s: Sequence[float], period_s: float) -> DiscreteFilter:
    """Unit-gain cascade of first-order lags ``1/(tau s + 1)`` (taus in s, zeros skipped),
    ZOH-discretised at ``period_s`` (s)."""
    import control

    sys = control.tf([1.0], [1.0])
    for tau in time_constants_s:
        if tau > 0.0:
            sys = sys * control.tf([1.0], [tau, 1.0])
    return DiscreteFilter.zoh(sys, period_s)


# ----------------------------------------------------------------------------- the harness


@dataclass(frozen=True, eq=False)
class ClosedLoopTrace:
    """One run, one entry per tick (arrays of equal length).

    ``t_s`` (s); ``setpoint_t_h``, ``measured_t_h`` (what the controller saw, noisy, held at
    the load-cell rate), ``rate_t_h`` (transmitter output without noise: the delivered rate),
    ``cut_rate_t_h`` (at the wheel, undelayed), all t/h; ``angle_deg`` (true, deg);
    ``speed_deg_s`` (true, deg/s); ``command_ma`` (controller output), ``valve_ma`` (after the
    input filter, as commanded to the valve), ``coil_ma`` (amplifier output), all mA;
    ``final``: the plant state after the last tick; ``belt_speed_m_s`` the true belt speed
    (m/s) or None.
    """

    t_s: FloatArray
    setpoint_t_h: FloatArray
    measured_t_h: FloatArray
    rate_t_h: FloatArray
    cut_rate_t_h: FloatArray
    angle_deg: FloatArray
    speed_deg_s: FloatArray
    command_ma: FloatArray
    valve_ma: FloatArray
    coil_ma: FloatArray
    final: PlantState
    belt_speed_m_s: FloatArray | None = None


class _SpeedPerturbation:
    """Additive slew-speed perturbation ``omega_Delta = G(s) i`` carried, by superposition,
    through copies of the simulator's belt and transmitter filter (both linear), so that the
    rate the load cell reports is that of the perturbed speed ``omega + omega_Delta``.

    Internal to :func:`run_closed_loop`; advanced one physics step at a time.
    """

    def __init__(self, sim: SimulatedReclaimer, g: control.StateSpace | control.TransferFunction):
        from gateway.sim.belt import Belt
        from gateway.sim.sensors import LoadCell

        self.filter = DiscreteFilter.zoh(g, sim.step_s)
        self.x = self.filter.steady_state(0.0)
        self.belt = Belt(sim.cfg.belt, sim.step_s)
        self.belt.delay_s = sim.belt.delay_s
        self.loadcell = LoadCell(sim.cfg.loadcell, sim.step_s, sim.cfg.belt.belt_speed_m_s)
        self.boom_length_m = sim.cfg.geometry.boom_length_m
        self.step_s = sim.step_s
        self.speed_deg_s = 0.0
        """Present speed perturbation, deg/s."""
        self.angle_deg = 0.0
        """Integral of the speed perturbation, deg."""
        self.cut_rate_t_h = 0.0
        """Change of the cut rate the perturbation makes, t/h."""

    @property
    def measured_t_h(self) -> float:
        """Change of the transmitter output (noise-free), t/h."""
        return self.loadcell.filtered_t_h

    def step(self, sim: SimulatedReclaimer, truth: PlantState, current_ma: float) -> None:
        """Advance one physics step (after ``sim`` advanced) with the valve current in mA."""
        from gateway.sim.hydraulics import DEG
        from gateway.sim.pile import T_S_TO_T_H

        # The speed at the end of the step (the input held over it).
        self.x = self.filter.advance(self.x, current_ma)
        self.angle_deg += 0.5 * self.step_s * self.speed_deg_s
        self.speed_deg_s = self.filter.output(self.x, current_ma)
        self.angle_deg += 0.5 * self.step_s * self.speed_deg_s
        # Cut rate q = rho h' L delta max(omega dir, 0) of the simulator, for the perturbed speed.
        per_rad_s = (
            truth.density_t_m3
            * truth.bench_height_m
            * self.boom_length_m
            * truth.delta_m
            * T_S_TO_T_H
        )
        direction = sim.travel.direction
        w = sim.drive.omega_rad_s
        q = per_rad_s * max((w + self.speed_deg_s * DEG) * direction, 0.0)
        self.cut_rate_t_h = q - per_rad_s * max(w * direction, 0.0)
        self.loadcell.advance(self.belt.push(self.cut_rate_t_h))


def run_closed_loop(
    sim: SimulatedReclaimer,
    step: ControllerStep[S],
    state: S,
    *,
    rate_hz: float,
    duration_s: float,
    setpoint: Callable[[float], float],
    input_filter: control.StateSpace | control.TransferFunction | None = None,
    speed_perturbation: control.StateSpace | control.TransferFunction | None = None,
    loadcell_rate_hz: float | None = None,
    belt_speed_valid: Callable[[float], bool] | None = None,
) -> tuple[S, ClosedLoopTrace]:
    """Run ``step`` against ``sim`` for ``duration_s`` (s) of simulated time at ``rate_hz`` (Hz).

    Args:
        sim: the simulator (advanced from its present time).
        step: the controller; ``state`` its initial state.
        rate_hz: loop rate, Hz (its period must be a whole number of physics steps).
        duration_s: simulated time to run, s.
        setpoint: set-point in t/h as a function of the simulated time in s.
        input_filter: continuous SISO dynamics (mA -> mA) between the controller and the
            valve (e.g. the ``filter_s`` of :func:`eq32_plant`), or None.
        speed_perturbation: continuous SISO dynamics ``G`` (mA -> deg/s) whose output
            ``G i`` is *added* to the slew speed (e.g. the ``g_delta_s`` of :func:`eq32_plant`):
            the encoder reads ``omega + G i`` and its integral, the rate that is cut and
            carried by the belt to the load cell is that of ``omega + G i`` (superposition
            through copies of the simulator's linear belt and transmitter filter); the
            hydraulics and the pile do not see it. Or None.
        loadcell_rate_hz: load-cell frame rate, Hz (default ``sim.cfg.devices``).
        belt_speed_valid: whether the belt speed of a frame at time t (s) reaches the
            controller (a speed-sensor fault or an integrator without a speed output);
            default always. A frame flagged with a speed fault never delivers it.

    Returns:
        The controller's final state and the trace.

    Raises:
        ControlError: the loop period is not a whole number of physics steps.
    """
    h = 1.0 / rate_hz
    substeps = round(h / sim.step_s)
    if substeps < 1 or not math.isclose(substeps * sim.step_s, h, rel_tol=1e-9):
        raise ControlError(f"loop period {h} s is not a whole number of physics steps")
    lc_rate = sim.cfg.devices.loadcell_rate_hz if loadcell_rate_hz is None else loadcell_rate_hz
    lc_period = 1.0 / lc_rate
    filt = None if input_filter is None else DiscreteFilter.zoh(input_filter, sim.step_s)
    fx = () if filt is None else filt.steady_state(0.0)
    pert = None if speed_perturbation is None else _SpeedPerturbation(sim, speed_perturbation)

    n = round(duration_s * rate_hz)
    cols = np.zeros((11, n))
    t0 = sim.t_s
    angle, speed = 0.0, 0.0
    frames = 0  # load-cell frames read so far; frame m is sent at t0 + m * lc_period
    measured = [0.0]  # the last frame's value (a cell, so the helper can update it)
    belt_speed: list[float | None] = [None]

    def read_frame(m: int) -> int:
        """Read load-cell frame ``m`` now; returns ``m + 1``."""
        lc = sim.read_loadcell()
        if lc is not None:
            measured[0] = lc.mass_flow_t_h + (0.0 if pert is None else pert.measured_t_h)
            v = lc.belt_speed_m_s
            ok = not lc.speed_fault and math.isfinite(v)
            if ok and belt_speed_valid is not None:
                ok = belt_speed_valid(sim.t_s)
            belt_speed[0] = v if ok else None
        return m + 1

    def read_due_frames(now: float) -> int:
        """Read the frames due at or before ``now`` (s); returns the new frame count."""
        m = frames
        while t0 + m * lc_period <= now + 1e-9:
            m = read_frame(m)
        return m

    frames = read_due_frames(t0)
    valve = 0.0
    for k in range(n):
        t = t0 + k * h
        enc = sim.read_encoder()
        if enc is not None:
            angle, speed = enc.angle_deg, enc.speed_deg_s
        truth = sim.state
        a_meas, s_meas = angle, speed
        rate, cut, th, om = (
            truth.loadcell_filtered_t_h,
            truth.cut_rate_t_h,
            truth.theta_deg,
            truth.omega_deg_s,
        )
        if pert is not None:
            a_meas, s_meas = angle + pert.angle_deg, speed + pert.speed_deg_s
            rate, cut = rate + pert.measured_t_h, cut + pert.cut_rate_t_h
            th, om = th + pert.angle_deg, om + pert.speed_deg_s
        r = setpoint(t)
        measured_before = measured[0]
        state, u = step(state, Sample(t, r, measured_before, a_meas, s_meas, belt_speed[0]))
        t_next = t0 + (k + 1) * h
        if filt is None and pert is None:
            valve = u
            sim.command_valve(True, False, u)
            # A frame sent during the tick carries the value at its own time.
            while t0 + frames * lc_period <= t_next + 1e-9:
                sim.advance_to(t0 + frames * lc_period)
                frames = read_frame(frames)
            sim.advance_to(t_next)
        else:
            for j in range(substeps):
                if filt is not None:
                    valve = filt.output(fx, u)
                    fx = filt.advance(fx, u)
                else:
                    valve = u
                sim.command_valve(True, False, valve)
                now = t + (j + 1) * sim.step_s
                sim.advance_to(now)
                if pert is not None:
                    pert.step(sim, truth, valve)
                frames = read_due_frames(now)
        cols[:, k] = (
            t,
            r,
            measured_before,
            rate,
            cut,
            th,
            om,
            u,
            valve,
            truth.coil_current_ma,
            truth.belt_speed_m_s,
        )
    c = [np.ascontiguousarray(row) for row in cols]
    trace = ClosedLoopTrace(
        t_s=c[0],
        setpoint_t_h=c[1],
        measured_t_h=c[2],
        rate_t_h=c[3],
        cut_rate_t_h=c[4],
        angle_deg=c[5],
        speed_deg_s=c[6],
        command_ma=c[7],
        valve_ma=c[8],
        coil_ma=c[9],
        final=sim.state,
        belt_speed_m_s=c[10],
    )
    return state, trace


__all__ = [
    "ClosedLoopTrace",
    "ControllerStep",
    "DiscreteFilter",
    "Eq32Plant",
    "GainScheduledPidAdapter",
    "LaggedPredictionAdapter",
    "ReclaimAdapter",
    "Sample",
    "eq32_plant",
    "first_order_lags",
    "gain_schedule_factor",
    "run_closed_loop",
    "with_params",
    "without_predictor",
    "zoh_continuous_equivalent",
]
