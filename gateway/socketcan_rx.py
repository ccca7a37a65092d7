"""SocketCAN receive with the kernel's drop counter (SO_RXQ_OVFL).

python-can's socketcan receive asserts that exactly one ancillary message (the timestamp)
arrives, so it cannot carry the overflow counter. When the counter is enabled the receive
thread reads the raw socket here instead: ``recvmsg`` with room for both control messages,
the frame parsed with python-can's own ``dissect_can_frame``. The counter is the kernel's
running total of frames dropped on this socket because its receive buffer was full.
"""

from __future__ import annotations

import logging
import select
import socket
import struct

import can

log = logging.getLogger(__name__)

SO_TIMESTAMPNS = 35
SO_RXQ_OVFL = 40
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CANFD_MTU = 72
CANFD_BRS = 0x01
CANFD_ESI = 0x02
_TIMESPEC = struct.Struct("@ll")
_U32 = struct.Struct("@I")
ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_U32.size)


def raw_socket_of(bus: can.BusABC) -> socket.socket | None:
    """The raw CAN socket of a socketcan bus, None for any other interface."""
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket) and sock.family == getattr(socket, "AF_CAN", -1):
        return sock
    return None


def enable_overflow_counter(sock: socket.socket) -> bool:
    """Ask the kernel to report drops with every frame. False (and a warning) if refused."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    except OSError as e:
        log.warning("SO_RXQ_OVFL not available (%s): kernel drops will not be counted", e)
        return False
    return True


def parse(
    frame: bytes, ancillary: list[tuple[int, int, bytes]], msg_flags: int, channel: str | None
) -> tuple[can.Message, int | None]:
    """A received frame and its control messages -> (message, kernel drop total or None)."""
    from can.interfaces.socketcan.socketcan import dissect_can_frame

    can_id, dlc, flags, data = dissect_can_frame(frame)
    timestamp = 0.0
    drops: int | None = None
    for level, kind, payload in ancillary:
        if level != socket.SOL_SOCKET:
            continue
        if kind == SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(payload)
            timestamp = sec + nsec * 1e-9
        elif kind == SO_RXQ_OVFL and len(payload) >= _U32.size:
            (drops,) = _U32.unpack_from(payload)
    extended = bool(can_id & CAN_EFF_FLAG)
    msg = can.Message(
        timestamp=timestamp,
        arbitration_id=can_id & (0x1FFFFFFF if extended else 0x7FF),
        is_extended_id=extended,
        is_remote_frame=bool(can_id & CAN_RTR_FLAG),
        is_error_frame=bool(can_id & CAN_ERR_FLAG),
        is_fd=len(frame) == CANFD_MTU,
        bitrate_switch=bool(flags & CANFD_BRS),
        error_state_indicator=bool(flags & CANFD_ESI),
        is_rx=not bool(msg_flags & socket.MSG_DONTROUTE),
        dlc=dlc,
        data=data,
        channel=channel,
    )
    return msg, drops


def recv(sock: socket.socket, timeout_s: float) -> tuple[can.Message | None, int | None]:
    """Wait up to ``timeout_s`` for one frame: (message or None, kernel drop total or None)."""
    ready, _, _ = select.select([sock], [], [], timeout_s)
    if not ready:
        return None, None
    frame, ancillary, msg_flags, addr = sock.recvmsg(CANFD_MTU, ANCILLARY_BYTES)
    channel = addr[0] if isinstance(addr, tuple) else None
    return parse(frame, ancillary, msg_flags, channel)
