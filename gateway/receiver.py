"""The one receive path: frames in, latest-value slots out, stamped with their receive time.

Every reading is timed by its kernel receive timestamp where one exists (socketcan:
SO_TIMESTAMPNS, python-can's ``msg.timestamp``), by the receive clock only where none does
(python-can's ``virtual`` bus, simulated time). The kernel stamp is wall-clock
(CLOCK_REALTIME) while the loop runs on a monotonic clock: at receipt the frame's age on the
wall clock (``wall_s() - msg.timestamp``) is subtracted from the loop clock, so a frame that
waited in the socket's queue (a stalled receive thread, a start-up backlog) keeps its true
age. Frames stamped before the receive path started are the start-up backlog: drained,
counted and recorded, never applied. A gap between two frames of one device stays visible
(:attr:`gateway.inputs.Slot.max_gap_s`) even when both were read within one tick.

A socket does not always deliver its frames in kernel-stamp order: the kernel puts each
frame on the backlog of the CPU that received (on vcan: sent) it, so a sender that moves
between CPUs can be read out of order (the hil guest's candump witness saw it). A valid
reading stamped before the one its slot already holds is counted (``BusHealth.reordered``)
and recorded, never applied: a slot's receive time never goes back. Its e-stop and STOP
bits, and an NMT BOOTUP or STOPPED, still count.

:class:`Receiver` routes each frame through the codecs into its device's :class:`Slot` under a
lock; the loop takes one consistent :class:`Snapshot` per tick. It runs two ways:

- in a :class:`ReceiveThread` against a live bus (real time), whose failure is never silent:
  it is logged, recorded in the snapshot's health and trips the gateway;
- synchronously with :meth:`Receiver.drain` in simulated time (tests, benchmarks, the
  faster-than-real-time demo).

On socketcan the kernel's receive-queue overflow counter (SO_RXQ_OVFL) is enabled and read
with each frame (:mod:`gateway.socketcan_rx`); python-can's own receive path cannot carry it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import can

from drivers import e2e
from drivers.codecs import Codecs
from drivers.common import Invalid
from drivers.contracts import Device
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from drivers.plc import PlcCommand, PlcMode
from drivers.secoc import PlcAuth, verify
from drivers.valve import ValveStatus
from gateway import can_errors
from gateway.busload import LoadCounter
from gateway.inputs import HEARTBEAT_NODES, BusHealth, PlcTraffic, Slot, Snapshot

if TYPE_CHECKING:
    from gateway.buslink import BusLink
    from gateway.plc_auth import PlcAuthSettings
from gateway.plc_confirm import ConfirmPolicy, ConfirmState, on_frame

log = logging.getLogger(__name__)

MAX_AUTH_PENDING = 4
"""Command frames at most waiting for their PLC_AUTH (``plc.authentication: secoc``); one
more rejects the oldest."""


@dataclass(frozen=True, slots=True)
class _AwaitingAuth:
    """A CRC-valid PLC command frame waiting for its PLC_AUTH: the frame, its reading and
    its receive time (s, loop clock)."""

    msg: can.Message
    command: PlcCommand
    rx_s: float


FrameListener = Callable[[can.Message, Device, object], None]
"""Called with every received frame, its device and its reading or Invalid (e.g. the
recorder's enqueue). It must not block."""


class Receiver:
    """Latest-value slots for every device, filled from frames.

    Args:
        codecs: the configuration's codecs.
        now_s: the loop clock in s; every slot is stamped with it on receipt (minus the
            frame's age by its kernel stamp, where it has one).
        listener: optional callback for every frame (must not block).
        e2e_max_delta: the largest accepted alive-counter increment of the PLC command
            (``safety.e2e_max_delta_counter``); a frame beyond it, or a repeated counter, is
            an E2E error and its content is not used (its e-stop and STOP still count).
        wall_s: the wall clock in s (CLOCK_REALTIME, what kernel stamps are on); injected in
            tests with the loop clock.
        late_after_s: staleness limit per device, in s:
            a frame older than its limit when read is counted in ``BusHealth.late``.
        plc_rate_window_s: window of the PLC frame-rate count
            (``safety.plc_rate_window_s``), in s: see ``PlcTraffic.window_frames_peak``.
        plc_confirm: how a PLC command is confirmed before safety acts on it
            (:mod:`gateway.plc_confirm`; default: 3 frames, ``e2e_max_delta``); every frame
            on the PLC id goes through it, in reading order, with its receive time.
        plc_auth: with ``plc.authentication: secoc`` (:mod:`gateway.plc_auth`), the key and
            the bound: a CRC-valid PLC command frame is trusted (E2E counter check, slot,
            confirmation) only once a PLC_AUTH frame arriving within ``timeout_s`` of it
            verifies it (:func:`drivers.secoc.verify`) with a freshness strictly greater than
            the last accepted one; otherwise it is an E2E-style error (counted in
            ``PlcTraffic.e2e_errors``, it restarts the confirmation count and counts toward
            FOREIGN_PLC), and its STOP still acts (a STOP is taken from any CRC-valid frame).
            Its e-stop and STOP bits are counted on arrival, before any authentication:
            stopping never waits for, nor depends on, the authenticator. None (``none``):
            E2E only, and a PLC_AUTH frame is an unknown id, as without this option.
    """

    def __init__(
        self,
        codecs: Codecs,
        now_s: Callable[[], float],
        listener: FrameListener | None = None,
        *,
        e2e_max_delta: int = 2,
        wall_s: Callable[[], float] = time.time,
        late_after_s: Mapping[Device, float] | None = None,
        plc_rate_window_s: float = 1.0,
        plc_confirm: ConfirmPolicy | None = None,
        plc_auth: PlcAuthSettings | None = None,
    ) -> None:
        self._codecs = codecs
        self._now_s = now_s
        self._wall_s = wall_s
        self._late_after = dict(late_after_s or {})
        self._start_wall_s: float | None = None
        self._backlog_open = False
        self._listener = listener
        self._lock = threading.Lock()
        self._encoder: Slot[EncoderReading] = Slot()
        self._loadcell: Slot[LoadCellReading] = Slot()
        self._valve: Slot[ValveStatus] = Slot()
        self._plc: Slot[PlcCommand] = Slot()
        self._heartbeats: dict[str, Slot[Heartbeat]] = {n: Slot() for n in HEARTBEAT_NODES}
        self._health = BusHealth()
        self._hb_route = {Device.heartbeat(n): n for n in HEARTBEAT_NODES}
        self._plc_traffic = PlcTraffic()
        self._plc_e2e = e2e.E2EState()
        self._plc_rate_window_s = plc_rate_window_s
        self._plc_rx_window: deque[float] = deque()
        self._e2e_max_delta = e2e_max_delta
        self._confirm_policy = plc_confirm or ConfirmPolicy(max_delta=e2e_max_delta)
        self._confirm = ConfirmState()
        self._auth = plc_auth
        self._auth_pending: list[_AwaitingAuth] = []
        self._freshness: int | None = None
        """The freshness of the last command trusted (``plc.authentication: secoc``)."""
        self._nmt_lost: dict[str, int] = {n: 0 for n in HEARTBEAT_NODES}
        self.load = LoadCounter()
        """Bits on the wire per id (received frames, and sent ones via :meth:`count_sent`)."""

    def mark_start(self) -> None:
        """The receive path starts now: kernel-stamped frames from before are the start-up
        backlog (drained and counted, not acted on)."""
        self._start_wall_s = self._wall_s()
        self._backlog_open = True

    def ingest(self, msg: can.Message, *, kernel_stamped: bool = False) -> None:
        """Route one frame into its slot. Never raises on a frame's content.

        Args:
            msg: the frame.
            kernel_stamped: ``msg.timestamp`` is the kernel's receive stamp (wall clock, s);
                the reading is then timed by it, else by the receive clock.
        """
        if msg.is_error_frame:  # the controller's state, current even from the backlog
            self._ingest_error(msg)
            return
        now = self._now_s()
        age = 0.0
        stamp = float(msg.timestamp)
        if kernel_stamped and stamp > 0.0 and math.isfinite(stamp):
            age = max(0.0, self._wall_s() - stamp)
            start = self._start_wall_s
            if start is not None and stamp < start:
                self._drain_backlog(msg)
                return
        if self._backlog_open:
            self._backlog_open = False
            if self._health.backlog:
                log.warning(
                    "start-up backlog: %d frame(s) queued before the receive path started were "
                    "drained and counted, not acted on",
                    self._health.backlog,
                )
        rx = now - age
        self.load.add(msg)
        name, reading = self._codecs.decode(msg)
        if name == Device.PLC_AUTH and self._auth is None:  # the option off: as before it
            name, reading = (
                Device.UNKNOWN,
                Invalid(stamp, msg.arbitration_id, f"unknown id 0x{msg.arbitration_id:X}"),
            )
        limit = self._late_after.get(name)
        now = rx
        with self._lock:
            h = self._health
            h = replace(h, frames=h.frames + 1)
            out_of_order = False
            if limit is not None and age > limit:
                h = replace(h, late=h.late + 1)
            if name == Device.UNKNOWN:
                h = replace(h, unknown=h.unknown + 1)
            elif name == Device.VALVE_COMMAND:
                # Our own socket never receives our own frames (socketcan without
                # receive_own_messages; udp_multicast drops them by their source address,
                # drivers.udp_multicast): this is another master.
                h = replace(h, foreign_commands=h.foreign_commands + 1)
            elif name == Device.ENCODER:
                self._encoder, out_of_order = _apply(self._encoder, reading, EncoderReading, now)
            elif name == Device.LOADCELL:
                self._loadcell, out_of_order = _apply(self._loadcell, reading, LoadCellReading, now)
            elif name == Device.VALVE:
                self._valve, out_of_order = _apply(self._valve, reading, ValveStatus, now)
            elif name == Device.PLC:
                out_of_order = self._ingest_plc(msg, reading, now)
            elif name == Device.PLC_AUTH:
                out_of_order = self._ingest_plc_auth(reading, now)
            elif name in self._hb_route:
                node = self._hb_route[name]
                self._heartbeats[node], out_of_order = _apply(
                    self._heartbeats[node], reading, Heartbeat, now
                )
                if isinstance(reading, Heartbeat) and reading.state in (
                    NmtState.BOOTUP,
                    NmtState.STOPPED,
                ):
                    self._nmt_lost[node] += 1
            if out_of_order:
                h = replace(h, reordered=h.reordered + 1)
            self._health = h
        self._notify(msg, name, reading)

    def _ingest_error(self, msg: can.Message) -> None:
        """An error frame: its classes counted, the controller's state followed."""
        frame = can_errors.decode_message(msg)
        with self._lock:
            h = self._health
            counts = can_errors.fold(h.can_errors, frame)
            self._health = replace(
                h,
                frames=h.frames + 1,
                error_frames=h.error_frames + 1,
                can_errors=counts,
                bus_off=counts.state == can_errors.ErrorState.BUS_OFF,
            )
        if frame.state is not None and frame.state != h.can_errors.state:
            log.warning("CAN controller %s: %s", frame.state.name, frame.describe())
        self._notify(msg, Device.ERROR, None)

    def _ingest_plc(self, msg: can.Message, reading: object, now: float) -> bool:
        """One frame on the PLC command id (lock held): e-stop/STOP from every frame, the
        E2E counter check, and the slot only from a frame that passes it. True for a command
        stamped before the slot's (read out of order): its bits count, nothing else. With
        authentication, a CRC-valid command waits for its PLC_AUTH (its bits count now)."""
        t = self._plc_traffic
        estop_bit, _ = self._codecs.plc_command.raw_stop_bits(msg)
        self._plc_rx_window.append(now)
        in_window = self._plc_window_count(now)
        last_estop = t.last_estop_rx_s
        if estop_bit and (last_estop is None or now > last_estop):  # never moves back
            last_estop = now
        t = replace(
            t,
            frames=t.frames + 1,
            window_frames_peak=max(t.window_frames_peak, in_window),
            estop_frames=t.estop_frames + int(estop_bit),
            last_estop_rx_s=last_estop,
        )
        if isinstance(reading, PlcCommand) and reading.mode == PlcMode.STOP:
            last_stop = t.last_stop_rx_s
            last_stop = now if last_stop is None else max(last_stop, now)  # never moves back
            t = replace(t, stop_frames=t.stop_frames + 1, last_stop_rx_s=last_stop)
        self._plc_traffic = t
        if self._auth is not None:
            self._expire_auth(now)
            if isinstance(reading, PlcCommand):
                self._await_auth(_AwaitingAuth(msg, reading, now))
                return False
        return self._accept_plc(msg, reading, now)

    def _accept_plc(self, msg: can.Message, reading: object, now: float) -> bool:
        """A frame on the PLC command id, trusted as far as E2E goes (lock held): the counter
        check, the slot, the confirmation. True for a command read out of order."""
        t = self._plc_traffic
        out_of_order = isinstance(reading, PlcCommand) and self._plc.holds_later(now)
        e2e_error = isinstance(reading, Invalid)
        if isinstance(reading, PlcCommand) and not out_of_order:  # else: only its bits count
            self._plc_e2e, status = e2e.check(self._plc_e2e, reading.counter, self._e2e_max_delta)
            e2e_error = status.is_error
            if status.is_error:
                t = replace(
                    t,
                    e2e_errors=t.e2e_errors + 1,
                    last_e2e_error=f"PLC command counter {reading.counter}: {status.value}",
                )
            else:
                self._plc = self._plc.updated(reading, now)
        elif isinstance(reading, Invalid):
            self._plc = self._plc.invalidated(reading)
            t = replace(t, e2e_errors=t.e2e_errors + 1, last_e2e_error=reading.reason)
        self._plc_traffic = self._confirm_plc(t, msg, reading, now, e2e_error, out_of_order)
        return out_of_order

    # -- SecOC-style authentication (plc.authentication: secoc) --------------------------------

    def _await_auth(self, frame: _AwaitingAuth) -> None:
        """Hold a CRC-valid command until its PLC_AUTH (lock held)."""
        self._auth_pending.append(frame)
        while len(self._auth_pending) > MAX_AUTH_PENDING:
            self._reject_plc(
                self._auth_pending.pop(0),
                f"more than {MAX_AUTH_PENDING} commands waiting for their PLC_AUTH",
            )

    def _expire_auth(self, now: float) -> None:
        """Reject every command that waited more than the bound for its PLC_AUTH (lock
        held); ``now`` in s on the loop clock."""
        if self._auth is None or not self._auth_pending:
            return
        bound = self._auth.timeout_s
        late = [f for f in self._auth_pending if now - f.rx_s > bound]
        if not late:
            return
        self._auth_pending = [f for f in self._auth_pending if now - f.rx_s <= bound]
        for f in late:
            self._reject_plc(f, f"no PLC_AUTH within {bound:g} s")

    def _ingest_plc_auth(self, reading: object, now: float) -> bool:
        """One PLC_AUTH frame (lock held): the command it verifies is trusted, every other
        command waiting is rejected. True if that command was read out of order."""
        auth = self._auth
        assert auth is not None  # ingest remaps PLC_AUTH to unknown without authentication
        self._expire_auth(now)
        if not isinstance(reading, PlcAuth):
            why = reading.reason if isinstance(reading, Invalid) else "undecodable PLC_AUTH"
            self._auth_failed(why)
            return False
        waiting = self._auth_pending
        match = next(
            (
                i
                for i, f in enumerate(waiting)
                if verify(
                    auth.key,
                    f.msg.arbitration_id,
                    bytes(f.msg.data),
                    reading.freshness,
                    reading.mac,
                )
            ),
            None,
        )
        if match is None:
            self._auth_failed(
                f"PLC_AUTH freshness {reading.freshness}: its MAC verifies none of the "
                f"{len(waiting)} command(s) waiting"
            )
            return False
        self._auth_pending = []
        out_of_order = False
        for i, f in enumerate(waiting):
            if i < match:
                self._reject_plc(f, "another command's PLC_AUTH came first")
            elif i > match:
                self._reject_plc(f, "sent between another command and its PLC_AUTH")
            elif self._freshness is not None and reading.freshness <= self._freshness:
                self._reject_plc(
                    f,
                    f"freshness {reading.freshness} not greater than the last accepted "
                    f"{self._freshness}: a replay",
                )
            else:
                self._freshness = reading.freshness
                t = self._plc_traffic
                self._plc_traffic = replace(t, auth_ok=t.auth_ok + 1)
                out_of_order = self._accept_plc(f.msg, f.command, f.rx_s)
        return out_of_order

    def _auth_failed(self, why: str) -> None:
        t = self._plc_traffic
        self._plc_traffic = replace(t, auth_failures=t.auth_failures + 1, last_auth_failure=why)

    def _reject_plc(self, frame: _AwaitingAuth, why: str) -> None:
        """A command not authenticated (lock held): an E2E-style error; its STOP still acts
        through the confirmation (and its bits were counted on arrival)."""
        t = self._plc_traffic
        c = frame.command
        t = replace(
            t,
            e2e_errors=t.e2e_errors + 1,
            last_e2e_error=f"PLC command counter {c.counter}: not authenticated ({why})",
            auth_failures=t.auth_failures + 1,
            last_auth_failure=why,
        )
        reordered = self._plc.holds_later(frame.rx_s)
        self._plc_traffic = self._confirm_plc(t, frame.msg, c, frame.rx_s, True, reordered)

    def _confirm_plc(
        self,
        t: PlcTraffic,
        msg: can.Message,
        reading: object,
        now: float,
        e2e_error: bool,
        reordered: bool,
    ) -> PlcTraffic:
        """The frame through the command confirmation and the counter-takeover check
        (:mod:`gateway.plc_confirm`, lock held): ``t`` with their results."""
        if not isinstance(reading, PlcCommand | Invalid):
            return t
        command = reading if isinstance(reading, PlcCommand) else None
        self._confirm, taken = on_frame(
            self._confirm,
            self._confirm_policy,
            command,
            bytes(msg.data),
            now,
            e2e_error=e2e_error,
            reordered=reordered,
        )
        if taken is not None:
            t = replace(t, takeovers=t.takeovers + 1, last_takeover=taken)
        c = self._confirm
        return replace(
            t,
            confirmed=c.confirmed,
            pending=c.candidate,
            pending_frames=c.frames,
            confirm_restarts=c.restarts,
        )

    def _plc_window_count(self, until: float) -> int:
        """PLC command frames received within the rate window ending at ``until`` (loop
        clock, s), forgetting older ones (lock held). The times are in reading order, which
        is kernel-stamp order but for a frame read out of order, a few ms at most: the count
        is exact to that."""
        window = self._plc_rx_window
        while window and window[0] <= until - self._plc_rate_window_s:
            window.popleft()
        return len(window)

    def _drain_backlog(self, msg: can.Message) -> None:
        self.load.add(msg)
        name, reading = self._codecs.decode(msg)
        with self._lock:
            h = self._health
            self._health = replace(h, frames=h.frames + 1, backlog=h.backlog + 1)
        self._notify(msg, name, reading)

    def _notify(self, msg: can.Message, name: Device, reading: object) -> None:
        if self._listener is not None:
            try:
                self._listener(msg, name, reading)
            except Exception:  # a listener never takes the receive path down
                log.exception("frame listener failed")

    def add_overflows(self, dropped: int) -> None:
        """Account for frames the kernel dropped before we could read them."""
        if dropped > 0:
            with self._lock:
                self._health = replace(
                    self._health, rx_overflows=self._health.rx_overflows + dropped
                )

    def set_bus_off(self, bus_off: bool) -> None:
        """Record the controller's bus-off state."""
        with self._lock:
            self._health = replace(self._health, bus_off=bus_off)

    def count_sent(self, msg: can.Message) -> None:
        """A frame the gateway sent: its bits count in the bus load."""
        self.load.add(msg)

    def set_link(self, down: str | None, faults: int, reopens: int) -> None:
        """Record the link's state (:class:`gateway.buslink.BusLink` calls it)."""
        with self._lock:
            self._health = replace(
                self._health, link_down=down, link_faults=faults, reopens=reopens
            )

    def mark_failed(self, reason: str) -> None:
        """The receive path has died; the next snapshot says why (and safety trips)."""
        with self._lock:
            self._health = replace(self._health, receiver_failure=reason)

    def snapshot(self) -> Snapshot:
        """One consistent view of every slot, stamped with the loop clock.

        Each slot's gap window (``max_gap_s``) restarts: the loop takes one snapshot a tick.
        """
        now = self._now_s()
        with self._lock:
            self._expire_auth(now)
            traffic = self._plc_traffic
            in_window = self._plc_window_count(now)
            if in_window > traffic.window_frames_peak:
                # no new frame, or fewer: the window ending now still holds these
                traffic = replace(traffic, window_frames_peak=in_window)
            snap = Snapshot(
                now_s=now,
                encoder=self._encoder,
                loadcell=self._loadcell,
                valve=self._valve,
                plc=self._plc,
                heartbeats=dict(self._heartbeats),
                health=self._health,
                plc_traffic=traffic,
                nmt_lost=dict(self._nmt_lost),
            )
            self._encoder = self._encoder.gap_reset()
            self._loadcell = self._loadcell.gap_reset()
            self._valve = self._valve.gap_reset()
            self._plc = self._plc.gap_reset()
            if self._plc_traffic.window_frames_peak:
                self._plc_traffic = replace(self._plc_traffic, window_frames_peak=0)
            self._heartbeats = {n: s.gap_reset() for n, s in self._heartbeats.items()}
            return snap

    def drain(self, bus: can.BusABC, max_frames: int = 100_000) -> int:
        """Read every frame waiting on ``bus`` without blocking (simulated-time mode).

        Returns the number of frames read.
        """
        n = 0
        while n < max_frames:
            msg = bus.recv(timeout=0.0)
            if msg is None:
                break
            self.ingest(msg)
            n += 1
        return n


def _apply(slot: Slot[Any], reading: object, kind: type, now: float) -> tuple[Slot[Any], bool]:
    """``slot`` after ``reading`` received at ``now`` (s, loop clock), and whether that was a
    valid reading stamped before the one the slot holds (read out of order: not applied)."""
    if isinstance(reading, Invalid):
        return slot.invalidated(reading), False
    if isinstance(reading, kind):
        if slot.holds_later(now):
            return slot, True
        return slot.updated(reading, now), False
    return slot, False


class ReceiveThread(threading.Thread):
    """Receives from a live bus into a :class:`Receiver` until stopped or failed.

    ``on_idle`` is called whenever ``poll_s`` passes without a frame.

    Any exception ends the thread, is logged and is recorded with
    :meth:`Receiver.mark_failed` so the loop trips; nothing is swallowed silently. With a
    ``link`` (:class:`gateway.buslink.BusLink`), a link fault (ENETDOWN, ENODEV, ...) is
    reported to it instead (that trips too); the thread waits while the loop reopens the bus
    and then reads the new one.

    The bus-off state comes from the controller's error frames (:mod:`gateway.can_errors`):
    python-can's socketcan interface does not implement ``bus.state``.
    """

    def __init__(
        self,
        bus: can.BusABC,
        receiver: Receiver,
        poll_s: float = 0.05,
        on_idle: Callable[[], None] | None = None,
        link: BusLink | None = None,
    ) -> None:
        super().__init__(name="can-rx", daemon=True)
        self._bus = bus
        self._link = link
        self._receiver = receiver
        self._poll_s = poll_s
        self._on_idle = on_idle
        self._stop_event = threading.Event()
        self.failure: BaseException | None = None

    def stop(self) -> None:
        """Ask the thread to finish (within one poll interval)."""
        self._stop_event.set()

    def run(self) -> None:
        from gateway import socketcan_rx
        from gateway.buslink import link_errno

        link = self._link
        sock = socketcan_rx.raw_socket_of(self._bus)
        overflow = sock is not None and socketcan_rx.enable_overflow_counter(sock)
        kernel_stamped = sock is not None  # socketcan: msg.timestamp is SO_TIMESTAMPNS
        self._receiver.mark_start()
        last_drops = 0
        generation = 0 if link is None else link.generation
        try:
            while not self._stop_event.is_set():
                if link is not None:
                    if link.down is not None:  # the loop reopens it; nothing to read
                        self._stop_event.wait(self._poll_s)
                        continue
                    if link.generation != generation:  # reopened: read the new bus
                        generation = link.generation
                        for old in link.take_retired():
                            old.shutdown()
                        self._bus = link.bus
                        sock = socketcan_rx.raw_socket_of(self._bus)
                        overflow = sock is not None and socketcan_rx.enable_overflow_counter(sock)
                        last_drops = 0
                try:
                    if overflow and sock is not None:
                        msg, drops = socketcan_rx.recv(sock, self._poll_s)
                        if drops is not None:
                            self._receiver.add_overflows((drops - last_drops) & 0xFFFFFFFF)
                            last_drops = drops
                    else:
                        msg = self._bus.recv(timeout=self._poll_s)
                except (can.CanError, OSError) as e:
                    if link is None or link_errno(e) is None:
                        raise
                    link.fault(e, "receive")
                    continue
                if msg is not None:
                    self._receiver.ingest(msg, kernel_stamped=kernel_stamped)
                elif self._on_idle is not None:
                    self._on_idle()  # e.g. hand the recorder's batch over while the bus is quiet
                if sock is None:  # interfaces that implement bus.state (socketcan does not)
                    state = getattr(self._bus, "state", None)
                    if state is not None and state == can.BusState.ERROR:
                        self._receiver.set_bus_off(True)
        except Exception as e:
            self.failure = e
            reason = f"{type(e).__name__}: {e}"
            log.error("CAN receive thread failed: %s", reason, exc_info=True)
            self._receiver.mark_failed(reason)
