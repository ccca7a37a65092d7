"""Valve-controlled hydraulic slew drive of the boom (paper Eqs 1-3 plus the spool lag).

Model
-----
A 4-way servo valve with spool position ``x`` (expressed as the coil current that holds it, in
mA, saturating at +-``valve_rated_current_ma``) connects chamber A of the slew motor to the
supply ``p_s`` and chamber B to tank when ``x > 0``, and swaps the ports when ``x < 0``. Each of
the four metering edges is an orifice::

    Q = k * f(dp),   f(dp) = dp / (dp^2 + p_t^2)^(1/4)   (= sign(dp) sqrt|dp| for |dp| >> p_t)

with ``k = k0 + kf * max(+-x, 0)``: ``kf`` the flow gain per mA and ``k0 = kf * x0`` a small
null opening (``x0 = valve_null_opening_ma``, the underlap), so that at zero current the motor
is connected to supply and tank through four small equal orifices and brakes the boom. ``p_t``
is the laminar transition pressure that keeps ``f`` smooth at ``dp = 0``; ``f`` is signed, so
flow reverses physically when a chamber pressure passes ``p_s`` or drops below tank. Then (SI,
omega in rad/s)::

    mu dpA/dt = kPA f(ps - pA) - kAT f(pA) - D omega - pA / Re          (Eq 1)
    mu dpB/dt = kPB f(ps - pB) - kBT f(pB) + D omega - pB / Re          (Eq 2)
    J domega/dt = D (pA - pB) - B omega - T_L - T_c tanh(omega / w_c)   (Eq 3)
    tau_s dx/dt = clip(i, +-i_rated) - x                                (spool lag)

For ``x > 0`` this is exactly the paper's Eq 1/2 (metering in through P->A with coefficient
``k0 + kf i``, metering out through B->T) plus the two null-leak edges A->T and P->B. ``D`` is
the displacement referred to the boom (motor displacement times gear ratio, m^3/rad), ``mu`` the
flow capacitance of one side (chamber + line volume over bulk modulus, m^3/Pa), ``Re`` the
leakage resistance (Pa s/m^3), ``T_L`` a constant external torque and ``T_c`` the Coulomb-like
cutting resistance of the bucket wheel in the pile (from :mod:`gateway.sim.pile`), smoothed over
``w_c``. The slew angle ``theta`` has hard mechanical stops: at a stop the boom's speed is zero
and it stays there while the net torque pushes it into the stop (an inelastic impact; the
kinetic energy lost is counted in :attr:`SlewDrive.impact_energy_j`).

Pressures are clipped to [0, p_s] after a step only as the physical anti-cavitation / relief
bound (counted in :attr:`SlewDrive.clip_count`); in normal operation the signed orifices keep them
inside without clipping.

Linearisation and the choice of parameters
------------------------------------------
At an operating point with ``x0 > 0`` and the leakage asymmetry neglected, the two metering
edges carry the same flow ``Q0 ~ D omega0`` across the same drop ``dpv = (ps - pL0)/2``
(``pL0 = pA - pB`` the load pressure). With ``Kx = kf sqrt(dpv)`` the flow gain and
``gv = Q0 / (2 dpv)`` the flow-pressure coefficient of one edge, ``g = gv + 1/Re``, the load
pressure ``pL`` and the mean pressure decouple::

    mu dpL/dt = 2 Kx dx - g pL - 2 D omega,     J domega/dt = D pL - B omega

so that, with the spool lag, the small-signal current -> speed transfer function is::

    omega/i = K wn^2 / ((s^2 + 2 zeta wn s + wn^2)(tau_s s + 1))
    wn^2 = (g B + 2 D^2) / (mu J),  2 zeta wn = g/mu + B/J,  K = 2 Kx D / (g B + 2 D^2)

(Eq 4 of the paper, with ``mu/2`` per side). The paper's identified model, Eq 28, is the least
squares ARX fit ``omega(k) = -a1 omega(k-1) - a0 omega(k-2) + b0 i(k-1)`` at 15 Hz. For a
plant without a zero that structure is biased (it lacks the ``z^-2`` input term of the ZOH
discretisation): identifying a plant that has the paper's continuous poles (wn = 22.5 rad/s)
this way returns wn ~ 16 rad/s. The drive is therefore designed so that *identifying it the way
the paper did* returns Eq 28 (DC 0.1493 deg/s/mA, wn 22.48 rad/s, zeta 0.51).

Design, step by step:

1. Realistic magnitudes are chosen first: p_s = 20 MPa; J = 1.0e8 kg m^2 (a ~100 t boom and
   wheel at 50 m); D = 1.3 m^3/rad (e.g. four 500 cm^3/rev motors through a ~4000:1 slew
   gear); Re = 6e10 Pa s/m^3 (10 L/min of drain per side at 10 MPa); a null opening of
   0.1 mA (1 % of the 10 mA rated stroke); p_t = 0.2 MPa; spool lag 10 ms; amplifier current
   loop 2 ms; operating point 2.2 mA at 45 deg with the cutting resistance of the nominal
   pile (30 kPa x h' x delta x L = 1.33 MN m).
2. The continuous plant whose 15 Hz ARX fit (PRBS, 3-sample clock) is Eq 28 is found
   numerically on the linear model (``K wn^2/((s^2 + 2 zeta wn s + wn^2)(tau_s s + 1))``
   behind the amplifier lag): K = 0.159 deg/s/mA, wn = 32.8 rad/s, zeta = 0.30.
3. With ``gv`` and ``dpv`` from the operating point, ``g/mu + B/J = 2 zeta wn`` and
   ``(g B + 2 D^2)/(mu J) = wn^2`` give ``mu`` and ``B``, and
   ``Kx = K (g B + 2 D^2)/(2 D)`` gives ``kf = Kx/sqrt(dpv)``; as ``gv`` and ``dpv`` depend
   on ``kf`` and on the load pressure, the three are iterated to a fixed point:
   kf = 1.29e-6 m^3/s/mA/sqrt(Pa), mu = 3.30e-11 m^3/Pa (46 L per side at 1.4 GPa),
   B = 3.15e8 N m s/rad (2 MN m of bearing and gear friction at the operating speed).

At that point the drive slews at 0.366 deg/s with pA = 11.0 MPa, pB = 8.4 MPa; the full
model's linearisation (:func:`linearise`, finite differences over all four edges, leakage and
cutting torque) has DC gain 0.160 deg/s/mA, wn = 32.8 rad/s, zeta = 0.30, within 1 % of the
formulas above; and identifying the nonlinear simulator with a PRBS of +-0.5 mA at 15 Hz
(tests/sim/test_identification.py) gives DC 0.149 deg/s/mA, wn 22.6 rad/s, zeta 0.52 (a 4-sample
clock: 0.153, 23.1, 0.51): within 3 % of Eq 28's continuous equivalent.

Units: pressures Pa, flows m^3/s, angles rad and speeds rad/s inside (deg, deg/s at the API
edges where named), torques N m, currents mA, time s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from gateway.errors import GatewayError
from gateway.sim.config import HydraulicsConfig

DEG = math.pi / 180.0
"""One degree, in rad."""

Derivative = Callable[
    [float, float, float, float, float, float, float],
    tuple[float, float, float, float, float],
]


@dataclass(frozen=True, slots=True)
class SlewParams:
    """Physical parameters of the drive in SI units (see the module docstring).

    Attributes:
        supply_pressure_pa: p_s, Pa.
        flow_gain_m3_s_per_ma_sqrt_pa: kf, m^3/s per mA per sqrt(Pa).
        null_opening_ma: x0, the null (underlap) opening as an equivalent current, mA.
        transition_pressure_pa: p_t, laminar transition pressure of the orifices, Pa.
        leakage_resistance_pa_s_m3: Re, Pa s/m^3.
        capacitance_m3_pa: mu, flow capacitance of one side, m^3/Pa.
        displacement_m3_rad: D, boom-referred displacement, m^3/rad.
        inertia_kg_m2: J, boom inertia about the slew axis, kg m^2.
        viscous_friction_n_m_s_rad: B, N m s/rad.
        external_torque_n_m: T_L, constant external torque (positive opposes +omega), N m.
        spool_time_constant_s: tau_s, s.
        rated_current_ma: spool saturation, mA.
        coulomb_smoothing_rad_s: w_c, rad/s.
        arc_min_rad, arc_max_rad: hard stops, rad.
    """

    supply_pressure_pa: float
    flow_gain_m3_s_per_ma_sqrt_pa: float
    null_opening_ma: float
    transition_pressure_pa: float
    leakage_resistance_pa_s_m3: float
    capacitance_m3_pa: float
    displacement_m3_rad: float
    inertia_kg_m2: float
    viscous_friction_n_m_s_rad: float
    external_torque_n_m: float
    spool_time_constant_s: float
    rated_current_ma: float
    coulomb_smoothing_rad_s: float
    arc_min_rad: float
    arc_max_rad: float

    @classmethod
    def from_config(
        cls,
        cfg: HydraulicsConfig,
        *,
        arc_min_deg: float,
        arc_max_deg: float,
        coulomb_smoothing_deg_s: float,
    ) -> SlewParams:
        """Parameters from the config section and the hard stops (deg) and smoothing (deg/s)."""
        return cls(
            supply_pressure_pa=cfg.supply_pressure_pa,
            flow_gain_m3_s_per_ma_sqrt_pa=cfg.valve_flow_gain_m3_s_per_ma_sqrt_pa,
            null_opening_ma=cfg.valve_null_opening_ma,
            transition_pressure_pa=cfg.orifice_transition_pressure_pa,
            leakage_resistance_pa_s_m3=cfg.motor_leakage_resistance_pa_s_m3,
            capacitance_m3_pa=cfg.flow_capacitance_m3_pa,
            displacement_m3_rad=cfg.motor_displacement_m3_rad,
            inertia_kg_m2=cfg.boom_inertia_kg_m2,
            viscous_friction_n_m_s_rad=cfg.viscous_friction_n_m_s_rad,
            external_torque_n_m=cfg.external_load_torque_n_m,
            spool_time_constant_s=cfg.spool_time_constant_s,
            rated_current_ma=cfg.valve_rated_current_ma,
            coulomb_smoothing_rad_s=coulomb_smoothing_deg_s * DEG,
            arc_min_rad=arc_min_deg * DEG,
            arc_max_rad=arc_max_deg * DEG,
        )


@dataclass(frozen=True, slots=True)
class SlewState:
    """Snapshot of the drive's state.

    Attributes:
        theta_rad: slew angle, rad.
        omega_rad_s: slew speed, rad/s.
        p_a_pa: pressure of chamber A (driving +omega), Pa.
        p_b_pa: pressure of chamber B, Pa.
        spool_ma: spool position as an equivalent current, mA.
    """

    theta_rad: float
    omega_rad_s: float
    p_a_pa: float
    p_b_pa: float
    spool_ma: float

    @property
    def theta_deg(self) -> float:
        """Slew angle, deg."""
        return self.theta_rad / DEG

    @property
    def omega_deg_s(self) -> float:
        """Slew speed, deg/s."""
        return self.omega_rad_s / DEG


@dataclass(frozen=True, slots=True)
class PowerTerms:
    """Instantaneous power flows of the drive, all in W (see the energy test).

    ``supply_w = throttling_w + leakage_w + d(compression)/dt + motor_w`` and
    ``motor_w = friction_w + load_w + d(kinetic)/dt`` hold exactly for the continuous model.

    Attributes:
        supply_w: hydraulic power drawn from the supply, p_s (Q_PA + Q_PB).
        throttling_w: power dissipated across the four metering edges.
        leakage_w: power dissipated by leakage, (pA^2 + pB^2)/Re.
        motor_w: mechanical power of the motor, D (pA - pB) omega.
        friction_w: viscous friction loss, B omega^2.
        load_w: power into the external and cutting torques.
        kinetic_j: kinetic energy 1/2 J omega^2, J.
        compression_j: energy stored in the compressed oil, 1/2 mu (pA^2 + pB^2), J.
    """

    supply_w: float
    throttling_w: float
    leakage_w: float
    motor_w: float
    friction_w: float
    load_w: float
    kinetic_j: float
    compression_j: float


def orifice(dp_pa: float, transition_pa: float) -> float:
    """Signed, smoothed square root of a pressure drop: dp / (dp^2 + p_t^2)^(1/4), sqrt(Pa)."""
    return dp_pa / math.sqrt(math.sqrt(dp_pa * dp_pa + transition_pa * transition_pa))


def _edges(p: SlewParams, x_ma: float) -> tuple[float, float]:
    """Orifice coefficients (k_PA = k_BT, k_AT = k_PB) for spool position x, m^3/s/sqrt(Pa)."""
    kf = p.flow_gain_m3_s_per_ma_sqrt_pa
    k0 = kf * p.null_opening_ma
    return k0 + kf * max(x_ma, 0.0), k0 + kf * max(-x_ma, 0.0)


def make_derivative(p: SlewParams) -> Derivative:
    """The right-hand side of the model as a fast closure over ``p``.

    ``f(theta, omega, pA, pB, x, i_ma, coulomb_n_m) -> (dtheta, domega, dpA, dpB, dx)`` in SI
    units (x and i in mA). At a hard stop with the net torque pushing into it, dtheta and domega
    are zero.
    """
    ps = p.supply_pressure_pa
    kf = p.flow_gain_m3_s_per_ma_sqrt_pa
    k0 = kf * p.null_opening_ma
    pt2 = p.transition_pressure_pa**2
    ge = 1.0 / p.leakage_resistance_pa_s_m3
    inv_mu = 1.0 / p.capacitance_m3_pa
    dm = p.displacement_m3_rad
    inv_j = 1.0 / p.inertia_kg_m2
    bv = p.viscous_friction_n_m_s_rad
    tl = p.external_torque_n_m
    inv_tau = 1.0 / p.spool_time_constant_s
    i_max = p.rated_current_ma
    inv_wc = 1.0 / p.coulomb_smoothing_rad_s
    th_min = p.arc_min_rad
    th_max = p.arc_max_rad
    sqrt = math.sqrt
    tanh = math.tanh

    def f(
        theta: float,
        omega: float,
        pa: float,
        pb: float,
        x: float,
        i_ma: float,
        coulomb: float,
    ) -> tuple[float, float, float, float, float]:
        if x >= 0.0:
            k_on = k0 + kf * x
            k_off = k0
        else:
            k_on = k0
            k_off = k0 - kf * x
        d = ps - pa
        q_pa = k_on * d / sqrt(sqrt(d * d + pt2))
        q_at = k_off * pa / sqrt(sqrt(pa * pa + pt2))
        d = ps - pb
        q_pb = k_off * d / sqrt(sqrt(d * d + pt2))
        q_bt = k_on * pb / sqrt(sqrt(pb * pb + pt2))
        dpa = (q_pa - q_at - dm * omega - pa * ge) * inv_mu
        dpb = (q_pb - q_bt + dm * omega - pb * ge) * inv_mu
        torque = dm * (pa - pb) - bv * omega - tl - coulomb * tanh(omega * inv_wc)
        if (theta >= th_max and omega >= 0.0 and torque >= 0.0) or (
            theta <= th_min and omega <= 0.0 and torque <= 0.0
        ):
            dtheta = 0.0
            domega = 0.0
        else:
            dtheta = omega
            domega = torque * inv_j
        target = i_ma if -i_max <= i_ma <= i_max else math.copysign(i_max, i_ma)
        return dtheta, domega, dpa, dpb, (target - x) * inv_tau

    return f


def power_terms(p: SlewParams, s: SlewState, coulomb_n_m: float) -> PowerTerms:
    """Instantaneous power flows at state ``s`` with cutting torque ``coulomb_n_m`` (N m), W."""
    ps, pt = p.supply_pressure_pa, p.transition_pressure_pa
    k_on, k_off = _edges(p, s.spool_ma)
    pa, pb, w = s.p_a_pa, s.p_b_pa, s.omega_rad_s
    q_pa = k_on * orifice(ps - pa, pt)
    q_at = k_off * orifice(pa, pt)
    q_pb = k_off * orifice(ps - pb, pt)
    q_bt = k_on * orifice(pb, pt)
    dm = p.displacement_m3_rad
    t_load = p.external_torque_n_m + coulomb_n_m * math.tanh(w / p.coulomb_smoothing_rad_s)
    return PowerTerms(
        supply_w=ps * (q_pa + q_pb),
        throttling_w=(ps - pa) * q_pa + pa * q_at + (ps - pb) * q_pb + pb * q_bt,
        leakage_w=(pa * pa + pb * pb) / p.leakage_resistance_pa_s_m3,
        motor_w=dm * (pa - pb) * w,
        friction_w=p.viscous_friction_n_m_s_rad * w * w,
        load_w=t_load * w,
        kinetic_j=0.5 * p.inertia_kg_m2 * w * w,
        compression_j=0.5 * p.capacitance_m3_pa * (pa * pa + pb * pb),
    )


def rest_pressure(p: SlewParams) -> float:
    """Chamber pressure at rest with the spool at null (both sides equal), Pa.

    Solves ``k0 f(ps - p) = k0 f(p) + p/Re`` by bisection; with no null opening it is 0.
    """
    if p.null_opening_ma <= 0.0:
        return 0.0
    k0 = p.flow_gain_m3_s_per_ma_sqrt_pa * p.null_opening_ma
    ps, pt, ge = p.supply_pressure_pa, p.transition_pressure_pa, 1.0 / p.leakage_resistance_pa_s_m3
    lo, hi = 0.0, ps
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        net = k0 * orifice(ps - mid, pt) - k0 * orifice(mid, pt) - mid * ge
        if net > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


class SlewDrive:
    """The drive integrated with fixed-step classical RK4.

    Args:
        params: physical parameters.
        theta_deg: initial slew angle, deg (at rest, spool at null, pressures at rest).

    The current ``i_ma`` (mA) and cutting torque (N m) are held constant over a step.
    """

    def __init__(self, params: SlewParams, theta_deg: float = 0.0) -> None:
        self.params = params
        self._f = make_derivative(params)
        p_rest = rest_pressure(params)
        self.theta_rad = min(max(theta_deg * DEG, params.arc_min_rad), params.arc_max_rad)
        self.omega_rad_s = 0.0
        self.p_a_pa = p_rest
        self.p_b_pa = p_rest
        self.spool_ma = 0.0
        self.clip_count = 0
        """Steps at which a pressure had to be clipped to [0, p_s] (relief / cavitation)."""
        self.stop_hits = 0
        """Times the boom ran into a hard stop."""
        self.impact_energy_j = 0.0
        """Kinetic energy lost in hard-stop impacts, J."""

    @property
    def state(self) -> SlewState:
        """The current state."""
        return SlewState(self.theta_rad, self.omega_rad_s, self.p_a_pa, self.p_b_pa, self.spool_ma)

    def set_state(self, s: SlewState) -> None:
        """Overwrite the state (tests, initialisation at an operating point)."""
        self.theta_rad = s.theta_rad
        self.omega_rad_s = s.omega_rad_s
        self.p_a_pa = s.p_a_pa
        self.p_b_pa = s.p_b_pa
        self.spool_ma = s.spool_ma

    @property
    def at_stop(self) -> bool:
        """The boom rests against a hard stop."""
        p = self.params
        return self.omega_rad_s == 0.0 and (
            self.theta_rad >= p.arc_max_rad or self.theta_rad <= p.arc_min_rad
        )

    def step(self, h_s: float, i_ma: float, coulomb_n_m: float) -> None:
        """Advance one RK4 step of ``h_s`` seconds with coil current ``i_ma`` (mA) held."""
        f = self._f
        th, w, pa, pb, x = self.theta_rad, self.omega_rad_s, self.p_a_pa, self.p_b_pa, self.spool_ma
        h2 = 0.5 * h_s
        a1, b1, c1, d1, e1 = f(th, w, pa, pb, x, i_ma, coulomb_n_m)
        a2, b2, c2, d2, e2 = f(
            th + h2 * a1, w + h2 * b1, pa + h2 * c1, pb + h2 * d1, x + h2 * e1, i_ma, coulomb_n_m
        )
        a3, b3, c3, d3, e3 = f(
            th + h2 * a2, w + h2 * b2, pa + h2 * c2, pb + h2 * d2, x + h2 * e2, i_ma, coulomb_n_m
        )
        a4, b4, c4, d4, e4 = f(
            th + h_s * a3,
            w + h_s * b3,
            pa + h_s * c3,
            pb + h_s * d3,
            x + h_s * e3,
            i_ma,
            coulomb_n_m,
        )
        h6 = h_s / 6.0
        th += h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        w += h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        pa += h6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
        pb += h6 * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
        x += h6 * (e1 + 2.0 * e2 + 2.0 * e3 + e4)
        p = self.params
        if th >= p.arc_max_rad and w >= 0.0:
            th = p.arc_max_rad
            if w > 0.0:
                self.stop_hits += 1
                self.impact_energy_j += 0.5 * p.inertia_kg_m2 * w * w
            w = 0.0
        elif th <= p.arc_min_rad and w <= 0.0:
            th = p.arc_min_rad
            if w < 0.0:
                self.stop_hits += 1
                self.impact_energy_j += 0.5 * p.inertia_kg_m2 * w * w
            w = 0.0
        ps = p.supply_pressure_pa
        if not (0.0 <= pa <= ps and 0.0 <= pb <= ps):
            self.clip_count += 1
            pa = min(max(pa, 0.0), ps)
            pb = min(max(pb, 0.0), ps)
        self.theta_rad, self.omega_rad_s, self.p_a_pa, self.p_b_pa, self.spool_ma = th, w, pa, pb, x


# ---------------------------------------------------------------------------------------------
# Steady state and small-signal linearisation (analysis; used by tests and the report)


@dataclass(frozen=True, slots=True)
class LinearModel:
    """Small-signal model ``dz/dt = A z + B di``, ``d omega = C z`` around an operating point.

    States z = (omega rad/s, pA Pa, pB Pa, x mA); input di in mA; output in deg/s.

    Attributes:
        a, b, c: the state-space matrices.
        operating_point: the steady state linearised about (theta is irrelevant).
        current_ma: operating-point current, mA.
    """

    a: npt.NDArray[np.float64]
    b: npt.NDArray[np.float64]
    c: npt.NDArray[np.float64]
    operating_point: SlewState
    current_ma: float

    @property
    def dc_gain_deg_s_per_ma(self) -> float:
        """Steady-state gain d omega / d i, deg/s per mA."""
        return float((-self.c @ np.linalg.solve(self.a, self.b))[0, 0])

    def dominant_mode(self) -> tuple[float, float]:
        """(natural frequency rad/s, damping ratio) of the lightly damped complex pole pair."""
        eig = np.linalg.eigvals(self.a)
        cplx = [e for e in eig if abs(e.imag) > 1e-9]
        if not cplx:
            slowest = sorted(eig, key=lambda e: abs(e))[:2]
            wn = float(math.sqrt(abs(slowest[0] * slowest[1])))
            return wn, float(-(slowest[0] + slowest[1]).real / (2.0 * wn))
        e = max(cplx, key=lambda v: v.imag)
        wn = float(abs(e))
        return wn, float(-e.real / wn)


def steady_state(p: SlewParams, current_ma: float, coulomb_n_m: float) -> SlewState:
    """Steady slewing state at constant current ``current_ma`` (mA) and cutting torque (N m).

    Solved with scipy's ``fsolve`` from the symmetric estimate; theta is set to 0 (the stops
    are ignored). Raises GatewayError if it does not converge.
    """
    from scipy.optimize import fsolve  # analysis only: keep the import out of the hot path

    f = make_derivative(replace(p, arc_min_rad=-math.inf, arc_max_rad=math.inf))
    x = max(-p.rated_current_ma, min(p.rated_current_ma, current_ma))
    ps = p.supply_pressure_pa
    k_on, _ = _edges(p, abs(x))
    w0 = math.copysign(k_on * math.sqrt(ps / 2.0) / p.displacement_m3_rad, x) if x else 0.0
    scale = np.array([max(abs(w0), 1e-6), ps, ps])

    def residual(z: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        w, pa, pb = z * scale
        _, dw, dpa, dpb, _ = f(0.0, w, pa, pb, x, x, coulomb_n_m)
        return np.array(
            [
                dw * p.inertia_kg_m2 / (p.displacement_m3_rad * ps),
                dpa * p.capacitance_m3_pa / (p.displacement_m3_rad * scale[0]),
                dpb * p.capacitance_m3_pa / (p.displacement_m3_rad * scale[0]),
            ]
        )

    z0 = np.array([w0, 0.5 * ps, 0.5 * ps]) / scale
    sol, _info, ier, msg = fsolve(residual, z0, full_output=True, xtol=1e-12)
    if ier != 1:
        raise GatewayError(f"steady state at {current_ma} mA not found: {msg}")
    w, pa, pb = (sol * scale).tolist()
    return SlewState(0.0, w, pa, pb, x)


def linearise(p: SlewParams, current_ma: float, coulomb_n_m: float) -> LinearModel:
    """Finite-difference linearisation of the full model at the steady state for ``current_ma``.

    Args:
        p: parameters.
        current_ma: operating-point current, mA.
        coulomb_n_m: cutting torque magnitude at the operating point, N m.
    """
    op = steady_state(p, current_ma, coulomb_n_m)
    f = make_derivative(replace(p, arc_min_rad=-math.inf, arc_max_rad=math.inf))
    z0 = np.array([op.omega_rad_s, op.p_a_pa, op.p_b_pa, op.spool_ma])
    steps = np.array(
        [
            max(abs(op.omega_rad_s), 1e-4) * 1e-4,
            p.supply_pressure_pa * 1e-6,
            p.supply_pressure_pa * 1e-6,
            1e-5,
        ]
    )

    def g(z: npt.NDArray[np.float64], i: float) -> npt.NDArray[np.float64]:
        _, dw, dpa, dpb, dx = f(
            0.0, float(z[0]), float(z[1]), float(z[2]), float(z[3]), i, coulomb_n_m
        )
        return np.array([dw, dpa, dpb, dx])

    a = np.zeros((4, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = steps[j]
        a[:, j] = (g(z0 + e, current_ma) - g(z0 - e, current_ma)) / (2.0 * steps[j])
    b = ((g(z0, current_ma + 1e-4) - g(z0, current_ma - 1e-4)) / 2e-4).reshape(4, 1)
    c = np.array([[1.0 / DEG, 0.0, 0.0, 0.0]])
    return LinearModel(a=a, b=b, c=c, operating_point=op, current_ma=current_ma)
