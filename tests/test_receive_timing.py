"""Findings 1-4: readings timed by kernel stamps, gaps, the start-up backlog, late frames,
kernel drops logged and recorded, and the receive buffer read back."""

from __future__ import annotations

import logging
import os
import socket
from typing import Any

import can
import pytest

from drivers.bus import set_receive_buffer
from drivers.codecs import Codecs, build_codecs
from drivers.contracts import Node
from drivers.e2e import COUNTER_MODULO
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from drivers.plc import PlcCommand, PlcMode
from drivers.valve import ValveStatus
from gateway.inputs import HEARTBEAT_NODES
from gateway.receiver import Receiver
from gateway.safety import Limits, SafetyInputs, SafetyState, State, TripCode
from gateway.safety import step as safety_step
from gateway.sim.composed import load_sim_config

WALL0 = 1_765_000_000.0  # wall clock (CLOCK_REALTIME), s
MONO0 = 100.0  # loop clock (monotonic), s: a different epoch on purpose


class Clocks:
    """A monotonic loop clock and a wall clock advancing together (s)."""

    def __init__(self) -> None:
        self.dt = 0.0

    def mono(self) -> float:
        return MONO0 + self.dt

    def wall(self) -> float:
        return WALL0 + self.dt


@pytest.fixture
def codecs() -> Codecs:
    return build_codecs(load_sim_config(None))


def _stamped(msg: can.Message, wall_s: float) -> can.Message:
    msg.timestamp = wall_s
    return msg


def _all_devices(codecs: Codecs, wall_s: float, counter: int = 0) -> list[can.Message]:
    """One valid frame of every supervised device, kernel-stamped at ``wall_s``; the PLC
    command carries the E2E alive counter ``counter`` (a real PLC increments it per frame,
    and a repeated counter is an E2E error whose content is not used)."""
    frames = [
        codecs.encoder.encode(EncoderReading(0.0, 1.0, 0.0)),
        codecs.loadcell.encode(LoadCellReading(0.0, 1000.0, 10.0)),
        codecs.valve_status.encode(ValveStatus(0.0, True, True, False, 0.0)),
        codecs.plc_command.encode(
            PlcCommand(0.0, PlcMode.STOP, 2000.0, counter=counter % COUNTER_MODULO)
        ),
    ]
    for node in HEARTBEAT_NODES:
        hb = codecs.heartbeat[node]
        frames.append(hb.encode(Heartbeat(0.0, hb.node_id, NmtState.OPERATIONAL)))
    return [_stamped(m, wall_s) for m in frames]


def _limits() -> Limits:
    return Limits.from_config(load_sim_config(None))


def test_kernel_stamp_times_a_reading_read_late(codecs: Codecs) -> None:
    # Finding 1: a load-cell frame stamped 6.37 s ago by the kernel, read only now (the
    # receive thread was stalled), is 6.37 s old, not fresh.
    c = Clocks()
    rx = Receiver(codecs, c.mono, wall_s=c.wall)
    c.dt = 10.0
    msg = _stamped(codecs.loadcell.encode(LoadCellReading(0.0, 1000.0, 10.0)), c.wall() - 6.37)
    rx.ingest(msg, kernel_stamped=True)
    snap = rx.snapshot()
    assert snap.loadcell.age_s(snap.now_s) == pytest.approx(6.37, abs=1e-6)


def test_without_a_kernel_stamp_the_receive_clock_times_it(codecs: Codecs) -> None:
    c = Clocks()
    rx = Receiver(codecs, c.mono, wall_s=c.wall)
    msg = _stamped(codecs.loadcell.encode(LoadCellReading(0.0, 1000.0, 10.0)), 12.0)
    rx.ingest(msg)  # virtual bus: the timestamp is the sender's, not a kernel stamp
    snap = rx.snapshot()
    assert snap.loadcell.rx_s == MONO0


