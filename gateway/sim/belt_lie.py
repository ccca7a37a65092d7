"""A lying belt scale: the load-cell frame's belt speed rewritten on the bus, in co-simulation.

The true belt keeps its speed (the simulator's); from ``start_s`` every LOADCELL_TPDO1 frame
the gateway receives carries ``speed`` instead of the measured one (and, with
``consistent_load``, a belt load rewritten to match ``rate / (3.6 speed)``, the stronger attack
that the frame check cannot see). :func:`run_lie` runs the gateway against the simulated
reclaimer with a lie and reports what control did; :func:`lie_metrics` compares it with a run
without one. Used by ``tests/test_belt_speed_lies.py`` and ``bench/reliability.py``.

Units: time in s (simulated), speed in m/s, rates in t/h, current in mA.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import can

from drivers.loadcell import LoadCellReading
from drivers.plc import PlcMode
from gateway.cosim import CoSim, cosim
from gateway.daemon import TickReport
from gateway.safety import Alarm, SafetyEvent, State
from gateway.sim.composed import SimGatewayConfig, load_sim_config, parse_sim_config

T_STOP_S, T_AUTO_S = 1.0, 2.0
"""The operator's STOP then AUTO (the gateway reclaims from T_AUTO_S), s."""
LIE_START_S = 30.0
"""When the lies begin: the rate has been at the set-point for several seconds, s."""


@dataclass(frozen=True)
class BeltSpeedLie:
    """A rewritten belt speed.

    Attributes:
        name: a label.
        speed: reported speed (m/s) from the time since ``start_s`` (s) and the true speed
            (m/s).
        start_s: when the rewriting begins, s.
        consistent_load: also rewrite the belt load to ``rate / (3.6 speed)``.
    """

    name: str
    speed: Callable[[float, float], float]
    start_s: float = LIE_START_S
    consistent_load: bool = False


def step_lie(name: str, speed_m_s: float, **kw: Any) -> BeltSpeedLie:
    """The reported speed steps to ``speed_m_s`` (m/s) and stays there."""
    return BeltSpeedLie(name, lambda dt, v: speed_m_s, **kw)


def drift_lie(name: str, to_m_s: float, over_s: float, **kw: Any) -> BeltSpeedLie:
    """The reported speed drifts linearly from the true one to ``to_m_s`` (m/s) over
    ``over_s`` (s), then stays."""
    return BeltSpeedLie(
        name, lambda dt, v: v + (to_m_s - v) * min(max(dt, 0.0) / over_s, 1.0), **kw
    )


def lie_cfg(changes: dict[str, Any] | None = None) -> SimGatewayConfig:
    """The shipped config (panel in STOP, no recording, boom at 0 deg so no arc end within a
    run, set-point ramp 200 t/h/s) plus dotted-path ``changes``."""
    shipped = load_sim_config()
    data = copy.deepcopy(shipped.model_dump(mode="json"))
    data["sim"]["panel"]["mode"] = "stop"
    data["recording"]["enabled"] = False
    data["controller"]["setpoint_ramp_t_h_s"] = 200.0
    data["sim"]["geometry"]["initial_angle_deg"] = 0.0
    for path, value in (changes or {}).items():
        node = data
        *parents, leaf = path.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = value
    return parse_sim_config(data, base_dir=shipped.base_dir)


def install(cs: CoSim, lie: BeltSpeedLie) -> None:
    """Rewrite the simulated load cell's frames from ``lie.start_s``."""
    (stream,) = [st for st in cs.devices._streams if st.name == "loadcell"]
    make = stream.make
    codec = cs.gateway.codecs.loadcell

    def rewritten(t: float) -> list[can.Message]:
        frames: list[can.Message] = make(t)
        if t < lie.start_s or not frames:
            return frames
        real = codec.decode(frames[0])
        if not isinstance(real, LoadCellReading):
            return frames
        v = lie.speed(t - lie.start_s, real.belt_speed_m_s)
        load = real.belt_load_kg_m
        if lie.consistent_load and v > 0.0:
            load = min(max(real.mass_flow_t_h / (3.6 * v), 0.0), 6000.0)
        return [codec.encode(replace(real, belt_speed_m_s=v, belt_load_kg_m=load))]

    stream.make = rewritten


@dataclass
class LieRun:
    """What a run produced."""

    lie: BeltSpeedLie | None
    reports: list[TickReport] = field(default_factory=list)
    events: list[SafetyEvent] = field(default_factory=list)

    def first_response_s(self, after_s: float) -> tuple[float | None, str]:
        """Simulated time of the first fallback (alarm bit 10, or the supervisor's fallback
        action) or trip at or after ``after_s`` (s), and what it was."""
        for e in self.events:
            if e.time_s < after_s - 1e-9:
                continue
            if e.kind == "trip":
                return e.time_s, f"trip {e.code.name}"
            if e.kind == "alarm" and e.alarm == Alarm.BELT_SPEED_FALLBACK:
                return e.time_s, "BELT_SPEED_FALLBACK: " + e.detail
            if e.kind == "alarm" and "action:" in e.detail:
                return e.time_s, f"supervisor fallback ({e.alarm.name})"
        return None, ""


def run_lie(
    lie: BeltSpeedLie | None,
    end_s: float,
    changes: dict[str, Any] | None = None,
    actions: tuple[tuple[float, Callable[[CoSim], None]], ...] = (),
) -> LieRun:
    """Run the gateway against the plant (AUTO from ``T_AUTO_S``) to ``end_s`` (s) with
    ``lie`` (None: an honest scale) and timed ``actions``."""
    run = LieRun(lie)
    with cosim(lie_cfg(changes), on_tick=run.reports.append, on_event=run.events.append) as cs:
        if lie is not None:
            install(cs, lie)
        cs.clock.at(T_STOP_S, lambda: cs.panel.set_mode(PlcMode.STOP))
        cs.clock.at(T_AUTO_S, lambda: cs.panel.set_mode(PlcMode.AUTO))
        for t, act in actions:
            cs.clock.at(t, lambda act=act: act(cs))  # type: ignore[misc]
        cs.run_for(end_s - cs.clock.now_ns() * 1e-9)
    return run


def window(run: LieRun, from_s: float, to_s: float = math.inf) -> dict[str, float]:
    """Mean |set-point - measured| and the measured rate's peak-to-peak (t/h), the peak
    |command| (mA) and the ticks out of AUTO, over ``from_s <= t < to_s`` (s)."""
    rows = [r for r in run.reports if from_s <= r.time_s < to_s]
    if not rows:
        return {
            "mean_error_t_h": math.nan,
            "ptp_t_h": math.nan,
            "peak_ma": math.nan,
            "ticks_not_auto": 0,
        }
    err = [abs(r.setpoint_t_h - r.measured_t_h) for r in rows]
    y = [r.measured_t_h for r in rows]
    return {
        "mean_error_t_h": sum(err) / len(err),
        "ptp_t_h": max(y) - min(y),
        "peak_ma": max(abs(r.command_ma) for r in rows),
        "ticks_not_auto": sum(1 for r in rows if r.state != State.AUTO),
    }


__all__ = [
    "LIE_START_S",
    "T_AUTO_S",
    "BeltSpeedLie",
    "LieRun",
    "drift_lie",
    "install",
    "lie_cfg",
    "run_lie",
    "step_lie",
    "window",
]
