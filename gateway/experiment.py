"""Identification experiment: the real gateway in MANUAL with an excitation on top.

The gateway runs exactly as deployed (daemon, safety state machine, limits, recorder); the
only difference is its controller, wrapped by :class:`ExcitingController`: while the safety
state is MANUAL, the excitation current is added to the operator's manual base current
(the PLC's manual current) before the controller's own current limit and slew limit. Any
other mode passes through untouched, so a trip, an e-stop or a STOP from the PLC ends the
excitation at once, and the soft limits stop the motion like any other (safety trips a slew
beyond them). The excitation also pauses while the boom is within the sequencer's deceleration
zone of a soft limit, so it never pushes the boom over one.

Signals (``i`` in mA, ``t`` in s from the segment start):

- ``multisine``: three sinusoids of equal amplitude, Schroeder phases, at ``freqs_hz``
  (default: the paper's band, 10^-3.25 .. 10^-2.78 Hz, on top of the operator's slow slew);
- ``prbs``: a maximum-length pseudo-random binary sequence of +-``amplitude_ma`` with clock
  period ``clock_s`` (a PRBS with a clock near the boom's time constant excites G_o's poles).

Every segment is marked on ``/gateway/experiment`` (``active`` true at its start, false at
its end), read back by :mod:`gateway.analysis.inputs`.

With ``--sim`` it runs against the simulated reclaimer in simulated time
(:mod:`gateway.cosim`) as one continuous loop: the simulated operator holds a slow slew
(``base_ma``) and reverses it before each soft limit, by actions on the simulated clock, so the
valve stays enabled from the start of MANUAL to the end of the run.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from gateway.control.reclaim import (
    Mode,
    ReclaimController,
    ReclaimInputs,
    ReclaimOutputs,
    ReclaimParams,
)
from gateway.recording.schema import Field, MessageSchema
from gateway.sim.composed import SimGatewayConfig, parse_sim_config

EXPERIMENT_TOPIC = "/gateway/experiment"
EXPERIMENT_SCHEMA = MessageSchema(
    "reclaimer_msgs/msg/ExperimentMark",
    [
        Field("time_s", "float64", "gateway clock at the mark [s]"),
        Field("segment", "string", "segment label, e.g. prbs-1"),
        Field("signal", "string", "multisine | prbs"),
        Field("active", "bool", "true at the segment start, false at its end"),
        Field("excitation_ma", "float64", "excitation current added this tick [mA]"),
        Field("reason", "string", "why the segment ended (duration, soft limit, mode)"),
    ],
    doc="Start and end of an identification experiment's excitation segment.",
)

PAPER_BAND_HZ = (10**-3.25, 10**-3.015, 10**-2.78)
"""The paper's three sinusoid frequencies (Section 5, Step 1), Hz."""


