"""Failures degrade recording with an alarm and never block or break the caller."""

from __future__ import annotations

import errno
import io
import json
import os
import signal
import threading
from pathlib import Path
from typing import BinaryIO

import can
import pytest
from typing_extensions import Buffer

from gateway.recording import Direction, Recorder, RecordingReader, RecordingSettings
from gateway.recording.info import inspect_recording
from gateway.recording.recover import recover
from gateway.recording.schemas import CONTROL_TICK_SCHEMA, CONTROL_TOPIC
from gateway.recording.settings import WriteErrorAction
from gateway.recording.sink import RECORDER_STATUS_SCHEMA, STATUS_TOPIC
from gateway.recording.writer_process import StatusWriter
from tests.recording.conftest import T0_S, FakeClock, LaneEncoder, make_frames, new_sink


class DiskFull(io.FileIO):
    """A real file that raises ENOSPC once ``budget`` bytes have been written to it."""

    def __init__(self, path: Path, budget: int) -> None:
        super().__init__(path, "xb")
        self.budget = budget

    def write(self, b: Buffer) -> int:
        data = memoryview(b).cast("B")
        if len(data) > self.budget:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.budget -= len(data)
        return super().write(data)


class Opener:
    """Injected opener: the first files fill the disk after ``budget`` bytes, later ones not."""

    def __init__(self, budgets: list[int]) -> None:
        self.budgets = list(budgets)
        self.opened: list[Path] = []

    def __call__(self, path: Path) -> BinaryIO:
        self.opened.append(path)
        budget = self.budgets.pop(0) if self.budgets else 1 << 40
        return io.BufferedWriter(DiskFull(path, budget), buffer_size=8192)


def _status_messages(path: Path) -> list[dict[str, object]]:
    return [
        RECORDER_STATUS_SCHEMA.decode(m.data)
        for _c, m in RecordingReader(path, strict=False).messages([STATUS_TOPIC])
    ]


def test_sink_enospc_degrades_counts_losses_and_resumes(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock]
) -> None:
    opener = Opener([70_000])  # room for a couple of 64 KiB chunks, then ENOSPC
    sink = new_sink(settings, clocks, {"x": 1}, opener=opener)
    assert sink.open()
    lane = LaneEncoder()
    frames = make_frames(6000, seed=2)
    used = 0
    for i in range(0, 6000, 250):
        used += sink.feed(0, lane.frames(frames[i : i + 250]))  # never raises
        sink.poll()
    st = sink.stats
    assert st.write_errors == 1 and st.degraded
    assert "ENOSPC" in st.last_error and "No space left" in st.last_error
    assert st.frames_received == 6000
    assert st.lost_write_error > 0
    first = opener.opened[0]
    # recovery time: after retry_interval_s a new file opens and recording resumes
    clocks[0].advance_s(settings.retry_interval_s)
    sink.poll()
    assert not st.degraded and len(opener.opened) == 2
    more = make_frames(100, seed=9, t0=T0_S + 10)
    sink.feed(0, lane.frames(more))
    sink.close()
    second = opener.opened[1]
    statuses = _status_messages(second)
    assert statuses[0]["reason"] == "resumed" and statuses[0]["write_errors"] == 1
    assert statuses[-1]["lost_write_error"] == st.lost_write_error
    kept_second = sum(1 for _ in RecordingReader(second).frames())
    assert kept_second == 100
    # the failed file was left unfinished: recovery keeps what reached the disk
    report = recover(first)
    kept_first = sum(1 for _ in RecordingReader(first).frames())
    assert report.chunks_kept >= 1
    assert kept_first + st.lost_write_error == 6000  # every frame is either on disk or counted


def test_open_failure_is_a_counted_error_not_an_exception(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock]
) -> None:
    def refuse(path: Path) -> BinaryIO:
        raise PermissionError(errno.EACCES, "Permission denied", str(path))

    sink = new_sink(settings, clocks, opener=refuse)
    assert not sink.open()
    assert sink.stats.write_errors == 1 and "EACCES" in sink.stats.last_error
    sink.feed(0, LaneEncoder().frames(make_frames(10)))
    assert sink.stats.lost_write_error == 10
    sink.close()


