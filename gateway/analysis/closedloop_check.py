"""The controller that runs, in closed loop on the identified plant, for a set-point step.

Units: current in mA, rate in t/h, angle in deg, speed in deg/s, time in s (simulated).

The controller is the daemon's own :class:`~gateway.control.reclaim.ReclaimController`
(sequencer + Smith predictor with its gain and delay adaptation, the distance-based delay line,
the PID with its current limit, slew limit, set-point ramp and anti-windup), stepped by
:func:`gateway.sim.closedloop.run_closed_loop` through its
:class:`~gateway.sim.closedloop.ReclaimAdapter`, exactly as the simulator tests step it.

The plant is :class:`IdentifiedPlant`: what the analysis found, nothing else. The identified
ARX boom (current -> slew speed, its exact ZOH continuous equivalent re-discretised at the
plant step), the angle as the integral of the speed, the output map ``q = k(theta) |omega|``
of the identified gain (Eq 10 with the measured ``rho h' L``), the identified transport delay
(linear interpolation between plant steps), the identified lags (first order, in series) and
a load cell read at the recording's frame rate. It is noise free: the figures are the
controller's, not the noise's.

The scenario (:func:`step_scenario`): MANUAL at the constant current that cuts the config's
set-point ``controller.setpoint_t_h`` where AUTO will take over, slewing towards the low arc
end from above the linearisation angle, until the longest delay line and the lags are full;
AUTO from then on (bumpless) at that set-point; one delay later the set-point steps by the
design step (the tuner's 500 t/h), so the step happens near the linearisation angle. Figures
are from the step on: settling to +-2 % of the step around the new set-point, overshoot (% of
the step), IAE of the delivered rate against the stepped set-point (t/h s), peak current (mA),
peak slew speed (deg/s, against ``safety.overspeed_deg_s``) and stability.

The simulator modules are imported inside the functions: importing the analysis never loads
the simulator (``tests/analysis/test_boundaries.py``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from gateway.control.model import NominalModel
from gateway.control.pid import PidParams
from gateway.control.smith import LAG_SETTLED_TIME_CONSTANTS
from gateway.errors import ControlError

if TYPE_CHECKING:
    from gateway.config import GatewayConfig
    from gateway.control.reclaim import ReclaimController

FloatArray = npt.NDArray[np.float64]

STEP_T_H = 500.0
"""Set-point step, t/h (the tuner's design step, :func:`gateway.control.design.tune`)."""
TUNE_HORIZON_S = 60.0
"""Settling horizon of the tuner's delay-free step, s (:func:`gateway.control.design.tune`);
the closed loop gets it after the delay and the set-point ramp."""
SETTLE_BAND = 0.02
"""Settling band, fraction of the step."""
LAG_SETTLED = LAG_SETTLED_TIME_CONSTANTS
"""A first-order lag has settled after this many time constants (the predictor's own)."""
PLANT_STEPS_PER_TICK = 2
"""Plant steps per loop tick (the held current makes the boom's ZOH step exact)."""


@dataclass(frozen=True)
class PlantSpec:
    """What the analysis identified: the boom ``model`` (ARX, output gain via its density,
    deg/s per mA and t/h per deg/s), the true transport ``delay_s`` (s) and ``lags_s``
    (time constants, s), the reported ``belt_speed_m_s`` (m/s, 0: none) and the load-cell
    frame rate ``loadcell_rate_hz`` (Hz)."""

    model: NominalModel
    delay_s: float
    lags_s: tuple[float, ...]
    belt_speed_m_s: float
    loadcell_rate_hz: float


@dataclass(frozen=True)
class _Encoder:
    angle_deg: float
    speed_deg_s: float


@dataclass(frozen=True)
class _LoadCell:
    mass_flow_t_h: float
    belt_speed_m_s: float
    speed_fault: bool = False


@dataclass(frozen=True)
class _Truth:
    t_s: float
    theta_deg: float
    omega_deg_s: float
    cut_rate_t_h: float
    loadcell_filtered_t_h: float
    coil_current_ma: float
    belt_speed_m_s: float


class _Devices:
    def __init__(self, loadcell_rate_hz: float) -> None:
        self.loadcell_rate_hz = loadcell_rate_hz


class _Cfg:
    def __init__(self, loadcell_rate_hz: float) -> None:
        self.devices = _Devices(loadcell_rate_hz)


class IdentifiedPlant:
    """The identified plant with the simulator's interface as
    :func:`gateway.sim.closedloop.run_closed_loop` uses it (``step_s``, ``t_s``,
    ``command_valve``, ``advance_to``, ``read_encoder``, ``read_loadcell``, ``state``).

    Args:
        spec: the identified plant.
        step_s: plant step, s (a whole fraction of the loop period).
        initial_angle_deg: slew angle at rest at t = 0, deg.

    Raises:
        ControlError: the ARX model has no real continuous equivalent, or a bad delay/lag.
    """

    def __init__(self, spec: PlantSpec, step_s: float, initial_angle_deg: float) -> None:
        if not (spec.delay_s >= 0.0 and math.isfinite(spec.delay_s)):
            raise ControlError(f"plant delay must be finite and >= 0 s (got {spec.delay_s!r})")
        if any(not (t >= 0.0 and math.isfinite(t)) for t in spec.lags_s):
            raise ControlError(f"plant lags must be finite and >= 0 s (got {spec.lags_s!r})")
        self.spec = spec
        self.cfg = _Cfg(spec.loadcell_rate_hz)
        self.step_s = step_s
        self.step_count = 0
        boom = spec.model.discretise(1.0 / step_s)
        self._a = np.array(boom.A, dtype=float)
        self._b = np.array(boom.B, dtype=float)
        self._c = np.array(boom.C, dtype=float)
        self._x = np.zeros(boom.order)
        self._theta = initial_angle_deg
        self._omega = 0.0
        self._u = 0.0
        self._cut = 0.0
        n = math.floor(spec.delay_s / step_s)
        self._d_int = n
        self._d_frac = spec.delay_s / step_s - n
        self._line = np.zeros(n + 2)
        self._head = 0
        self._lag_pole = [math.exp(-step_s / t) if t > 0 else 0.0 for t in spec.lags_s]
        self._lag_x = [0.0] * len(spec.lags_s)
        self._measured = 0.0

    @property
    def t_s(self) -> float:
        """Simulated time, s."""
        return self.step_count * self.step_s

    def command_valve(self, enable: bool, fault_reset: bool, current_ma: float) -> None:
        """Hold ``current_ma`` (mA) from now; a disabled valve holds 0 mA."""
        del fault_reset
        self._u = float(current_ma) if enable else 0.0

    def advance_to(self, t_s: float) -> None:
        """Advance by whole plant steps to the last step at or before ``t_s`` (s)."""
        target = math.floor(t_s / self.step_s + 1e-6)
        while self.step_count < target:
            self._step()

    def _step(self) -> None:
        h = self.step_s
        omega0 = self._omega
        self._x = self._a @ self._x + self._b * self._u
        self._omega = float(self._c @ self._x)
        self._theta += 0.5 * h * (omega0 + self._omega)
        self._cut = self.spec.model.output_gain(self._theta) * abs(self._omega)
        size = self._line.size
        self._head = (self._head + 1) % size
        self._line[self._head] = self._cut
        i0 = self._line[(self._head - self._d_int) % size]
        i1 = self._line[(self._head - self._d_int - 1) % size]
        v = i0 + self._d_frac * (i1 - i0)
        for j, a in enumerate(self._lag_pole):
            self._lag_x[j] = a * self._lag_x[j] + (1.0 - a) * v
            v = self._lag_x[j]
        self._measured = v
        self.step_count += 1

    def read_encoder(self) -> _Encoder:
        """Angle (deg) and speed (deg/s) now, exact."""
        return _Encoder(self._theta, self._omega)

    def read_loadcell(self) -> _LoadCell:
        """The delivered rate (t/h) and the belt speed (m/s; NaN when none is reported)."""
        v = self.spec.belt_speed_m_s
        return _LoadCell(self._measured, v if v > 0.0 else math.nan)

    @property
    def state(self) -> _Truth:
        """The plant's true state now."""
        v = self.spec.belt_speed_m_s
        return _Truth(
            self.t_s,
            self._theta,
            self._omega,
            self._cut,
            self._measured,
            self._u,
            v if v > 0.0 else math.nan,
        )


def controller_for(
    cfg: GatewayConfig, model: NominalModel, measurement_lag_s: float, pid: PidParams
) -> ReclaimController:
    """The controller ``cfg`` builds (:meth:`ReclaimParams.from_config`) with another nominal
    ``model`` (its delay too), measurement lag (s) and PID ``pid``: what a config carrying
    them would run."""
    from gateway.control.reclaim import ReclaimController, ReclaimParams
    from gateway.control.sequencer import SequencerParams
    from gateway.control.smith import SmithParams

    c = cfg.controller
    smith = SmithParams.build(
        model,
        pid,
        predictor=str(c.predictor),
        prediction_filter_s=float(c.prediction_filter_s),
        measurement_lag_s=float(measurement_lag_s),
        gain_adaptation_s=float(c.gain_adaptation_s),
        delay_adaptation_range_s=float(c.delay_adaptation_range_s),
        belt_length_m=float(model.delay_s * cfg.plant.belt_speed_m_s),
        belt_speed_min_m_s=float(cfg.plant.belt_speed_min_m_s),
    )
    seq = replace(
        SequencerParams.from_config(cfg), dc_gain_deg_s_per_ma=model.dc_gain_deg_s_per_ma()
    )
    return ReclaimController(ReclaimParams(smith=smith, sequencer=seq))


@dataclass(frozen=True)
class Scenario:
    """The step scenario (s, deg, mA, t/h): MANUAL at ``manual_current_ma`` from rest at
    ``initial_angle_deg`` until ``auto_from_s``, AUTO at ``setpoint_t_h``, the step of
    ``step_t_h`` at ``step_at_s``, the run ends at ``end_s``."""

    initial_angle_deg: float
    manual_current_ma: float
    auto_from_s: float
    setpoint_t_h: float
    step_t_h: float
    step_at_s: float
    end_s: float


def step_scenario(
    cfg: GatewayConfig,
    spec: PlantSpec,
    longest_delay_s: float,
    theta_op_deg: float,
    step_t_h: float = STEP_T_H,
) -> Scenario:
    """The scenario of the module doc for the plant ``spec`` and a controller whose delay line
    holds ``longest_delay_s`` (s); the step comes near ``theta_op_deg`` (deg).

    Raises:
        ControlError: the plant's static gain is not positive.
    """
    m = spec.model
    k_op = m.output_gain(theta_op_deg)
    g0 = m.dc_gain_deg_s_per_ma()
    if not (k_op > 0.0 and g0 > 0.0 and math.isfinite(k_op * g0)):
        raise ControlError("the identified plant's static gain must be > 0")
    r0 = float(cfg.controller.setpoint_t_h)
    omega = r0 / k_op
    lag_sum = float(sum(spec.lags_s))
    auto_from = max(longest_delay_s, spec.delay_s) + LAG_SETTLED * lag_sum
    step_at = auto_from + spec.delay_s + LAG_SETTLED * lag_sum
    ramp = step_t_h / cfg.controller.setpoint_ramp_t_h_s
    end = step_at + spec.delay_s + ramp + TUNE_HORIZON_S
    # Slewing towards the low end, the boom passes theta_op at the step; the manual current
    # cuts the set-point where AUTO takes over, so AUTO starts near its steady state.
    theta0 = min(theta_op_deg + omega * step_at, cfg.safety.soft_limit_max_deg)
    k_auto = m.output_gain(max(theta0 - omega * auto_from, theta_op_deg))
    return Scenario(
        initial_angle_deg=theta0,
        manual_current_ma=-r0 / (k_auto * g0),
        auto_from_s=auto_from,
        setpoint_t_h=r0,
        step_t_h=step_t_h,
        step_at_s=step_at,
        end_s=end,
    )


def run_step(
    cfg: GatewayConfig,
    controller: ReclaimController,
    spec: PlantSpec,
    theta_op_deg: float,
    series_points: int = 600,
) -> dict[str, Any]:
    """Run the scenario of the module doc; returns the figures (JSON-ready) and the rate.

    Keys: ``settling_2pct_s`` (s from the step, None if it never settles), ``settled``,
    ``overshoot_percent`` (% of the step), ``iae_t_h_s``, ``rise_10_90_s`` (s, None if never),
    ``peak_current_ma``, ``peak_speed_deg_s``, ``overspeed`` (the peak reaches
    ``safety.overspeed_deg_s``: the daemon would trip), ``stable`` (bounded, and settled or
    the error's envelope halves from the second to the last quarter), ``bounded``,
    ``plant_delay_s``, ``step_t_h``, ``step_at_s``, ``time_s`` / ``rate_t_h`` (from the step,
    at most ``series_points`` points), and the adaptation's estimates at the end:
    ``final_gain_estimate`` (dimensionless) and ``final_delay_estimate_s`` (s, None when the
    delay is fixed).
    """
    from gateway.sim.closedloop import ReclaimAdapter, run_closed_loop

    if TYPE_CHECKING:
        from gateway.sim.plant import SimulatedReclaimer

    sp = controller.params.smith
    # The line is read at most the nominal delay plus the adaptation range ago (the longer
    # length a distance-based line holds is for belts slower than this plant's).
    sc = step_scenario(cfg, spec, sp.delay.delay_s + sp.delay_adaptation_range_s, theta_op_deg)
    rate = float(cfg.loop.rate_hz)
    plant = IdentifiedPlant(spec, 1.0 / (rate * PLANT_STEPS_PER_TICK), sc.initial_angle_deg)
    adapter = ReclaimAdapter(controller, sc.auto_from_s, sc.manual_current_ma)
    state = adapter.initial_state(sc.initial_angle_deg)

    def setpoint(t: float) -> float:
        return sc.setpoint_t_h + (sc.step_t_h if t >= sc.step_at_s - 1e-9 else 0.0)

    sim: SimulatedReclaimer = plant  # type: ignore[assignment]  # the interface it uses
    final, trace = run_closed_loop(
        sim,
        adapter.step,
        state,
        rate_hz=rate,
        duration_s=sc.end_s,
        setpoint=setpoint,
        loadcell_rate_hz=spec.loadcell_rate_hz,
    )
    out = summarise(
        trace.t_s,
        trace.rate_t_h,
        trace.command_ma,
        trace.speed_deg_s,
        sc,
        float(cfg.safety.overspeed_deg_s),
        spec.delay_s,
        series_points,
    )
    sm = final.smith
    out["final_gain_estimate"] = float(sm.gain_estimate)
    out["final_delay_estimate_s"] = (
        float(sm.delay_estimate_s) if sm.delay_estimate_s is not None else None
    )
    return out


def summarise(
    t: FloatArray,
    y: FloatArray,
    u: FloatArray,
    omega: FloatArray,
    sc: Scenario,
    overspeed_deg_s: float,
    plant_delay_s: float,
    series_points: int = 600,
) -> dict[str, Any]:
    """The figures of :func:`run_step` from its time series (s, t/h, mA, deg/s)."""
    after = t >= sc.step_at_s - 1e-9
    ts = t[after] - sc.step_at_s
    ys = y[after]
    target = sc.setpoint_t_h + sc.step_t_h
    step = sc.step_t_h
    bounded = bool(np.all(np.isfinite(ys)) and np.max(np.abs(ys)) < 1e3 * max(target, step))
    dt = float(ts[1] - ts[0]) if ts.size > 1 else 0.0
    err = target - ys
    yn = (ys - sc.setpoint_t_h) / step
    outside = np.nonzero(np.abs(yn - 1.0) > SETTLE_BAND)[0]
    settled = bool(bounded and (outside.size == 0 or outside[-1] < ts.size - 1))
    settling: float | None = None
    if settled:
        settling = float(ts[outside[-1] + 1]) if outside.size else 0.0
    q = max(ts.size // 4, 1)
    mid = float(np.max(np.abs(err[q : 2 * q]))) if ts.size >= 2 * q else math.inf
    tail = float(np.max(np.abs(err[-q:])))
    stable = bool(bounded and (settled or tail < 0.5 * mid))
    a10 = np.nonzero(yn >= 0.1)[0]
    a90 = np.nonzero(yn >= 0.9)[0]
    rise = float(ts[a90[0]] - ts[a10[0]]) if a10.size and a90.size else None
    stride = max(1, ts.size // max(series_points, 1))
    peak_speed = float(np.max(np.abs(omega[after])))
    return {
        "settling_2pct_s": settling,
        "settled": settled,
        "overshoot_percent": 100.0 * max(0.0, float(np.max(yn)) - 1.0) if bounded else None,
        "iae_t_h_s": float(np.sum(np.abs(err)) * dt) if bounded else None,
        "rise_10_90_s": rise,
        "peak_current_ma": float(np.max(np.abs(u[after]))),
        "peak_speed_deg_s": peak_speed,
        "overspeed": bool(peak_speed >= overspeed_deg_s),
        "stable": stable,
        "bounded": bounded,
        "plant_delay_s": plant_delay_s,
        "step_t_h": step,
        "setpoint_before_t_h": sc.setpoint_t_h,
        "step_at_s": sc.step_at_s,
        "time_s": [float(v) for v in ts[::stride]],
        "rate_t_h": [float(v) for v in ys[::stride]],
    }


def loadcell_rate_hz(recording: Any, default_hz: float) -> float:
    """The load-cell frame rate of ``recording`` (Hz: the median spacing of its rate channel),
    else ``default_hz``."""
    ch = getattr(recording, "rate_t_h", None)
    t = getattr(ch, "time_s", None)
    if t is None or np.size(t) < 3:
        return default_hz
    d = np.diff(np.asarray(t, dtype=float))
    d = d[d > 0]
    if not d.size:
        return default_hz
    return float(1.0 / np.median(d))


def closed_loop_set(
    cfg: GatewayConfig,
    controller: ReclaimController,
    spec: PlantSpec,
    delays_s: Sequence[tuple[str, float]],
    theta_op_deg: float,
) -> dict[str, Any]:
    """:func:`run_step` at each named true delay (s); a run that cannot be built is reported
    with ``status: failed`` and its reason, the others go on."""
    out: dict[str, Any] = {}
    for name, d in delays_s:
        try:
            out[name] = {
                "status": "ok",
                **run_step(cfg, controller, replace(spec, delay_s=d), theta_op_deg),
            }
        except ControlError as e:
            out[name] = {"status": "failed", "reason": str(e), "plant_delay_s": d}
    return out


__all__ = [
    "IdentifiedPlant",
    "PlantSpec",
    "Scenario",
    "closed_loop_set",
    "controller_for",
    "loadcell_rate_hz",
    "run_step",
    "step_scenario",
    "summarise",
]
