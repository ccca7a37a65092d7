"""A real CAN controller's faults (issue 18, part 3), without a kernel: error frames built as
the kernel's drivers build them, safety's reactions, the link's reopen with backoff on a fake
bus, and the bus-load arithmetic against hand-computed frames."""

from __future__ import annotations

import errno
import random
import socket
import struct
import time
from collections.abc import Iterator
from typing import Any

import can
import pytest

from drivers.codecs import build_codecs
from gateway import can_errors as ce
from gateway.buslink import Backoff, BusLink, link_errno
from gateway.busload import LoadCounter, LoadTotals, frame_bits, rates, stuff_bits
from gateway.can_errors import ErrorState, decode, error_frame, fold
from gateway.config import GatewayConfig
from gateway.inputs import BusHealth
from gateway.receiver import Receiver
from gateway.safety import Limits, State, TripCode
from gateway.socketcan_rx import parse

CFG = GatewayConfig()


def kernel_frame(classes: int, data: bytes = bytes(8)) -> bytes:
    """A ``struct can_frame`` as a driver queues it (alloc_can_err_skb: CAN_ERR_FLAG, DLC 8)."""
    return struct.pack("=IB3x8s", ce.CAN_ERR_FLAG | classes, 8, data)


def via_socket(classes: int, data: bytes = bytes(8)) -> can.Message:
    """The frame as the receive path parses it from a raw socket."""
    msg, _ = parse(kernel_frame(classes, data), [], 0, "can0")
    return msg


def d(**at: int) -> bytes:
    b = bytearray(8)
    for k, v in at.items():
        b[int(k[1:])] = v
    return bytes(b)


# -- the decoder -------------------------------------------------------------------------------


def test_can_change_state_frames_decode_to_states_and_counters() -> None:
    # can_change_state(): CAN_ERR_CRTL | CAN_ERR_CNT, data[1] the new state, data[6]/[7] TEC/REC
    passive = via_socket(ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, d(b1=ce.CAN_ERR_CRTL_TX_PASSIVE, b6=128))
    assert passive.is_error_frame
    f = ce.decode_message(passive)
    assert f.state == ErrorState.PASSIVE and (f.tec, f.rec) == (128, 0)
    assert "tx-passive" in f.describe() and "TEC 128 REC 0" in f.describe()
    warn = decode(ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, d(b1=ce.CAN_ERR_CRTL_RX_WARNING, b6=3, b7=97))
    assert warn.state == ErrorState.WARNING and warn.rec == 97
    active = decode(ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, d(b1=ce.CAN_ERR_CRTL_ACTIVE, b6=90))
    assert active.state == ErrorState.ACTIVE
    # older kernels: no CAN_ERR_CNT, the counters are not trusted
    assert decode(ce.CAN_ERR_CRTL, d(b1=0x10, b6=130)).tec is None
    assert decode(ce.CAN_ERR_BUSOFF, bytes(8)).state == ErrorState.BUS_OFF
    assert decode(ce.CAN_ERR_RESTARTED, bytes(8)).state == ErrorState.ACTIVE
    overflow = decode(ce.CAN_ERR_CRTL, d(b1=ce.CAN_ERR_CRTL_RX_OVERFLOW))
    assert overflow.state is None  # an overflow is no state change


