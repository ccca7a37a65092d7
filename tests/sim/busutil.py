"""Small helpers for the simulator's CAN tests."""

from __future__ import annotations

import can


def drain(bus: can.BusABC) -> list[can.Message]:
    """Every frame waiting on ``bus``, without blocking."""
    out: list[can.Message] = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out