def test_stale_by_kernel_stamp_trips_in_auto(codecs: Codecs) -> None:
    c = Clocks()
    rx = Receiver(codecs, c.mono, wall_s=c.wall)
    lim = _limits()
    c.dt = 20.0
    old = lim.cfg.loadcell_stale_s + 0.2
    for m in _all_devices(codecs, c.wall()):
        if m.arbitration_id == codecs.loadcell.frame_id:
            m.timestamp = c.wall() - old
        rx.ingest(m, kernel_stamped=True)
    st = SafetyState(state=State.AUTO, armed=True, last_mode=PlcMode.AUTO)
    _, out = safety_step(st, SafetyInputs(snapshot=rx.snapshot()), lim)
    assert out.trip_code == TripCode.LOADCELL_STALE


def test_a_gap_read_within_one_tick_still_trips(codecs: Codecs) -> None:
    # A gap on the wire longer than the limit, both sides read in one go (a backlog): the
    # newest frame is fresh, but the gap is seen.
    c = Clocks()
    lim = _limits()
    rx = Receiver(codecs, c.mono, wall_s=c.wall)
    c.dt = 30.0
    gap = lim.cfg.encoder_stale_s * 3 + 0.05
    for m in _all_devices(codecs, c.wall() - gap, counter=0):
        rx.ingest(m, kernel_stamped=True)
    for m in _all_devices(codecs, c.wall(), counter=1):
        rx.ingest(m, kernel_stamped=True)
    snap = rx.snapshot()
    assert snap.encoder.age_s(snap.now_s) == pytest.approx(0.0, abs=1e-9)
    assert snap.encoder.max_gap_s == pytest.approx(gap, abs=1e-6)
    st = SafetyState(state=State.AUTO, armed=True, last_mode=PlcMode.AUTO)
    _, out = safety_step(st, SafetyInputs(snapshot=snap), lim)
    assert out.trip_code == TripCode.ENCODER_STALE
    assert "gap" in dict(_.latched)[TripCode.ENCODER_STALE]
    # the gap window restarts with each snapshot
    assert rx.snapshot().encoder.max_gap_s == 0.0


def test_a_reading_read_out_of_stamp_order_is_counted_not_applied(codecs: Codecs) -> None:
    # A socket can deliver two frames of one sender out of kernel-stamp order (the sender
    # moved between CPUs: each CPU's backlog is drained on its own). The older reading, read
    # second, must not replace the newer one nor move the slot's time back.
    c = Clocks()
    rx = Receiver(codecs, c.mono, wall_s=c.wall)
    c.dt = 10.0
    newer = _stamped(codecs.encoder.encode(EncoderReading(0.0, 2.0, 0.5)), c.wall() - 0.01)
    older = _stamped(codecs.encoder.encode(EncoderReading(0.0, 1.0, 0.5)), c.wall() - 0.02)
    rx.ingest(newer, kernel_stamped=True)
    rx.ingest(older, kernel_stamped=True)
    snap = rx.snapshot()
    assert snap.encoder.value is not None
    assert snap.encoder.value.angle_deg == pytest.approx(2.0, abs=0.01)  # in whole counts
    assert snap.encoder.rx_s == pytest.approx(c.mono() - 0.01, abs=1e-6)
    assert snap.encoder.count == 1 and snap.encoder.max_gap_s == 0.0
    assert snap.health.reordered == 1 and snap.health.frames == 2
    # the next frame in order is applied as usual
    rx.ingest(
        _stamped(codecs.encoder.encode(EncoderReading(0.0, 3.0, 0.5)), c.wall()),
        kernel_stamped=True,
    )
    snap = rx.snapshot()
    assert snap.encoder.value is not None
    assert snap.encoder.value.angle_deg == pytest.approx(3.0, abs=0.01)  # in whole counts
    assert snap.health.reordered == 1
    # frames stamped alike are in order, not reordered
    for m in _all_devices(codecs, c.wall(), counter=0) + _all_devices(codecs, c.wall(), 1):
        rx.ingest(m, kernel_stamped=True)
    assert rx.snapshot().health.reordered == 1


