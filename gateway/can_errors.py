"""SocketCAN error frames, decoded by ``linux/can/error.h`` (pure: no I/O).

A CAN controller driver reports bus problems as error frames: ``can_id`` carries
``CAN_ERR_FLAG`` and the error *classes* (bits below), ``data`` the details. python-can hands
them over as ``Message(is_error_frame=True)`` with the class bits in ``arbitration_id``
(socketcan enables all of them: ``CAN_RAW_ERR_FILTER = CAN_ERR_MASK``).

:func:`decode` turns one frame into an :class:`ErrorFrame`; :func:`fold` adds it to the
running :class:`CanErrorCounts` (kept in :class:`gateway.inputs.BusHealth`), including the
controller's fault-confinement state (error-active, warning, passive, bus-off) as the
driver reports its changes (``can_change_state``), and TEC/REC where the frame carries them
(``CAN_ERR_CNT``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import IntEnum

import can

CAN_ERR_FLAG = 0x20000000
CAN_ERR_MASK = 0x1FFFFFFF

# Error classes (can_id).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
"""TX error counter in data[6], RX error counter in data[7] (Linux 5.x+)."""

# data[1]: controller problems (CAN_ERR_CRTL).
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

# data[2]: protocol violation types (CAN_ERR_PROT).
PROT_TYPES = {
    0x01: "bit",
    0x02: "form",
    0x04: "stuff",
    0x08: "bit0",
    0x10: "bit1",
    0x20: "overload",
    0x40: "active-error-announcement",
    0x80: "tx",
}
# data[3]: where in the frame (CAN_ERR_PROT).
PROT_LOCATIONS = {
    0x03: "SOF",
    0x02: "ID28-21",
    0x06: "ID20-18",
    0x04: "SRTR",
    0x05: "IDE",
    0x07: "ID17-13",
    0x0F: "ID12-05",
    0x0E: "ID04-00",
    0x0C: "RTR",
    0x0D: "RES1",
    0x09: "RES0",
    0x0B: "DLC",
    0x0A: "DATA",
    0x08: "CRC-SEQ",
    0x18: "CRC-DEL",
    0x19: "ACK-SLOT",
    0x1B: "ACK-DEL",
    0x1A: "EOF",
    0x12: "INTERMISSION",
}
# data[4]: transceiver status (CAN_ERR_TRX).
TRX_STATUS = {
    0x04: "CANH no wire",
    0x05: "CANH short to BAT",
    0x06: "CANH short to VCC",
    0x07: "CANH short to GND",
    0x40: "CANL no wire",
    0x50: "CANL short to BAT",
    0x60: "CANL short to VCC",
    0x70: "CANL short to GND",
    0x80: "CANL short to CANH",
}

CLASS_NAMES = {
    CAN_ERR_TX_TIMEOUT: "tx-timeout",
    CAN_ERR_LOSTARB: "lost-arbitration",
    CAN_ERR_CRTL: "controller",
    CAN_ERR_PROT: "protocol",
    CAN_ERR_TRX: "transceiver",
    CAN_ERR_ACK: "no-ack",
    CAN_ERR_BUSOFF: "bus-off",
    CAN_ERR_BUSERROR: "bus-error",
    CAN_ERR_RESTARTED: "restarted",
    CAN_ERR_CNT: "counters",
}

BUS_ERROR_CLASSES = CAN_ERR_TX_TIMEOUT | CAN_ERR_PROT | CAN_ERR_TRX | CAN_ERR_ACK | CAN_ERR_BUSERROR
"""Classes that mean a frame was corrupted or not delivered: counted toward the sustained
error rate (``safety.bus_errors_trip``). Lost arbitration is normal CAN operation; the
controller-state, bus-off and restart classes have reactions of their own."""


class ErrorState(IntEnum):
    """The controller's fault-confinement state (ISO 11898-1), as the driver reports it."""

    ACTIVE = 0
    WARNING = 1
    """TEC or REC >= 96."""
    PASSIVE = 2
    """TEC or REC >= 128: the node may no longer signal errors actively."""
    BUS_OFF = 3
    """TEC > 255: the node has left the bus until the controller is restarted."""


