"""A real CAN controller's faults on a real kernel (issue 18, part 3), in this process.

- every error class, as a raw frame with CAN_ERR_FLAG sent on vcan0 (vcan passes it to every
  socket with an error mask, as python-can's socketcan sets one), decoded and counted;
- bus-off trips and needs the controller's restart and then the reset sequence;
  error-passive raises the alarm;
- ``ip link set vcan0 down`` / ``up`` during AUTO: the valve goes to its safe state, the bus
  is reopened with backoff, and only the reset sequence brings AUTO back;
- a full TX queue: vcan never queues (``txqueuelen`` alone changes nothing), so a ``plug``
  qdisc holding two frames stands for a controller that cannot get its frames out: sends fail
  with ENOBUFS exactly as on a real interface.

Device traffic comes from the kernel's periodic sender (can_bcm); the PLC is a small thread
whose mode and reset bit the test sets, with its E2E counter advancing per frame sent.
"""

from __future__ import annotations

import socket
import struct
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import can
import pytest

from drivers.bus import open_bus
from drivers.codecs import Codecs, build_codecs
from drivers.plc import PlcCommand, PlcMode
from drivers.valve import ValveCommand
from gateway import can_errors as ce
from gateway.daemon import Gateway
from gateway.receiver import Receiver, ReceiveThread
from gateway.safety import Alarm, SafetyEvent, State, TripCode
from gateway.sim.composed import SimGatewayConfig
from tests.hil.conftest import wait_until
from tests.hil.test_receive_path import Devices, _cfg, running

CAN_RAW_ERR_FILTER = 2


def inject(channel: str, classes: int, data: bytes = bytes(8)) -> None:
    """Send one error frame as a driver would queue it (CAN_ERR_FLAG, DLC 8) from a raw socket."""
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
        s.bind((channel,))
        s.send(struct.pack("=IB3x8s", ce.CAN_ERR_FLAG | classes, 8, data))


def sh(*argv: str) -> None:
    subprocess.run(argv, check=True, capture_output=True, text=True)


class Plc(threading.Thread):
    """The PLC's command frame at ``period_s``, with the mode and reset bit the test sets."""

    def __init__(self, channel: str, codecs: Codecs, period_s: float) -> None:
        super().__init__(name="plc", daemon=True)
        self.bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True)
        self.codecs = codecs
        self.period_s = period_s
        self.mode = PlcMode.STOP
        self.reset = False
        self.failures = 0
        self._stop_event = threading.Event()
        self._counter = 0

    def run(self) -> None:
        while not self._stop_event.wait(self.period_s):
            cmd = PlcCommand(0.0, self.mode, 0.0, 0.0, self.reset, counter=self._counter)
            try:
                self.bus.send(self.codecs.plc_command.encode(cmd))
                self._counter = (self._counter + 1) % 16
            except (can.CanError, OSError):
                self.failures += 1  # link down or queue full: the frame is not sent

    def close(self) -> None:
        self._stop_event.set()
        self.join(5.0)
        self.bus.shutdown()


class Rig:
    """The gateway (reopening with open_bus), the devices (can_bcm) and the PLC thread."""

    def __init__(self, channel: str) -> None:
        cfg: SimGatewayConfig = _cfg(channel)
        self.channel = channel
        self.cfg = cfg
        self.codecs = build_codecs(cfg)
        self.events: list[SafetyEvent] = []
        self.devices = Devices(channel, self.codecs, cfg)
        self.devices.stop("plc")  # the Plc thread sends the command frame
        self.plc = Plc(channel, self.codecs, 1.0 / cfg.sim.panel.command_rate_hz)
        self.plc.start()
        self.bus = open_bus(cfg.bus, can_filters=self.codecs.filters())
        self.gw = Gateway(
            cfg,
            self.bus,
            codecs=self.codecs,
            on_event=self.events.append,
            reopen=lambda: open_bus(cfg.bus, can_filters=self.codecs.filters()),
        )

    def restart_devices(self) -> None:
        """New periodic tasks after the link was down (the old ones may have stopped)."""
        with suppress(Exception):
            self.devices.close()
        self.devices = Devices(self.channel, self.codecs, self.cfg)
        self.devices.stop("plc")

    def state(self) -> State:
        return self.gw.safety.state

    def to(self, mode: PlcMode, state: State, timeout_s: float = 60.0) -> None:
        self.plc.mode = mode
        wait_until(lambda: self.state() == state, timeout_s, state.name)

    def to_auto(self) -> None:
        wait_until(lambda: self.state() == State.STANDBY, 120.0, "STANDBY")
        self.to(PlcMode.STOP, State.STANDBY)
        time.sleep(0.5)
        self.to(PlcMode.AUTO, State.AUTO)
        wait_until(lambda: self.gw.last_sent.enable, 30.0, "the valve enabled")

    def reset_to_auto(self, timeout_s: float = 60.0) -> None:
        """The PLC's reset sequence: STOP, the fault-reset bit (pressed again each 2 s: a
        reset is an edge), then AUTO again."""
        self.plc.mode = PlcMode.STOP
        end = time.monotonic() + timeout_s
        while self.state() != State.STANDBY:
            assert time.monotonic() < end, f"no STANDBY after resets: {self.gw.safety.latched}"
            self.plc.reset = True
            time.sleep(1.0)
            self.plc.reset = False
            time.sleep(1.0)
        time.sleep(0.5)
        self.to(PlcMode.AUTO, State.AUTO)

    def close(self) -> None:
        self.plc.close()
        self.devices.close()
        self.bus.shutdown()