def test_an_e_stop_or_reboot_read_out_of_stamp_order_still_counts(codecs: Codecs) -> None:
    # Out of order, a frame's reading is not applied; what it says about safety still counts.
    c = Clocks()
    lim = _limits()
    rx = Receiver(codecs, c.mono, wall_s=c.wall, plc_rate_window_s=lim.cfg.plc_rate_window_s)
    c.dt = 20.0
    for m in _all_devices(codecs, c.wall() - 0.01, counter=1):
        rx.ingest(m, kernel_stamped=True)
    estop = codecs.plc_command.encode(
        PlcCommand(0.0, PlcMode.AUTO, 2000.0, emergency_stop=True, counter=0)
    )
    rx.ingest(_stamped(estop, c.wall() - 0.05), kernel_stamped=True)
    valve_hb = codecs.heartbeat[Node.VALVE]
    boot = valve_hb.encode(Heartbeat(0.0, valve_hb.node_id, NmtState.BOOTUP))
    rx.ingest(_stamped(boot, c.wall() - 0.05), kernel_stamped=True)
    snap = rx.snapshot()
    assert snap.health.reordered == 2
    # the PLC slot keeps the newer frame, and its E2E check never saw the older counter
    assert snap.plc.value is not None and not snap.plc.value.emergency_stop
    assert snap.plc.value.counter == 1 and snap.plc_traffic.e2e_errors == 0
    assert snap.plc_traffic.estop_frames == 1
    assert snap.plc_traffic.last_estop_rx_s == pytest.approx(c.mono() - 0.05, abs=1e-6)
    assert snap.nmt_lost[Node.VALVE] == 1
    beat = snap.heartbeats[Node.VALVE].value
    assert beat is not None and beat.state == NmtState.OPERATIONAL
    st = SafetyState(state=State.AUTO, armed=True, last_mode=PlcMode.AUTO)
    st, out = safety_step(st, SafetyInputs(snapshot=snap), lim)
    assert {TripCode.EMERGENCY_STOP, TripCode.VALVE_REBOOT} <= set(st.latched_codes)
    assert out.state == State.ESTOP


def test_startup_backlog_is_drained_counted_recorded_not_acted_on(
    codecs: Codecs, caplog: pytest.LogCaptureFixture
) -> None:
    # Finding 2: frames queued long before the receive path started.
    c = Clocks()
    seen: list[str] = []
    rx = Receiver(codecs, c.mono, lambda m, n, r: seen.append(n), wall_s=c.wall)
    queued = [m for t in range(3) for m in _all_devices(codecs, c.wall() + t, counter=t)]
    c.dt = 80.0
    rx.mark_start()
    caplog.set_level(logging.WARNING, logger="gateway.receiver")
    for m in queued:
        rx.ingest(m, kernel_stamped=True)
    snap = rx.snapshot()
    assert snap.health.backlog == len(queued) == snap.health.frames
    assert snap.encoder.value is None and snap.plc.value is None  # nothing applied
    assert len(seen) == len(queued)  # but every frame reached the recorder
    # the state machine stays in INIT on them
    _, out = safety_step(SafetyState(), SafetyInputs(snapshot=snap), _limits())
    assert out.state == State.INIT
    # the first live frame ends the backlog and it is logged with its count
    rx.ingest(_all_devices(codecs, c.wall())[0], kernel_stamped=True)
    assert any(f"{len(queued)} frame(s)" in r.getMessage() for r in caplog.records)
    assert rx.snapshot().encoder.value is not None


