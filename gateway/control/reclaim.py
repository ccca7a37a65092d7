"""The reclaim-rate controller the daemon runs: sequencer (direction) + Smith predictor (magnitude).

One pure ``step(state, inputs) -> (state, outputs)`` per tick, in three modes:

- **AUTO**: entered from rest, the boom first heads for the nearer arc end (finishing the
  cut there); entered while moving, it keeps its direction. Then the sequencer gives the
  slew direction, a current cap near the arc ends and the hold at reversals; the Smith
  predictor regulates the current magnitude towards the rate set-point; the command is
  ``direction * magnitude``. Leaving a hold, the integrator (which kept the current the rate
  needs) is suspended until the model's boom speed has settled on the applied current
  (conditional integration), so the re-acceleration is not integrated into an overshoot.
- **MANUAL**: the PLC's signed manual current, limited to the current limit; the predictor's
  model and PID track it (bumpless return to AUTO), and the sequencer follows the direction of
  motion so AUTO resumes towards the arc end the boom is heading for.
- **SAFE** (any state that does not command): zero current; model and PID track zero, so the
  prediction stays consistent with the stopped boom and nothing winds up.

Units: current in mA, rates in t/h, angles in deg, speeds in deg/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum
from typing import TYPE_CHECKING

from gateway.control.sequencer import (
    Phase,
    Sequencer,
    SequencerInputs,
    SequencerParams,
    SequencerState,
)
from gateway.control.smith import SmithInputs, SmithOutputs, SmithParams, SmithPredictor, SmithState

if TYPE_CHECKING:
    from gateway.config import GatewayConfig


class Mode(Enum):
    """What the controller does this tick (chosen by safety)."""

    AUTO = "auto"
    MANUAL = "manual"
    SAFE = "safe"


@dataclass(frozen=True)
class ReclaimParams:
    """The Smith predictor and the sequencer at the loop period."""

    smith: SmithParams
    sequencer: SequencerParams

    @staticmethod
    def from_config(cfg: GatewayConfig) -> ReclaimParams:
        """Parameters from the whole config."""
        return ReclaimParams(
            smith=SmithParams.from_config(cfg), sequencer=SequencerParams.from_config(cfg)
        )


@dataclass(frozen=True)
class ReclaimState:
    """Smith-predictor and sequencer state, the previous mode, and the restart after a hold
    (``restart_ticks`` > 0: ticks left with the integrator suspended)."""

    smith: SmithState
    sequencer: SequencerState
    mode: Mode
    restart_ticks: int = 0


#: Longest integrator suspension after a hold, s (the boom model settles in ~0.3 s).
RESTART_MAX_S = 2.0
#: The restart ends once the model speed is within this fraction of its steady state.
RESTART_SETTLED = 0.05


@dataclass(frozen=True)
class ReclaimInputs:
    """One tick's inputs.

    Args:
        mode: AUTO, MANUAL or SAFE.
        setpoint_t_h: rate set-point, t/h.
        measured_rate_t_h: load-cell rate (transport-delayed), t/h.
        angle_deg: measured slew angle, deg.
        speed_deg_s: measured slew speed (signed), deg/s.
        manual_current_ma: signed manual current, mA (MANUAL only).
        belt_speed_m_s: belt speed reported by the belt scale, m/s; None if missing, stale
            or invalid (the predictor's distance-based delay line falls back).
        belt_load_kg_m: belt load in the same frame, kg/m (None if missing).
        conservative: the supervisor's fallback action (time-based line, conservative gains).
    """

    mode: Mode
    setpoint_t_h: float
    measured_rate_t_h: float
    angle_deg: float
    speed_deg_s: float
    manual_current_ma: float = 0.0
    belt_speed_m_s: float | None = None
    belt_load_kg_m: float | None = None
    conservative: bool = False


@dataclass(frozen=True)
class ReclaimOutputs:
    """One tick's outputs: the signed ``current_ma`` to command (mA), the sequencer
    ``phase`` and ``direction``, whether the travel drive may advance, and the predictor's
    outputs (predicted undelayed/delayed rates in t/h)."""

    current_ma: float
    direction: int
    phase: Phase
    advance_request: bool
    smith: SmithOutputs


@dataclass(frozen=True, eq=False)
class ReclaimController:
    """Sequencer + Smith predictor; pure ``step(state, inputs) -> (state, outputs)``."""

    params: ReclaimParams

    @property
    def smith(self) -> SmithPredictor:
        """The Smith predictor."""
        return SmithPredictor(self.params.smith)

    @property
    def sequencer(self) -> Sequencer:
        """The sequencer."""
        return Sequencer(self.params.sequencer)

    def initial_state(self, angle_deg: float = 0.0) -> ReclaimState:
        """At rest at ``angle_deg`` (deg), heading for the farther arc end."""
        return ReclaimState(
            smith=self.smith.initial_state(current_ma=0.0, angle_deg=angle_deg),
            sequencer=self.sequencer.initial_state(angle_deg),
            mode=Mode.SAFE,
        )

    def step(self, state: ReclaimState, inp: ReclaimInputs) -> tuple[ReclaimState, ReclaimOutputs]:
        """One tick (see the module docstring)."""
        seq_state = state.sequencer
        limit = self.params.smith.pid.current_limit_ma
        restart = state.restart_ticks
        if inp.mode is Mode.AUTO:
            if state.mode is not Mode.AUTO:
                # Resume towards the end the boom is moving to; from rest, finish the cut
                # towards the nearer end (the sequencer reverses there).
                sp = self.params.sequencer
                moving = abs(inp.speed_deg_s) > sp.reversal_speed_deg_s
                if moving:
                    direction = 1 if inp.speed_deg_s > 0 else -1
                else:
                    nearer_high = sp.arc_max_deg - inp.angle_deg <= inp.angle_deg - sp.arc_min_deg
                    direction = 1 if nearer_high else -1
                seq_state = self.sequencer.initial_state(inp.angle_deg, direction)
            was_holding = seq_state.phase is Phase.HOLD and state.mode is Mode.AUTO
            seq_state, seq = self.sequencer.step(
                seq_state, SequencerInputs(inp.angle_deg, inp.speed_deg_s)
            )
            if was_holding and not seq.hold:
                # Leaving the hold: the integrator kept the current the rate needs; while the
                # boom accelerates again, integrating the transient error would overshoot.
                restart = round(RESTART_MAX_S / self.params.smith.pid.period_s)
            smith_state, sm = self.smith.step(
                state.smith,
                SmithInputs(
                    setpoint_t_h=inp.setpoint_t_h,
                    measured_rate_t_h=inp.measured_rate_t_h,
                    angle_deg=inp.angle_deg,
                    auto=True,
                    current_cap_ma=seq.current_cap_ma,
                    hold=seq.hold,
                    integrate=restart == 0,
                    belt_speed_m_s=inp.belt_speed_m_s,
                    belt_load_kg_m=inp.belt_load_kg_m,
                    conservative=inp.conservative,
                    free_slew=seq.phase is Phase.SLEW and restart == 0,
                ),
            )
            if restart > 0:
                settled = self.params.smith.boom.dc_gain() * sm.current_ma
                near = abs(sm.model_speed_deg_s - settled) <= RESTART_SETTLED * abs(settled)
                restart = 0 if (near and sm.current_ma > 0.0) else restart - 1
            current = seq.direction * sm.current_ma
            out = ReclaimOutputs(current, seq.direction, seq.phase, seq.advance_request, sm)
        else:
            manual = 0.0
            if inp.mode is Mode.MANUAL and math.isfinite(inp.manual_current_ma):
                manual = max(-limit, min(limit, inp.manual_current_ma))
            prior = state.smith
            if inp.mode is Mode.SAFE:
                # Safety dropped the current at once (no slew limit): so does the model.
                prior = replace(prior, pid=replace(prior.pid, current_ma=0.0))
            smith_state, sm = self.smith.step(
                prior,
                SmithInputs(
                    setpoint_t_h=inp.setpoint_t_h,
                    measured_rate_t_h=inp.measured_rate_t_h,
                    angle_deg=inp.angle_deg,
                    auto=False,
                    manual_current_ma=abs(manual),
                    belt_speed_m_s=inp.belt_speed_m_s,
                    belt_load_kg_m=inp.belt_load_kg_m,
                    conservative=inp.conservative,
                ),
            )
            direction = seq_state.direction if manual == 0.0 else (1 if manual > 0 else -1)
            current = direction * sm.current_ma if inp.mode is Mode.MANUAL else 0.0
            out = ReclaimOutputs(current, direction, seq_state.phase, False, sm)
            restart = 0
        return ReclaimState(smith_state, seq_state, inp.mode, restart), out
