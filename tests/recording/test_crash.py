"""Crashes and damage: SIGKILL mid-write, truncation, corruption, recovery, SIGTERM."""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import threading
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from gateway.errors import RecordingError
from gateway.recording import Direction, Recorder, RecordingReader, RecordingSettings
from gateway.recording.canframe import FRAMES_TOPIC, decode_frame_batch
from gateway.recording.reader import ChunkRecord, McapScanner, is_finished
from gateway.recording.recover import recover, recover_directory
from tests.recording.conftest import (
    T0_S,
    FakeClock,
    LaneEncoder,
    make_frames,
    new_sink,
    standard_frame_keys,
)


def _numbered(i: int) -> can.Message:
    return can.Message(
        timestamp=T0_S + i * 1e-5,
        arbitration_id=i % 2048,
        data=i.to_bytes(8, "little"),
        channel="can0",
    )


def _numbers(path: Path) -> list[int]:
    return [int.from_bytes(m.data, "little") for m in RecordingReader(path).frames(ordered=False)]


def _crash_settings(tmp_path: Path) -> RecordingSettings:
    return RecordingSettings(
        directory=tmp_path,
        fsync=False,
        host="crash",
        chunk_size_bytes=32 * 1024,
        status_interval_s=0.01,
        recover_on_start=False,
    )


