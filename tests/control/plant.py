"""A simple linear reclaimer plant for the control tests (not the nonlinear simulator).

Signed valve current i (mA) -> boom speed omega (deg/s) through a discrete state space at the
test's loop period, slew angle theta (deg) integrated from omega, reclaiming rate
q = k(theta) |omega| (t/h) through a transport delay of whole + fractional ticks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from gateway.control.model import (
    DelayLineState,
    DelaySpec,
    DiscreteBoomModel,
    NominalModel,
    delay_line_init,
    delay_line_step,
)


@dataclass
class LinearPlant:
    """Mutable test plant; ``gain`` scales the boom model (1.0 = the nominal model);
    ``fixed_angle`` keeps theta constant (a plant linearised at one angle)."""

    boom: DiscreteBoomModel
    nominal: NominalModel
    delay: DelaySpec
    gain: float = 1.0
    angle_deg: float = 0.0
    fixed_angle: bool = False
    x: tuple[float, ...] = field(default=())
    line: DelayLineState | None = None

    def __post_init__(self) -> None:
        if not self.x:
            self.x = (0.0,) * self.boom.order
        if self.line is None:
            self.line = delay_line_init(self.delay, 0.0)

    @property
    def speed_deg_s(self) -> float:
        """Present slew speed, deg/s (depends on currents up to the previous tick)."""
        return self.gain * self.boom.output(self.x)

    def undelayed_rate_t_h(self) -> float:
        """Rate being cut now, t/h."""
        return self.nominal.output_gain(self.angle_deg) * abs(self.speed_deg_s)

    def measure(self) -> tuple[float, float, float]:
        """(measured rate t/h, angle deg, speed deg/s) at the present tick; advances the
        delay line by one tick (call exactly once per tick, before :meth:`apply`)."""
        assert self.line is not None
        self.line, q = delay_line_step(self.delay, self.line, self.undelayed_rate_t_h())
        return q, self.angle_deg, self.speed_deg_s

    def apply(self, current_ma: float) -> None:
        """Apply a signed current (mA) for one period."""
        if not self.fixed_angle:
            self.angle_deg += self.speed_deg_s * self.boom.period_s
        self.x = self.boom.advance(self.x, current_ma)


def boom_from_tf(num: list[float], den: list[float], period_s: float) -> DiscreteBoomModel:
    """A discrete boom model from ``num/den`` in descending powers of z (deg/s per mA)."""
    import control
    import numpy as np

    sd = control.ss(control.tf(num, den, period_s))
    a = np.asarray(sd.A, dtype=float)
    return DiscreteBoomModel(
        period_s=period_s,
        A=tuple(tuple(float(v) for v in row) for row in a),
        B=tuple(float(v) for v in np.asarray(sd.B, dtype=float).reshape(-1)),
        C=tuple(float(v) for v in np.asarray(sd.C, dtype=float).reshape(-1)),
        D=float(np.asarray(sd.D, dtype=float).reshape(-1)[0]),
    )
