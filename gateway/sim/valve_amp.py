"""Servo-valve current amplifier: enable/fault state machine, watchdog, current loop.

States and transitions (one command frame = ``enable``, ``fault_reset``, ``current_ma``):

* DISABLED -> ENABLED on a frame with Enable set (and FaultReset clear).
* ENABLED -> DISABLED on a frame with Enable clear, or when no frame arrived for
  ``watchdog_timeout_s`` (the watchdog; it latches FAULT instead when
  ``watchdog_latches_fault``).
* any -> FAULT on an injected amplifier fault; FAULT -> DISABLED on a frame with FaultReset
  set. The Enable bit of that frame is ignored: a later frame must enable.

When ENABLED the coil current follows the set-point (clipped to +-``current_limit_ma``)
through the current loop's first-order lag; otherwise it returns to null (0 mA) through the
same lag. Ready = not FAULT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from gateway.sim.config import ValveAmpConfig


class AmpState(Enum):
    """Amplifier state."""

    DISABLED = "disabled"
    ENABLED = "enabled"
    FAULT = "fault"


@dataclass(frozen=True, slots=True)
class AmpStatus:
    """The amplifier's status word and measured current.

    Attributes:
        timestamp_s: simulated time, s.
        ready: powered and without fault.
        enabled: output enabled and following the set-point.
        fault: a fault is latched.
        current_ma: actual coil current, mA.
    """

    timestamp_s: float
    ready: bool
    enabled: bool
    fault: bool
    current_ma: float


class ValveAmp:
    """The amplifier, advanced one fixed physics step at a time.

    Args:
        cfg: the amplifier section.
        step_s: physics step, s.
    """

    def __init__(self, cfg: ValveAmpConfig, step_s: float) -> None:
        self.cfg = cfg
        tau = cfg.current_loop_time_constant_s
        self._alpha = 1.0 - math.exp(-step_s / tau) if tau > 0.0 else 1.0
        self.state = AmpState.DISABLED
        self.setpoint_ma = 0.0
        """Last commanded set-point (clipped), mA."""
        self.current_ma = 0.0
        """Actual coil current, mA."""
        self.last_command_s = -math.inf
        """Simulated time of the last command frame, s."""
        self.watchdog_trips = 0
        self.commands = 0
        self.fault_reason = ""

    def command(self, t_s: float, enable: bool, fault_reset: bool, current_ma: float) -> None:
        """Handle a command frame received at simulated time ``t_s`` (s); current in mA."""
        self.commands += 1
        self.last_command_s = t_s
        lim = self.cfg.current_limit_ma
        self.setpoint_ma = min(max(current_ma, -lim), lim)
        if self.state is AmpState.FAULT:
            if fault_reset:
                self.state = AmpState.DISABLED
                self.fault_reason = ""
            return
        if enable and not fault_reset:
            self.state = AmpState.ENABLED
        elif not enable:
            self.state = AmpState.DISABLED

    def inject_fault(self, reason: str) -> None:
        """Latch a fault (coil open, overtemperature, ...): null current until reset."""
        self.state = AmpState.FAULT
        self.fault_reason = reason

    def update(self, t_s: float) -> float:
        """Advance one physics step ending at ``t_s`` (s); return the coil current (mA)."""
        if (
            self.state is AmpState.ENABLED
            and t_s - self.last_command_s > self.cfg.watchdog_timeout_s
        ):
            self.watchdog_trips += 1
            if self.cfg.watchdog_latches_fault:
                self.inject_fault("watchdog")
            else:
                self.state = AmpState.DISABLED
        target = self.setpoint_ma if self.state is AmpState.ENABLED else 0.0
        self.current_ma += self._alpha * (target - self.current_ma)
        return self.current_ma

    def status(self, t_s: float) -> AmpStatus:
        """The status at simulated time ``t_s`` (s)."""
        fault = self.state is AmpState.FAULT
        return AmpStatus(
            timestamp_s=t_s,
            ready=not fault,
            enabled=self.state is AmpState.ENABLED,
            fault=fault,
            current_ma=self.current_ma,
        )
