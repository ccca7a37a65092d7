"""The gateway's receive path on a real kernel socket (findings 1-4), in this process.

Device traffic comes from the kernel's periodic sender (can_bcm, python-can's send_periodic on
socketcan), not from Python loops, so it keeps its rate in a slow guest.
"""

from __future__ import annotations

import errno
import logging
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import can
import pytest

from drivers.bus import open_bus, receive_buffer_size, set_receive_buffer
from drivers.codecs import Codecs, build_codecs
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from drivers.plc import PlcCommand, PlcMode
from drivers.valve import ValveStatus
from gateway.daemon import Gateway
from gateway.inputs import HEARTBEAT_NODES
from gateway.receiver import Receiver, ReceiveThread
from gateway.safety import SafetyEvent, State, TripCode
from gateway.sim.composed import SimGatewayConfig, load_sim_config
from tests.hil.conftest import HIL_CONFIG, wait_until


def _cfg(channel: str) -> SimGatewayConfig:
    cfg = load_sim_config(HIL_CONFIG)
    return cfg.model_copy(update={"bus": cfg.bus.model_copy(update={"channel": channel})})


def _device_frames(
    codecs: Codecs, cfg: SimGatewayConfig
) -> dict[str, tuple[can.Message | list[can.Message], float]]:
    """Every device's frame (a machine at rest, PLC in STOP) and its period in s.

    The PLC command is a cycle of 16 frames, its E2E alive counter 0..15, which the kernel's
    periodic sender (can_bcm) sends in turn, as a real PLC would."""
    rates = cfg.sim.devices
    frames: dict[str, tuple[can.Message | list[can.Message], float]] = {
        "encoder": (
            codecs.encoder.encode(EncoderReading(0.0, 1.0, 0.0)),
            1.0 / rates.encoder_rate_hz,
        ),
        "loadcell": (
            codecs.loadcell.encode(LoadCellReading(0.0, 0.0, 0.0)),
            1.0 / rates.loadcell_rate_hz,
        ),
        "valve": (
            codecs.valve_status.encode(ValveStatus(0.0, True, False, False, 0.0)),
            1.0 / rates.valve_status_rate_hz,
        ),
        "plc": (
            [
                codecs.plc_command.encode(PlcCommand(0.0, PlcMode.STOP, 2000.0, counter=c))
                for c in range(16)
            ],
            1.0 / cfg.sim.panel.command_rate_hz,
        ),
    }
    for node in HEARTBEAT_NODES:
        hb = codecs.heartbeat[node]
        frames[f"heartbeat.{node}"] = (
            hb.encode(Heartbeat(0.0, hb.node_id, NmtState.OPERATIONAL)),
            1.0 / rates.heartbeat_rate_hz,
        )
    return frames


class Devices:
    """The devices as kernel periodic tasks (can_bcm) on their own socket."""

    def __init__(self, channel: str, codecs: Codecs, cfg: SimGatewayConfig) -> None:
        self.bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True)
        self.frames = _device_frames(codecs, cfg)
        self.tasks: dict[str, can.broadcastmanager.CyclicSendTaskABC] = {}
        for name in self.frames:
            self.start(name)

    def start(self, name: str) -> None:
        msg, period = self.frames[name]
        self.tasks[name] = self.bus.send_periodic(msg, period, store_task=False)

    def stop(self, name: str) -> None:
        self.tasks.pop(name).stop()

    def close(self) -> None:
        for task in self.tasks.values():
            task.stop()
        self.tasks.clear()
        self.bus.shutdown()


@contextmanager
def running(gw: Gateway) -> Iterator[threading.Thread]:
    t = threading.Thread(target=gw.run, name="gateway", daemon=True)
    t.start()
    try:
        yield t
    finally:
        gw.request_stop()
        t.join(timeout=60.0)
        assert not t.is_alive(), "the gateway did not stop"