@pytest.fixture
def rig(vcan: str) -> Iterator[Rig]:
    r = Rig(vcan)
    try:
        with running(r.gw):
            yield r
    finally:
        r.close()
        # whatever the test left behind: the link up, no qdisc of ours
        subprocess.run(["tc", "qdisc", "del", "dev", vcan, "root"], capture_output=True)
        subprocess.run(["ip", "link", "set", vcan, "up"], capture_output=True)


@contextmanager
def witness(channel: str, codecs: Codecs) -> Iterator[list[ValveCommand]]:
    """The valve commands on the wire while the block runs (what the valve receives)."""
    got: list[ValveCommand] = []
    vc = codecs.valve_command
    bus = can.Bus(
        interface="socketcan",
        channel=channel,
        ignore_config=True,
        can_filters=[{"can_id": vc.frame_id, "can_mask": 0x7FF, "extended": False}],
    )
    stop = threading.Event()

    def read() -> None:
        while not stop.is_set():
            try:
                msg = bus.recv(0.1)
            except can.CanError:  # e.g. ENETDOWN: reported once
                continue
            if msg is not None and not msg.is_error_frame:
                cmd = vc.decode(msg)
                if isinstance(cmd, ValveCommand):
                    got.append(cmd)

    t = threading.Thread(target=read, daemon=True)
    t.start()
    try:
        yield got
    finally:
        stop.set()
        t.join(5.0)
        bus.shutdown()


def test_every_error_class_from_vcan_is_decoded_and_counted(vcan: str) -> None:
    cfg = _cfg(vcan)
    codecs = build_codecs(cfg)
    bus = open_bus(cfg.bus, can_filters=codecs.filters())  # id filters do not hide them
    receiver = Receiver(codecs, time.monotonic)
    thread = ReceiveThread(bus, receiver)
    frames = [
        (ce.CAN_ERR_TX_TIMEOUT, bytes(8)),
        (ce.CAN_ERR_LOSTARB, bytes([5, 0, 0, 0, 0, 0, 0, 0])),
        (ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, bytes([0, 0x04, 0, 0, 0, 0, 0, 97])),  # rx warning
        (ce.CAN_ERR_CRTL, bytes([0, 0x01, 0, 0, 0, 0, 0, 0])),  # rx overflow
        (ce.CAN_ERR_CRTL, bytes([0, 0x02, 0, 0, 0, 0, 0, 0])),  # tx overflow
        (ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, bytes([0, 0x20, 0, 0, 0, 0, 130, 0])),  # tx passive
        (ce.CAN_ERR_PROT | ce.CAN_ERR_BUSERROR, bytes([0, 0, 0x04, 0x0A, 0, 0, 0, 0])),
        (ce.CAN_ERR_TRX, bytes([0, 0, 0, 0, 0x70, 0, 0, 0])),
        (ce.CAN_ERR_ACK | ce.CAN_ERR_BUSERROR, bytes(8)),
        (ce.CAN_ERR_BUSOFF, bytes(8)),
        (ce.CAN_ERR_RESTARTED, bytes(8)),
        (ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, bytes([0, 0x10, 0, 0, 0, 0, 0, 128])),  # rx passive
        (ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, bytes([0, 0x40, 0, 0, 0, 0, 12, 3])),  # active
    ]
    thread.start()
    try:
        for classes, data in frames:
            inject(vcan, classes, data)
        wait_until(
            lambda: receiver.snapshot().health.error_frames >= len(frames), 60.0, "every frame"
        )
    finally:
        thread.stop()
        thread.join(5.0)
        bus.shutdown()
    h = receiver.snapshot().health
    c = h.can_errors
    assert h.error_frames == len(frames) and thread.failure is None
    assert (c.tx_timeout, c.lost_arbitration, c.protocol, c.transceiver, c.no_ack) == (1,) * 5
    assert (c.bus_off, c.restarted, c.bus_error) == (1, 1, 2)
    assert (c.rx_warning, c.rx_overflow, c.tx_overflow, c.tx_passive, c.rx_passive) == (1,) * 5
    assert c.back_to_active == 1 and c.bus_errors == 4
    assert c.state == ce.ErrorState.ACTIVE and (c.tec, c.rec) == (12, 3) and not h.bus_off