@pytest.mark.parametrize("action", ["trip", "keep_controlling"])
def test_recorder_write_error_raises_alarm_and_flags_the_action(
    tmp_path: Path, action: WriteErrorAction
) -> None:
    mono = FakeClock(1_000_000_000)
    s = RecordingSettings(
        directory=tmp_path,
        fsync=False,
        writer="thread",
        on_write_error=action,
        chunk_size_bytes=4096,
        recover_on_start=False,
    )
    rec = Recorder(s, mono_ns=mono, opener=Opener([20_000]))
    rec.start()
    assert rec.poll() == [] and not rec.failed
    for m in make_frames(3000):
        rec.record_frame(m, Direction.RX)
    assert rec.stats().frames == 3000 and rec.dropped == 0  # the producer never notices
    rec.flush()
    assert rec.wait_status(lambda st: st["write_errors"] >= 1, 20) is not None
    events = rec.poll()
    assert [e.kind for e in events] == ["write_error"]
    assert "ENOSPC" in events[0].message
    assert rec.failed and rec.alarm
    assert rec.trip_requested is (action == "trip")
    assert not rec.clear_alarm()  # still degraded: the alarm stays
    stats = rec.stop()
    assert stats.write_errors == 1 and stats.lost_write_error > 0


def test_queue_overflow_is_counted_surfaced_and_in_the_file(tmp_path: Path) -> None:
    s = RecordingSettings(
        directory=tmp_path,
        fsync=False,
        host="ovf",
        queue_depth=64,
        pipe_bytes=4096,
        batch_bytes=1024,
        recover_on_start=False,
    )
    rec = Recorder(s)
    rec.register(CONTROL_TOPIC, CONTROL_TICK_SCHEMA)
    rec.start()
    pid = rec.writer_pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)  # a stalled writer: the queue must fill, not block
    try:
        for m in make_frames(5000, fd=False):
            rec.record_frame(m, Direction.RX)  # returns at once, full queue or not
        accepted = rec.stats().frames
        dropped = rec.dropped
        assert dropped > 4000 and accepted + dropped == 5000
        events = rec.poll()
        assert [e.kind for e in events] == ["queue_overflow"] and events[0].count == dropped
        assert rec.alarm and not rec.failed and not rec.trip_requested
        assert rec.poll() == []  # reported once per new drop, not per poll
    finally:
        os.kill(pid, signal.SIGCONT)
    stats = rec.stop()
    assert stats.frames == accepted and stats.frames_received == accepted
    (path,) = tmp_path.glob("ovf-*.mcap")
    assert sum(1 for _ in RecordingReader(path).frames()) == accepted
    info = inspect_recording(path)
    assert info.recorder_status is not None
    assert info.recorder_status["queue_dropped"] == dropped and info.drop_events >= 1


def test_writer_death_is_detected_and_producers_keep_going(tmp_path: Path) -> None:
    s = RecordingSettings(
        directory=tmp_path, fsync=False, on_write_error="trip", recover_on_start=False
    )
    rec = Recorder(s)
    rec.start()
    pid = rec.writer_pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    assert rec.wait_status(lambda st: False, 0.2) is None  # until the writer is gone
    for m in make_frames(2000):
        rec.record_frame(m, Direction.RX)  # EPIPE inside: never raises
    rec.flush()
    events = rec.poll()
    assert "writer_died" in [e.kind for e in events]
    assert rec.failed and rec.trip_requested and rec.alarm and not rec.writer_alive
    assert rec.dropped > 0
    rec.stop()


def test_rejected_records_are_counted_and_surfaced(tmp_path: Path) -> None:
    rec = Recorder(RecordingSettings(directory=tmp_path, fsync=False, writer="thread"))
    rec.register(CONTROL_TOPIC, CONTROL_TICK_SCHEMA)
    rec.start()
    rec.record("/not/registered", {"x": 1})
    rec.record(CONTROL_TOPIC, {"tick": 1})  # missing fields
    rec.record_frame(can.Message(data=b"x" * 8, dlc=300, check=False), Direction.RX, "c")
    events = rec.poll()
    assert [e.kind for e in events] == ["rejected"] and events[0].count == 3
    assert rec.stats().rejected == 3 and rec.alarm
    rec.stop()


