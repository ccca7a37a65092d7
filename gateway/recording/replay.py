"""Replay recorded ``/can/frames`` onto a bus with the original timing, scaled, or flat out.

For regression runs: the rx frames of a recording (what the plant sent) are played back onto
a bus so a gateway under test sees the same sensor traffic. Timing follows the recorded
timestamps divided by ``speed`` (1 = real time, 10 = ten times faster, 0 = no waiting);
gaps longer than ``max_gap_s`` (recorded time) are shortened to it. The clock and the sleep
are injected (tests run in simulated time). Times in s.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import can

__all__ = ["ReplayReport", "replay"]


@dataclass(frozen=True)
class ReplayReport:
    """``sent`` frames, ``send_errors`` (CanError on send), ``duration_s`` of the replay
    (by the injected clock), ``recorded_span_s`` between first and last frame replayed,
    ``max_late_s`` worst send lateness against its schedule."""

    sent: int
    send_errors: int
    duration_s: float
    recorded_span_s: float
    max_late_s: float


def replay(
    frames: Iterable[can.Message],
    bus: can.BusABC,
    *,
    speed: float = 1.0,
    max_gap_s: float | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    on_error: Callable[[can.Message, Exception], None] | None = None,
) -> ReplayReport:
    """Send ``frames`` (time-ordered) on ``bus`` on their recorded schedule / ``speed``.

    Each frame's ``channel`` is cleared before sending so SocketCAN sends it on ``bus``'s
    channel, never on the recorded one.
    """
    if speed < 0:
        raise ValueError("speed must be >= 0 (0 = as fast as possible)")
    start = clock()
    first_ts: float | None = None
    last_ts = 0.0
    skipped = 0.0
    prev_ts: float | None = None
    sent = errors = 0
    max_late = 0.0
    for msg in frames:
        ts = msg.timestamp
        if first_ts is None:
            first_ts = ts
        if prev_ts is not None and max_gap_s is not None and ts - prev_ts > max_gap_s:
            skipped += ts - prev_ts - max_gap_s
        prev_ts = ts
        last_ts = ts
        if speed > 0:
            due = start + (ts - first_ts - skipped) / speed
            wait = due - clock()
            if wait > 0:
                sleep(wait)
            max_late = max(max_late, clock() - due)
        msg.channel = None
        try:
            bus.send(msg)
            sent += 1
        except can.CanError as e:
            errors += 1
            if on_error is not None:
                on_error(msg, e)
    span = (last_ts - first_ts) if first_ts is not None else 0.0
    return ReplayReport(sent, errors, clock() - start, span, max_late)
