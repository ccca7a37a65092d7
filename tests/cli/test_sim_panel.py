"""Finding 6: ``sim`` stops cleanly on SIGTERM; ``panel`` sends the PLC command frame."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from pathlib import Path

import can
import pytest

from drivers.codecs import build_codecs
from drivers.heartbeat import Heartbeat
from drivers.plc import PlcCommand, PlcMode
from gateway.cli import panel as panel_cli
from gateway.sim.composed import load_sim_config

ROOT = Path(__file__).resolve().parents[2]


def test_sim_sigterm_is_a_clean_stop_with_its_summary() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "gateway", "sim", "--interface", "virtual", "--channel", "sigterm"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.startswith("sim: running"), first + proc.stderr.read() if proc.stderr else ""
        os.kill(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "frames sent" in out and "stopped by SIGTERM" in out, out


@pytest.mark.parametrize(
    ("words", "name", "value"),
    [
        (["auto"], "auto", None),
        (["STOP"], "stop", None),
        (["manual", "3.5"], "manual", 3.5),
        (["setpoint", "2500"], "setpoint", 2500.0),
        (["estop"], "estop", None),
        (["reset"], "reset", None),
    ],
)
def test_panel_parses_commands(words: list[str], name: str, value: float | None) -> None:
    cmd = panel_cli.parse_command(words)
    assert (cmd.name, cmd.value) == (name, value)


@pytest.mark.parametrize(
    "words", [[], ["go"], ["setpoint"], ["setpoint", "-1"], ["manual", "99"], ["auto", "1"]]
)
def test_panel_rejects_bad_commands(words: list[str]) -> None:
    with pytest.raises(ValueError):
        panel_cli.parse_command(words)


def _run_panel(words: list[str], duration_s: float, channel: str) -> list[can.Message]:
    args = argparse.Namespace(
        command=words,
        config=None,
        interface="virtual",
        channel=channel,
        duration_s=duration_s,
        stdin=False,
        reset_hold_s=0.3,
    )
    rx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    try:
        assert panel_cli.run(args) == 0
        frames = []
        while (m := rx.recv(timeout=0.0)) is not None:
            frames.append(m)
    finally:
        rx.shutdown()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    return frames


def test_panel_sends_the_plc_command_at_its_rate_through_the_codec() -> None:
    cfg = load_sim_config(None)
    codecs = build_codecs(cfg)
    frames = _run_panel(["setpoint", "2500"], 1.0, "panel-rate")
    decoded = [codecs.decode(m) for m in frames]
    cmds = [r for n, r in decoded if n == "plc" and isinstance(r, PlcCommand)]
    beats = [r for n, r in decoded if n == "heartbeat.plc" and isinstance(r, Heartbeat)]
    rate = cfg.sim.panel.command_rate_hz
    assert abs(len(cmds) - rate * 1.0) <= 2, len(cmds)
    assert len(beats) >= 1
    assert all(c.mode == PlcMode.STOP and c.setpoint_t_h == pytest.approx(2500.0) for c in cmds)
    assert not any(c.fault_reset or c.emergency_stop for c in cmds)


def test_panel_reset_holds_fault_reset_then_releases_it() -> None:
    codecs = build_codecs(load_sim_config(None))
    frames = _run_panel(["reset"], 1.0, "panel-reset")
    cmds = [r for n, r in map(codecs.decode, frames) if isinstance(r, PlcCommand)]
    bits = [c.fault_reset for c in cmds]
    assert bits[0] and not bits[-1]
    # one contiguous hold at the start: one rising edge for the gateway
    assert bits == sorted(bits, reverse=True)


def _run_signing_panel(
    key_file: str, channel: str, duration_s: float = 0.5
) -> tuple[int, list[can.Message]]:
    args = argparse.Namespace(
        command=["stop"],
        config=None,
        interface="virtual",
        channel=channel,
        duration_s=duration_s,
        stdin=False,
        reset_hold_s=0.3,
        key_file=key_file,
        freshness_start=1000,
    )
    rx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    try:
        code = panel_cli.run(args)
        frames = []
        while (m := rx.recv(timeout=0.0)) is not None:
            frames.append(m)
    finally:
        rx.shutdown()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    return code, frames


def test_panel_signs_every_command_with_key_file(tmp_path: Path) -> None:
    from drivers.secoc import PlcAuth, SecOcKey, verify

    key = tmp_path / "plc.key"
    key.write_bytes(bytes(range(16)))
    key.chmod(0o600)
    code, frames = _run_signing_panel(str(key), "panel-signs")
    assert code == 0
    codecs = build_codecs(load_sim_config(None))
    plc = [m for m in frames if m.arbitration_id in (0x1C0, 0x2C0)]
    assert len(plc) >= 8 and len(plc) % 2 == 0
    fresh = []
    for cmd, auth in zip(plc[::2], plc[1::2], strict=True):
        assert (cmd.arbitration_id, auth.arbitration_id) == (0x1C0, 0x2C0)  # auth right after
        a = codecs.plc_auth.decode(auth)
        assert isinstance(a, PlcAuth)
        assert verify(SecOcKey(bytes(range(16))), 0x1C0, bytes(cmd.data), a.freshness, a.mac)
        fresh.append(a.freshness)
    assert fresh == list(range(1000, 1000 + len(fresh)))


def test_panel_refuses_a_key_file_others_can_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    key = tmp_path / "plc.key"
    key.write_bytes(bytes(range(16)))
    key.chmod(0o644)
    code, frames = _run_signing_panel(str(key), "panel-refuses")
    assert code == 2 and not frames
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("--key-file:") and "0644" in err[0]
    assert bytes(range(16)).hex() not in err[0]
