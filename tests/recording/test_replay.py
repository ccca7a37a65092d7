"""Replay: recorded timing (scaled), gap shortening, channel safety, the CLI end to end."""

from __future__ import annotations

import argparse
from pathlib import Path

import can
import pytest

from gateway.cli import replay as replay_cli
from gateway.recording import RecordingSettings
from gateway.recording.replay import replay
from tests.recording.conftest import T0_S, FakeClock, LaneEncoder, make_frames, new_sink

CONFIG = Path(__file__).resolve().parents[2] / "config" / "reclaimer.yaml"


class SimTime:
    """A clock (s) whose sleep advances it: replay in simulated time."""

    def __init__(self) -> None:
        self.t = 100.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += s


class ListBus(can.BusABC):
    """Test double: records what is sent (and fails on request)."""

    def __init__(self, fail_ids: set[int] | None = None, clock: SimTime | None = None) -> None:
        super().__init__(channel="list")
        self.sent: list[tuple[float, can.Message]] = []
        self.fail_ids = fail_ids or set()
        self.sim = clock

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id in self.fail_ids:
            raise can.CanOperationError("ENOBUFS")
        self.sent.append((self.sim.t if self.sim else 0.0, msg))

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


def _msgs(times: list[float]) -> list[can.Message]:
    return [
        can.Message(timestamp=T0_S + t, arbitration_id=i, channel="can0")
        for i, t in enumerate(times)
    ]


@pytest.mark.parametrize("speed", [1.0, 10.0])
def test_original_timing_scaled(speed: float) -> None:
    sim = SimTime()
    bus = ListBus(clock=sim)
    times = [0.0, 0.01, 0.5, 0.5, 2.0, 2.25]
    try:
        report = replay(_msgs(times), bus, speed=speed, clock=sim.clock, sleep=sim.sleep)
    finally:
        bus.shutdown()
    sent_at = [t - 100.0 for t, _ in bus.sent]
    assert sent_at == pytest.approx([t / speed for t in times])
    assert report.sent == 6 and report.recorded_span_s == pytest.approx(2.25)
    assert report.duration_s == pytest.approx(2.25 / speed)
    assert all(m.channel is None for _, m in bus.sent)  # never the recorded channel


def test_flat_out_and_gap_shortening_and_send_errors() -> None:
    sim = SimTime()
    bus = ListBus(fail_ids={2}, clock=sim)
    errors: list[int] = []
    try:
        r0 = replay(
            _msgs([0, 1, 2, 3]),
            bus,
            speed=0,
            clock=sim.clock,
            sleep=sim.sleep,
            on_error=lambda m, e: errors.append(m.arbitration_id),
        )
        assert sim.sleeps == [] and r0.sent == 3 and r0.send_errors == 1 and errors == [2]
        bus.sent.clear()
        replay(
            _msgs([0.0, 0.1, 60.1, 60.2]),
            bus,
            speed=1,
            max_gap_s=0.5,
            clock=sim.clock,
            sleep=sim.sleep,
        )
        start = bus.sent[0][0]  # id 2 (at 60.1 s) fails on this bus; the 60 s gap shrinks
        assert [(round(t - start, 6), m.arbitration_id) for t, m in bus.sent] == [
            (0.0, 0),
            (0.1, 1),
            (0.7, 3),
        ]
    finally:
        bus.shutdown()
    with pytest.raises(ValueError):
        replay([], bus, speed=-1)


def test_replay_cli_sends_rx_frames_onto_the_bus(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock]
) -> None:
    frames = make_frames(400, seed=12)
    sink = new_sink(settings, clocks)
    sink.open()
    sink.feed(0, LaneEncoder().frames(frames))
    sink.close()
    path = Path(sink.stats.files[0])
    parser = argparse.ArgumentParser()
    replay_cli.add_arguments(parser)
    args = parser.parse_args(
        [
            str(path),
            "--config",
            str(CONFIG),
            "--speed",
            "0",
            "--interface",
            "virtual",
            "--channel",
            "replay-test",
        ]
    )
    with can.Bus(interface="virtual", channel="replay-test", ignore_config=True) as sniffer:
        assert replay_cli.run(args) == 0
        got = []
        while (m := sniffer.recv(0)) is not None:
            got.append(m)
    expected = sorted(
        (m for m in frames if m.is_rx and not m.is_error_frame), key=lambda m: m.timestamp
    )
    assert [(m.arbitration_id, bytes(m.data), m.is_fd) for m in got] == [
        (m.arbitration_id, bytes(m.data), m.is_fd) for m in expected
    ]


def test_replay_cli_bad_input(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    replay_cli.add_arguments(parser)
    assert (
        replay_cli.run(parser.parse_args([str(tmp_path / "none.mcap"), "--config", str(CONFIG)]))
        == 2
    )
    p = tmp_path / "x.mcap"
    p.write_bytes(b"")
    assert replay_cli.run(parser.parse_args([str(p), "--config", str(tmp_path / "nope.yaml")])) == 2