def test_every_class_is_decoded_and_counted() -> None:
    frames = [
        (ce.CAN_ERR_TX_TIMEOUT, bytes(8), "tx_timeout"),
        (ce.CAN_ERR_LOSTARB, d(b0=7), "lost_arbitration"),
        (ce.CAN_ERR_PROT | ce.CAN_ERR_BUSERROR, d(b2=0x04, b3=0x0A), "protocol"),
        (ce.CAN_ERR_TRX, d(b4=0x70), "transceiver"),
        (ce.CAN_ERR_ACK | ce.CAN_ERR_BUSERROR, bytes(8), "no_ack"),
        (ce.CAN_ERR_BUSOFF, bytes(8), "bus_off"),
        (ce.CAN_ERR_RESTARTED, bytes(8), "restarted"),
        (ce.CAN_ERR_CRTL, d(b1=ce.CAN_ERR_CRTL_RX_OVERFLOW), "rx_overflow"),
        (ce.CAN_ERR_CRTL, d(b1=ce.CAN_ERR_CRTL_TX_OVERFLOW), "tx_overflow"),
        (ce.CAN_ERR_CRTL, d(b1=ce.CAN_ERR_CRTL_RX_WARNING), "rx_warning"),
        (ce.CAN_ERR_CRTL, d(b1=ce.CAN_ERR_CRTL_TX_WARNING), "tx_warning"),
        (ce.CAN_ERR_CRTL, d(b1=ce.CAN_ERR_CRTL_RX_PASSIVE), "rx_passive"),
        (ce.CAN_ERR_CRTL, d(b1=ce.CAN_ERR_CRTL_TX_PASSIVE), "tx_passive"),
        (ce.CAN_ERR_CRTL, d(b1=ce.CAN_ERR_CRTL_ACTIVE), "back_to_active"),
    ]
    counts = ce.CanErrorCounts()
    for classes, data, name in frames:
        before = getattr(counts, name)
        counts = fold(counts, ce.decode_message(via_socket(classes, data)))
        assert getattr(counts, name) == before + 1, name
    assert counts.bus_error == 2 and counts.bus_errors == 4  # PROT+ACK, TRX, TX timeout
    assert decode(ce.CAN_ERR_PROT, d(b2=0x04, b3=0x0A)).describe() == "protocol (stuff at DATA)"
    assert decode(ce.CAN_ERR_LOSTARB, d(b0=7)).describe() == "lost-arbitration (bit 7)"
    assert "CANL short to GND" in decode(ce.CAN_ERR_TRX, d(b4=0x70)).describe()
    assert counts.as_record()["state"] == "ACTIVE"  # the last state frame: back to active


def test_receiver_counts_classes_and_follows_bus_off() -> None:
    rx = Receiver(build_codecs(CFG), time.monotonic)
    rx.ingest(
        error_frame(ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, d(b1=ce.CAN_ERR_CRTL_TX_PASSIVE, b6=136))
    )
    h = rx.snapshot().health
    assert h.error_frames == 1 and h.can_errors.state == ErrorState.PASSIVE
    assert h.can_errors.tec == 136 and not h.bus_off
    rx.ingest(error_frame(ce.CAN_ERR_BUSOFF))
    assert rx.snapshot().health.bus_off
    rx.ingest(error_frame(ce.CAN_ERR_RESTARTED))
    h = rx.snapshot().health
    assert not h.bus_off and h.can_errors.state == ErrorState.ACTIVE
    assert (h.can_errors.bus_off, h.can_errors.restarted, h.error_frames) == (1, 1, 3)


# -- safety ------------------------------------------------------------------------------------


def _runner(lim: Limits | None = None) -> Any:
    from tests.test_safety import LIM, Runner

    r = Runner(lim or LIM)
    r.cmd = 2.0
    r.to_auto()
    return r


def _reset_to_auto(r: Any) -> None:
    r.world.reset = True
    r.tick()
    r.world.reset = False
    r.tick()
    assert r.tick().state == State.STANDBY
    r.world.mode = r.world.mode.__class__.STOP
    r.tick()
    r.world.mode = r.world.mode.__class__.AUTO
    assert r.tick().state == State.AUTO


def test_single_error_frames_are_counted_not_tripped() -> None:
    r = _runner()
    counts = ce.CanErrorCounts()
    for classes, data in (
        (ce.CAN_ERR_PROT | ce.CAN_ERR_BUSERROR, d(b2=0x04)),
        (ce.CAN_ERR_LOSTARB, d(b0=3)),
        (ce.CAN_ERR_ACK, bytes(8)),
        (ce.CAN_ERR_CRTL, d(b1=ce.CAN_ERR_CRTL_TX_WARNING)),
        (ce.CAN_ERR_CRTL, d(b1=ce.CAN_ERR_CRTL_TX_PASSIVE)),  # an alarm (daemon), no trip
    ):
        counts = fold(counts, decode(classes, data))
        r.world.health = BusHealth(error_frames=r.world.health.error_frames + 1, can_errors=counts)
        assert r.tick().state == State.AUTO