def test_receive_buffer_is_read_back_forced_or_warned(
    vcan: str, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = _cfg(vcan)
    with open("/proc/sys/net/core/rmem_max") as f:
        rmem_max = int(f.read())
    want = 4 * rmem_max
    bus_cfg = cfg.bus.model_copy(update={"receive_buffer_bytes": want})
    caplog.set_level(logging.INFO, logger="drivers.bus")
    bus = open_bus(bus_cfg)
    try:
        granted = receive_buffer_size(bus)
        assert granted is not None and granted >= want  # root: SO_RCVBUFFORCE
        sock = bus.socket  # type: ignore[attr-defined]
        capped = set_receive_buffer(sock, want, force=False, label=vcan)
    finally:
        bus.shutdown()
    assert capped == 2 * rmem_max < want  # the kernel doubles the capped request
    assert any(f"{capped} B granted" in r.getMessage() for r in caplog.records)


def test_burst_larger_than_the_receive_buffer_is_received_or_counted(
    vcan: str, caplog: pytest.LogCaptureFixture
) -> None:
    codecs = build_codecs(_cfg(vcan))
    rx_bus = can.Bus(interface="socketcan", channel=vcan, ignore_config=True)
    tx_bus = can.Bus(interface="socketcan", channel=vcan, ignore_config=True)
    receiver = Receiver(codecs, time.monotonic)
    try:
        set_receive_buffer(rx_bus.socket, 4096, force=False)  # type: ignore[attr-defined]
        from gateway import socketcan_rx

        assert socketcan_rx.enable_overflow_counter(rx_bus.socket)  # type: ignore[attr-defined]
        sent = 0
        n = 2000
        while sent < n:
            msg = can.Message(arbitration_id=0x7E0, data=sent.to_bytes(4, "little"))
            try:
                tx_bus.send(msg)
                sent += 1
            except can.CanError as e:
                if getattr(e, "error_code", None) not in (errno.ENOBUFS, None):
                    raise
                time.sleep(0.001)
        thread = ReceiveThread(rx_bus, receiver)
        thread.start()
        try:
            time.sleep(1.0)
            # the kernel reports drops with the next frame queued after them
            tx_bus.send(can.Message(arbitration_id=0x7E0, data=b"end"))
            wait_until(
                lambda: (h := receiver.snapshot().health).frames + h.rx_overflows >= n + 1,
                120.0,
                "every frame received or counted",
            )
        finally:
            thread.stop()
            thread.join(5.0)
    finally:
        rx_bus.shutdown()
        tx_bus.shutdown()
    h = receiver.snapshot().health
    assert h.frames + h.rx_overflows == n + 1
    assert h.rx_overflows > 0, "a 4 KiB buffer should not hold 2000 frames"
    assert thread.failure is None


def test_a_gap_trips_although_the_receive_path_was_stalled(vcan: str) -> None:
    # Finding 1: the loop and the receive thread stall (as a slow guest does) across a gap on
    # the wire longer than the limit; afterwards the frames on both sides are read at once.
    cfg = _cfg(vcan)
    codecs = build_codecs(cfg)
    events: list[SafetyEvent] = []
    devices = Devices(vcan, codecs, cfg)
    bus = open_bus(cfg.bus, can_filters=codecs.filters())
    try:
        gw = Gateway(cfg, bus, codecs=codecs, on_event=events.append)
        with running(gw):
            wait_until(lambda: gw.safety.state == State.STANDBY, 120.0, "STANDBY")
            limit = cfg.safety.encoder_stale_s
            with gw.receiver._lock:  # stall both the receive thread and the loop's read
                devices.stop("encoder")
                time.sleep(limit + 1.4)
                devices.start("encoder")
                time.sleep(0.5)
            wait_until(lambda: TripCode.ENCODER_STALE in gw.safety.latched_codes, 60.0, "the trip")
    finally:
        bus.shutdown()
        devices.close()
    trips = [e for e in events if e.kind == "trip" and e.code == TripCode.ENCODER_STALE]
    assert trips, events
    assert gw.command.enable is False and gw.command.current_ma == 0.0


def test_startup_backlog_is_drained_and_not_acted_on(vcan: str) -> None:
    # Finding 2: the bus is open long before the loop runs; the queued frames are counted,
    # and INIT -> STANDBY happens on live frames only.
    cfg = _cfg(vcan)
    codecs = build_codecs(cfg)
    events: list[SafetyEvent] = []
    bus = open_bus(cfg.bus, can_filters=codecs.filters())
    devices = Devices(vcan, codecs, cfg)
    try:
        queued_s = 3.0
        time.sleep(queued_s)
        gw = Gateway(cfg, bus, codecs=codecs, on_event=events.append)
        with running(gw):
            wait_until(lambda: gw.safety.state == State.STANDBY, 120.0, "STANDBY")
            health = gw.receiver.snapshot().health
    finally:
        devices.close()
        bus.shutdown()
    per_s = sum(1.0 / p for _, p in devices.frames.values())
    assert health.backlog >= 0.8 * per_s * queued_s, (health, per_s)
    ready = [e for e in events if e.to_state == State.STANDBY]
    assert len(ready) == 1 and ready[0].from_state == State.INIT
