"""The demo: the simulated reclaimer and the gateway together on a virtual bus.

A set-point schedule over a pile with a density change and slew reversals, in real time (the
plant in its own thread, the gateway with its receive thread, exactly as deployed) or faster
than real time (co-simulation in simulated time). A live status line while it runs, a summary
table at the end: tracking error, trips and loop timing.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, TextIO

import can

from drivers.contracts import EventKind
from drivers.plc import PlcMode
from gateway.daemon import FrameSink, Gateway, TickReport
from gateway.safety import SafetyEvent, State
from gateway.sim.composed import SimGatewayConfig, parse_sim_config
from gateway.sim.faults import DensityStep, FaultSchedule

AUTO_AT_S = 3.0
"""The operator requests AUTO this long after start (after a STOP, as safety demands)."""


def demo_config(
    base: SimGatewayConfig, duration_s: float, realtime: bool = False
) -> SimGatewayConfig:
    """The shipped config with the demo's scenario: start near an arc end, a set-point
    schedule over ``duration_s`` (s).

    In real time (``realtime``) the plant, its bus and the gateway share one Python process
    on whatever machine runs the demo; a shared VM freezes now and then for 10-250 ms, so the
    staleness thresholds are relaxed to 0.5-2 s there (a deployed gateway keeps its own).
    """
    data = base.model_dump(mode="json")
    if realtime:
        safety = data["safety"]
        safety["encoder_stale_s"] = max(safety["encoder_stale_s"], 0.5)
        safety["valve_stale_s"] = max(safety["valve_stale_s"], 0.5)
        safety["loadcell_stale_s"] = max(safety["loadcell_stale_s"], 1.0)
        safety["heartbeat_timeout_s"] = max(safety["heartbeat_timeout_s"], 2.0)
        safety["plc_stale_s"] = max(safety["plc_stale_s"], 2.0)
    sim = data["sim"]
    sim["geometry"]["initial_angle_deg"] = 40.0
    sim["panel"]["mode"] = "stop"
    sim["panel"]["setpoint_t_h"] = 1800.0
    sim["panel"]["setpoint_schedule"] = [
        [0.40 * duration_s, 2300.0],
        [0.75 * duration_s, 1900.0],
    ]
    return parse_sim_config(data, base_dir=base.base_dir)


def demo_faults(duration_s: float) -> FaultSchedule:
    """The pile's density rises by 12 % part-way through (a disturbance)."""
    return FaultSchedule([DensityStep(at_s=0.55 * duration_s, factor=1.12)])


@dataclass
class ErrorStats:
    """|q - set-point| statistics over a set of ticks (t/h)."""

    n: int = 0
    abs_sum: float = 0.0
    sq_sum: float = 0.0
    within_5pct: int = 0

    def add(self, error_t_h: float, setpoint_t_h: float) -> None:
        """Fold in one tick's error."""
        self.n += 1
        self.abs_sum += abs(error_t_h)
        self.sq_sum += error_t_h * error_t_h
        if abs(error_t_h) <= 0.05 * setpoint_t_h:
            self.within_5pct += 1

    def rows(self, label: str) -> list[tuple[str, str]]:
        """Summary rows, or one saying there were no such ticks."""
        if not self.n:
            return [(f"tracking {label}", "no such ticks")]
        return [
            (f"tracking {label}: mean |q - sp|", f"{self.abs_sum / self.n:.1f} t/h"),
            (f"tracking {label}: RMS", f"{math.sqrt(self.sq_sum / self.n):.1f} t/h"),
            (f"tracking {label}: within +-5 %", f"{100.0 * self.within_5pct / self.n:.1f} %"),
        ]


SETTLE_BAND = 0.02
"""A set-point change has settled once the delivered rate stays within this fraction of the
new set-point."""
SETTLED_FOR_S = 5.0
"""... and has stayed there this long before the next change (or the end), s."""
RAMP_GAP_S = 1.0
"""A set-point that moves again after this long still is a new change, s."""


