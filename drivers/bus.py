"""Opening python-can buses from the config, and nothing else.

Buses are opened only with ``can.Bus(interface=..., channel=..., ignore_config=True)`` so that
no environment variable or ``~/can.conf`` leaks in. There is no wrapper around BusABC; the one
exception is ``udp_multicast``, opened as :class:`drivers.udp_multicast.HostUdpMulticastBus`
(python-can's bus, minus its own frames looped back, kept on this host).

``virtual`` is python-can's in-process bus: only buses of one process see each other (the
demo, the tests). Separate processes (``sim``, ``run``, ``face``, ``decode``) need socketcan
(vcan) or ``udp_multicast`` (``config/udp_multicast.yaml``).
"""

from __future__ import annotations

import logging
import socket
from collections.abc import Sequence
from typing import Any, Protocol

import can

from drivers.errors import BusError

log = logging.getLogger(__name__)


IN_PROCESS_ONLY = (
    "bus.interface 'virtual' is python-can's in-process bus: no other process (sim, run, face, "
    "decode, panel) sees its frames; separate processes need socketcan (vcan0) or udp_multicast "
    "(config/udp_multicast.yaml)"
)
"""The one-line note wherever the ``virtual`` interface is chosen for a process of its own."""


def in_process_note(interface: str) -> str | None:
    """:data:`IN_PROCESS_ONLY` for the ``virtual`` interface, None for any other."""
    return IN_PROCESS_ONLY if interface == "virtual" else None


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


def missing_channel_problem(
    cfg: BusSettings, interface: str | None, channel: str | None
) -> str | None:
    """The one line why an ``interface`` override needs its ``channel``, or None: the config's
    channel belongs to the config's interface (``--interface socketcan`` alone would open the
    virtual bus's channel name as a kernel device)."""
    iface = interface or cfg.interface
    if channel is None and iface != cfg.interface:
        return (
            f"interface {iface!r} needs a channel (--channel): the config's channel "
            f"{cfg.channel!r} is for its interface {cfg.interface!r}"
        )
    return None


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

    The config's channel belongs to the config's interface: an ``interface`` that differs
    from it needs its own ``channel`` (``--interface socketcan`` alone would otherwise open
    the virtual bus's channel name as a kernel device).

    Raises:
        BusError: the interface is unknown or the device is missing, naming both; or another
            interface than the config's without a channel.
    """
    problem = missing_channel_problem(cfg, interface, channel)
    if problem is not None:
        raise BusError(problem)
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
        if iface == "udp_multicast":
            from drivers.udp_multicast import HostUdpMulticastBus

            bus: can.BusABC = HostUdpMulticastBus(
                chan,
                receive_own_messages=receive_own_messages,
                fd=cfg.fd,
                can_filters=kwargs.get("can_filters"),
            )
        else:
            bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as e:
        raise BusError(f"cannot open CAN bus interface={iface!r} channel={chan!r}: {e}") from e
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket):
        set_receive_buffer(sock, cfg.receive_buffer_bytes, label=str(chan))
    return bus


SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
RMEM_MAX_PATH = "/proc/sys/net/core/rmem_max"


def _rmem_max() -> int | None:
    try:
        with open(RMEM_MAX_PATH, encoding="ascii") as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return None


def set_receive_buffer(
    sock: socket.socket, requested_bytes: int, *, force: bool = True, label: str = ""
) -> int:
    """Ask for a receive buffer of ``requested_bytes`` and return what the kernel granted (B).

    With ``force`` SO_RCVBUFFORCE is tried first: it passes ``net.core.rmem_max`` but needs
    CAP_NET_ADMIN (EPERM otherwise, then plain SO_RCVBUF, which the kernel silently caps at
    ``rmem_max``). The size is read back (Linux reports twice the usable request, its
    bookkeeping overhead included) and a warning names the shortfall and the fix when the
    granted size is smaller than requested.
    """
    forced = False
    if force:
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, requested_bytes)
            forced = True
        except OSError:
            forced = False  # no CAP_NET_ADMIN: fall back to the capped request
    if not forced:
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, requested_bytes)
        except OSError as e:
            log.warning("could not set SO_RCVBUF=%d on %s: %s", requested_bytes, label, e)
    granted = int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    if granted < requested_bytes:
        rmem = _rmem_max()
        log.warning(
            "CAN receive buffer on %s: %d B requested, %d B granted (net.core.rmem_max=%s, "
            "no CAP_NET_ADMIN for SO_RCVBUFFORCE): a burst can overflow it. Raise the limit "
            "with `sysctl -w net.core.rmem_max=%d` or run with CAP_NET_ADMIN",
            label or "socket",
            requested_bytes,
            granted,
            "?" if rmem is None else rmem,
            requested_bytes,
        )
    else:
        log.info(
            "CAN receive buffer on %s: %d B granted for %d B requested%s",
            label or "socket",
            granted,
            requested_bytes,
            " (SO_RCVBUFFORCE)" if forced else "",
        )
    return granted


def receive_buffer_size(bus: can.BusABC) -> int | None:
    """The receive buffer the kernel holds for ``bus``'s socket (B), None without a socket."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    try:
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError:
        return None