@dataclass(frozen=True, slots=True)
class ErrorFrame:
    """One decoded error frame.

    Attributes:
        classes: the error-class bits of ``can_id`` (``CAN_ERR_*``).
        lostarb_bit: the bit where arbitration was lost (data[0]), or None.
        ctrl: controller status bits (data[1], ``CAN_ERR_CRTL_*``).
        prot_type: protocol violation type bits (data[2]).
        prot_location: protocol violation location (data[3]).
        trx: transceiver status (data[4]).
        tec, rec: transmit / receive error counters (data[6], data[7]) when the frame
            carries ``CAN_ERR_CNT``, else None.
    """

    classes: int
    lostarb_bit: int | None = None
    ctrl: int = 0
    prot_type: int = 0
    prot_location: int = 0
    trx: int = 0
    tec: int | None = None
    rec: int | None = None

    def has(self, cls: int) -> bool:
        """The frame carries error class ``cls``."""
        return bool(self.classes & cls)

    @property
    def state(self) -> ErrorState | None:
        """The controller state this frame reports, None if it reports none."""
        if self.has(CAN_ERR_BUSOFF):
            return ErrorState.BUS_OFF
        if self.has(CAN_ERR_RESTARTED):
            return ErrorState.ACTIVE
        if self.has(CAN_ERR_CRTL):
            if self.ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                return ErrorState.PASSIVE
            if self.ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
                return ErrorState.WARNING
            if self.ctrl & CAN_ERR_CRTL_ACTIVE:
                return ErrorState.ACTIVE
        return None

    def describe(self) -> str:
        """The frame in words, e.g. ``protocol (stuff at DATA), TEC 8 REC 0``."""
        parts: list[str] = []
        for bit, name in CLASS_NAMES.items():
            if not self.has(bit) or bit == CAN_ERR_CNT:
                continue
            detail: list[str] = []
            if bit == CAN_ERR_LOSTARB and self.lostarb_bit:
                detail.append(f"bit {self.lostarb_bit}")
            elif bit == CAN_ERR_CRTL:
                detail += [
                    n
                    for b, n in (
                        (CAN_ERR_CRTL_RX_OVERFLOW, "rx-overflow"),
                        (CAN_ERR_CRTL_TX_OVERFLOW, "tx-overflow"),
                        (CAN_ERR_CRTL_RX_WARNING, "rx-warning"),
                        (CAN_ERR_CRTL_TX_WARNING, "tx-warning"),
                        (CAN_ERR_CRTL_RX_PASSIVE, "rx-passive"),
                        (CAN_ERR_CRTL_TX_PASSIVE, "tx-passive"),
                        (CAN_ERR_CRTL_ACTIVE, "back to error-active"),
                    )
                    if self.ctrl & b
                ]
            elif bit == CAN_ERR_PROT:
                kinds = [n for b, n in PROT_TYPES.items() if self.prot_type & b]
                where = PROT_LOCATIONS.get(self.prot_location)
                detail.append("/".join(kinds) + (f" at {where}" if where else ""))
            elif bit == CAN_ERR_TRX and self.trx:
                detail.append(TRX_STATUS.get(self.trx, f"0x{self.trx:02x}"))
            text = " ".join(d for d in detail if d)
            parts.append(f"{name} ({text})" if text else name)
        out = ", ".join(parts) or "unspecified"
        if self.tec is not None:
            out += f", TEC {self.tec} REC {self.rec}"
        return out


def decode(can_id: int, data: bytes | bytearray) -> ErrorFrame:
    """Decode an error frame's ``can_id`` (with or without ``CAN_ERR_FLAG``) and data."""
    d = bytes(data) + bytes(max(0, 8 - len(data)))
    classes = can_id & CAN_ERR_MASK
    cnt = bool(classes & CAN_ERR_CNT)
    return ErrorFrame(
        classes=classes,
        lostarb_bit=d[0] if classes & CAN_ERR_LOSTARB else None,
        ctrl=d[1] if classes & CAN_ERR_CRTL else 0,
        prot_type=d[2] if classes & CAN_ERR_PROT else 0,
        prot_location=d[3] if classes & CAN_ERR_PROT else 0,
        trx=d[4] if classes & CAN_ERR_TRX else 0,
        tec=d[6] if cnt else None,
        rec=d[7] if cnt else None,
    )


def decode_message(msg: can.Message) -> ErrorFrame:
    """Decode a python-can error frame (``is_error_frame``)."""
    return decode(int(msg.arbitration_id), msg.data)


