"""The daemon: frame rates on the bus, the control loop against the plant, sd_notify, signals."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import can
import pytest

from drivers.plc import GatewayStatus, GatewayStatus2, PlcMode
from gateway.cosim import cosim, spy_valve_commands
from gateway.daemon import TickReport
from gateway.safety import State
from tests.test_reliability import make_cfg

ROOT = Path(__file__).resolve().parents[1]


def test_frames_on_the_bus_and_tracking() -> None:
    """One valve command per tick, status at 10 Hz, heartbeat at 5 Hz; the rate is reached."""
    cfg = make_cfg()
    reports: list[TickReport] = []
    with cosim(cfg, on_tick=reports.append) as cs:
        sniffer = can.Bus(
            interface="virtual", channel=cs.channel, ignore_config=True, preserve_timestamps=True
        )
        try:
            cs.clock.at(1.0, lambda: cs.panel.set_mode(PlcMode.STOP))
            cs.clock.at(2.0, lambda: cs.panel.set_mode(PlcMode.AUTO))
            cs.run_for(60.0)
            counts: Counter[str] = Counter()
            statuses: list[GatewayStatus] = []
            while (msg := sniffer.recv(timeout=0.0)) is not None:
                name, reading = cs.gateway.codecs.decode(msg)
                if name == "gateway_status" and isinstance(reading, GatewayStatus2):
                    name = "gateway_status2"
                if isinstance(reading, GatewayStatus):
                    statuses.append(reading)
                counts[name] += 1
        finally:
            sniffer.shutdown()
    ticks = 60 * cfg.loop.rate_hz
    assert counts["valve_command"] == ticks + 1  # every tick, plus the final safe command
    assert counts["gateway_status"] == pytest.approx(60 * 10, abs=2)
    assert counts["gateway_status2"] == counts["gateway_status"]
    assert counts["heartbeat.gateway"] == pytest.approx(60 * 5, abs=1)
    # Reclaiming until the end; the final status (sent by the safe stop, as on SIGTERM) says
    # the state the gateway leaves in, never AUTO.
    assert statuses[-2].state == int(State.AUTO)
    assert statuses[-1].state == int(State.STANDBY)
    late = [r for r in reports if r.time_s > 45.0]
    mean = sum(r.measured_t_h for r in late) / len(late)
    assert mean == pytest.approx(2000.0, rel=0.03)
    assert all(abs(r.command_ma) <= cfg.controller.current_limit_ma for r in reports)
    # the undelayed prediction leads the measurement by about the transport delay
    assert max(r.predicted_t_h for r in reports if r.time_s < 10.0) > 500.0
    assert max(r.measured_t_h for r in reports if r.time_s < 10.0) < 200.0


def test_normal_stop_ends_with_safe_command() -> None:
    cfg = make_cfg()
    with cosim(cfg) as cs:
        timed = spy_valve_commands(cs.gateway)
        cs.clock.at(1.0, lambda: cs.panel.set_mode(PlcMode.STOP))
        cs.clock.at(2.0, lambda: cs.panel.set_mode(PlcMode.AUTO))
        cs.run_for(15.0)
    sent = [c for _, c in timed]
    assert any(c.current_ma != 0.0 for c in sent)
    assert not sent[-1].enable and sent[-1].current_ma == 0.0


class NotifySocket:
    """A real unix datagram socket standing in for systemd's $NOTIFY_SOCKET."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.messages: list[dict[str, str]] = []

    def wait_for(self, key: str, timeout_s: float = 60.0) -> dict[str, str]:
        end = time.monotonic() + timeout_s
        for m in self.messages:
            if key in m:
                return m
        while time.monotonic() < end:
            self.sock.settimeout(max(0.01, end - time.monotonic()))
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                break
            fields = dict(line.split("=", 1) for line in data.decode().splitlines() if line)
            self.messages.append(fields)
            if key in fields:
                return fields
        raise AssertionError(f"no {key} from the daemon; got {self.messages}")

    def close(self) -> None:
        self.sock.close()


def _start_daemon(
    tmp_path: Path, *extra: str, watchdog_usec: int | None = None
) -> tuple[subprocess.Popen[str], NotifySocket]:
    notify = NotifySocket(tmp_path / "notify.sock")
    env = dict(os.environ, NOTIFY_SOCKET=str(notify.path))
    if watchdog_usec is not None:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    proc = subprocess.Popen(
        [sys.executable, "-m", "gateway", "run", "--no-record", "--log-level", "WARNING", *extra],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, notify


def test_sd_notify_ready_watchdog_status_stopping(tmp_path: Path) -> None:
    proc, notify = _start_daemon(tmp_path, "--duration", "3", watchdog_usec=400_000)
    try:
        ready = notify.wait_for("READY")
        assert ready["READY"] == "1"
        notify.wait_for("WATCHDOG")
        status = notify.wait_for("STATUS")
        assert "INIT" in status["STATUS"] or "state" in status["STATUS"]
        stopping = notify.wait_for("STOPPING")
        assert stopping["STOPPING"] == "1"
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        pings = [m for m in notify.messages if "WATCHDOG" in m]
        assert len(pings) >= 3  # every 200 ms (half of WATCHDOG_USEC) over 3 s
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        notify.close()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_cleanly(tmp_path: Path, sig: signal.Signals) -> None:
    proc, notify = _start_daemon(tmp_path)
    try:
        notify.wait_for("READY")
        proc.send_signal(sig)
        notify.wait_for("STOPPING")
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        assert "Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        notify.close()
