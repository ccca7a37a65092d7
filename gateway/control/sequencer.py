"""Slew sequencer: owns the slew direction; decelerates, stops, holds and reverses at arc ends.

Units: angle in deg, speed in deg/s, current in mA, time in s.

The rate controller regulates the *magnitude* of the slew speed; the sequencer decides its sign
and caps it near the arc ends (the safety soft limits, which lie inside the hard stops):

``SLEW``
    Free slewing towards the end ``end = arc_max`` (direction +1) or ``arc_min`` (-1); no cap.
    When the distance to the end ``d = direction (end - theta)`` drops below ``decel_zone_deg``
    the phase becomes DECEL and the entry speed ``v0 = max(|omega|, reversal_speed)`` is kept.
``DECEL``
    The speed is capped by a constant-deceleration profile that reaches zero *at* the end,
    ``v_cap(d) = v0 sqrt(d / decel_zone_deg)``; the current cap is
    ``v_cap / dc_gain_deg_s_per_ma``. The profile brings the cap (not only the speed) to zero at
    the end, so a plant with more gain than the model also stops there. When the boom is slow
    (``|omega| <= reversal_speed`` while ``v_cap <= reversal_speed``: it has all but stopped
    at the end, e.g. in a valve dead band) or the end is reached (``d <= 0``), the phase
    becomes HOLD.
``HOLD``
    Zero current command (the controller freezes its integrator) and ``advance_request`` for
    the travel drive, for ``advance_pause_s``; then, once ``|omega| <= reversal_speed``, the
    direction flips and the phase returns to SLEW. A boom at or beyond the end it is heading
    for (``d <= 0``) is never driven further out: the sequencer holds, then reverses.

Pure: :meth:`Sequencer.step` ``(state, inputs) -> (state, outputs)``, no clock (time is counted
in ticks of ``period_s``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

from gateway.errors import ControlError

if TYPE_CHECKING:
    from gateway.config import GatewayConfig


class Phase(Enum):
    """Phase of the slew pass."""

    SLEW = "slew"
    DECEL = "decel"
    HOLD = "hold"


@dataclass(frozen=True)
class SequencerParams:
    """Parameters.

    Args:
        arc_min_deg, arc_max_deg: arc ends (the soft limits), deg.
        decel_zone_deg: length of the deceleration zone before each end, deg.
        reversal_speed_deg_s: speed magnitude below which the boom counts as stopped, deg/s.
        advance_pause_s: hold at each reversal while the travel drive advances, s.
        dc_gain_deg_s_per_ma: static gain of the boom model, deg/s per mA (speed cap ->
            current cap).
        period_s: loop period, s.
    """

    arc_min_deg: float
    arc_max_deg: float
    decel_zone_deg: float
    reversal_speed_deg_s: float
    advance_pause_s: float
    dc_gain_deg_s_per_ma: float
    period_s: float

    def __post_init__(self) -> None:
        problems = []
        if not self.arc_max_deg > self.arc_min_deg:
            problems.append("arc_max_deg must be > arc_min_deg")
        if not 0 < self.decel_zone_deg < (self.arc_max_deg - self.arc_min_deg) / 2:
            problems.append("decel_zone_deg must be > 0 and < half the arc")
        if not self.reversal_speed_deg_s >= 0:
            problems.append("reversal_speed_deg_s must be >= 0")
        if not self.advance_pause_s >= 0:
            problems.append("advance_pause_s must be >= 0")
        if not (self.dc_gain_deg_s_per_ma > 0 and math.isfinite(self.dc_gain_deg_s_per_ma)):
            problems.append("dc_gain_deg_s_per_ma must be finite and > 0")
        if not self.period_s > 0:
            problems.append("period_s must be > 0")
        if problems:
            raise ControlError("; ".join(problems))

    @staticmethod
    def from_config(cfg: GatewayConfig) -> SequencerParams:
        """Arc ends from ``cfg.safety`` soft limits, the rest from ``cfg.controller.sequencer``,
        the model gain from ``cfg.plant.arx`` and the period from ``cfg.loop``."""
        from gateway.control.model import NominalModel

        s = cfg.controller.sequencer
        return SequencerParams(
            arc_min_deg=float(cfg.safety.soft_limit_min_deg),
            arc_max_deg=float(cfg.safety.soft_limit_max_deg),
            decel_zone_deg=float(s.decel_zone_deg),
            reversal_speed_deg_s=float(s.reversal_speed_deg_s),
            advance_pause_s=float(s.advance_pause_s),
            dc_gain_deg_s_per_ma=NominalModel.from_config(cfg).dc_gain_deg_s_per_ma(),
            period_s=1.0 / float(cfg.loop.rate_hz),
        )

    @property
    def pause_ticks(self) -> int:
        """Advance pause in whole ticks (rounded up)."""
        return math.ceil(self.advance_pause_s / self.period_s - 1e-9)


@dataclass(frozen=True)
class SequencerState:
    """``direction`` +1/-1 (sign of the slew), ``phase``, ``entry_speed_deg_s`` (v0 of the
    deceleration profile, deg/s) and ``hold_ticks`` (ticks spent in HOLD)."""

    direction: int
    phase: Phase
    entry_speed_deg_s: float
    hold_ticks: int


@dataclass(frozen=True)
class SequencerInputs:
    """Measured slew ``angle_deg`` (deg) and ``speed_deg_s`` (signed, deg/s)."""

    angle_deg: float
    speed_deg_s: float


@dataclass(frozen=True)
class SequencerOutputs:
    """``direction`` (+1/-1) to apply to the current magnitude; ``hold`` (command 0, freeze
    integrator); ``advance_request`` (travel drive may advance); ``speed_cap_deg_s`` (deg/s)
    and ``current_cap_ma`` (mA), ``inf`` when uncapped; ``phase``; ``distance_deg`` to the end
    in the direction of travel (deg)."""

    direction: int
    hold: bool
    advance_request: bool
    speed_cap_deg_s: float
    current_cap_ma: float
    phase: Phase
    distance_deg: float


@dataclass(frozen=True)
class Sequencer:
    """The slew sequencer; pure ``step(state, inputs) -> (state, outputs)``."""

    params: SequencerParams

    def initial_state(self, angle_deg: float, direction: int | None = None) -> SequencerState:
        """Start slewing towards the farther end (or ``direction``, +1/-1)."""
        p = self.params
        if direction is None:
            direction = 1 if (p.arc_max_deg - angle_deg) >= (angle_deg - p.arc_min_deg) else -1
        if direction not in (1, -1):
            raise ControlError("direction must be +1 or -1")
        return SequencerState(
            direction=direction, phase=Phase.SLEW, entry_speed_deg_s=0.0, hold_ticks=0
        )

    def _distance(self, direction: int, angle_deg: float) -> float:
        p = self.params
        end = p.arc_max_deg if direction > 0 else p.arc_min_deg
        return direction * (end - angle_deg)

    def step(
        self, state: SequencerState, inputs: SequencerInputs
    ) -> tuple[SequencerState, SequencerOutputs]:
        """One tick."""
        p = self.params
        direction, phase = state.direction, state.phase
        v0, hold_ticks = state.entry_speed_deg_s, state.hold_ticks
        speed = abs(inputs.speed_deg_s)
        d = self._distance(direction, inputs.angle_deg)

        if phase is Phase.HOLD:
            hold_ticks += 1
            if hold_ticks >= p.pause_ticks and speed <= p.reversal_speed_deg_s:
                direction = -direction
                phase, hold_ticks = Phase.SLEW, 0
                d = self._distance(direction, inputs.angle_deg)
        if phase is Phase.SLEW and d < p.decel_zone_deg:
            phase, v0 = Phase.DECEL, max(speed, p.reversal_speed_deg_s)
        cap = math.inf
        if phase is Phase.DECEL:
            cap = v0 * math.sqrt(max(0.0, d) / p.decel_zone_deg)
            slow = speed <= p.reversal_speed_deg_s and cap <= p.reversal_speed_deg_s
            if d <= 0.0 or slow:
                phase, hold_ticks = Phase.HOLD, 0
        if phase is Phase.HOLD:
            cap = 0.0

        hold = phase is Phase.HOLD
        new_state = SequencerState(
            direction=direction, phase=phase, entry_speed_deg_s=v0, hold_ticks=hold_ticks
        )
        out = SequencerOutputs(
            direction=direction,
            hold=hold,
            advance_request=hold,
            speed_cap_deg_s=cap,
            current_cap_ma=cap / p.dc_gain_deg_s_per_ma,
            phase=phase,
            distance_deg=d,
        )
        return new_state, out


__all__ = [
    "Phase",
    "Sequencer",
    "SequencerInputs",
    "SequencerOutputs",
    "SequencerParams",
    "SequencerState",
]