@dataclass
class SetpointChange:
    """One change of the (ramped) set-point in AUTO: from ``from_t_h`` to ``to_t_h`` (t/h),
    its ramp starting at ``at_s`` (s); ``last_out_s`` the last tick (s) with the delivered rate
    outside ``SETTLE_BAND`` of ``to_t_h`` (None: none yet), ``until_s`` the last tick it was
    followed (s); ``closed_by`` what ended the window before the next change, if anything (a
    slew reversal or a disturbance reaching the scale), and ``closes_at_s`` when (s)."""

    at_s: float
    from_t_h: float
    to_t_h: float
    last_out_s: float | None = None
    until_s: float = 0.0
    closed_by: str = ""
    closes_at_s: float = math.inf

    def settling_s(self) -> float | None:
        """Time from the change to the last tick outside the band (s), None if the rate had
        not stayed in the band for ``SETTLED_FOR_S`` when the window closed."""
        end = self.at_s if self.last_out_s is None else self.last_out_s
        if self.until_s - end < SETTLED_FOR_S:
            return None
        return end - self.at_s

    def row(self) -> tuple[str, str]:
        """The summary row."""
        key = f"set-point {self.from_t_h:.0f} -> {self.to_t_h:.0f} t/h at {self.at_s:.1f} s"
        settled = self.settling_s()
        band = f"+-{100 * SETTLE_BAND:g} %"
        if settled is not None:
            return key, f"settled to {band} in {settled:.1f} s"
        if self.closed_by:
            return key, f"not settled to {band} when {self.closed_by} reached the scale"
        return key, f"not settled to {band} by {self.until_s:.1f} s"


@dataclass
class Tracker:
    """Accumulates what the summary reports, one tick at a time.

    The tracking error is the rate the sinter plant gets (measured) against the set-point, in
    AUTO after ``settle_s``. "Between reversals" leaves out each slew reversal's unavoidable
    gap: from the deceleration until one transport delay plus ``settle_s``/3 after slewing
    resumes. "Holding the set-point" leaves out, in the same way, each set-point change (its
    ramp and one delay plus ``settle_s``/3 after it): what is left is how well the rate is held
    against the pile's variation and the ``disturbances``. Each set-point change in AUTO (the
    start-up ramp included) gets its settling time to +-``SETTLE_BAND`` of the new set-point,
    judged until the next change, a slew reversal or a disturbance reaches the scale (one
    delay after it happens). ``delay_s`` is the true transport delay (s), ``settle_s`` the
    start-up allowance (s), ``disturbances`` the scheduled ``(time s, name)`` pairs.
    """

    delay_s: float = 7.8
    settle_s: float = 30.0
    disturbances: tuple[tuple[float, str], ...] = ()
    auto_since_s: float | None = None
    last_reversal_s: float = -math.inf
    last_setpoint_move_s: float = -math.inf
    last_setpoint_t_h: float | None = None
    all: ErrorStats = field(default_factory=ErrorStats)
    steady: ErrorStats = field(default_factory=ErrorStats)
    holding: ErrorStats = field(default_factory=ErrorStats)
    changes: list[SetpointChange] = field(default_factory=list)
    max_current_ma: float = 0.0
    states: dict[str, int] = field(default_factory=dict)

    def add(self, r: TickReport) -> None:
        """Fold in one tick."""
        self.states[r.state.name] = self.states.get(r.state.name, 0) + 1
        self.max_current_ma = max(self.max_current_ma, abs(r.command_ma))
        if r.state != State.AUTO:
            self.auto_since_s = None
            self.last_setpoint_t_h = None
            return
        reversing = r.phase not in ("SLEW", "")
        if reversing:
            self.last_reversal_s = r.time_s
        if self.auto_since_s is None:
            self.auto_since_s = r.time_s
        self._follow_change(r, reversing)
        if r.time_s - self.auto_since_s < self.settle_s or r.setpoint_t_h <= 0:
            return
        e = r.measured_t_h - r.setpoint_t_h
        self.all.add(e, r.setpoint_t_h)
        after = self.delay_s + self.settle_s / 3
        if r.time_s - self.last_reversal_s > after:
            self.steady.add(e, r.setpoint_t_h)
            if r.time_s - self.last_setpoint_move_s > after:
                self.holding.add(e, r.setpoint_t_h)

    def _follow_change(self, r: TickReport, reversing: bool) -> None:
        """Follow the set-point changes and their settling (see the class doc)."""
        sp = r.setpoint_t_h
        prev = self.last_setpoint_t_h
        self.last_setpoint_t_h = sp
        if prev is not None and abs(sp - prev) > 1e-6:
            if r.time_s - self.last_setpoint_move_s > RAMP_GAP_S or not self.changes:
                # A new change (a ramp's every tick continues the one it belongs to).
                self.changes.append(SetpointChange(r.time_s, prev, sp))
            self.last_setpoint_move_s = r.time_s
            ch = self.changes[-1]
            ch.to_t_h = sp
            ch.until_s = r.time_s
            ch.last_out_s = r.time_s
            return
        if not self.changes:
            return
        ch = self.changes[-1]
        if r.time_s >= ch.closes_at_s:
            return
        if reversing:
            self._close(ch, r.time_s + self.delay_s, "a slew reversal")
        for at_s, name in self.disturbances:
            if ch.at_s < at_s <= r.time_s:
                self._close(ch, at_s + self.delay_s, f"the {name}")
        if r.time_s >= ch.closes_at_s:
            return
        ch.until_s = r.time_s
        if ch.to_t_h > 0 and abs(r.measured_t_h - ch.to_t_h) > SETTLE_BAND * ch.to_t_h:
            ch.last_out_s = r.time_s

    @staticmethod
    def _close(ch: SetpointChange, at_s: float, by: str) -> None:
        if at_s < ch.closes_at_s:
            ch.closes_at_s, ch.closed_by = at_s, by