def test_sigkill_writer_loses_at_most_the_open_chunk(tmp_path: Path) -> None:
    rec = Recorder(_crash_settings(tmp_path))
    rec.start()
    sent = 0

    def send(n: int) -> None:
        nonlocal sent
        for i in range(sent, sent + n):
            rec.record_frame(_numbered(i), Direction.RX)
        sent += n
        rec.flush()
        assert rec.stats().frames == sent and rec.dropped == 0

    send(5000)
    st = rec.wait_status(lambda s: s["frames_received"] >= 5000 and s["chunks_written"] >= 3, 20)
    assert st is not None
    send(200)  # these stay in the writer's open chunk
    st = rec.wait_status(lambda s: s["frames_received"] >= 5200 and s["open_chunk_messages"], 20)
    assert st is not None
    received, chunks_done, open_msgs = (
        st["frames_received"],
        st["chunks_written"],
        st["open_chunk_messages"],
    )
    pid = rec.writer_pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    assert rec.wait_status(lambda s: False, 0.2) is None  # returns once the writer has exited
    events = rec.poll()
    assert [e.kind for e in events] == ["writer_died"]
    assert rec.failed and rec.alarm
    rec.stop()
    (path,) = tmp_path.glob("crash-*.mcap")
    assert not is_finished(path)

    with pytest.raises(RecordingError, match=r"data ends early|without Data End"):
        list(RecordingReader(path).frames())
    report = recover(path)
    assert not report.was_finished and report.chunks_kept == chunks_done
    assert is_finished(path)
    got = _numbers(path)
    assert got == list(range(len(got)))  # an exact prefix: nothing reordered or corrupted
    lost = received - len(got)
    per_chunk = max(32 * 1024 // 60, 1)  # upper bound of frames in one 32 KiB chunk (>= 60 B each)
    print(
        f"\nSIGKILL: writer had {received} frames, {len(got)} recovered, lost {lost} "
        f"(open chunk: {open_msgs} messages, frames span {lost * 1e-5 * 1e3:.2f} ms)"
    )
    assert 0 < lost <= open_msgs <= per_chunk
    # the recovered file is a normal indexed MCAP for the standard reader
    with path.open("rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None
        stats = summary.statistics
        assert stats is not None and stats.chunk_count == chunks_done
    assert len(standard_frame_keys(path)) == len(got)


def test_sigkill_while_streaming_leaves_a_clean_prefix(tmp_path: Path) -> None:
    """Killed at an arbitrary moment (likely inside a chunk write): still a clean prefix."""
    s = _crash_settings(tmp_path)
    rec = Recorder(s)
    rec.start()
    stop = threading.Event()
    count = [0]

    def produce() -> None:
        i = 0
        while not stop.is_set():
            rec.record_frame(_numbered(i), Direction.RX)
            i += 1
        count[0] = i

    t = threading.Thread(target=produce)
    t.start()
    st = rec.wait_status(lambda x: x["chunks_written"] >= 10, 30)
    pid = rec.writer_pid
    assert st is not None and pid is not None
    os.kill(pid, signal.SIGKILL)
    stop.set()
    t.join()
    rec.stop()
    (path,) = tmp_path.glob("crash-*.mcap")
    report = recover(path)
    got = _numbers(path)
    assert len(got) > 0 and report.chunks_kept >= 10
    # drops at the producer are counted and in-band, so the numbers may have holes only
    # where the file says frames were dropped; the writer side never reorders or corrupts
    assert got == sorted(got) and len(set(got)) == len(got)


def _finished_file(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock]
) -> tuple[Path, list[can.Message]]:
    """A finished file of 4000 frames in 8 chunks (one closed by age per 500 frames)."""
    frames = make_frames(4000, seed=11)
    sink = new_sink(settings, clocks, {"a": 1})
    sink.open()
    lane = LaneEncoder()
    for i in range(0, 4000, 500):
        sink.feed(0, lane.frames(frames[i : i + 500]))
        clocks[0].advance_s(1.0)
        sink.poll()  # age closes the chunk: one chunk per 500 frames
    sink.close()
    return Path(sink.stats.files[0]), frames


def test_truncated_file_yields_every_complete_chunk_then_a_clear_error(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock], tmp_path: Path
) -> None:
    path, frames = _finished_file(settings, clocks)
    data = path.read_bytes()
    chunk_spans = []
    with McapScanner(path) as sc:
        for item in sc.chunks_and_messages():
            if not isinstance(item, ChunkRecord):
                continue
            n = sum(
                len(decode_frame_batch(m.data))
                for _, m in sc.chunk_messages(item)
                if sc.channels[m.channel_id].topic == FRAMES_TOPIC
            )
            chunk_spans.append((item.offset, item.offset + item.length, n))
    assert len(chunk_spans) == 9  # 8 x 500 frames, then the closing status message
    first_chunk = chunk_spans[0][0]
    cuts = list(range(0, first_chunk + 40, 7)) + [
        c for s, e, _ in chunk_spans for c in (s, s + 1, (s + e) // 2, e - 1, e, e + 3)
    ]
    cut_dir = tmp_path / "cuts"
    cut_dir.mkdir()
    for cut in sorted(set(cuts)):
        p = cut_dir / "cut.mcap"
        p.write_bytes(data[:cut])
        complete = [c for c in chunk_spans if c[1] <= cut]
        expected_frames = sum(n for _, _, n in complete)
        got: list[can.Message] = []
        if cut < 8:
            with pytest.raises(RecordingError, match="not an MCAP file"):
                list(RecordingReader(p).frames(ordered=False))
            continue
        with pytest.raises(RecordingError) as err:
            for m in RecordingReader(p).frames():
                got.append(m)
        msg = str(err.value)
        assert "data ends early at byte" in msg and "log recover" in msg, msg
        assert len(got) == expected_frames  # every frame of every complete chunk, no more
        keys = [(m.arbitration_id, bytes(m.data)) for m in got]
        assert keys == [(m.arbitration_id, bytes(m.data)) for m in frames[: len(got)]]


def test_zero_filled_and_corrupt_tails(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock], tmp_path: Path
) -> None:
    path, _frames = _finished_file(settings, clocks)
    data = path.read_bytes()
    with McapScanner(path) as sc:
        spans = [
            (c.offset, c.length) for c in sc.chunks_and_messages() if isinstance(c, ChunkRecord)
        ]
    third_start, third_len = spans[2]
    zero = tmp_path / "zero.mcap"
    zero.write_bytes(data[:third_start] + b"\x00" * 4096)  # ext4-style zero-filled tail
    with pytest.raises(RecordingError, match="invalid opcode 0x00"):
        list(RecordingReader(zero).frames())
    bad = bytearray(data)
    bad[third_start + third_len - 20] ^= 0xFF  # flip a byte inside the 3rd chunk's payload
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(bad))
    got: list[can.Message] = []
    with pytest.raises(RecordingError, match=r"corrupt record|CRC|zstd"):
        got.extend(RecordingReader(corrupt).frames(ordered=False))
    assert recover(corrupt).was_finished  # finished files are left alone...
    report = recover(corrupt, force=True)  # ...unless forced
    assert report.chunks_kept == 2
    assert len(list(RecordingReader(corrupt).frames())) == len(got) == 1000


