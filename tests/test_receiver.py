"""The receive path: latest-value slots stamped with receive time, health counters, failures."""

from __future__ import annotations

import socket
import struct
import threading

import can
import pytest

from drivers.codecs import Codecs
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from drivers.valve import ValveCommand
from gateway import socketcan_rx
from gateway.receiver import Receiver, ReceiveThread
from tests.drivers.conftest import codecs  # noqa: F401  (fixture)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_slots_keep_latest_valid_and_count_invalid(codecs: Codecs) -> None:  # noqa: F811
    clock = FakeClock()
    rx = Receiver(codecs, clock)
    rx.ingest(codecs.encoder.encode(EncoderReading(5.0, 10.0, 0.2)))
    clock.t = 100.5
    bad = can.Message(arbitration_id=codecs.encoder.frame_id, data=b"\x00", is_extended_id=False)
    rx.ingest(bad)
    rx.ingest(bad)
    snap = rx.snapshot()
    assert snap.now_s == 100.5
    assert snap.encoder.value is not None and snap.encoder.value.angle_deg == pytest.approx(
        10.0, abs=2e-3
    )
    assert snap.encoder.rx_s == 100.0  # receive time, not the frame's own timestamp
    assert snap.encoder.age_s(snap.now_s) == pytest.approx(0.5)
    assert snap.encoder.invalid_streak == 2 and snap.encoder.invalid is not None
    rx.ingest(codecs.encoder.encode(EncoderReading(6.0, 11.0, 0.2)))
    snap = rx.snapshot()
    assert snap.encoder.invalid_streak == 0 and snap.encoder.count == 2


def test_health_counters(codecs: Codecs) -> None:  # noqa: F811
    rx = Receiver(codecs, FakeClock())
    rx.ingest(codecs.valve_command.encode(ValveCommand(0.0, True, False, 1.0)))
    rx.ingest(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
    rx.ingest(can.Message(is_error_frame=True, arbitration_id=0x4, data=bytes(8)))
    rx.add_overflows(7)
    rx.ingest(codecs.heartbeat["plc"].encode(Heartbeat(0.0, 64, NmtState.OPERATIONAL)))
    rx.ingest(codecs.loadcell.encode(LoadCellReading(0.0, 100.0, 10.0)))
    h = rx.snapshot().health
    assert (h.frames, h.foreign_commands, h.unknown, h.error_frames, h.rx_overflows) == (
        5,
        1,
        1,
        1,
        7,
    )
    snap = rx.snapshot()
    assert snap.heartbeats["plc"].value is not None and snap.loadcell.value is not None


def test_listener_sees_every_frame_and_cannot_break_rx(codecs: Codecs) -> None:  # noqa: F811
    seen: list[str] = []

    def listener(msg: can.Message, name: str, reading: object) -> None:
        seen.append(name)
        raise RuntimeError("recorder bug")

    rx = Receiver(codecs, FakeClock(), listener)
    rx.ingest(codecs.encoder.encode(EncoderReading(0.0, 1.0, 0.0)))
    assert seen == ["encoder"] and rx.snapshot().encoder.count == 1


def test_drain_reads_everything_without_blocking(codecs: Codecs) -> None:  # noqa: F811
    rx = Receiver(codecs, FakeClock())
    with (
        can.Bus(interface="virtual", channel="rx-drain", ignore_config=True) as a,
        can.Bus(interface="virtual", channel="rx-drain", ignore_config=True) as b,
    ):
        for i in range(50):
            b.send(codecs.encoder.encode(EncoderReading(0.0, float(i), 0.0)))
        assert rx.drain(a) == 50
        assert rx.drain(a) == 0
    snap = rx.snapshot()
    assert snap.encoder.count == 50
    assert snap.encoder.value is not None and snap.encoder.value.angle_deg == pytest.approx(
        49.0, abs=2e-3
    )


class ExplodingBus(can.BusABC):
    def __init__(self) -> None:
        super().__init__(channel="explode")
        self.channel_info = "explode"

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError("interface went down")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise NotImplementedError


def test_thread_failure_is_surfaced(codecs: Codecs) -> None:  # noqa: F811
    rx = Receiver(codecs, FakeClock())
    bus = ExplodingBus()
    try:
        t = ReceiveThread(bus, rx)
        t.start()
        t.join(5)
        assert not t.is_alive()
    finally:
        bus.shutdown()
    failure = rx.snapshot().health.receiver_failure
    assert failure is not None and "interface went down" in failure
    assert isinstance(t.failure, can.CanOperationError)


def test_thread_receives_and_stops(codecs: Codecs) -> None:  # noqa: F811
    rx = Receiver(codecs, FakeClock())
    got = threading.Event()

    def listener(msg: can.Message, name: str, reading: object) -> None:
        got.set()

    rx = Receiver(codecs, FakeClock(), listener)
    with (
        can.Bus(interface="virtual", channel="rx-thread", ignore_config=True) as a,
        can.Bus(interface="virtual", channel="rx-thread", ignore_config=True) as b,
    ):
        t = ReceiveThread(a, rx, poll_s=0.01)
        t.start()
        b.send(codecs.encoder.encode(EncoderReading(0.0, 3.0, 0.0)))
        assert got.wait(5)
        t.stop()
        t.join(5)
        assert not t.is_alive() and t.failure is None
    assert rx.snapshot().encoder.count == 1


def test_socketcan_ancillary_parse() -> None:
    """The frame + SO_TIMESTAMPNS + SO_RXQ_OVFL control messages, as the kernel lays them out."""
    frame = struct.pack("=IBBBB8s", 0x190, 8, 0, 0, 0, bytes(range(8)))
    anc = [
        (socket.SOL_SOCKET, socketcan_rx.SO_TIMESTAMPNS, struct.pack("@ll", 12, 500_000_000)),
        (socket.SOL_SOCKET, socketcan_rx.SO_RXQ_OVFL, struct.pack("@I", 42)),
    ]
    msg, drops = socketcan_rx.parse(frame, anc, 0, "vcan0")
    assert drops == 42
    assert msg.arbitration_id == 0x190 and not msg.is_extended_id
    assert msg.timestamp == pytest.approx(12.5) and bytes(msg.data) == bytes(range(8))
    ext = struct.pack("=IBBBB8s", 0x80000123, 2, 0, 0, 0, b"\x01\x02" + bytes(6))
    msg, drops = socketcan_rx.parse(ext, [], 0, None)
    assert msg.is_extended_id and msg.arbitration_id == 0x123 and drops is None and msg.dlc == 2


def test_raw_socket_of_virtual_is_none() -> None:
    with can.Bus(interface="virtual", channel="rx-raw", ignore_config=True) as bus:
        assert socketcan_rx.raw_socket_of(bus) is None
