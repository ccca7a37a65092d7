"""Running the simulated devices against a bus in real time (``reclaimer-gateway sim``).

The simulated time is the wall time since start: every ``tick_s`` the runner polls the devices
up to ``(now - start)`` and then sleeps until the next absolute deadline
``start + k * tick`` on the monotonic clock (``time.monotonic_ns``; ``clock_nanosleep`` with
``TIMER_ABSTIME`` where libc has it), so lateness never accumulates. A tick that overruns its
deadline is counted and the next deadline is the first one still in the future.

A device in the field samples and sends when its frame is due; it never sends a backlog. So
when a poll comes late (the process was starved of CPU, as in a loaded virtual machine), the
frames due more than ``late_s`` before now are skipped and counted, not sent in a burst: the
bus shows the gap that really happened. With ``late_s`` set, the plant is advanced to the poll
time before the frames due are produced, so each carries the state of the moment it is sent
(the kernel's receive stamp), not of its due instant up to ``late_s`` earlier.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import can

from gateway.sim.devices import SimDevices

NS_PER_S = 1_000_000_000
LATE_S = 0.1
"""Default of ``run_realtime(late_s=...)``: a frame this late (s) is skipped, not sent."""


class Clock(Protocol):
    """A monotonic clock in integer ns (``gateway.loop.MonotonicClock`` fits)."""

    def now_ns(self) -> int:
        """Current time, ns."""
        ...

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Block until ``now_ns() >= deadline_ns`` (absolute, ns)."""
        ...


@dataclass(frozen=True)
class RealtimeSummary:
    """What a real-time run did.

    Attributes:
        duration_s: simulated (= wall) time covered, s.
        ticks: polls made.
        overruns: ticks that finished after the next deadline.
        max_lateness_s: largest wake-up lateness past a deadline, s.
        frames_sent: frames sent.
        frames_skipped: due frames skipped because the poll came more than ``late_s`` late.
    """

    duration_s: float
    ticks: int
    overruns: int
    max_lateness_s: float
    frames_sent: int
    frames_skipped: int = 0


def run_realtime(
    devices: SimDevices,
    bus: can.BusABC,
    *,
    tick_s: float,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    clock: Clock | None = None,
    late_s: float | None = LATE_S,
    on_tick: Callable[[float], None] | None = None,
) -> RealtimeSummary:
    """Pace ``devices`` against ``bus`` in real time until ``duration_s`` (s) or ``stop``.

    Args:
        devices: the simulated devices (their plant starts at its current time).
        bus: an open python-can bus (not shut down here).
        tick_s: pacing period, s.
        duration_s: stop after this long, s (None: until ``stop`` is set).
        stop: event that ends the run at the next tick.
        clock: the monotonic clock (default: ``gateway.loop.MonotonicClock()``).
        late_s: frames due more than this long before a poll are skipped, s (None: send
            every due frame, however late).
        on_tick: called with the simulated time (s) before each poll, in this thread (run-time
            commands, e.g. a density step, are applied here).
    """
    if clock is None:
        from gateway.loop import MonotonicClock

        clock = MonotonicClock()
    if not tick_s > 0.0:
        raise ValueError(f"tick_s must be > 0 (got {tick_s})")
    if late_s is not None and not late_s >= 0.0:
        raise ValueError(f"late_s must be >= 0 (got {late_s})")
    tick_ns = round(tick_s * NS_PER_S)
    t_sim0 = devices.plant.t_s
    start_ns = clock.now_ns()
    end_ns = None if duration_s is None else start_ns + round(duration_s * NS_PER_S)
    k = 0
    ticks = overruns = sent = 0
    max_late_ns = 0
    elapsed_ns = 0
    while stop is None or not stop.is_set():
        now_ns = clock.now_ns()
        if end_ns is not None and now_ns >= end_ns:
            now_ns = end_ns
        elapsed_ns = now_ns - start_ns
        t_sim = t_sim0 + elapsed_ns / NS_PER_S
        if on_tick is not None:
            on_tick(t_sim)
        if late_s is not None:
            # The physics first, so every frame below carries the state of the moment it is
            # sent (a field device samples when it sends; the kernel stamps the send).
            late = devices.plant.t_s < t_sim - late_s
            devices.plant.advance_to(t_sim)
            if late:
                # catching up can take long in a starved process: the clock again, so the
                # frames sent are those due by now, not by the late wake-up
                now_ns = clock.now_ns()
                if end_ns is not None and now_ns >= end_ns:
                    now_ns = end_ns
                elapsed_ns = now_ns - start_ns
                t_sim = t_sim0 + elapsed_ns / NS_PER_S
                devices.plant.advance_to(t_sim)
        sent += devices.poll(bus, t_sim, late_s)
        ticks += 1
        if end_ns is not None and now_ns >= end_ns:
            break
        k += 1
        deadline = start_ns + k * tick_ns
        after = clock.now_ns()
        if after > deadline:
            overruns += 1
            k = (after - start_ns) // tick_ns + 1
            deadline = start_ns + k * tick_ns
        if end_ns is not None:
            deadline = min(deadline, end_ns)
        clock.sleep_until_ns(deadline)
        max_late_ns = max(max_late_ns, clock.now_ns() - deadline)
    return RealtimeSummary(
        duration_s=elapsed_ns / NS_PER_S,
        ticks=ticks,
        overruns=overruns,
        max_lateness_s=max_late_ns / NS_PER_S,
        frames_sent=sent,
        frames_skipped=devices.counters.skipped,
    )