def test_a_sustained_bus_error_rate_trips() -> None:
    r = _runner()
    n = CFG.safety.bus_errors_trip
    counts = ce.CanErrorCounts()
    frame = decode(ce.CAN_ERR_PROT | ce.CAN_ERR_BUSERROR, d(b2=0x01))
    per_tick = max(1, n // 10)  # n within 0.2 s, inside bus_error_window_s
    sent = 0
    while r.tick().state == State.AUTO:
        assert sent < n, "no trip at the limit"
        for _ in range(per_tick):
            counts = fold(counts, frame)
        sent += per_tick
        r.world.health = BusHealth(error_frames=sent, can_errors=counts)
    assert sent >= n and TripCode.BUS_ERROR in r.state.latched_codes
    assert "bus-error frames within" in r.state.latched[0][1]


def test_bus_off_trips_and_resets_only_after_the_restart() -> None:
    r = _runner()
    off = fold(ce.CanErrorCounts(), decode(ce.CAN_ERR_BUSOFF, bytes(8)))
    r.world.health = BusHealth(error_frames=1, can_errors=off, bus_off=True)
    out = r.tick()
    assert out.state == State.TRIPPED and not out.commanding
    assert TripCode.BUS_ERROR in r.state.latched_codes
    r.world.reset = True
    refused = r.tick()
    assert refused.state == State.TRIPPED
    assert any(e.kind == "reset_refused" and "bus-off" in e.detail for e in refused.events)
    r.world.reset = False
    for _ in range(60):  # longer than the pending-reset window
        r.tick()
    restarted = fold(off, decode(ce.CAN_ERR_RESTARTED, bytes(8)))
    r.world.health = BusHealth(error_frames=2, can_errors=restarted)
    for _ in range(10):  # restart-ms: back on the bus, but the trip stays latched
        assert r.tick().state == State.TRIPPED
    _reset_to_auto(r)


def test_bus_off_and_restart_within_one_tick_still_trips() -> None:
    r = _runner()
    counts = fold(ce.CanErrorCounts(), decode(ce.CAN_ERR_BUSOFF, bytes(8)))
    counts = fold(counts, decode(ce.CAN_ERR_RESTARTED, bytes(8)))
    r.world.health = BusHealth(error_frames=2, can_errors=counts)
    assert r.tick().state == State.TRIPPED
    assert "restarted" in dict(r.state.latched)[TripCode.BUS_ERROR]


@pytest.mark.parametrize(
    ("where", "code"), [("send", TripCode.SEND_FAILURE), ("receive", TripCode.RECEIVE_FAILURE)]
)
def test_a_link_fault_trips_until_reopened_and_reset(where: str, code: TripCode) -> None:
    r = _runner()
    down = f"{where}: ENETDOWN (Network is down)"
    r.world.health = BusHealth(link_down=down, link_faults=1)
    assert r.tick().state == State.TRIPPED and code in r.state.latched_codes
    r.world.reset = True
    assert r.tick().state == State.TRIPPED  # refused: the link is still down
    r.world.reset = False
    for _ in range(60):
        r.tick()
    r.world.health = BusHealth(link_faults=1, reopens=1)  # reopened
    for _ in range(10):
        assert r.tick().state == State.TRIPPED  # reopening never re-enables the valve
    _reset_to_auto(r)


# -- the link: reopen with backoff -------------------------------------------------------------


_FAKES: list[FakeBus] = []


@pytest.fixture(autouse=True)
def _shut_fakes() -> Iterator[None]:
    yield
    while _FAKES:
        _FAKES.pop().shutdown()


class FakeBus(can.BusABC):
    """A bus whose send and recv raise what it is told to."""

    def __init__(self, name: str = "fake") -> None:
        _FAKES.append(self)
        self.name = name
        self.raise_on_send: BaseException | None = None
        self.raise_on_recv: BaseException | None = None
        self.sent: list[can.Message] = []
        self.closed = False
        self._is_shutdown = False
        self.channel_info = name

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.raise_on_send is not None:
            raise self.raise_on_send
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.raise_on_recv is not None:
            raise self.raise_on_recv
        return None, False

    def shutdown(self) -> None:
        self.closed = True
        self._is_shutdown = True


def enetdown(op: str = "transmit") -> can.CanOperationError:
    return can.CanOperationError(f"Failed to {op}: Network is down", errno.ENETDOWN)


def enobufs() -> can.CanOperationError:
    return can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)


def test_link_errnos() -> None:
    assert link_errno(enetdown()) == errno.ENETDOWN
    assert link_errno(enobufs()) == errno.ENOBUFS
    assert link_errno(OSError(errno.ENODEV, "No such device")) == errno.ENODEV
    assert link_errno(can.CanOperationError("Transmit buffer full")) is None
    assert link_errno(OSError(errno.EINVAL, "bad")) is None
    try:
        try:
            raise OSError(errno.ENETDOWN, "Network is down")
        except OSError as e:
            raise can.CanOperationError("wrapped") from e
    except can.CanOperationError as wrapped:
        assert link_errno(wrapped) == errno.ENETDOWN