def test_disabled_recorder_is_a_no_op(tmp_path: Path) -> None:
    rec = Recorder(RecordingSettings(enabled=False, directory=tmp_path / "none"))
    rec.start()
    rec.record_frame(can.Message(arbitration_id=1), Direction.TX, "can0")
    assert rec.poll() == [] and not rec.failed and rec.stats().frames == 0
    rec.stop()
    assert not (tmp_path / "none").exists()


def test_records_before_start_are_refused_not_raised(tmp_path: Path) -> None:
    rec = Recorder(RecordingSettings(directory=tmp_path, writer="thread"))
    rec.record_frame(can.Message(arbitration_id=1))
    assert rec.stats().frames == 0
    rec.start()
    rec.record_frame(can.Message(arbitration_id=1))
    assert rec.stats().frames == 1
    stats = rec.stop()
    assert stats.frames_received == 1
    rec.record_frame(can.Message(arbitration_id=1))
    assert rec.stats().frames == 1


def test_lanes_of_exited_threads_are_reused(tmp_path: Path) -> None:
    rec = Recorder(RecordingSettings(directory=tmp_path, fsync=False, writer="thread", lanes=1))
    rec.start()
    results: list[int] = []

    def once(i: int) -> None:
        rec.record_frame(can.Message(arbitration_id=i, timestamp=T0_S + i), Direction.RX)
        results.append(rec.stats().frames)
        rec.flush()

    for i in range(3):
        t = threading.Thread(target=once, args=(i,))
        t.start()
        t.join()
    assert results == [1, 2, 3] and rec.stats().rejected == 0
    rec.stop()
    (path,) = tmp_path.glob("*.mcap")
    assert [m.arbitration_id for m in RecordingReader(path).frames()] == [0, 1, 2]


def test_status_lines_stay_whole_when_the_reader_falls_behind() -> None:
    r, w = os.pipe()
    sw = StatusWriter(w)  # owns w
    buf = bytearray()
    try:
        for i in range(5000):  # ~1 MB of status into a 64 KiB pipe nobody reads
            sw.send({"i": i, "pad": "x" * 200})
        assert sw.dropped > 0
        os.set_blocking(r, False)
        while True:  # now the reader catches up
            try:
                chunk = os.read(r, 65536)
            except BlockingIOError:
                chunk = b""
            buf += chunk
            sw.pump()
            if not chunk and not sw.pending:
                break
        sw.send({"i": -1, "pad": ""})
        sw.close()
        os.set_blocking(r, True)
        while chunk := os.read(r, 65536):
            buf += chunk
    finally:
        os.close(r)
    got = [json.loads(line)["i"] for line in bytes(buf).split(b"\n") if line]
    assert got[-1] == -1 and got[:-1] == sorted(got[:-1])  # every line parses, in order


def test_disk_full_retries_leave_no_empty_files(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock]
) -> None:
    """A disk with no room at all: every retry fails at the MCAP magic. No 0-byte .mcap file
    is left behind (``log info`` and ``log recover`` reject them); once there is room, the
    recording resumes in a good file."""
    opener = Opener([0, 0, 0])
    sink = new_sink(settings, clocks, {"x": 1}, opener=opener)
    assert not sink.open()
    for _ in range(3):
        clocks[0].advance_s(settings.retry_interval_s)
        sink.poll()
    assert len(opener.opened) == 4 and sink.stats.write_errors == 3
    lane = LaneEncoder()
    sink.feed(0, lane.frames(make_frames(50, seed=4)))
    sink.close()
    files = sorted(settings.directory.glob("*.mcap"))
    assert [f for f in files if f.stat().st_size == 0] == []
    assert files == [opener.opened[-1]]
    assert sum(1 for _ in RecordingReader(files[0]).frames()) == 50