def error_frame(classes: int, data: bytes = bytes(8), timestamp: float = 0.0) -> can.Message:
    """A python-can error frame as the kernel builds one (tests, benchmarks, injection)."""
    return can.Message(
        timestamp=timestamp,
        arbitration_id=classes & CAN_ERR_MASK,
        is_extended_id=False,
        is_error_frame=True,
        dlc=8,
        data=(bytes(data) + bytes(8))[:8],
    )


@dataclass(frozen=True, slots=True)
class CanErrorCounts:
    """Error frames by class, and the controller's state (cumulative since start).

    A frame carrying several classes counts in each. Attributes (all counts of frames):
        tx_timeout, lost_arbitration, protocol, transceiver, no_ack, bus_off, bus_error,
        restarted: frames of that class.
        rx_overflow, tx_overflow, rx_warning, tx_warning, rx_passive, tx_passive,
        back_to_active: controller (CAN_ERR_CRTL) frames with that bit in data[1].
        bus_errors: frames of a :data:`BUS_ERROR_CLASSES` class (the error rate).
        state: the controller state by the latest frame that reported one.
        tec, rec: the latest error counters a frame carried, None before any.
        last: the latest error frame, in words.
    """

    tx_timeout: int = 0
    lost_arbitration: int = 0
    protocol: int = 0
    transceiver: int = 0
    no_ack: int = 0
    bus_off: int = 0
    bus_error: int = 0
    restarted: int = 0
    rx_overflow: int = 0
    tx_overflow: int = 0
    rx_warning: int = 0
    tx_warning: int = 0
    rx_passive: int = 0
    tx_passive: int = 0
    back_to_active: int = 0
    bus_errors: int = 0
    state: ErrorState = ErrorState.ACTIVE
    tec: int | None = None
    rec: int | None = None
    last: str | None = None

    def as_record(self) -> dict[str, object]:
        """The counters as plain values (``state`` by name, unknown TEC/REC as -1)."""
        out: dict[str, object] = {
            f: getattr(self, f) for f in self.__slots__ if f not in ("state", "tec", "rec", "last")
        }
        out["state"] = self.state.name
        out["tec"] = -1 if self.tec is None else self.tec
        out["rec"] = -1 if self.rec is None else self.rec
        out["last"] = self.last or ""
        return out


COUNTED_CLASSES = (
    ("tx_timeout", CAN_ERR_TX_TIMEOUT),
    ("lost_arbitration", CAN_ERR_LOSTARB),
    ("protocol", CAN_ERR_PROT),
    ("transceiver", CAN_ERR_TRX),
    ("no_ack", CAN_ERR_ACK),
    ("bus_off", CAN_ERR_BUSOFF),
    ("bus_error", CAN_ERR_BUSERROR),
    ("restarted", CAN_ERR_RESTARTED),
)
COUNTED_CTRL = (
    ("rx_overflow", CAN_ERR_CRTL_RX_OVERFLOW),
    ("tx_overflow", CAN_ERR_CRTL_TX_OVERFLOW),
    ("rx_warning", CAN_ERR_CRTL_RX_WARNING),
    ("tx_warning", CAN_ERR_CRTL_TX_WARNING),
    ("rx_passive", CAN_ERR_CRTL_RX_PASSIVE),
    ("tx_passive", CAN_ERR_CRTL_TX_PASSIVE),
    ("back_to_active", CAN_ERR_CRTL_ACTIVE),
)


def fold(counts: CanErrorCounts, frame: ErrorFrame) -> CanErrorCounts:
    """``counts`` after one more error frame."""
    changes: dict[str, object] = {}
    for name, bit in COUNTED_CLASSES:
        if frame.classes & bit:
            changes[name] = getattr(counts, name) + 1
    if frame.classes & CAN_ERR_CRTL:
        for name, bit in COUNTED_CTRL:
            if frame.ctrl & bit:
                changes[name] = getattr(counts, name) + 1
    if frame.classes & BUS_ERROR_CLASSES:
        changes["bus_errors"] = counts.bus_errors + 1
    state = frame.state
    if state is not None:
        changes["state"] = state
    if frame.tec is not None:
        changes["tec"], changes["rec"] = frame.tec, frame.rec
    elif state in (ErrorState.ACTIVE,) and frame.classes & CAN_ERR_RESTARTED:
        changes["tec"], changes["rec"] = (0, 0) if counts.tec is not None else (None, None)
    changes["last"] = frame.describe()
    return replace(counts, **changes)  # type: ignore[arg-type]
