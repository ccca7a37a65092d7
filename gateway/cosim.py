"""Co-simulation: the real gateway against the simulated reclaimer, in simulated time.

Both sides sit on one python-can ``virtual`` channel, each with its own bus, exactly as they
would on a real bus; nothing is shared but frames. :class:`CoSimClock` is the gateway loop's
clock: each sleep to the next deadline first runs the simulated devices up to it (sending their
frames, consuming the gateway's), then jumps. Nothing sleeps; a run is deterministic for a
seed. Used by the tests, the benchmarks and ``make demo --fast``.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import can

from drivers.codecs import build_codecs
from drivers.valve import ValveCommand
from gateway.daemon import FrameSink, Gateway, TickReport
from gateway.plc_auth import load_plc_key
from gateway.safety import SafetyEvent
from gateway.sim.composed import SimGatewayConfig
from gateway.sim.devices import SimDevices, SimPanel
from gateway.sim.faults import FaultSchedule
from gateway.sim.plant import SimulatedReclaimer

_channels = itertools.count()

START_S = 1.0
"""Simulated time at which a co-simulation starts, s (the plant rests until then)."""


class CoSimClock:
    """A loop clock (ns) that advances the simulated plant whenever the loop sleeps.

    Args:
        devices: the simulated nodes.
        bus: the plant's bus.
        start_ns: the initial time, ns.
    """

    def __init__(self, devices: SimDevices, bus: can.BusABC, start_ns: int = 0) -> None:
        self._devices = devices
        self._bus = bus
        self._now_ns = start_ns
        self._actions: list[tuple[int, int, Callable[[], None]]] = []
        self._seq = itertools.count()

    def now_ns(self) -> int:
        """The simulated time, ns."""
        return self._now_ns

    def at(self, t_s: float, action: Callable[[], None]) -> None:
        """Run ``action`` once simulated time reaches ``t_s`` (s), before that tick's read."""
        heapq.heappush(self._actions, (round(t_s * 1e9), next(self._seq), action))

    def advance(self, duration_ns: int) -> None:
        """Let ``duration_ns`` pass now (e.g. a slow tick's compute time); the plant runs on."""
        if duration_ns < 0:
            raise ValueError("time cannot go backwards")
        target = self._now_ns + duration_ns
        self._devices.run_until(self._bus, target * 1e-9)
        self._now_ns = target

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Run the plant (and scheduled actions) up to ``deadline_ns``, then jump there."""
        if deadline_ns <= self._now_ns:
            return
        while self._actions and self._actions[0][0] <= deadline_ns:
            t_ns, _, action = heapq.heappop(self._actions)
            t_ns = max(t_ns, self._now_ns)
            self._devices.run_until(self._bus, t_ns * 1e-9)
            self._now_ns = t_ns
            action()
        self._devices.run_until(self._bus, deadline_ns * 1e-9)
        self._now_ns = deadline_ns


@dataclass
class CoSim:
    """A gateway and a simulated reclaimer wired together on virtual channel ``channel``."""

    cfg: SimGatewayConfig
    gateway: Gateway
    plant: SimulatedReclaimer
    devices: SimDevices
    clock: CoSimClock
    faults: FaultSchedule
    channel: str

    def run_for(self, duration_s: float) -> None:
        """Run the gateway loop for ``duration_s`` of simulated time (s)."""
        ticks = round(duration_s * self.cfg.loop.rate_hz)
        self.gateway.loop.run(max_ticks=ticks)

    @property
    def panel(self) -> SimPanel:
        """The simulated PLC / operator panel (raises if the config disables it)."""
        if self.devices.panel is None:
            raise RuntimeError("the simulated panel is disabled in this config (sim.panel)")
        return self.devices.panel


@contextmanager
def cosim(
    cfg: SimGatewayConfig,
    *,
    faults: FaultSchedule | None = None,
    recorder: FrameSink | None = None,
    on_tick: Callable[[TickReport], None] | None = None,
    on_event: Callable[[SafetyEvent], None] | None = None,
    channel: str | None = None,
) -> Iterator[CoSim]:
    """A ready co-simulation; both buses are shut down on exit."""
    chan = channel or f"cosim-{next(_channels)}"
    # preserve_timestamps: frames keep their simulated send time instead of the wall clock.
    gw_bus = can.Bus(
        interface="virtual", channel=chan, ignore_config=True, preserve_timestamps=True
    )
    try:
        plant_bus = can.Bus(
            interface="virtual", channel=chan, ignore_config=True, preserve_timestamps=True
        )
        try:
            schedule = faults if faults is not None else FaultSchedule()
            plant = SimulatedReclaimer(cfg.sim, schedule)
            # Start one second in: a frame stamped 0.0 reads as "no timestamp" to recorders.
            plant.advance_to(max(plant.t_s, START_S))
            codecs = build_codecs(cfg)
            devices = SimDevices(plant, codecs, plc_key=load_plc_key(cfg))
            clock = CoSimClock(devices, plant_bus, start_ns=round(plant.t_s * 1e9))
            gateway = Gateway(
                cfg,
                gw_bus,
                clock=clock,
                threaded_rx=False,
                recorder=recorder,
                on_tick=on_tick,
                on_event=on_event,
                codecs=codecs,
            )
            yield CoSim(cfg, gateway, plant, devices, clock, schedule, chan)
        finally:
            plant_bus.shutdown()
    finally:
        gw_bus.shutdown()


def spy_valve_commands(gw: Gateway) -> list[tuple[float, ValveCommand]]:
    """Wrap ``gw``'s bus send: returns the list that receives every valve command the gateway
    actually sent, each with the simulated time of the tick that sent it (s)."""
    sent: list[tuple[float, ValveCommand]] = []
    original_send = gw.bus.send

    def spy(msg: can.Message, timeout: float | None = None) -> None:
        original_send(msg, timeout)
        if msg.arbitration_id == gw.codecs.valve_command.frame_id:
            decoded = gw.codecs.valve_command.decode(msg)
            assert isinstance(decoded, ValveCommand)
            sent.append((gw.snapshot.now_s, decoded))

    gw.bus.send = spy  # type: ignore[method-assign]
    return sent