def demo_tracker(cfg: SimGatewayConfig, duration_s: float) -> Tracker:
    """The demo's tracker: judged on the simulated plant's true delay (one yardstick for every
    config run on the same plant) and its scheduled disturbances."""
    faults = demo_faults(duration_s)
    return Tracker(
        delay_s=cfg.sim.belt.delay_s,
        disturbances=tuple((f.at_s, "density step") for f in faults.of_type(DensityStep)),
    )


@dataclass
class DemoResult:
    """Everything the summary table shows."""

    mode: str
    duration_s: float
    wall_s: float
    tracker: Tracker
    gateway: Gateway
    reversals: int
    frames_from_plant: int
    events: list[SafetyEvent]


def _status_line(r: TickReport, t_s: float, duration_s: float, trips: int, tty: bool) -> str:
    return (
        ("\r" if tty else "")
        + (
            f"[{t_s:6.1f}/{duration_s:.0f} s] {r.state.name:<8} sp {r.setpoint_t_h:6.0f} t/h  "
            f"q {r.measured_t_h:6.0f}  pred {r.predicted_t_h:6.0f}  i {r.command_ma:+6.2f} mA  "
            f"theta {r.angle_deg:+6.1f} deg  trips {trips}   "
        )
        + ("" if tty else "\n")
    )


def run_fast(
    cfg: SimGatewayConfig,
    duration_s: float,
    out: TextIO,
    recorder: FrameSink | None = None,
    status_every_s: float = 5.0,
) -> DemoResult:
    """The demo in simulated time (as fast as the machine goes)."""
    from gateway.cosim import cosim

    tracker = demo_tracker(cfg, duration_s)
    tty = out.isatty()
    events: list[SafetyEvent] = []
    next_status = [0.0]
    holder: dict[str, Any] = {}

    def on_tick(r: TickReport) -> None:
        tracker.add(r)
        if r.time_s >= next_status[0]:
            next_status[0] = r.time_s + status_every_s
            out.write(_status_line(r, r.time_s, duration_s, holder["gw"].counters.trips, tty))
            out.flush()

    t0 = time.monotonic()
    with cosim(
        cfg,
        faults=demo_faults(duration_s),
        recorder=recorder,
        on_tick=on_tick,
        on_event=events.append,
    ) as cs:
        holder["gw"] = cs.gateway
        cs.clock.at(AUTO_AT_S, lambda: cs.panel.set_mode(PlcMode.AUTO))
        cs.run_for(duration_s)
        result = DemoResult(
            mode="simulated time",
            duration_s=duration_s,
            wall_s=time.monotonic() - t0,
            tracker=tracker,
            gateway=cs.gateway,
            reversals=cs.plant.state.reversals,
            frames_from_plant=sum(cs.devices.counters.sent.values()),
            events=events,
        )
    out.write("\n")
    return result