def test_backoff_is_bounded_exponential() -> None:
    b = Backoff(0.1, 1.0)
    assert [b.delay_s(i) for i in range(6)] == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.0, 1.0])
    assert Backoff(0.1, 5.0).delay_s(10_000) == 5.0


def test_reopen_waits_doubles_while_the_link_stays_down_and_restarts_after_a_stable_run() -> None:
    now = [0.0]
    up = [False]
    opened: list[FakeBus] = []
    changes: list[tuple[str | None, int, int]] = []

    def opener() -> FakeBus:
        bus = FakeBus(f"reopened{len(opened)}")
        opened.append(bus)
        return bus

    first = FakeBus("first")
    link = BusLink(
        first,
        backoff=Backoff(0.1, 0.8),
        clock=lambda: now[0],
        opener=opener,
        link_up=lambda: up[0],
        on_change=lambda *a: changes.append(a),
    )
    assert link.fault(enetdown(), "send")
    assert not link.fault(enobufs(), "receive")  # already down: one fault
    assert link.down is not None and link.down.startswith("send: ENETDOWN")
    tries: list[float] = []
    while now[0] < 3.0:
        now[0] = round(now[0] + 0.01, 6)
        before = link.attempts
        link.poll()
        if link.attempts != before:
            tries.append(now[0])
    # attempts at 0.1, then +0.2, +0.4, +0.8, +0.8 ... (the link stays down: none succeeds)
    assert tries[:5] == pytest.approx([0.1, 0.3, 0.7, 1.5, 2.3], abs=0.011)  # 10 ms polls
    assert link.down is not None and not opened  # never opened while the interface is down
    up[0] = True
    now[0] = 3.2
    assert link.poll() and link.down is None and link.reopens == 1
    assert link.bus is opened[0] and link.generation == 1
    assert link.take_retired() == [first]  # replaced: the reader shuts it down
    assert changes[0][0] is not None and changes[-1] == (None, 1, 1)
    # a fault soon after the reopen continues the series; one after a stable run restarts it
    now[0] = 3.3
    link.fault(enobufs(), "send")
    assert link.next_try_s == pytest.approx(3.3 + 0.8)
    now[0] = 4.2
    assert link.poll() and link.bus is opened[1]
    assert link.take_retired() == [opened[0]]
    now[0] = 10.0
    link.fault(enetdown(), "receive")
    assert link.next_try_s == pytest.approx(10.1)
    link.close()
    assert opened[1].closed and not first.closed


def test_a_failing_opener_is_a_failed_attempt() -> None:
    now = [0.0]

    def opener() -> can.BusABC:
        raise OSError(errno.ENODEV, "No such device")

    link = BusLink(FakeBus(), backoff=Backoff(0.1, 1.0), clock=lambda: now[0], opener=opener)
    link.fault(OSError(errno.ENODEV, "No such device"), "receive")
    now[0] = 0.1
    assert not link.poll() and link.attempts == 1 and link.next_try_s == pytest.approx(0.3)


def _gateway(bus: can.BusABC, **kw: Any) -> Any:
    from gateway.daemon import Gateway
    from gateway.loop import SimClock

    return Gateway(CFG, bus, clock=SimClock(), threaded_rx=False, **kw)


@pytest.mark.parametrize("fault", [enetdown, enobufs])
def test_gateway_trips_on_a_send_link_fault_and_reopens_without_re_enabling(fault: Any) -> None:
    bus = FakeBus()
    new = FakeBus("new")
    gw = _gateway(bus, reopen=lambda: new)
    gw.run(max_ticks=3)
    gw._safe_stopped = False
    bus.raise_on_send = fault()
    gw.run(max_ticks=2)
    assert gw.link.down is not None and gw.link.faults == 1
    assert TripCode.SEND_FAILURE in gw.safety.latched_codes
    gw._safe_stopped = False
    gw.run(max_ticks=int(CFG.bus.reopen_backoff_initial_s * CFG.loop.rate_hz) + 3)
    assert gw.link.down is None and gw.bus is new and bus.closed  # reopened, old one shut
    h = gw.receiver.snapshot().health
    assert (h.link_faults, h.reopens, h.link_down) == (1, 1, None)
    assert TripCode.SEND_FAILURE in gw.safety.latched_codes  # latched until a reset
    assert new.sent and all(not m.is_error_frame for m in new.sent)
    valve = [
        gw.codecs.valve_command.decode(m)
        for m in new.sent
        if m.arbitration_id == gw.codecs.valve_command.frame_id
    ]
    assert valve and all(not v.enable and v.current_ma == 0.0 for v in valve)


