"""Conveyor belt: transport delay from the bucket wheel to the load cell plus spreading.

The material cut at time t reaches the load cell at t + delay (the true delay, which a fault may
change at run time; the buffer holds up to ``max_delay_s``). The belt's spreading of the
material is a first-order lag, discretised exactly for the fixed step.
"""

from __future__ import annotations

import math

from gateway.sim.config import BeltConfig


class Belt:
    """Delay line plus spreading lag, advanced one fixed physics step at a time.

    Args:
        cfg: the belt section.
        step_s: physics step, in s.
    """

    def __init__(self, cfg: BeltConfig, step_s: float) -> None:
        self.step_s = step_s
        self.max_delay_s = cfg.max_delay_s
        self._size = math.ceil(cfg.max_delay_s / step_s) + 2
        self._buf = [0.0] * self._size
        self._head = 0  # index of the newest sample
        self._delay_steps = 0.0
        self.delay_s = cfg.delay_s
        tau = cfg.spreading_time_constant_s
        self._alpha = 1.0 - math.exp(-step_s / tau) if tau > 0.0 else 1.0
        self.delayed_t_h = 0.0
        """Rate leaving the delay line (before spreading), t/h."""
        self.output_t_h = 0.0
        """Rate arriving at the load cell (after spreading), t/h."""

    @property
    def delay_s(self) -> float:
        """Transport delay, in s."""
        return self._delay_steps * self.step_s

    @delay_s.setter
    def delay_s(self, value: float) -> None:
        if not 0.0 <= value <= self.max_delay_s:
            raise ValueError(f"belt delay {value} s outside [0, {self.max_delay_s}] s")
        self._delay_steps = value / self.step_s

    def push(self, cut_rate_t_h: float) -> float:
        """Enter the rate cut during this step (t/h); return the rate at the load cell (t/h)."""
        size = self._size
        self._head = head = (self._head + 1) % size
        self._buf[head] = cut_rate_t_h
        n = int(self._delay_steps)
        frac = self._delay_steps - n
        newer = self._buf[(head - n) % size]
        if frac > 1e-12:
            older = self._buf[(head - n - 1) % size]
            newer = newer + frac * (older - newer)
        self.delayed_t_h = newer
        self.output_t_h += self._alpha * (newer - self.output_t_h)
        return self.output_t_h
