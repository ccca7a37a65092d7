"""The python-can plugin: can.Logger / can.LogReader / can.logger / can.player with .mcap."""

from __future__ import annotations

import re
import subprocess
import sys
from operator import itemgetter
from pathlib import Path

import can
import can.logger
import can.player
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from gateway.errors import RecordingError
from gateway.recording.canframe import FRAMES_TOPIC
from gateway.recording.canio import McapReader, McapWriter
from gateway.recording.reader import ChunkRecord, McapScanner, RecordingReader
from gateway.recording.settings import RecordingSettings
from tests.recording.conftest import (
    T0_S,
    FakeClock,
    LaneEncoder,
    frame_key,
    make_frames,
    new_sink,
    standard_frame_keys,
)

PY = sys.executable
T0 = T0_S  # s since the UNIX epoch


def test_entry_points_register_the_plugin(tmp_path: Path) -> None:
    w = can.Logger(tmp_path / "x.mcap")
    try:
        assert isinstance(w, McapWriter)
    finally:
        w.stop()
    r = can.LogReader(tmp_path / "x.mcap")
    assert isinstance(r, McapReader)
    r.stop()


def test_writer_reader_round_trip_and_standard_decoder(tmp_path: Path) -> None:
    frames = make_frames(3000, seed=21)
    path = tmp_path / "plug.mcap"
    with can.Logger(path, chunk_size=8192) as w:
        assert isinstance(w, McapWriter)
        for m in frames:
            w.on_message_received(m)
        assert w.file_size() > 0
    with can.LogReader(path) as r:
        got = list(r)
    assert [frame_key(m) for m in got] == sorted((frame_key(m) for m in frames), key=itemgetter(0))
    with can.LogReader(path, direction="tx") as r:
        assert all(not m.is_rx for m in r)
    # the standard readers (mcap's indexed reader, mcap_ros2's decoder) see the same frames
    std = standard_frame_keys(path)
    assert sorted(std, key=itemgetter(0)) == sorted(
        (frame_key(m) for m in frames), key=itemgetter(0)
    )
    with path.open("rb") as f:
        n = sum(
            len(msg.frames)
            for *_, msg in make_reader(
                f, decoder_factories=[DecoderFactory()]
            ).iter_decoded_messages()
        )
    assert n == 3000


def test_append_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="append"):
        McapWriter(tmp_path / "a.mcap", append=True)


