"""The stockpile and the reclaiming rate (paper Eqs 8-10, with the boom-length factor).

The bucket wheel at the tip of a boom of length L slewing at omega (rad/s) sweeps the arc at
L |omega| m/s and, after the travel drive advanced by d1, cuts a crescent of width delta(theta)
(Eq 8) and height h', so the mass flow is (Eq 10 with the L the printed equation drops)::

    q = rho * h' * L * |omega| * delta(theta)        [t/s]  (x 3600 -> t/h)
    delta(theta) = (L + d1 cos theta) - sqrt(L^2 - d1^2 sin^2 theta)          [m]

Material is cut only while the boom moves in the direction of the current pass; at each slew
reversal the travel drive advances by d1 (the PLC does this on a real machine; here it is
instantaneous) and a fresh slice is available. Density and bench height vary along the pile
(piecewise-linear profiles along the travel plus a seeded smooth random field over travel and
arc). The slewing resistance of the wheel in the pile is a Coulomb-like torque
``k_c * h' * delta * L`` (N m) opposing the motion.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from gateway.sim.config import GeometryConfig, PileConfig

T_S_TO_T_H = 3600.0
"""Conversion from t/s to t/h."""


def delta_m(theta_rad: float, boom_length_m: float, advance_m: float) -> float:
    """Width of the cut crescent delta(theta) of Eq 8, in m (theta in rad, L and d1 in m)."""
    s = advance_m * math.sin(theta_rad)
    return (boom_length_m + advance_m * math.cos(theta_rad)) - math.sqrt(
        boom_length_m * boom_length_m - s * s
    )


def reclaim_rate_t_h(
    density_t_m3: float,
    bench_height_m: float,
    boom_length_m: float,
    omega_rad_s: float,
    delta: float,
) -> float:
    """q = rho * h' * L * |omega| * delta, converted to t/h (rho t/m^3, h' m, L m, omega rad/s,
    delta m)."""
    return density_t_m3 * bench_height_m * boom_length_m * abs(omega_rad_s) * delta * T_S_TO_T_H


class RandomField:
    """A seeded smooth random field of zero mean and unit variance over (travel, arc length).

    Random Fourier features: ``f(x, s) = sqrt(2/N) sum_j cos(kx_j x + ks_j s + phi_j)`` with
    ``kx ~ N(0, 1/lx^2)``, ``ks ~ N(0, 1/ls^2)``, ``phi ~ U(0, 2 pi)``, whose covariance is
    ``exp(-(dx^2/lx^2 + ds^2/ls^2)/2)``.

    Args:
        rng: the generator the modes are drawn from.
        modes: number of modes N.
        corr_travel_m: correlation length lx along the travel, in m.
        corr_arc_m: correlation length ls along the arc, in m.
    """

    def __init__(
        self, rng: np.random.Generator, modes: int, corr_travel_m: float, corr_arc_m: float
    ) -> None:
        self._kx = [float(v) for v in rng.normal(0.0, 1.0 / corr_travel_m, modes)]
        self._ks = [float(v) for v in rng.normal(0.0, 1.0 / corr_arc_m, modes)]
        self._phi = [float(v) for v in rng.uniform(0.0, 2.0 * math.pi, modes)]
        self._amp = math.sqrt(2.0 / modes)

    def __call__(self, travel_m: float, arc_m: float) -> float:
        """Value of the field at travel position ``travel_m`` and arc length ``arc_m`` (m)."""
        cos = math.cos
        total = 0.0
        for kx, ks, phi in zip(self._kx, self._ks, self._phi, strict=True):
            total += cos(kx * travel_m + ks * arc_m + phi)
        return self._amp * total


def profile_factor(points: Sequence[tuple[float, float]], travel_m: float) -> float:
    """Piecewise-linear profile through (travel m, factor) points; 1 if empty, held at ends."""
    if not points:
        return 1.0
    if travel_m <= points[0][0]:
        return points[0][1]
    for (x0, f0), (x1, f1) in itertools.pairwise(points):
        if travel_m <= x1:
            return f0 + (f1 - f0) * (travel_m - x0) / (x1 - x0)
    return points[-1][1]


class Pile:
    """Density, bench height and cutting resistance along the pile.

    Args:
        cfg: the pile section.
        geometry: the machine geometry (boom length, advance).
        rng: generator for the random fields (drawn once, at construction).
    """

    def __init__(self, cfg: PileConfig, geometry: GeometryConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.boom_length_m = geometry.boom_length_m
        self.advance_m = geometry.advance_m
        self._density_field = RandomField(
            rng, cfg.random_modes, cfg.correlation_travel_m, cfg.correlation_arc_m
        )
        self._height_field = RandomField(
            rng, cfg.random_modes, cfg.correlation_travel_m, cfg.correlation_arc_m
        )
        self.density_factor = 1.0
        """Extra multiplicative density factor (density-step faults), dimensionless."""

    def density_t_m3(self, travel_m: float, theta_rad: float) -> float:
        """Bulk density at travel position ``travel_m`` (m) and slew angle ``theta_rad``, t/m^3."""
        c = self.cfg
        rel = 1.0 + c.density_variation_rel * self._density_field(
            travel_m, self.boom_length_m * theta_rad
        )
        return (
            c.density_t_m3
            * profile_factor(c.density_profile, travel_m)
            * max(rel, 0.05)
            * self.density_factor
        )

    def bench_height_m(self, travel_m: float, theta_rad: float) -> float:
        """Bench height h' at travel position ``travel_m`` (m) and slew angle (rad), in m."""
        c = self.cfg
        rel = 1.0 + c.bench_height_variation_rel * self._height_field(
            travel_m, self.boom_length_m * theta_rad
        )
        return c.bench_height_m * profile_factor(c.bench_height_profile, travel_m) * max(rel, 0.05)

    def delta_m(self, theta_rad: float) -> float:
        """delta(theta) of Eq 8 for this machine, in m."""
        return delta_m(theta_rad, self.boom_length_m, self.advance_m)

    def cutting_torque_n_m(self, bench_height_m: float, delta: float) -> float:
        """Magnitude of the Coulomb-like slewing resistance k_c h' delta L, in N m."""
        return self.cfg.cutting_resistance_pa * bench_height_m * delta * self.boom_length_m