def test_bus_off_trips_until_restart_and_reset_error_passive_alarms(rig: Rig) -> None:
    t0 = time.monotonic()
    rig.to_auto()
    gw = rig.gw
    inject(rig.channel, ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT, bytes([0, 0x20, 0, 0, 0, 0, 128, 0]))
    wait_until(lambda: bool(gw.alarms() & Alarm.CAN_ERROR_PASSIVE), 30.0, "the passive alarm")
    assert rig.state() == State.AUTO  # an alarm, not a trip
    inject(rig.channel, ce.CAN_ERR_BUSOFF)
    wait_until(lambda: rig.state() == State.TRIPPED, 30.0, "the bus-off trip")
    assert TripCode.BUS_ERROR in gw.safety.latched_codes
    wait_until(lambda: not gw.command.enable, 10.0, "the safe command")
    rig.plc.mode = PlcMode.STOP
    rig.plc.reset = True  # refused: still bus-off
    wait_until(lambda: any(e.kind == "reset_refused" for e in rig.events), 30.0, "a refused reset")
    rig.plc.reset = False
    time.sleep(1.5)
    assert rig.state() == State.TRIPPED
    inject(rig.channel, ce.CAN_ERR_RESTARTED)  # restart-ms: the controller is back
    wait_until(lambda: not gw.snapshot.health.bus_off, 30.0, "the restart")
    time.sleep(1.5)
    assert rig.state() == State.TRIPPED  # a restart alone never re-enables the valve
    rig.reset_to_auto()
    assert not gw.alarms() & Alarm.CAN_ERROR_PASSIVE  # RESTARTED: error-active again
    print(f"bus-off scenario: {time.monotonic() - t0:.1f} s")


def test_link_down_and_up_during_auto(rig: Rig) -> None:
    t0 = time.monotonic()
    rig.to_auto()
    gw = rig.gw
    sh("ip", "link", "set", rig.channel, "down")
    t_down = time.monotonic()
    wait_until(lambda: rig.state() == State.TRIPPED, 30.0, "the trip")
    detected_s = time.monotonic() - t_down
    latched = gw.safety.latched_codes
    assert latched & {TripCode.RECEIVE_FAILURE, TripCode.SEND_FAILURE}, latched
    assert gw.link.down is not None and "ENETDOWN" in gw.link.down
    assert gw.command.current_ma == 0.0  # zero current at once, then disabled
    wait_until(lambda: not gw.command.enable, 10.0, "the valve disabled")
    time.sleep(2.0)  # reopen attempts fail meanwhile: the interface is down
    assert gw.link.down is not None and gw.link.reopens == 0
    sh("ip", "link", "set", rig.channel, "up")
    t_up = time.monotonic()
    # (a raw socket bound while its interface is down reports ENETDOWN on its first read)
    with witness(rig.channel, rig.codecs) as sent:
        rig.restart_devices()
        wait_until(lambda: gw.link.down is None, 60.0, "the reopen")
        reopened_s = time.monotonic() - t_up
        time.sleep(2.0)
        assert rig.state() == State.TRIPPED  # reopening never re-enables the valve
        assert sent and all(not c.enable and c.current_ma == 0.0 for c in sent)
    h = gw.snapshot.health
    assert h.reopens >= 1 and h.link_faults >= 1 and h.receiver_failure is None
    assert gw.bus is not rig.bus  # a new socket
    rig.reset_to_auto()
    wait_until(lambda: gw.last_sent.enable, 30.0, "the valve enabled again")
    print(
        f"link down: tripped after {detected_s:.2f} s, reopened {reopened_s:.2f} s after up; "
        f"scenario {time.monotonic() - t0:.1f} s"
    )


def test_full_tx_queue_enobufs_trips_and_reopens(rig: Rig) -> None:
    t0 = time.monotonic()
    rig.to_auto()
    gw = rig.gw
    # vcan has no queue of its own: ``txqueuelen 1`` alone never gives ENOBUFS. A plug qdisc
    # holding 32 bytes (two frames) and never releasing them is a controller that cannot send.
    qlen = (Path("/sys/class/net") / rig.channel / "tx_queue_len").read_text().strip()
    sh("ip", "link", "set", rig.channel, "txqueuelen", "1")
    sh("tc", "qdisc", "add", "dev", rig.channel, "root", "plug", "limit", "32")
    try:
        wait_until(lambda: rig.state() == State.TRIPPED, 30.0, "the trip")
        assert TripCode.SEND_FAILURE in gw.safety.latched_codes
        wait_until(lambda: gw.link.faults >= 1, 10.0, "the link fault")
        assert any("ENOBUFS" in e.detail for e in rig.events if e.kind == "trip")
    finally:
        sh("tc", "qdisc", "del", "dev", rig.channel, "root")
        sh("ip", "link", "set", rig.channel, "txqueuelen", qlen)
    wait_until(lambda: gw.link.down is None and gw.link.reopens >= 1, 60.0, "the reopen")
    time.sleep(1.5)
    assert rig.state() == State.TRIPPED and not gw.last_sent.enable
    rig.reset_to_auto()
    print(f"ENOBUFS scenario: {time.monotonic() - t0:.1f} s")