def test_frames_older_than_their_limit_never_count_as_presence(codecs: Codecs) -> None:
    # Read after the receive path started but already older than every limit (a stall):
    # counted as late, applied with their true age, so INIT does not become STANDBY.
    c = Clocks()
    lim = _limits()
    late_after = {"encoder": lim.cfg.encoder_stale_s, "loadcell": lim.cfg.loadcell_stale_s}
    rx = Receiver(codecs, c.mono, wall_s=c.wall, late_after_s=late_after)
    rx.mark_start()
    c.dt = 90.0
    for m in _all_devices(codecs, c.wall() - 80.0, counter=0):
        rx.ingest(m, kernel_stamped=True)
    snap = rx.snapshot()
    assert snap.health.late == 2 and snap.health.backlog == 0
    _, out = safety_step(SafetyState(), SafetyInputs(snapshot=snap), lim)
    assert out.state == State.INIT
    # fresh frames: the 80 s gap they end is still absence in this tick; then all present
    for m in _all_devices(codecs, c.wall(), counter=1):
        rx.ingest(m, kernel_stamped=True)
    _, out = safety_step(SafetyState(), SafetyInputs(snapshot=rx.snapshot()), lim)
    assert out.state == State.INIT
    c.dt += 0.01
    for m in _all_devices(codecs, c.wall(), counter=2):
        rx.ingest(m, kernel_stamped=True)
    _, out = safety_step(SafetyState(), SafetyInputs(snapshot=rx.snapshot()), lim)
    assert out.state == State.STANDBY


def _plc_frames(codecs: Codecs, wall_s: list[float]) -> list[can.Message]:
    """PLC command frames kernel-stamped at ``wall_s`` (s), with consecutive E2E alive
    counters (no E2E error: only the frame rate can tell a second sender)."""
    return [
        _stamped(
            codecs.plc_command.encode(
                PlcCommand(0.0, PlcMode.AUTO, 2000.0, counter=i % COUNTER_MODULO)
            ),
            t,
        )
        for i, t in enumerate(wall_s)
    ]


def _plc_rate_receiver(codecs: Codecs) -> tuple[Clocks, Limits, Receiver]:
    """Clocks, the default limits and a receiver counting the PLC rate over their window."""
    c = Clocks()
    lim = _limits()
    rx = Receiver(codecs, c.mono, wall_s=c.wall, plc_rate_window_s=lim.cfg.plc_rate_window_s)
    return c, lim, rx


def _foreign_plc_cause(snap: Any, lim: Limits) -> str | None:
    """The FOREIGN_PLC cause safety sees in ``snap`` from a fresh state (no history)."""
    st, _ = safety_step(
        SafetyState(state=State.AUTO, armed=True, last_mode=PlcMode.AUTO),
        SafetyInputs(snapshot=snap),
        lim,
    )
    return dict(st.latched).get(TripCode.FOREIGN_PLC)


def test_plc_frames_queued_by_a_stall_count_at_their_kernel_stamped_rate(
    codecs: Codecs,
) -> None:
    # The receive thread stalled for 3 s; the PLC's frames (every 99 ms, the PLC 1 % fast)
    # waited in the socket queue and are all read in one tick. 31 frames in the tick, but
    # only 11 within any 1 s window of their kernel stamps: no second sender.
    c, lim, rx = _plc_rate_receiver(codecs)
    s = lim.cfg
    c.dt = 47.0
    st = SafetyState(state=State.AUTO, armed=True, last_mode=PlcMode.AUTO)
    st, _ = safety_step(st, SafetyInputs(snapshot=rx.snapshot()), lim)  # the tick before
    c.dt = 50.0
    period = 0.099
    stamps = [c.wall() - 3.0 + i * period for i in range(31)]
    for m in _plc_frames(codecs, stamps):
        rx.ingest(m, kernel_stamped=True)
    snap = rx.snapshot()
    assert snap.plc_traffic.frames == 31
    assert snap.plc_traffic.window_frames_peak == 11
    assert 11 <= s.plc_max_rate_hz * s.plc_rate_window_s < 31  # the check can tell them apart
    st, _ = safety_step(st, SafetyInputs(snapshot=snap), lim)
    assert TripCode.FOREIGN_PLC not in st.latched_codes