def test_gateway_receive_link_fault_in_simulated_time() -> None:
    bus = FakeBus()
    bus.raise_on_recv = can.CanOperationError("Error receiving: Network is down", errno.ENETDOWN)
    gw = _gateway(bus)
    gw.run(max_ticks=2)
    assert gw.link.faults >= 1
    assert TripCode.RECEIVE_FAILURE in gw.safety.latched_codes
    assert gw.snapshot.health.receiver_failure is None  # a link fault, not a dead receiver


def test_error_passive_raises_the_alarm_and_an_event() -> None:
    from gateway.safety import Alarm

    bus = FakeBus()
    events: list[Any] = []
    gw = _gateway(bus, on_event=events.append)
    gw.run(max_ticks=2)
    gw._safe_stopped = False
    gw.receiver.ingest(error_frame(ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, d(b1=0x20, b6=128)))
    gw.run(max_ticks=2)
    assert gw.alarms() & Alarm.CAN_ERROR_PASSIVE
    raised = [e for e in events if e.alarm == Alarm.CAN_ERROR_PASSIVE]
    assert raised and raised[0].kind == "alarm" and "PASSIVE" in raised[0].detail
    gw._safe_stopped = False
    gw.receiver.ingest(error_frame(ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, d(b1=0x40, b6=90)))
    gw.run(max_ticks=2)
    assert not gw.alarms() & Alarm.CAN_ERROR_PASSIVE
    assert [e.kind for e in events if e.alarm == Alarm.CAN_ERROR_PASSIVE] == [
        "alarm",
        "alarm_cleared",
    ]


# -- bus load ----------------------------------------------------------------------------------


def test_frame_bits_against_hand_computed_frames() -> None:
    # id 0x000, DLC 0: SOF + 11 id + RTR + IDE + r0 + 4 DLC = 19 dominant bits, CRC-15 of
    # all zeros = 0: 34 zeros in a row -> a stuff bit after every 5th: 6; 47 + 6 = 53 bits.
    # Worst case: floor((34 + 0 - 1) / 4) = 8 -> 55.
    zero = frame_bits(can.Message(arbitration_id=0, data=b"", is_extended_id=False))
    assert (zero.nominal, zero.stuffed, zero.worst) == (47, 53, 55)
    # 8 data bytes: 47 + 64 = 111 unstuffed, worst 111 + floor(97 / 4) = 135 (the textbook
    # figure); 29-bit id: 67 + 64 = 131, worst 131 + floor(117 / 4) = 160.
    full = frame_bits(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
    assert (full.nominal, full.worst) == (111, 135)
    ext = frame_bits(can.Message(arbitration_id=0x1234567, data=bytes(8), is_extended_id=True))
    assert (ext.nominal, ext.worst) == (131, 160)
    assert full.nominal <= full.stuffed <= full.worst


def test_stuffing_and_crc_by_an_independent_computation() -> None:
    # 0x7FF, DLC 1, data 0x55: the bits written out by hand, the CRC by polynomial division.
    head = [0] + [1] * 11 + [0, 0, 0] + [0, 0, 0, 1] + [0, 1, 0, 1, 0, 1, 0, 1]
    value = int("".join(map(str, head)), 2) << 15
    poly = 0x4599 | 0x8000  # x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1
    for shift in range(value.bit_length() - 16, -1, -1):
        if value >> (shift + 15) & 1:
            value ^= poly << shift
    crc_bits = [int(c) for c in f"{value:015b}"]
    # stuffing: SOF 0, then 11 recessive: 0 11111 s(0) 111111 -> after 5 ones a stuff bit,
    # which starts a run: count the rest by the rule
    expected = stuff_bits(head + crc_bits)
    fb = frame_bits(can.Message(arbitration_id=0x7FF, data=b"\x55", is_extended_id=False))
    assert fb.nominal == 47 + 8 and fb.stuffed == fb.nominal + expected
    assert stuff_bits([0] * 5) == 1 and stuff_bits([1, 1, 1, 1, 1, 0, 0, 0, 0]) == 2
    assert stuff_bits([0, 1] * 20) == 0


def _reference_stuffed_bits(can_id: int, extended: bool, data: bytes) -> int:
    """A frame's stuffed length bit by bit: the bits written out, the CRC by polynomial
    division, the stuffing by walking the stream (no tables, no caches)."""
    head = f"0{can_id >> 18:011b}11{can_id & 0x3FFFF:018b}000" if extended else f"0{can_id:011b}000"
    bits = head + f"{len(data):04b}" + "".join(f"{b:08b}" for b in data)
    value = int(bits, 2) << 15
    for shift in range(len(bits) - 1, -1, -1):
        if value >> (shift + 15) & 1:
            value ^= (0x4599 | 0x8000) << shift
    stream = bits + f"{value:015b}"
    stuffed, run, prev = 0, 0, ""
    for c in stream:
        run = run + 1 if c == prev else 1
        prev = c
        if run == 5:
            stuffed += 1
            prev, run = ("0" if c == "1" else "1"), 1
    return len(stream) + stuffed + 13


def test_frame_bits_match_a_bit_by_bit_computation_on_random_frames() -> None:
    rng = random.Random(18)
    for _ in range(3000):
        extended = rng.random() < 0.3
        can_id = rng.getrandbits(29 if extended else 11)
        # runs of equal bytes stress the stuffing; random bytes the CRC
        data = bytes(rng.choice((0x00, 0xFF, rng.getrandbits(8))) for _ in range(rng.randint(0, 8)))
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=extended)
        assert frame_bits(msg).stuffed == _reference_stuffed_bits(can_id, extended, data), msg