def test_truncated_plugin_file_warns_or_raises(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    with can.Logger(path, chunk_size=4096) as w:
        for m in make_frames(2000, seed=1):
            w.on_message_received(m)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with can.LogReader(path) as r:
        n = sum(1 for _ in r)  # lenient by default: every complete chunk, a logged warning
    assert 0 < n < 2000
    with pytest.raises(RecordingError), can.LogReader(path, strict=True) as r:
        for _ in r:
            pass


def test_can_logger_main_writes_mcap(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``python -m can.logger -f x.mcap`` in-process (the virtual bus is in-process only)."""
    path = tmp_path / "logged.mcap"
    frames = make_frames(500, seed=7, fd=False)
    rx = can.Bus(interface="virtual", channel="plugin-logger", ignore_config=True)
    with can.Bus(interface="virtual", channel="plugin-logger", ignore_config=True) as tx:
        for m in frames:
            tx.send(m)
    orig_recv = rx.recv

    def recv(timeout: float | None = None) -> can.Message | None:
        m = orig_recv(0)
        if m is None:
            raise KeyboardInterrupt  # what Ctrl-C does to can.logger: it then stops cleanly
        return m

    monkeypatch.setattr(rx, "recv", recv)
    monkeypatch.setattr(can.logger, "create_bus_from_namespace", lambda ns: rx)
    monkeypatch.setattr(
        sys, "argv", ["can.logger", "-i", "virtual", "-c", "plugin-logger", "-f", str(path)]
    )
    can.logger.main()  # shuts rx down on exit
    with can.LogReader(path) as r:
        got = list(r)
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got] == [
        (m.arbitration_id, bytes(m.data), m.is_extended_id) for m in frames
    ]
    assert all(m.is_rx for m in got)


def _write(path: Path, frames: list[can.Message]) -> None:
    with McapWriter(path) as w:
        for m in frames:
            w.on_message_received(m)


def test_can_player_in_a_subprocess_reads_through_the_plugin(tmp_path: Path) -> None:
    """A fresh interpreter finds the plugin through the installed entry points."""
    path = tmp_path / "play.mcap"
    frames = make_frames(50, seed=3, fd=False)
    frames = [m for m in frames if not m.is_error_frame]
    _write(path, frames)
    out = subprocess.run(
        [
            PY,
            "-m",
            "can.player",
            "-i",
            "virtual",
            "-c",
            "sub",
            "--ignore-timestamps",
            "-g",
            "0",
            "-v",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    printed = [
        (int(mo.group(1), 16), int(mo.group(2)))
        for mo in re.finditer(r"ID:\s+([0-9a-f]+)\s.*?DL:\s+(\d+)", out.stdout)
    ]
    expected = sorted(frames, key=lambda m: m.timestamp)
    assert printed == [(m.arbitration_id, m.dlc) for m in expected]


def test_can_player_main_replays_onto_a_virtual_bus(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "play2.mcap"
    frames = [m for m in make_frames(300, seed=4) if not m.is_error_frame]
    _write(path, frames)
    player_bus = can.Bus(
        interface="virtual", channel="plugin-player", ignore_config=True, receive_own_messages=False
    )
    monkeypatch.setattr(can.player, "create_bus_from_namespace", lambda ns: player_bus)
    monkeypatch.setattr(
        sys,
        "argv",
        [
            "can.player",
            "-i",
            "virtual",
            "-c",
            "plugin-player",
            "--ignore-timestamps",
            "-g",
            "0",
            str(path),
        ],
    )
    with can.Bus(interface="virtual", channel="plugin-player", ignore_config=True) as sniffer:
        can.player.main()  # closes player_bus (context manager)
        got = []
        while (m := sniffer.recv(0)) is not None:
            got.append(m)
    expected = sorted(frames, key=lambda m: m.timestamp)
    assert [(m.arbitration_id, bytes(m.data), m.is_fd, m.dlc) for m in got] == [
        (m.arbitration_id, bytes(m.data), m.is_fd, m.dlc) for m in expected
    ]


def _read(path: Path, **kwargs: object) -> list[can.Message]:
    with can.LogReader(path, **kwargs) as r:
        return list(r)


def _cut_summary(path: Path) -> None:
    """Drop the last byte: no valid footer, so the reader must scan the file sequentially."""
    path.write_bytes(path.read_bytes()[:-1])


def test_zero_timestamp_is_kept(tmp_path: Path) -> None:
    path = tmp_path / "z.mcap"
    with can.Logger(path) as w:
        for t in (0.0, 0.5, 1.0):
            w.on_message_received(can.Message(timestamp=t, arbitration_id=1))
    assert [m.timestamp for m in _read(path)] == [0.0, 0.5, 1.0]


@pytest.mark.parametrize("finished", [True, False], ids=["indexed", "sequential"])
def test_quiet_channels_come_back_in_time_order(tmp_path: Path, finished: bool) -> None:
    """Buses that send once and go quiet are not pushed behind the busy bus's frames."""
    frames = [
        can.Message(timestamp=(1000 + 100 * i) / 1e6, arbitration_id=i, channel=ch)
        for i, ch in enumerate(["a", 0, "b", 42, None])
    ]
    frames += [  # 200 s of a busy bus in 2025, in many chunks
        can.Message(timestamp=T0 + i * 0.01, arbitration_id=0x100, channel="busy", data=[i & 255])
        for i in range(20_000)
    ]
    path = tmp_path / "q.mcap"
    with McapWriter(path, chunk_size=16_384) as w:
        for m in frames:
            w.on_message_received(m)
    if not finished:
        _cut_summary(path)
    got = _read(path)
    assert [(m.timestamp, m.channel, m.arbitration_id) for m in got] == [
        (m.timestamp, m.channel, m.arbitration_id) for m in frames
    ]
    # the file itself is in time order batch by batch (what other MCAP tools show)
    times = [m.log_time for _, m in RecordingReader(path, strict=False).messages([FRAMES_TOPIC])]
    assert times == sorted(times)


def test_finished_file_is_time_ordered_whatever_the_write_order(tmp_path: Path) -> None:
    """Two logs merged bus after bus (hours apart, in reverse): read back in time order."""
    late = [
        can.Message(timestamp=T0 + 3600 + i * 0.001, arbitration_id=1, channel="can1")
        for i in range(3000)
    ]
    early = [
        can.Message(timestamp=T0 + i * 0.0013, arbitration_id=2, channel="can0")
        for i in range(3000)
    ]
    mixed = [
        can.Message(timestamp=T0 + 1 + i * 0.0007, arbitration_id=3, channel="can2")
        for i in range(3000)
    ]
    path = tmp_path / "m.mcap"
    with McapWriter(path, chunk_size=8192) as w:
        for m in late + early + mixed[::-1]:  # even a bus written backwards
            w.on_message_received(m)
    got = _read(path)
    expected = sorted(late + early + mixed, key=lambda m: m.timestamp)
    assert [(m.timestamp, m.channel) for m in got] == [(m.timestamp, m.channel) for m in expected]


@pytest.mark.parametrize("finished", [True, False], ids=["indexed", "sequential"])
def test_channels_and_timestamps_round_trip_exactly(tmp_path: Path, finished: bool) -> None:
    chans: list[str | int | None] = [None, 0, 42, "0x", "vcan0", 7, None]
    frames = [
        can.Message(timestamp=T0 + i * 0.123456789, arbitration_id=i, channel=ch)
        for i, ch in enumerate(chans)
    ]
    path = tmp_path / "c.mcap"
    with McapWriter(path) as w:
        for m in frames:
            w.on_message_received(m)
    if not finished:
        _cut_summary(path)
    got = _read(path)
    assert [(m.timestamp, m.channel) for m in got] == [(m.timestamp, m.channel) for m in frames]
    assert [type(m.channel) for m in got] == [type(c) for c in chans]


def test_default_channel_for_frames_without_one(tmp_path: Path) -> None:
    path = tmp_path / "d.mcap"
    with McapWriter(path, channel="can3") as w:
        w.on_message_received(can.Message(timestamp=T0, arbitration_id=5))
        w.on_message_received(can.Message(timestamp=T0 + 1, arbitration_id=6, channel="can1"))
    assert [m.channel for m in _read(path)] == ["can3", "can1"]


def test_logconvert_mcap_to_blf_and_back(tmp_path: Path) -> None:
    frames = [m for m in make_frames(400, seed=9) if not m.is_error_frame]
    for m in frames:
        m.channel = {"can0": 0, "can1": 1, "vcan-test": 2}[str(m.channel)]
    src = tmp_path / "rec.mcap"
    _write(src, frames)
    blf = tmp_path / "rec.blf"
    subprocess.run(
        [PY, "-m", "can.logconvert", str(src), str(blf)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    with can.BLFReader(blf) as r:
        got = list(r)
    expected = sorted(frames, key=lambda m: m.timestamp)
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        assert a.equals(b, timestamp_delta=1e-5, check_channel=False)
    back = tmp_path / "back.mcap"
    subprocess.run(
        [PY, "-m", "can.logconvert", str(blf), str(back)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert [(m.arbitration_id, bytes(m.data), m.is_fd) for m in _read(back)] == [
        (m.arbitration_id, bytes(m.data), m.is_fd) for m in expected
    ]


def test_gateway_recording_reads_and_converts_through_the_plugin(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock], tmp_path: Path
) -> None:
    """A file the gateway's recorder wrote (two lanes, batched per bus): can.LogReader gives
    its frames in time order, and ``can.logconvert`` turns it into a BLF."""
    frames = make_frames(3000, seed=8, fd=False)
    sink = new_sink(settings, clocks)
    assert sink.open()
    for lane, part in enumerate((frames[:1500], frames[1500:])):
        stream = LaneEncoder().frames(part)
        assert sink.feed(lane, stream) == len(stream)
    sink.close()
    path = Path(sink.stats.files[0])
    got = _read(path)
    assert [frame_key(m) for m in got] == sorted((frame_key(m) for m in frames), key=itemgetter(0))
    blf = tmp_path / "gw.blf"
    subprocess.run(
        [PY, "-m", "can.logconvert", str(path), str(blf)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    with can.BLFReader(blf) as r:
        conv = list(r)
    assert [(m.arbitration_id, bytes(m.data), m.is_error_frame) for m in conv] == [
        (m.arbitration_id, bytes(m.data), m.is_error_frame) for m in got
    ]


def _chunks(path: Path) -> list[tuple[int, int]]:
    """(offset, length) of each chunk record."""
    with McapScanner(path) as scan:
        return [
            (c.offset, c.length) for c in scan.chunks_and_messages() if isinstance(c, ChunkRecord)
        ]


def test_damaged_chunk_of_a_finished_file_warns_or_raises(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "bad.mcap"
    frames = make_frames(2000, seed=2)
    with McapWriter(path, chunk_size=4096) as w:
        for m in frames:
            w.on_message_received(m)
    chunks = _chunks(path)
    assert len(chunks) > 4
    off, length = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    for k in range(off + length // 2, off + length // 2 + 16):
        data[k] ^= 0xFF
    path.write_bytes(bytes(data))
    got = _read(path)  # lenient: the frames before the damage, in order, and a warning
    assert 0 < len(got) < 2000
    assert [m.timestamp for m in got] == sorted(m.timestamp for m in frames)[: len(got)]
    assert "damaged chunk" in caplog.text
    with (
        pytest.raises(RecordingError, match="damaged chunk"),
        can.LogReader(path, strict=True) as r,
    ):
        for _ in r:
            pass


def test_unreadable_summary_falls_back_to_a_sequential_scan(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "sum.mcap"
    frames = make_frames(1000, seed=6)
    _write(path, frames)
    data = bytearray(path.read_bytes())
    summary_start = int.from_bytes(data[-28:-20], "little")  # footer: start, offset, crc; magic
    data[summary_start : summary_start + 9] = b"\xff" * 9  # a garbage record header
    path.write_bytes(bytes(data))
    got = _read(path)
    assert [frame_key(m) for m in got] == sorted((frame_key(m) for m in frames), key=itemgetter(0))
    assert "reading sequentially" in caplog.text