def test_second_plc_sender_trips_on_kernel_stamps_and_stays_seen_for_a_window(
    codecs: Codecs,
) -> None:
    # Frames on the PLC id every 49 ms (the PLC plus a second sender continuing its counter),
    # read in one burst after a stall: 21 within 1 s, over the limit of 15.
    c, lim, rx = _plc_rate_receiver(codecs)
    s = lim.cfg
    c.dt = 60.0
    period = 0.049
    n = 41  # 2 s of them, the last stamped now
    stamps = [c.wall() - (n - 1 - i) * period for i in range(n)]
    for m in _plc_frames(codecs, stamps):
        rx.ingest(m, kernel_stamped=True)
    snap = rx.snapshot()
    assert snap.plc_traffic.window_frames_peak == 21 > s.plc_max_rate_hz * s.plc_rate_window_s
    cause = _foreign_plc_cause(snap, lim)
    assert cause is not None and cause.startswith("21 PLC command frames within 1 s")
    # No new frame: 0.2 s later the window ending now still holds 17 of them (the cause stays
    # present, a reset cannot clear it) ...
    c.dt += 0.2
    snap = rx.snapshot()
    assert snap.plc_traffic.window_frames_peak == 17
    assert _foreign_plc_cause(snap, lim) is not None
    # ... and once the window has passed the last of them, the count is 0 and the cause gone.
    c.dt += s.plc_rate_window_s - 0.2 + 0.01
    snap = rx.snapshot()
    assert snap.plc_traffic.window_frames_peak == 0
    assert _foreign_plc_cause(snap, lim) is None


class SinkSpy:
    """A FrameSink that keeps what it is given."""

    def __init__(self) -> None:
        self.records: list[tuple[str, Any]] = []

    def record_frame(self, msg: can.Message, direction: str, channel: str) -> None:
        pass

    def record(self, topic: str, value: Any, log_time_ns: int | None = None) -> None:
        self.records.append((topic, value))

    def flush(self) -> None:
        pass

    def poll(self) -> list[Any]:
        return []

    @property
    def failed(self) -> bool:
        return False

    @property
    def dropped(self) -> int:
        return 0


def test_kernel_drops_are_logged_and_recorded(caplog: pytest.LogCaptureFixture) -> None:
    # Finding 3: an SO_RXQ_OVFL count is a warning, a /gateway/events alarm and a
    # /gateway/receive record, not only a status alarm bit.
    from gateway.daemon import ALARM_RX_OVERFLOW, Gateway
    from gateway.loop import SimClock

    cfg = load_sim_config(None)
    bus = can.Bus(interface="virtual", channel="drops", ignore_config=True)
    sink = SinkSpy()
    try:
        gw = Gateway(cfg, bus, clock=SimClock(), threaded_rx=False, recorder=sink)
        caplog.set_level(logging.WARNING, logger="gateway.daemon")
        gw.run(max_ticks=3)
        gw.receiver.add_overflows(1989)
        gw._safe_stopped = False
        gw.run(max_ticks=3)
    finally:
        bus.shutdown()
    assert any("dropped 1989" in r.getMessage() for r in caplog.records)
    events = [v for t, v in sink.records if t == "/gateway/events"]
    assert any(e["kind"] == "alarm" and "dropped 1989" in e["detail"] for e in events)
    receive = [v for t, v in sink.records if t == "/gateway/receive"]
    assert receive[-1]["rx_overflows"] == 1989
    assert gw.alarms() & ALARM_RX_OVERFLOW


def _rmem_max() -> int:
    with open("/proc/sys/net/core/rmem_max") as f:
        return int(f.read())


def test_receive_buffer_is_read_back_and_a_shortfall_warned(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # Finding 4, on any socket: SO_RCVBUF is capped silently at net.core.rmem_max.
    want = 4 * _rmem_max()
    caplog.set_level(logging.WARNING, logger="drivers.bus")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        granted = set_receive_buffer(s, want, force=False, label="udp")
    assert granted < want
    warned = [r.getMessage() for r in caplog.records]
    assert any("rmem_max" in m and f"{granted} B granted" in m for m in warned), warned


@pytest.mark.skipif(os.geteuid() != 0, reason="SO_RCVBUFFORCE needs CAP_NET_ADMIN (root here)")
def test_receive_buffer_forced_past_rmem_max_with_cap_net_admin(
    caplog: pytest.LogCaptureFixture,
) -> None:
    want = 4 * _rmem_max()
    caplog.set_level(logging.WARNING, logger="drivers.bus")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        granted = set_receive_buffer(s, want, label="udp")
    assert granted >= want
    assert not caplog.records