def test_recover_rewrites_with_summary_and_keeps_config(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock], tmp_path: Path
) -> None:
    path, _frames = _finished_file(settings, clocks)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "fixed.mcap"
    report = recover(cut, out)
    assert report.problem is not None and report.bytes_dropped > 0
    assert is_finished(out) and not is_finished(cut)
    with out.open("rb") as f:
        r = make_reader(f)
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        assert meta["reclaimer_gateway.config"] == {"a": "1"}
        assert meta["reclaimer_gateway.recovery"]["bytes_dropped"] == str(report.bytes_dropped)
        assert [a.name for a in r.iter_attachments()] == ["config.yaml"]
        n = sum(1 for _ in r.iter_messages(topics=[FRAMES_TOPIC]))
    assert n == report.messages_kept - sum(
        1 for _ in RecordingReader(out).messages(["/recording/status"])
    )
    assert recover(out).was_finished
    with pytest.raises(RecordingError, match="not an MCAP"):
        (tmp_path / "junk.mcap").write_bytes(b"hello world, not mcap")
        recover(tmp_path / "junk.mcap")


def test_recorder_start_recovers_unfinished_files_but_not_locked_ones(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock], tmp_path: Path
) -> None:
    path, _frames = _finished_file(settings, clocks)
    logs = tmp_path / "logs2"
    logs.mkdir()
    data = path.read_bytes()
    crashed = logs / "gw-20250101T000000Z.mcap"
    crashed.write_bytes(data[: len(data) // 2])
    locked = logs / "gw-20250101T000001Z.mcap"
    locked.write_bytes(data[: len(data) // 2])
    with locked.open("rb") as holder:
        fcntl.flock(holder.fileno(), fcntl.LOCK_EX)  # as a live writer holds its file
        rec = Recorder(RecordingSettings(directory=logs, fsync=False, writer="thread"))
        rec.start()
        rec.stop()
    assert [r.path for r in rec.recovered] == [crashed]
    assert is_finished(crashed) and not is_finished(locked)
    assert recover_directory(logs)[0].path == locked


def test_sigterm_finishes_the_file(tmp_path: Path) -> None:
    s = RecordingSettings(directory=tmp_path, fsync=False, host="term", term_drain_s=0.05)
    rec = Recorder(s)
    rec.start()
    for i in range(1000):
        rec.record_frame(_numbered(i), Direction.RX)
    rec.flush()
    assert rec.wait_status(lambda st: st["frames_received"] >= 1000, 20) is not None
    pid = rec.writer_pid
    assert pid is not None
    os.kill(pid, signal.SIGTERM)
    final = rec.wait_status(lambda st: bool(st.get("final")), 20)
    assert final is not None
    rec.stop()
    (path,) = tmp_path.glob("term-*.mcap")
    assert is_finished(path)
    assert _numbers(path) == list(range(1000))


def test_copy_of_a_live_file_is_readable_up_to_its_last_chunk(tmp_path: Path) -> None:
    """What an operator sees copying the active file: complete chunks, a clear message."""
    rec = Recorder(_crash_settings(tmp_path))
    rec.start()
    for i in range(3000):
        rec.record_frame(_numbered(i), Direction.RX)
    rec.flush()
    st = rec.wait_status(lambda s: s["chunks_written"] >= 2, 20)
    assert st is not None
    (live,) = tmp_path.glob("crash-*.mcap")
    copy = tmp_path / "copy.mcap"
    shutil.copyfile(live, copy)
    rec.stop()
    got: list[int] = []
    with pytest.raises(RecordingError, match=r"without Data End|data ends early"):
        got.extend(int.from_bytes(m.data, "little") for m in RecordingReader(copy).frames())
    assert got == list(range(len(got))) and len(got) > 0
