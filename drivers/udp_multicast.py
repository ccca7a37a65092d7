"""python-can's ``udp_multicast`` bus, minus its own frames: CAN between processes of one host.

python-can's :class:`~can.interfaces.udp_multicast.UdpMulticastBus` (4.x) is the one
interface of python-can that connects separate processes without SocketCAN (``virtual`` is
in-process only). It sends and receives on one socket bound to the group's port, and the
kernel loops every datagram it sends back to every member on the host, the sender included:
a gateway on it reads its own valve commands back, and its foreign-master check
(``FOREIGN_MASTER``: a frame on the gateway's own command id comes from another master)
trips at once. python-can cannot tell them apart: ``receive_own_messages=True`` raises,
``msg.is_rx`` is never set, its receive drops the sender's address, and that address would
not help anyway: every member sends from the group's port on the same host address.

Measured on Linux 6.x (network namespaces; ``tests/test_udp_multicast.py`` keeps checking
it): ``IP_MULTICAST_LOOP`` off on the sending socket stops the looped-back copy to *every*
local socket on an Ethernet-like interface, so the other processes on the host lose the
frames too, and on the loopback device it changes nothing (lo's own transmit delivers the
frame back to every member, the sender included). It is no way to drop only one's own.

:class:`HostUdpMulticastBus` therefore sends from a second socket of its own: bound to an
ephemeral port without ``SO_REUSEADDR``/``SO_REUSEPORT`` (no other socket can hold that
address) and connected to the group (its source address is fixed). The kernel reports each
datagram's source address; one from exactly this bus's sending address is this bus's own
frame, any other is not. Own frames are dropped (socketcan's default,
``receive_own_messages=False``) or, with ``receive_own_messages=True``, delivered with
``is_rx=False``; every other frame has ``is_rx=True`` whatever the datagram says.

The trade-off, against the alternative of matching exact echoes (remember each frame sent and
swallow one identical copy arriving within a window): that needs a window to guess, a late
echo (a stalled receive thread) then counts as a foreign master, and an attacker's exact copy
of our frame within the window is indistinguishable from the echo. The source address needs
no window and sees every copy from elsewhere, identical or not. What it cannot tell apart:
a process on this host with CAP_NET_RAW forging this bus's source address and port (such a
process can equally send anything on socketcan). A remote host cannot: Linux drops a packet
that arrives from the network with one of the host's own addresses as its source
(``net.ipv4.conf.*.accept_local=0``, the default). udp_multicast is for simulation and
development; a machine runs on socketcan.

The hop limit (IPv4 TTL) is 0 by default: the frames never leave this host, so two
developers on one LAN with the same group do not drive each other's simulated machines.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import struct
import time
from typing import Any

import can
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

_log = logging.getLogger(__name__)

HOST_ONLY_HOP_LIMIT = 0
"""Multicast hop limit / TTL 0: delivered to the members on this host, never transmitted."""


class HostUdpMulticastBus(UdpMulticastBus):
    """python-can's udp_multicast bus that knows its own frames by their source address.

    Args:
        channel: the multicast group, an IPv4 (224.0.0.0/4) or IPv6 (ff00::/8) address.
        port: the group's UDP port.
        hop_limit: IPv4 TTL / IPv6 hop limit of the frames sent; 0 (the default) keeps them
            on this host.
        receive_own_messages: deliver this bus's own frames (``is_rx=False``) instead of
            dropping them.
        fd: CAN FD frames allowed.
        kwargs: passed to :class:`can.BusABC` (``can_filters``, ...).

    Raises:
        can.CanInitializationError: the sockets cannot be opened, joined or connected.
    """

    def __init__(
        self,
        channel: str = UdpMulticastBus.DEFAULT_GROUP_IPv4,
        port: int = 43113,
        hop_limit: int = HOST_ONLY_HOP_LIMIT,
        receive_own_messages: bool = False,
        fd: bool = True,
        **kwargs: Any,
    ) -> None:
        try:
            super().__init__(channel, port=port, hop_limit=hop_limit, fd=fd, **kwargs)
        except can.CanInitializationError as e:
            self._is_shutdown = True  # nothing is left open: no "not properly shut down"
            cause = e.__cause__
            why = f"{e}: {cause}" if cause is not None else str(e)
            raise can.CanInitializationError(
                f"{why} (the host needs a route for the group, e.g. a default route, or "
                "`ip route add 239.0.0.0/8 dev lo`)"
            ) from e
        self._receive_own = receive_own_messages
        ipv4 = self._multicast.ip_version == 4
        family = socket.AF_INET if ipv4 else socket.AF_INET6
        try:
            tx = socket.socket(family, socket.SOCK_DGRAM)
        except OSError as e:
            super().shutdown()
            raise can.CanInitializationError(f"cannot open the sending socket: {e}") from e
        try:
            hops = struct.pack("@I", hop_limit)
            if ipv4:
                tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, hops)
                tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            else:
                tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, hops)
                tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP, 1)
            tx.bind(("0.0.0.0", 0) if ipv4 else ("::", 0))  # an ephemeral port of its own
            tx.connect((channel, port))  # fixes the source address the receivers see
            name = tx.getsockname()
        except OSError as e:
            tx.close()
            super().shutdown()
            raise can.CanInitializationError(
                f"cannot open the sending socket to {channel} port {port}: {e}"
            ) from e
        self._tx = tx
        self.malformed_datagrams = 0
        """Datagrams on the group port that were no CAN frame: dropped, counted."""
        self.own_address: tuple[str, int] = (str(name[0]), int(name[1]))
        """This bus's sending address (host address, UDP port): what its frames come from."""
        self.channel_info = f"udp_multicast {channel} port {port} (hop limit {hop_limit})"

    def is_own(self, sender: tuple[Any, ...]) -> bool:
        """Whether a datagram from ``sender`` (the kernel's source address) is this bus's."""
        return (str(sender[0]), int(sender[1])) == self.own_address

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """The next frame from another sender (or an own one, ``is_rx=False``, when
        receiving own messages) within ``timeout`` s; own frames skipped do not end the
        wait early, so a non-blocking read (0 s) still drains everything queued."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            result = self._multicast.recv(left)
            if not result:
                return None, False
            data, sender, stamp = result
            own = self.is_own(sender)
            if own and not self._receive_own:
                continue
            try:
                msg = unpack_message(
                    data, replace={"timestamp": stamp, "is_rx": not own}, check=True
                )
            except Exception as e:  # anything on the group port may send anything
                # A datagram that is no frame is dropped and counted, as a malformed frame is:
                # python-can raises here, which would end the receive thread (and trip).
                self.malformed_datagrams += 1
                n = self.malformed_datagrams
                if n & (n - 1) == 0:  # the 1st, 2nd, 4th, ...: a flood logs a few lines
                    _log.warning(
                        "udp_multicast: dropped %d datagram(s) that are no CAN frame "
                        "(last from %s: %s)",
                        n,
                        sender[:2],
                        e,
                    )
                continue
            if self._can_protocol is not can.CanProtocol.CAN_FD and msg.is_fd:
                continue
            return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` to the group from this bus's own sending socket (``timeout`` in s)."""
        if self._can_protocol is not can.CanProtocol.CAN_FD and msg.is_fd:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        data = pack_message(msg)
        try:
            self._tx.settimeout(timeout)
            sent = self._tx.send(data)
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as e:
            raise can.CanOperationError(f"failed to send via socket: {e}", e.errno) from e
        if sent < len(data):
            raise can.CanTimeoutError()

    def shutdown(self) -> None:
        """Close both sockets (never raises)."""
        super().shutdown()
        with contextlib.suppress(OSError):
            self._tx.close()
