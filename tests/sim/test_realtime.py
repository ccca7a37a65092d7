"""Real-time mode: frames at their rates on a virtual bus (the only sim test that takes real
time, ~2 s), and the ``reclaimer-gateway sim`` subcommand."""

from __future__ import annotations

import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import can
import pytest

from drivers.codecs import Codecs
from gateway.cli.main import main
from gateway.sim.config import SimConfig
from gateway.sim.devices import SimDevices
from gateway.sim.plant import SimulatedReclaimer
from gateway.sim.realtime import RealtimeSummary, run_realtime

DURATION_S = 1.6
WINDOW_S = (0.3, 1.3)  # counted in a 1 s window of wall time, away from start and end


def test_realtime_publishes_frames_at_their_rates(
    codecs: Codecs, bus_pair: tuple[can.BusABC, can.BusABC]
) -> None:
    sim_bus, gw_bus = bus_pair
    cfg = SimConfig()
    dev = SimDevices(SimulatedReclaimer(cfg), codecs)
    result: list[RealtimeSummary] = []
    runner = threading.Thread(
        target=lambda: result.append(
            run_realtime(dev, sim_bus, tick_s=cfg.realtime_tick_s, duration_s=DURATION_S)
        ),
        daemon=True,
    )
    arrivals: list[tuple[float, int]] = []
    start = time.monotonic()
    runner.start()
    while runner.is_alive() or arrivals == []:
        msg = gw_bus.recv(timeout=0.05)
        if msg is not None:
            arrivals.append((time.monotonic() - start, msg.arbitration_id))
        if time.monotonic() - start > 10.0:
            break
    runner.join(timeout=5.0)
    while (msg := gw_bus.recv(timeout=0.0)) is not None:
        arrivals.append((time.monotonic() - start, msg.arbitration_id))
    assert result, "the real-time runner did not finish"
    summary = result[0]
    assert summary.duration_s == pytest.approx(DURATION_S, abs=1e-6)
    lo, hi = WINDOW_S
    counts = Counter(fid for t, fid in arrivals if lo <= t < hi)
    d, p = cfg.devices, cfg.panel
    expected = {
        codecs.encoder.frame_id: d.encoder_rate_hz,
        codecs.loadcell.frame_id: d.loadcell_rate_hz,
        codecs.valve_status.frame_id: d.valve_status_rate_hz,
        codecs.plc_command.frame_id: p.command_rate_hz,
        codecs.heartbeat["encoder"].frame_id: d.heartbeat_rate_hz,
        codecs.heartbeat["valve"].frame_id: d.heartbeat_rate_hz,
    }
    for fid, rate in expected.items():
        n = rate * (hi - lo)
        # scheduling jitter on a shared 2-core machine: 10 % plus one frame at each edge
        assert abs(counts[fid] - n) <= 0.1 * n + 2, (hex(fid), counts[fid], n)
    # sent in simulated time = wall time: all frames of the run, none left behind
    assert summary.frames_sent == len(arrivals)


def test_sim_subcommand_runs_and_reports(capsys: pytest.CaptureFixture[str]) -> None:
    channel = f"sim-cli-{uuid.uuid4().hex}"
    code = main(["sim", "--duration-s", "0.3", "--channel", channel, "--seed", "4"])
    out = capsys.readouterr().out
    assert code == 0
    assert "frames sent" in out and "0.300 s" in out


def test_sim_subcommand_rejects_bad_input(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("sim:\n  physics_step_s: 0.5\n  bogus: 1\n", encoding="utf-8")
    assert main(["sim", "--config", str(bad), "--duration-s", "0.1"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert any(line.startswith("sim.physics_step_s:") for line in err)
    assert any(line.startswith("sim.bogus:") for line in err)
    assert main(["sim", "--duration-s", "-1"]) == 2