@dataclass(frozen=True)
class Excitation:
    """An excitation signal (see the module doc). ``amplitude_ma`` in mA, ``clock_s`` s,
    ``freqs_hz`` Hz; ``seed`` picks the PRBS register's start."""

    signal: str
    amplitude_ma: float
    clock_s: float = 0.2
    freqs_hz: tuple[float, ...] = PAPER_BAND_HZ
    seed: int = 1

    def __post_init__(self) -> None:
        if self.signal not in ("multisine", "prbs"):
            raise ValueError(f"signal must be multisine or prbs (got {self.signal!r})")
        if not (self.amplitude_ma > 0 and math.isfinite(self.amplitude_ma)):
            raise ValueError("amplitude_ma must be > 0")
        if not self.clock_s > 0:
            raise ValueError("clock_s must be > 0")
        if self.signal == "multisine" and not self.freqs_hz:
            raise ValueError("multisine needs at least one frequency")

    def sequence(self) -> np.ndarray[Any, np.dtype[np.float64]]:
        """The PRBS bits as +-1 (one period of a 2^11 - 1 maximum-length sequence)."""
        import scipy.signal

        bits, _ = scipy.signal.max_len_seq(11, state=_seed_state(self.seed, 11))
        return np.asarray(2.0 * bits - 1.0, dtype=float)

    def value(self, t_s: float, _prbs: Sequence[float] | None = None) -> float:
        """Excitation current in mA at ``t_s`` s after the segment start."""
        if self.signal == "prbs":
            seq = self.sequence() if _prbs is None else _prbs
            return self.amplitude_ma * float(seq[int(t_s // self.clock_s) % len(seq)])
        n = len(self.freqs_hz)
        total = 0.0
        for k, f in enumerate(self.freqs_hz):
            phase = -math.pi * k * (k + 1) / n  # Schroeder: low crest factor
            total += math.sin(2 * math.pi * f * t_s + phase)
        return self.amplitude_ma * total / n


def _seed_state(seed: int, nbits: int) -> np.ndarray[Any, np.dtype[np.int8]]:
    rng = np.random.default_rng(seed)
    state = rng.integers(0, 2, nbits).astype(np.int8)
    if not state.any():
        state[0] = 1
    return state


class ExcitingController:
    """The gateway's controller with an excitation added to the manual current in MANUAL.

    Args:
        inner: the gateway's :class:`ReclaimController`.
        excitation: the signal.
        now_s: the gateway clock, s.
        soft_limits_deg: (low, high) soft limits; the excitation pauses within
            ``zone_deg`` of them.
        zone_deg: pause zone, deg.
        duration_s: total excitation time wanted, s.
        mark: ``mark(record)`` records a segment mark (the recorder), or None.
    """

    def __init__(
        self,
        inner: ReclaimController,
        excitation: Excitation,
        now_s: Callable[[], float],
        soft_limits_deg: tuple[float, float],
        zone_deg: float,
        duration_s: float,
        mark: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.inner = inner
        self.excitation = excitation
        self.now_s = now_s
        self.soft_limits_deg = soft_limits_deg
        self.zone_deg = zone_deg
        self.duration_s = duration_s
        self.mark = mark
        self.excited_s = 0.0
        self.segments = 0
        self.active_since: float | None = None
        self.last_s: float | None = None
        self._prbs = list(excitation.sequence()) if excitation.signal == "prbs" else None

    @property
    def params(self) -> ReclaimParams:
        """The wrapped controller's parameters (the supervisor reads its adaptation ranges)."""
        return self.inner.params

    @property
    def done(self) -> bool:
        """The excitation has run for ``duration_s``."""
        return self.excited_s >= self.duration_s

    def initial_state(self) -> Any:
        """The inner controller's initial state."""
        return self.inner.initial_state()

    def _close(self, now: float, reason: str) -> None:
        if self.active_since is not None and self.mark is not None:
            self.mark(
                {
                    "time_s": now,
                    "segment": f"{self.excitation.signal}-{self.segments}",
                    "signal": self.excitation.signal,
                    "active": False,
                    "excitation_ma": 0.0,
                    "reason": reason,
                }
            )
        self.active_since = None

    def step(self, state: Any, inp: ReclaimInputs) -> tuple[Any, ReclaimOutputs]:
        """Add the excitation in MANUAL (inside the soft-limit zone and duration), then step
        the inner controller."""
        now = self.now_s()
        dt = 0.0 if self.last_s is None else max(0.0, now - self.last_s)
        self.last_s = now
        lo, hi = self.soft_limits_deg
        inside = lo + self.zone_deg < inp.angle_deg < hi - self.zone_deg
        want = inp.mode is Mode.MANUAL and inside and not self.done
        if want and self.active_since is None:
            self.segments += 1
            self.active_since = now
            if self.mark is not None:
                self.mark(
                    {
                        "time_s": now,
                        "segment": f"{self.excitation.signal}-{self.segments}",
                        "signal": self.excitation.signal,
                        "active": True,
                        "excitation_ma": 0.0,
                        "reason": "",
                    }
                )
        elif not want and self.active_since is not None:
            reason = (
                "duration reached"
                if self.done
                else ("soft-limit zone" if not inside else f"mode {inp.mode.value}")
            )
            self._close(now, reason)
        if self.active_since is not None:
            self.excited_s += dt
            e = self.excitation.value(self.excited_s, self._prbs)
            inp = replace(inp, manual_current_ma=inp.manual_current_ma + e)
        return self.inner.step(state, inp)


# ----------------------------------------------------------------------------- --sim


@dataclass(frozen=True)
class ExperimentResult:
    """What a run did: files written, excitation seconds, segments, trips, end reason."""

    files: tuple[Path, ...]
    excited_s: float
    segments: int
    trips: int
    reason: str


def sim_config(
    base: SimGatewayConfig, out_dir: Path, base_ma: float, *, seed: int | None = None
) -> SimGatewayConfig:
    """``base`` with the simulated panel in STOP (the run requests MANUAL), the operator's
    base current, and recording into ``out_dir``."""
    data = base.model_dump(mode="json")
    data["sim"]["panel"]["mode"] = "stop"
    data["sim"]["panel"]["manual_current_ma"] = base_ma
    if seed is not None:
        data["sim"]["seed"] = seed
    data["recording"]["enabled"] = True
    data["recording"]["directory"] = str(out_dir.resolve())
    return parse_sim_config(data, base_dir=base.base_dir)


OPERATOR_CHECK_S = 1.0
"""``--sim``: how often (simulated s) the simulated operator looks at the boom (and reverses the
slow slew before a soft limit) and the run checks its progress, its end and a trip."""

MANUAL_AT_S = 2.0
"""``--sim``: the simulated operator requests MANUAL this long (s) after the start."""


def run_sim(
    cfg: SimGatewayConfig,
    excitation: Excitation,
    duration_s: float,
    out_dir: Path,
    *,
    base_ma: float = 2.0,
    progress: Callable[[float], None] | None = None,
    seed: int | None = None,
) -> ExperimentResult:
    """Run the experiment for ``duration_s`` s of excitation against the simulator
    (simulated time), recording into ``out_dir``; ``base_ma`` is the simulated operator's
    slow-slew current (mA), ``progress`` gets the excited fraction (0..1).

    The gateway loop runs once, from the start to the end: the simulated operator's
    reversals and the progress, end and trip checks are actions on the simulated clock
    every :data:`OPERATOR_CHECK_S`, so the valve stays enabled through the whole excitation
    and the gateway's safe stop (MANUAL -> STANDBY) comes once, at the end.
    """
    from drivers.plc import PlcMode
    from gateway.cosim import cosim
    from gateway.recording.recorder import open_recorder
    from gateway.safety import State

    out_dir.mkdir(parents=True, exist_ok=True)
    before = set(out_dir.glob("*.mcap"))
    scfg = sim_config(cfg, out_dir, base_ma, seed=seed)
    rec = open_recorder(scfg, start=False)
    rec.register(EXPERIMENT_TOPIC, EXPERIMENT_SCHEMA)
    rec.start()
    reason = "duration reached"
    try:
        with cosim(scfg, recorder=rec) as cs:
            gw = cs.gateway
            s = scfg.safety
            zone = scfg.controller.sequencer.decel_zone_deg
            exc = ExcitingController(
                gw.controller,
                excitation,
                lambda: gw.clock.now_ns() * 1e-9,
                (s.soft_limit_min_deg, s.soft_limit_max_deg),
                zone,
                duration_s,
                lambda r: rec.record(EXPERIMENT_TOPIC, r, gw.clock.now_ns()),
            )
            gw.controller = exc  # type: ignore[assignment]
            panel = cs.panel
            clock = cs.clock
            start_s = clock.now_ns() * 1e-9
            clock.at(start_s + MANUAL_AT_S, lambda: panel.set_mode(PlcMode.MANUAL))
            # The simulated operator reverses the slow slew well before each soft limit.
            turn = 2.0 * zone
            direction = 1.0
            ended: list[str] = []

            def check() -> None:
                nonlocal direction
                theta = cs.plant.state.theta_deg
                if direction > 0 and theta > s.soft_limit_max_deg - turn:
                    direction = -1.0
                elif direction < 0 and theta < s.soft_limit_min_deg + turn:
                    direction = 1.0
                panel.set_manual_current(direction * base_ma)
                if progress is not None:
                    progress(min(1.0, exc.excited_s / duration_s))
                if gw.safety.state in (State.TRIPPED, State.ESTOP):
                    ended.append(f"gateway {gw.safety.state.name}")
                if exc.done or ended:
                    gw.request_stop()  # the loop ends before its next tick: one safe stop
                    return
                clock.at(clock.now_ns() * 1e-9 + OPERATOR_CHECK_S, check)

            clock.at(start_s + OPERATOR_CHECK_S, check)
            cs.run_for(3.0 * duration_s + 120.0)  # the time limit; check() ends it sooner
            if ended:
                reason = ended[0]
            elif not exc.done:
                reason = "time limit: the gateway was not in MANUAL long enough"
            exc._close(gw.clock.now_ns() * 1e-9, reason)
            trips = gw.counters.trips
            excited, segments = exc.excited_s, exc.segments
            gw.controller = exc.inner
    finally:
        rec.close()
    files = tuple(sorted(set(out_dir.glob("*.mcap")) - before))
    return ExperimentResult(files, excited, segments, trips, reason)


def run_bus(
    cfg: SimGatewayConfig,
    excitation: Excitation,
    duration_s: float,
    *,
    interface: str | None = None,
    channel: str | None = None,
) -> ExperimentResult:
    """Run the experiment on the configured (real) bus until ``duration_s`` s of excitation
    or a stop signal. The operator provides the base current through the PLC in MANUAL."""
    import signal
    import threading

    from drivers.bus import open_bus
    from drivers.codecs import build_codecs
    from gateway.daemon import Gateway, TickReport
    from gateway.recording.recorder import open_recorder

    codecs = build_codecs(cfg)
    secoc = cfg.plc.authentication == "secoc"
    bus = open_bus(
        cfg.bus, interface=interface, channel=channel, can_filters=codecs.filters(plc_auth=secoc)
    )
    before = set(cfg.recording_dir.glob("*.mcap")) if cfg.recording_dir.exists() else set()
    rec = open_recorder(cfg, start=False)
    rec.register(EXPERIMENT_TOPIC, EXPERIMENT_SCHEMA)
    rec.start()
    stop = threading.Event()
    try:
        holder: dict[str, ExcitingController] = {}

        def on_tick(report: TickReport) -> None:
            if holder["exc"].done:
                stop.set()

        gw = Gateway(cfg, bus, codecs=codecs, recorder=rec, on_tick=on_tick, stop_event=stop)
        s = cfg.safety
        exc = ExcitingController(
            gw.controller,
            excitation,
            lambda: gw.clock.now_ns() * 1e-9,
            (s.soft_limit_min_deg, s.soft_limit_max_deg),
            cfg.controller.sequencer.decel_zone_deg,
            duration_s,
            lambda r: rec.record(EXPERIMENT_TOPIC, r),
        )
        holder["exc"] = exc
        gw.controller = exc  # type: ignore[assignment]
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        gw.run()
        exc._close(gw.clock.now_ns() * 1e-9, "stopped")
        print(f"experiment: {exc.excited_s:.0f} s excited", file=sys.stderr)
    finally:
        rec.close()
        bus.shutdown()
    after = set(cfg.recording_dir.glob("*.mcap"))
    return ExperimentResult(
        tuple(sorted(after - before)), exc.excited_s, exc.segments, gw.counters.trips, "stopped"
    )


__all__ = [
    "EXPERIMENT_SCHEMA",
    "EXPERIMENT_TOPIC",
    "MANUAL_AT_S",
    "OPERATOR_CHECK_S",
    "PAPER_BAND_HZ",
    "Excitation",
    "ExcitingController",
    "ExperimentResult",
    "run_bus",
    "run_sim",
    "sim_config",
]