def run_realtime(
    cfg: SimGatewayConfig,
    duration_s: float,
    out: TextIO,
    recorder: FrameSink | None = None,
    stop: threading.Event | None = None,
) -> DemoResult:
    """The demo in real time: plant thread + gateway loop with its receive thread."""
    from drivers.codecs import build_codecs
    from gateway.plc_auth import load_plc_key
    from gateway.sim.devices import SimDevices
    from gateway.sim.plant import SimulatedReclaimer
    from gateway.sim.realtime import run_realtime as run_plant

    stop = stop if stop is not None else threading.Event()
    codecs = build_codecs(cfg)
    channel = f"demo-{id(stop)}"
    tracker = demo_tracker(cfg, duration_s)
    events: list[SafetyEvent] = []
    plant = SimulatedReclaimer(cfg.sim, demo_faults(duration_s))
    devices = SimDevices(plant, codecs, plc_key=load_plc_key(cfg))
    panel = devices.panel
    assert panel is not None, "the demo needs the simulated panel (sim.panel.enabled)"
    t0 = time.monotonic()
    started: list[float] = []
    tty = out.isatty()
    last_draw = [0.0]
    holder: dict[str, Gateway] = {}

    def on_tick(r: TickReport) -> None:
        tracker.add(r)
        if not started:
            started.append(time.monotonic())  # machine time counts from the first tick
        elapsed = time.monotonic() - started[0]
        if elapsed >= AUTO_AT_S and panel.mode != PlcMode.AUTO:
            panel.set_mode(PlcMode.AUTO)
        if elapsed - last_draw[0] >= 0.5:
            last_draw[0] = elapsed
            out.write(_status_line(r, elapsed, duration_s, holder["gw"].counters.trips, tty))
            out.flush()
        if elapsed >= duration_s:
            stop.set()

    plant_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    gw_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    plant_thread: threading.Thread | None = None
    try:
        gateway = Gateway(
            cfg,
            gw_bus,
            codecs=codecs,
            recorder=recorder,
            on_tick=on_tick,
            on_event=events.append,
            stop_event=stop,
        )
        holder["gw"] = gateway
        plant_thread = threading.Thread(
            target=run_plant,
            args=(devices, plant_bus),
            kwargs={"tick_s": cfg.sim.realtime_tick_s, "stop": stop},
            name="sim-plant",
            daemon=True,
        )
        plant_thread.start()
        gateway.run()
    finally:
        stop.set()
        if plant_thread is not None:
            plant_thread.join(timeout=5.0)
        gw_bus.shutdown()
        plant_bus.shutdown()
    out.write("\n")
    return DemoResult(
        mode="real time",
        duration_s=duration_s,
        wall_s=time.monotonic() - t0,
        tracker=tracker,
        gateway=gateway,
        reversals=plant.state.reversals,
        frames_from_plant=sum(devices.counters.sent.values()),
        events=events,
    )


def summary_rows(result: DemoResult) -> list[tuple[str, str]]:
    """The summary table as (item, value) rows."""
    t = result.tracker
    g = result.gateway
    stats = g.loop.stats
    lat = stats.lateness.summary()
    comp = stats.compute.summary()

    def ms(summary: dict[str, Any], key: str) -> str:
        v = summary.get(key)
        return "-" if v is None else f"{float(v) / 1e6:.3f} ms"

    rows = [
        ("mode", result.mode),
        ("machine time", f"{result.duration_s:.1f} s (wall {result.wall_s:.1f} s)"),
        ("ticks", f"{stats.ticks} at {g.cfg.loop.rate_hz:g} Hz"),
        ("time in AUTO", f"{t.states.get('AUTO', 0) / g.cfg.loop.rate_hz:.1f} s"),
    ]
    rows += t.all.rows("in AUTO")
    rows += t.steady.rows("between reversals")
    rows += t.holding.rows("holding the set-point")
    rows += [c.row() for c in t.changes]
    trips = [e for e in result.events if e.kind == EventKind.TRIP]
    rows += [
        (
            "trips",
            str(len(trips)) + (": " + ", ".join(e.code.name for e in trips) if trips else ""),
        ),
        ("slew reversals", str(result.reversals)),
        ("peak current", f"{t.max_current_ma:.2f} mA"),
    ]
    if result.mode == "real time":
        rows += [
            (
                "loop lateness p50 / p99 / max",
                f"{ms(lat, 'p50_ns')} / {ms(lat, 'p99_ns')} / {ms(lat, 'max_ns')}",
            ),
            (
                "compute p50 / p99 / max",
                f"{ms(comp, 'p50_ns')} / {ms(comp, 'p99_ns')} / {ms(comp, 'max_ns')}",
            ),
            ("overruns / skipped ticks", f"{stats.overruns} / {stats.skipped}"),
        ]
    else:
        wall_us = 1e6 * result.wall_s / max(stats.ticks, 1)
        rows.append(("loop timing", f"simulated clock; {wall_us:.0f} us wall per tick incl. plant"))
    rows += [
        ("frames sent by gateway", str(g.counters.sent)),
        ("frames from the plant", str(result.frames_from_plant)),
        ("send failures", str(g.counters.send_failures)),
    ]
    return rows


def print_summary(result: DemoResult, out: TextIO = sys.stdout) -> None:
    """Print the summary table."""
    rows = summary_rows(result)
    width = max(len(k) for k, _ in rows)
    out.write("\n" + "-" * (width + 40) + "\n")
    for k, v in rows:
        out.write(f"{k:<{width}}  {v}\n")
    out.write("-" * (width + 40) + "\n")
