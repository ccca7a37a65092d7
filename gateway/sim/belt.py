"""Conveyor belt: transport from the bucket wheel to the load cell, at a varying speed.

The belt is ``length = delay_s x belt_speed_m_s`` long (``delay_s`` is the transport delay at
the nominal speed). Material cut at time t lands on the belt with a load (mass per metre) of
``q(t) / v(t)``; it reaches the scale when the belt has since travelled its length, and there
passes at the speed of that moment, so the rate at the scale is ``q(t_c) v(t) / v(t_c)`` with
``integral_{t_c}^{t} v dt = length``. At a constant speed this is ``q(t - delay_s)``.

The speed follows ``sim.belt.speed_profile`` (piecewise linear in time; steps) times a slow
sinusoidal drift (``speed_drift_rel``, ``speed_drift_period_s``). Positions are kept in units
of the nominal belt advance per physics step, so a constant nominal speed is exact in floating
point (integer positions). The buffer holds ``max_delay_s`` of steps (the config ensures the
slowest scheduled belt fits); the belt's spreading of the material is a first-order lag,
discretised exactly for the fixed step. A delay fault sets the length (``delay_s`` at the
nominal speed).
"""

from __future__ import annotations

import math

from gateway.sim.config import BeltConfig
from gateway.sim.pile import profile_factor


class Belt:
    """Distance-based transport plus spreading lag, advanced one fixed physics step at a time.

    Args:
        cfg: the belt section.
        step_s: physics step, in s.
    """

    def __init__(self, cfg: BeltConfig, step_s: float) -> None:
        self.step_s = step_s
        self.max_delay_s = cfg.max_delay_s
        self.nominal_speed_m_s = cfg.belt_speed_m_s
        self._profile = tuple(cfg.speed_profile)
        self._drift = cfg.speed_drift_rel
        self._drift_w = 2.0 * math.pi / cfg.speed_drift_period_s
        self._size = math.ceil(cfg.max_delay_s / step_s) + 2
        self._rate = [0.0] * self._size  # cut rate entered at each step, t/h
        self._speed = [1.0] * self._size  # speed factor at each step (of the nominal)
        self._pos = [float(i - self._size + 1) for i in range(self._size)]  # nominal steps
        self._count = self._size - 1  # absolute index of the newest sample
        self._read = 0  # absolute index j with pos[j] <= target < pos[j+1]
        self._length_steps = 0.0
        self._steps = 0
        self.delay_s = cfg.delay_s
        tau = cfg.spreading_time_constant_s
        self._alpha = 1.0 - math.exp(-step_s / tau) if tau > 0.0 else 1.0
        self.speed_factor = self.speed_factor_at(0.0)
        """Belt speed now, relative to the nominal speed."""
        self.delayed_t_h = 0.0
        """Rate arriving at the scale before spreading, t/h."""
        self.output_t_h = 0.0
        """Rate arriving at the load cell (after spreading), t/h."""

    @property
    def delay_s(self) -> float:
        """Transport delay at the nominal speed (the belt length / nominal speed), in s."""
        return self._length_steps * self.step_s

    @delay_s.setter
    def delay_s(self, value: float) -> None:
        if not 0.0 <= value <= self.max_delay_s:
            raise ValueError(f"belt delay {value} s outside [0, {self.max_delay_s}] s")
        self._length_steps = value / self.step_s

    @property
    def length_m(self) -> float:
        """Belt length from the bucket wheel to the scale, in m."""
        return self._length_steps * self.step_s * self.nominal_speed_m_s

    @property
    def speed_m_s(self) -> float:
        """Belt speed now, in m/s."""
        return self.speed_factor * self.nominal_speed_m_s

    def speed_factor_at(self, t_s: float) -> float:
        """Scheduled belt speed at ``t_s`` (s) relative to the nominal speed."""
        f = profile_factor(self._profile, t_s) if self._profile else 1.0
        if self._drift > 0.0:
            f *= 1.0 + self._drift * math.sin(self._drift_w * t_s)
        return f

    def push(self, cut_rate_t_h: float) -> float:
        """Enter the rate cut during this step (t/h); return the rate at the load cell (t/h)."""
        size = self._size
        self._steps += 1
        v = self.speed_factor = self.speed_factor_at(self._steps * self.step_s)
        prev = self._count % size
        self._count = c = self._count + 1
        i = c % size
        self._rate[i] = cut_rate_t_h
        self._speed[i] = v
        pos = self._pos
        pos[i] = now = pos[prev] + v
        target = now - self._length_steps
        oldest = c - size + 1
        j = min(max(self._read, oldest), c)
        while j < c and pos[(j + 1) % size] <= target:
            j += 1
        while j > oldest and pos[j % size] > target:
            j -= 1
        self._read = j
        a = j % size
        load_a = self._rate[a] / self._speed[a]
        if j < c and pos[a] <= target:
            b = (j + 1) % size
            span = pos[b] - pos[a]
            frac = (target - pos[a]) / span if span > 0.0 else 0.0
            load = load_a + frac * (self._rate[b] / self._speed[b] - load_a)
        else:  # the newest sample (no delay) or beyond the oldest (held)
            load = load_a
        self.delayed_t_h = out = load * v
        self.output_t_h += self._alpha * (out - self.output_t_h)
        return self.output_t_h
