"""Shared helpers for the recorder tests: a fake clock, frame factories, a sink feeder."""

from __future__ import annotations

import random
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from gateway.recording import wire
from gateway.recording.canframe import Direction, split_timestamp
from gateway.recording.settings import RecordingSettings
from gateway.recording.sink import RecordingSink

T0_S = 1_765_500_000.0  # a UNIX time in 2025, s


class FakeClock:
    """A settable ns clock (monotonic or wall)."""

    def __init__(self, start_ns: int) -> None:
        self.ns = start_ns

    def __call__(self) -> int:
        return self.ns

    def advance_s(self, s: float) -> None:
        self.ns += round(s * 1e9)


def make_frames(n: int, seed: int = 1, fd: bool = True, t0: float = T0_S) -> list[can.Message]:
    """A varied frame mix: 11/29-bit ids, rtr, error, FD with BRS/ESI, channels."""
    rng = random.Random(seed)
    out: list[can.Message] = []
    fd_lengths = [0, 1, 8, 12, 16, 20, 24, 32, 48, 64]
    for i in range(n):
        ext = rng.random() < 0.3
        aid = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        kind = rng.random()
        channel = rng.choice(["can0", "can1", "vcan-test"])
        ts = t0 + i * 1e-4 + rng.randrange(1000) * 1e-9
        if fd and kind < 0.2:
            n_data = rng.choice(fd_lengths)
            data = bytes(rng.randrange(256) for _ in range(n_data))
            msg = can.Message(
                timestamp=ts,
                arbitration_id=aid,
                is_extended_id=ext,
                data=data,
                is_fd=True,
                bitrate_switch=rng.random() < 0.5,
                error_state_indicator=rng.random() < 0.5,
                channel=channel,
            )
        elif kind < 0.25:
            msg = can.Message(
                timestamp=ts,
                arbitration_id=aid,
                is_extended_id=ext,
                is_remote_frame=True,
                dlc=rng.randrange(9),
                channel=channel,
            )
        elif kind < 0.27:
            msg = can.Message(
                timestamp=ts,
                arbitration_id=0,
                is_error_frame=True,
                data=b"\x00" * 8,
                channel=channel,
            )
        else:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
            msg = can.Message(
                timestamp=ts, arbitration_id=aid, is_extended_id=ext, data=data, channel=channel
            )
        msg.is_rx = rng.random() < 0.7
        out.append(msg)
    return out


def frame_record(msg: can.Message, chan_index: int) -> bytes:
    """One FRAME wire record, as the Recorder's hot path builds it."""
    return wire.FRAME_STRUCT.pack(
        wire.FRAME,
        chan_index,
        msg.is_extended_id,
        msg.is_remote_frame,
        msg.is_error_frame,
        msg.is_fd,
        msg.bitrate_switch,
        msg.error_state_indicator,
        not msg.is_rx,
        msg.dlc,
        len(msg.data),
        msg.timestamp,
        msg.arbitration_id,
    ) + bytes(msg.data)


def channel_record(index: int, name: str) -> bytes:
    """One CHANNEL wire record."""
    raw = name.encode()
    return wire.CHANNEL_STRUCT.pack(wire.CHANNEL, index, len(raw)) + raw


class LaneEncoder:
    """Builds one lane's wire stream the way the Recorder does (channel defs before use)."""

    def __init__(self) -> None:
        self.chan: dict[str, int] = {}

    def frames(self, msgs: list[can.Message]) -> bytes:
        out = bytearray()
        for m in msgs:
            name = str(m.channel)
            ci = self.chan.get(name)
            if ci is None:
                ci = self.chan[name] = len(self.chan)
                out += channel_record(ci, name)
            out += frame_record(m, ci)
        return bytes(out)


def frame_key(m: can.Message) -> tuple[object, ...]:
    """Every field /can/frames keeps (timestamp to 1 ns)."""
    return (
        split_timestamp(m.timestamp)[0],
        m.arbitration_id,
        m.is_extended_id,
        m.is_remote_frame,
        m.is_error_frame,
        m.is_fd,
        m.bitrate_switch,
        m.error_state_indicator,
        m.dlc,
        bytes(m.data),
        str(m.channel),
        Direction.RX if m.is_rx else Direction.TX,
    )


@pytest.fixture
def settings(tmp_path: Path) -> RecordingSettings:
    """Settings writing into a fresh directory, small chunks, no fsync (speed)."""
    return RecordingSettings(
        directory=tmp_path / "logs", chunk_size_bytes=64 * 1024, fsync=False, host="testhost"
    )


@pytest.fixture
def clocks() -> Iterator[tuple[FakeClock, FakeClock]]:
    """(monotonic, wall) fake clocks."""
    yield FakeClock(5_000_000_000), FakeClock(int(T0_S * 1e9))


def new_sink(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    config: dict[str, object] | None = None,
    **kw: object,
) -> RecordingSink:
    """A sink on the fake clocks."""
    mono, wall = clocks
    return RecordingSink(settings, config, mono_ns=mono, wall_ns=wall, **kw)  # type: ignore[arg-type]


def standard_frame_keys(path: Path) -> list[tuple[object, ...]]:
    """:func:`frame_key` of every ``/can/frames`` frame as the *standard* readers see it
    (``mcap`` indexed reader + ``mcap_ros2`` dynamic decoder), in log-time order."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: list[tuple[object, ...]] = []
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, _c, _m, msg in reader.iter_decoded_messages(topics=["/can/frames"]):
            base = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            for e in msg.frames:
                out.append(
                    (
                        base + e.offset_ns, e.id, e.is_extended, e.is_rtr, e.is_error, e.is_fd,
                        e.bitrate_switch, e.error_state_indicator, e.dlc, bytes(e.data),
                        msg.header.frame_id, e.direction,
                    )
                )  # fmt: skip
    return out
