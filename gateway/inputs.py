"""Latest-value slots and the per-tick snapshot the loop reads.

The receive path (:mod:`gateway.receiver`) fills one :class:`Slot` per device, stamped with
its receive time on the loop's clock (by its kernel receive timestamp where there is one).
Once per tick the loop takes one consistent
:class:`Snapshot`; inside the loop, errors are values here (a stale slot, an invalid frame),
never exceptions.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Generic, TypeVar

from drivers.common import Invalid
from drivers.contracts import Node
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat
from drivers.loadcell import LoadCellReading
from drivers.plc import PlcCommand
from drivers.valve import ValveStatus
from gateway.can_errors import CanErrorCounts

R = TypeVar("R")


@dataclass(frozen=True, slots=True)
class Slot(Generic[R]):
    """The latest frame of one device.

    Attributes:
        value: the latest valid reading, or None before the first.
        rx_s: receive time of ``value``, in s on the loop clock, or None.
        invalid: the latest invalid frame, if it came after ``value``.
        invalid_streak: invalid frames received since the last valid one.
        count: valid frames received in all.
        max_gap_s: the longest interval between consecutive valid frames since the previous
            snapshot, in s: a gap on the wire stays visible even when the receive path read
            the frames on both sides of it within one tick (a backlog).
    """

    value: R | None = None
    rx_s: float | None = None
    invalid: Invalid | None = None
    invalid_streak: int = 0
    count: int = 0
    max_gap_s: float = 0.0

    def age_s(self, now_s: float) -> float:
        """Seconds since the latest valid frame (infinite if none)."""
        return float("inf") if self.rx_s is None else now_s - self.rx_s

    def holds_later(self, rx_s: float) -> bool:
        """The slot's value was received after ``rx_s`` (s, loop clock): a frame received at
        ``rx_s`` now was read out of order."""
        return self.rx_s is not None and rx_s < self.rx_s

    def updated(self, value: R, rx_s: float) -> Slot[R]:
        """This slot after a valid frame received at ``rx_s`` (s, loop clock)."""
        gap = 0.0 if self.rx_s is None else rx_s - self.rx_s
        return Slot(value, rx_s, None, 0, self.count + 1, max(self.max_gap_s, gap))

    def invalidated(self, invalid: Invalid) -> Slot[R]:
        """This slot after an invalid frame."""
        return Slot(
            self.value, self.rx_s, invalid, self.invalid_streak + 1, self.count, self.max_gap_s
        )

    def gap_reset(self) -> Slot[R]:
        """This slot with its gap window restarted (after a snapshot took it)."""
        return self if self.max_gap_s == 0.0 else replace(self, max_gap_s=0.0)


HEARTBEAT_NODES: tuple[Node, ...] = (Node.ENCODER, Node.LOADCELL, Node.VALVE, Node.PLC)
"""Nodes whose heartbeat the gateway supervises."""


@dataclass(frozen=True, slots=True)
class BusHealth:
    """Counters of the receive path (cumulative since start).

    Attributes:
        frames: frames received.
        unknown: frames with ids we do not know (filtered out on socketcan).
        foreign_commands: frames on the gateway's own valve-command COB-ID (another master).
        error_frames: CAN error frames.
        rx_overflows: frames the kernel dropped (SO_RXQ_OVFL), where the interface reports it.
        backlog: frames already queued when the receive path started (kernel-stamped before
            it): drained and counted, recorded, never applied to a slot.
        late: frames older than their device's staleness limit when read (applied with their
            true, old stamp, so they never count as presence).
        reordered: valid readings stamped before the one their slot already held (read out
            of kernel-stamp order): counted, never applied, so a slot's time never goes back.
        bus_off: the controller is bus-off (a CAN_ERR_BUSOFF error frame, no
            CAN_ERR_RESTARTED since).
        receiver_failure: why the receive path died, or None while it runs.
        can_errors: the error frames by class and the controller's state
            (:mod:`gateway.can_errors`).
        link_down: why the link is down (ENETDOWN, ENOBUFS, ...: see
            :mod:`gateway.buslink`) while it is being reopened, None while it is up.
        link_faults: link faults so far (each one trips).
        reopens: times the bus was reopened after a link fault.
    """

    frames: int = 0
    unknown: int = 0
    foreign_commands: int = 0
    error_frames: int = 0
    rx_overflows: int = 0
    backlog: int = 0
    late: int = 0
    reordered: int = 0
    bus_off: bool = False
    receiver_failure: str | None = None
    can_errors: CanErrorCounts = field(default_factory=CanErrorCounts)
    link_down: str | None = None
    link_faults: int = 0
    reopens: int = 0


@dataclass(frozen=True, slots=True)
class PlcTraffic:
    """Everything seen on the PLC command id, frame by frame (cumulative since start).

    The PLC slot keeps only the latest trusted frame; these counters let safety see what every
    frame between two ticks said, so that a later frame never hides an earlier e-stop or STOP.

    Attributes:
        frames: frames received on the PLC command id, valid or not.
        estop_frames: frames with the EmergencyStop bit set (raw bit, even in a frame that
            fails its CRC or counter check: fail-safe).
        last_estop_rx_s: receive time of the latest of those, in s on the loop clock, or None.
        stop_frames: CRC-valid frames requesting STOP (even with a counter error).
        e2e_errors: frames failing the E2E check: wrong CRC or length, repeated counter, or a
            counter jump beyond the tolerance (see :mod:`drivers.e2e`).
        last_e2e_error: the latest of those, in words.
        window_frames_peak: not cumulative: the most PLC command frames whose receive times
            (kernel stamps where the bus has them, in the loop clock) lie within one rate
            window (``safety.plc_rate_window_s``), over the windows ending at each frame
            received since the previous snapshot and the one ending at this snapshot; 0 if
            none. Timed by the stamps, a burst of frames that waited in the socket's queue (a
            stalled receive thread) counts at its true rate, and a second sender stays seen
            for one window after its last frame, also on ticks without a PLC frame.
        last_stop_rx_s: receive time of the latest CRC-valid frame requesting STOP, in s on
            the loop clock, or None (``safety.stop_hold_s`` holds from it).
        confirmed: the confirmed command (:mod:`gateway.plc_confirm`): the mode, set-point
            and manual current safety acts on, or None before the first.
        pending: the first frame of a request still waiting for confirmation, or None.
        pending_frames: its agreeing consecutive frames so far.
        confirm_restarts: requests abandoned before confirmation (an E2E error, a counter
            gap, a disagreeing frame).
        takeovers: frames showing that a second sender took the alive counter over (a
            repeated counter with different data, or the counter going back).
        last_takeover: the latest of those, in words.
        auth_ok: with ``plc.authentication: secoc``, command frames trusted because their
            PLC_AUTH verified with a fresh freshness value (0 without authentication).
        auth_failures: command frames not trusted (no PLC_AUTH in time, a MAC matching no
            command, a stale freshness) and PLC_AUTH frames that failed; each command frame
            among them is also an E2E error.
        last_auth_failure: the latest of those, in words.
    """

    frames: int = 0
    estop_frames: int = 0
    last_estop_rx_s: float | None = None
    stop_frames: int = 0
    e2e_errors: int = 0
    last_e2e_error: str | None = None
    window_frames_peak: int = 0
    last_stop_rx_s: float | None = None
    confirmed: PlcCommand | None = None
    pending: PlcCommand | None = None
    pending_frames: int = 0
    confirm_restarts: int = 0
    takeovers: int = 0
    last_takeover: str | None = None
    auth_ok: int = 0
    auth_failures: int = 0
    last_auth_failure: str | None = None


@dataclass(frozen=True, slots=True)
class Snapshot:
    """One consistent view of every slot, taken once per tick.

    Attributes:
        now_s: the loop clock when the snapshot was taken, in s.
    """

    now_s: float
    encoder: Slot[EncoderReading] = field(default_factory=Slot)
    loadcell: Slot[LoadCellReading] = field(default_factory=Slot)
    valve: Slot[ValveStatus] = field(default_factory=Slot)
    plc: Slot[PlcCommand] = field(default_factory=Slot)
    heartbeats: dict[str, Slot[Heartbeat]] = field(default_factory=dict)
    health: BusHealth = field(default_factory=BusHealth)
    plc_traffic: PlcTraffic = field(default_factory=PlcTraffic)
    nmt_lost: dict[str, int] = field(default_factory=dict)
    """Per node: heartbeats received reporting BOOTUP or STOPPED (the node lost its state)."""
