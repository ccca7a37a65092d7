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
from drivers.encoder import EncoderReading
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


class StallingClock:
    """A fake monotonic clock (ns): sleeps jump to their deadline; the first sleep past
    ``stall_at_s`` wakes ``stall_s`` late (the process was starved of CPU)."""

    def __init__(self, stall_at_s: float, stall_s: float) -> None:
        self.now = 0
        self.stall_at_ns = round(stall_at_s * 1e9)
        self.stall_ns = round(stall_s * 1e9)
        self.stalled = False

    def now_ns(self) -> int:
        return self.now

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self.now = max(self.now, deadline_ns)
        if not self.stalled and self.now >= self.stall_at_ns:
            self.stalled = True
            self.now += self.stall_ns


def _received(bus: can.BusABC) -> list[can.Message]:
    """Every frame waiting on ``bus``."""
    frames = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        frames.append(msg)
    return frames


def _encoder_times(frames: list[can.Message], codecs: Codecs, t0: float) -> list[float]:
    """The encoder frames' stamps, s after ``t0`` (rounded to 1 us)."""
    return [
        round(m.timestamp - t0, 6) for m in frames if m.arbitration_id == codecs.encoder.frame_id
    ]


def _encoder_due(cfg: SimConfig, duration_s: float) -> list[float]:
    """Every encoder frame's due instant from 0 to ``duration_s`` (s)."""
    period = 1.0 / cfg.devices.encoder_rate_hz
    return [k * period for k in range(round(duration_s / period) + 1)]


def test_a_late_poll_skips_the_frames_it_missed_instead_of_bursting_them(
    codecs: Codecs, bus_pair: tuple[can.BusABC, can.BusABC]
) -> None:
    # A 1 s stall: a field device would not send its missed frames afterwards. Frames due
    # more than late_s before the late poll are skipped and counted; those sent carry their
    # due instant, which is at most late_s before the poll that sent them.
    sim_bus, gw_bus = bus_pair
    cfg = SimConfig()
    dev = SimDevices(SimulatedReclaimer(cfg), codecs)
    t0 = dev.plant.t_s
    clock = StallingClock(stall_at_s=0.5, stall_s=1.0)
    late_s = 0.105
    polls: list[float] = []
    summary = run_realtime(
        dev,
        sim_bus,
        tick_s=0.02,
        duration_s=2.0,
        clock=clock,
        late_s=late_s,
        on_tick=polls.append,
    )
    frames = _received(gw_bus)
    assert summary.frames_sent == len(frames) > 0
    assert summary.overruns == 1
    # polls at 0, 0.02 .. 0.48 s; the sleep to 0.5 s wakes at 1.5 s; then on time again
    late_poll = next(p - t0 for p in polls if p - t0 > 0.49)
    assert late_poll == pytest.approx(1.5)
    due = _encoder_due(cfg, 2.0)
    expected = [round(t, 6) for t in due if t <= 0.48 + 1e-9 or t >= late_poll - late_s]
    assert _encoder_times(frames, codecs, t0) == expected
    skipped = len(due) - len(expected)
    assert skipped > 0
    assert summary.frames_skipped == dev.counters.skipped > skipped  # the other streams too


def test_after_a_stall_frames_due_during_the_physics_catch_up_are_skipped_too(
    codecs: Codecs, bus_pair: tuple[can.BusABC, can.BusABC]
) -> None:
    # The late wake-up at 1.5 s spends 0.3 s catching the physics up: the frames sent are
    # those due within late_s of 1.8 s, when they are sent, not of the wake-up.
    sim_bus, gw_bus = bus_pair
    cfg = SimConfig()
    dev = SimDevices(SimulatedReclaimer(cfg), codecs)
    t0 = dev.plant.t_s
    late_s = 0.105
    clock = StallingClock(stall_at_s=0.5, stall_s=1.0)
    advance = dev.plant.advance_to

    def slow_physics(t_s: float) -> None:  # a whole second of physics costs 0.3 s here
        if t_s - dev.plant.t_s > 0.5:
            clock.now += 300_000_000
        advance(t_s)

    dev.plant.advance_to = slow_physics  # type: ignore[method-assign]
    run_realtime(dev, sim_bus, tick_s=0.02, duration_s=2.5, clock=clock, late_s=late_s)
    due = _encoder_due(cfg, 2.5)
    expected = [round(t, 6) for t in due if t <= 0.48 + 1e-9 or t >= 1.8 - late_s]
    assert _encoder_times(_received(gw_bus), codecs, t0) == expected


def test_without_late_s_a_late_poll_sends_every_missed_frame(
    codecs: Codecs, bus_pair: tuple[can.BusABC, can.BusABC]
) -> None:
    sim_bus, gw_bus = bus_pair
    cfg = SimConfig()
    dev = SimDevices(SimulatedReclaimer(cfg), codecs)
    t0 = dev.plant.t_s
    summary = run_realtime(
        dev, sim_bus, tick_s=0.02, duration_s=2.0, clock=StallingClock(0.5, 1.0), late_s=None
    )
    assert len(_encoder_times(_received(gw_bus), codecs, t0)) == len(_encoder_due(cfg, 2.0))
    assert summary.frames_skipped == 0


def test_sim_stdin_density_command_is_parsed() -> None:
    from gateway.cli.sim import parse_command

    assert parse_command("density 1.15\n") == pytest.approx(1.15)
    for bad in ("density", "density 0", "density 11", "speed 2", "density x"):
        with pytest.raises(ValueError):
            parse_command(bad)


def test_frames_of_a_late_poll_carry_the_state_of_when_they_are_sent(
    codecs: Codecs, bus_pair: tuple[can.BusABC, can.BusABC]
) -> None:
    # The boom slews; after the stall the encoder frames still due (within late_s) are sent
    # at 1.5 s with the angle at 1.5 s, not at their older due instants.
    sim_bus, gw_bus = bus_pair
    cfg = SimConfig()
    dev = SimDevices(SimulatedReclaimer(cfg), codecs)
    dev.plant.command_valve(True, False, 5.0)
    t0 = dev.plant.t_s
    late_s = 0.105
    run_realtime(
        dev, sim_bus, tick_s=0.02, duration_s=1.5, clock=StallingClock(0.5, 1.0), late_s=late_s
    )
    late: list[float] = []
    before: list[float] = []
    while (msg := gw_bus.recv(timeout=0.0)) is not None:
        if msg.arbitration_id == codecs.encoder.frame_id:
            r = codecs.encoder.decode(msg)
            assert isinstance(r, EncoderReading)
            (late if msg.timestamp - t0 > 0.5 else before).append(r.angle_deg)
    assert len(late) >= 2 and len(set(late)) == 1  # one sample, at the late poll
    assert len(set(before)) > 1 and late[0] != before[-1]  # it moved meanwhile
