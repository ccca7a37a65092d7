"""Opening python-can buses from the config, and nothing else.

Buses are opened only with ``can.Bus(interface=..., channel=..., ignore_config=True)`` so that
no environment variable or ``~/can.conf`` leaks in. There is no wrapper around BusABC.
"""

from __future__ import annotations

import logging
import socket
from collections.abc import Sequence
from typing import Any, Protocol

import can

from drivers.errors import BusError

log = logging.getLogger(__name__)


class BusSettings(Protocol):
    """What :func:`open_bus` reads of the bus configuration (``gateway.config.BusConfig``)."""

    @property
    def interface(self) -> str:
        """python-can interface name."""

    @property
    def channel(self) -> str:
        """python-can channel."""

    @property
    def bitrate_bit_s(self) -> int:
        """Nominal bit rate, in bit/s."""

    @property
    def fd(self) -> bool:
        """CAN FD mode."""

    @property
    def data_bitrate_bit_s(self) -> int | None:
        """CAN FD data-phase bit rate, in bit/s, or None."""

    @property
    def receive_buffer_bytes(self) -> int:
        """SO_RCVBUF to request, in bytes."""


def open_bus(
    cfg: BusSettings,
    *,
    interface: str | None = None,
    channel: str | None = None,
    can_filters: Sequence[dict[str, Any]] | None = None,
    receive_own_messages: bool = False,
) -> can.BusABC:
    """Open the configured bus (optionally overriding interface and channel).

    On socketcan the receive buffer (SO_RCVBUF) is raised to ``cfg.receive_buffer_bytes``.

    Raises:
        BusError: the interface is unknown or the device is missing, naming both.
    """
    iface = interface or cfg.interface
    chan = channel or cfg.channel
    kwargs: dict[str, Any] = {
        "interface": iface,
        "channel": chan,
        "ignore_config": True,
        "receive_own_messages": receive_own_messages,
    }
    if iface != "virtual":
        kwargs["bitrate"] = cfg.bitrate_bit_s
        kwargs["fd"] = cfg.fd
        if cfg.data_bitrate_bit_s is not None:
            kwargs["data_bitrate"] = cfg.data_bitrate_bit_s
    if can_filters is not None:
        kwargs["can_filters"] = list(can_filters)
    try:
        bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as e:
        raise BusError(f"cannot open CAN bus interface={iface!r} channel={chan!r}: {e}") from e
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket):
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, cfg.receive_buffer_bytes)
        except OSError as e:
            log.warning("could not set SO_RCVBUF=%d on %s: %s", cfg.receive_buffer_bytes, chan, e)
    return bus