class TravelDrive:
    """Slew-pass bookkeeping: pass direction, reversals and the travel position.

    The first motion faster than ``reversal_speed`` sets the pass direction (the first slice is
    assumed ready); a motion that fast against the pass direction is a reversal, after which the
    travel advances by d1 and the new pass starts.

    Args:
        geometry: the machine geometry (advance d1, initial travel, reversal speed).
    """

    def __init__(self, geometry: GeometryConfig) -> None:
        self.advance_m = geometry.advance_m
        self.travel_m = geometry.initial_travel_m
        self.direction = 0
        """Direction of the current pass: +1, -1, or 0 before the first motion."""
        self.reversals = 0
        self._threshold_rad_s = geometry.reversal_speed_deg_s * math.pi / 180.0

    def update(self, omega_rad_s: float) -> bool:
        """Account for the slew speed ``omega_rad_s`` (rad/s); True if the travel advanced."""
        if self.direction == 0:
            if abs(omega_rad_s) > self._threshold_rad_s:
                self.direction = 1 if omega_rad_s > 0.0 else -1
            return False
        if omega_rad_s * self.direction < -self._threshold_rad_s:
            self.direction = -self.direction
            self.reversals += 1
            self.travel_m += self.advance_m
            return True
        return False

    def cutting_speed_rad_s(self, omega_rad_s: float) -> float:
        """Speed along the pass direction that cuts fresh material, rad/s (>= 0)."""
        return max(omega_rad_s * self.direction, 0.0)