def test_load_rates_per_id_and_total() -> None:
    counter = LoadCounter()
    start = counter.totals(0.0)
    msg = can.Message(arbitration_id=0, data=b"", is_extended_id=False)  # 53 bits each
    for _ in range(100):
        counter.add(msg)
    counter.add(can.Message(arbitration_id=0x1F, data=b"", is_extended_id=True))
    counter.add(error_frame(ce.CAN_ERR_BUSOFF))  # not a wire frame
    after = counter.totals(2.0)
    r = rates(start, after, 500_000)
    assert r.by_id[0][0] == 0 and r.by_id[0][2] == pytest.approx(100 * 53 / 2.0)
    assert r.by_id[1][0] == 0x8000001F
    assert r.frames_s == pytest.approx(101 / 2.0)
    assert r.load == pytest.approx(r.bits_s / 500_000) and r.worst_load >= r.load
    assert rates(after, after, 500_000).bits_s == 0.0
    assert rates(LoadTotals(), LoadTotals(), 500_000).load == 0.0


def test_error_frame_from_a_raw_socket_keeps_its_classes() -> None:
    # python-can keeps the class bits in arbitration_id (11 bits suffice: CAN_ERR_CNT = 0x200)
    msg = via_socket(ce.CAN_ERR_RESTARTED | ce.CAN_ERR_CNT, d(b6=0, b7=0))
    assert msg.arbitration_id == 0x300 and not msg.is_extended_id
    assert ce.decode_message(msg).has(ce.CAN_ERR_CNT)
    assert socket.CMSG_SPACE(4) > 0


# -- the face's Prometheus metrics -------------------------------------------------------------


def test_face_metrics_show_error_classes_controller_state_and_bus_bits() -> None:
    from prometheus_client import CollectorRegistry, generate_latest

    from gateway.face.metrics import FaceCollector
    from gateway.face.model import FaceState, build_specs

    codecs = build_codecs(CFG)
    now = [100.0]
    state = FaceState(CFG, codecs, clock=lambda: now[0])
    registry = CollectorRegistry(auto_describe=False)
    registry.register(FaceCollector(state, build_specs(CFG, codecs)))
    generate_latest(registry)  # the first scrape starts the load window
    for _ in range(10):
        state.ingest(can.Message(arbitration_id=0, data=b"", is_extended_id=False))
    state.ingest(error_frame(ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, d(b1=0x20, b6=128, b7=5)))
    state.ingest(error_frame(ce.CAN_ERR_PROT | ce.CAN_ERR_BUSERROR, d(b2=0x04)))
    now[0] += 1.0
    text = generate_latest(registry).decode()
    assert 'reclaimer_bus_error_frames_total{class="tx_passive"} 1.0' in text
    assert 'reclaimer_bus_error_frames_total{class="protocol"} 1.0' in text
    assert "reclaimer_bus_controller_state 2.0" in text
    assert "reclaimer_bus_tec 128.0" in text and "reclaimer_bus_rec 5.0" in text
    assert 'reclaimer_bus_bits_total{id="0x000"} 530.0' in text  # 10 frames of 53 bits
    assert 'reclaimer_bus_worst_case_bits_total{id="0x000"} 550.0' in text
    assert 'reclaimer_bus_load_ratio{stuffing="frame"} 0.00106' in text  # 530 bit/s / 500k
