"""Files: names, chunk age bound (crash loss <= 1 s), rotation by size/duration, retention."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
from mcap.reader import make_reader

from gateway.errors import RecordingError
from gateway.recording import RecordingReader, RecordingSettings
from gateway.recording.files import enforce_retention, list_recordings, new_recording_path
from gateway.recording.reader import is_finished
from tests.recording.conftest import T0_S, FakeClock, LaneEncoder, make_frames, new_sink

NAME = re.compile(r"^testhost-\d{8}T\d{6}Z(_\d{2})?\.mcap$")


def _chunk_ranges(path: Path) -> list[tuple[int, int]]:
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [(c.message_start_time, c.message_end_time) for c in summary.chunk_indexes]


def test_file_name_is_host_and_utc_start(tmp_path: Path) -> None:
    p = new_recording_path(tmp_path, "gw01", int(1_765_500_000.7 * 1e9))
    assert p.name == "gw01-20251212T004000Z.mcap"
    p.write_bytes(b"")
    p2 = new_recording_path(tmp_path, "gw01", int(1_765_500_000.9 * 1e9))
    assert p2.name == "gw01-20251212T004000Z_01.mcap"
    p2.write_bytes(b"")
    assert [f.path.name for f in list_recordings(tmp_path)] == [p.name, p2.name]


def test_chunks_close_by_age_so_a_crash_loses_under_flush_interval(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock]
) -> None:
    """A slow trickle never fills a chunk: age closes it before flush_interval_s."""
    mono, wall = clocks
    s = dataclasses.replace(settings, flush_interval_s=1.0, batch_age_s=0.02)
    sink = new_sink(s, clocks)
    sink.open()
    lane = LaneEncoder()
    frames = make_frames(400, seed=4)
    dt = 0.05  # 20 frames/s
    for i, m in enumerate(frames):
        m.timestamp = T0_S + i * dt
        sink.feed(0, lane.frames([m]))
        sink.poll()
        opened = sink.chunk_opened_ns
        if opened is not None:  # data at risk: its chunk is due within the flush interval
            deadline = sink.next_deadline_ns()
            assert deadline is not None and deadline - opened <= 1_000_000_000 - 20_000_000
        mono.advance_s(dt)
        wall.advance_s(dt)
    sink.close()
    path = Path(sink.stats.files[0])
    ranges = _chunk_ranges(path)
    assert len(ranges) >= 18
    # every chunk spans less than the flush interval minus the producer batch age
    assert max(end - start for start, end in ranges[:-1]) < 1_000_000_000 - 20_000_000


def test_chunk_size_limit(settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock]) -> None:
    s = dataclasses.replace(settings, chunk_size_bytes=16 * 1024)
    sink = new_sink(s, clocks)
    sink.open()
    lane = LaneEncoder()
    sink.feed(0, lane.frames(make_frames(10_000, fd=False)))  # one big read
    sink.close()
    with Path(sink.stats.files[0]).open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    sizes = [c.uncompressed_size for c in summary.chunk_indexes]
    assert len(sizes) >= 15
    assert max(sizes) <= 16 * 1024 * 1.4  # a segment of overshoot at most


def test_rotation_by_size_and_duration_with_retention(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock]
) -> None:
    mono, wall = clocks
    s = dataclasses.replace(
        settings,
        rotate_size_mb=0.02,
        rotate_duration_s=10.0,
        retention_total_mb=0.08,
        chunk_size_bytes=16 * 1024,
    )
    sink = new_sink(s, clocks, {"cfg": True})
    sink.open()
    lane = LaneEncoder()
    frames = make_frames(12_000, seed=8, fd=False)
    for i in range(0, 12_000, 400):
        sink.feed(0, lane.frames(frames[i : i + 400]))
        sink.poll()
        mono.advance_s(0.1)
        wall.advance_s(1.1)  # distinct UTC seconds for names
    sizes_opened = len(sink.stats.files)
    assert sizes_opened >= 5  # size rotation
    # duration rotation: a quiet recorder still starts a new file after rotate_duration_s
    before = len(sink.stats.files)
    mono.advance_s(10.0)
    sink.poll()
    assert len(sink.stats.files) == before + 1
    sink.close()
    on_disk = list_recordings(s.directory)
    total = sum(f.size_bytes for f in on_disk)
    assert total <= 0.08e6 + 0.02e6 * 1.5  # limit, give or take the active file
    assert sink.stats.deleted  # the oldest went
    deleted = [Path(p).name for p in sink.stats.deleted]
    remaining = [f.path.name for f in on_disk]
    assert max(deleted) < min(remaining)  # oldest first
    for f in on_disk:
        assert NAME.match(f.path.name), f.path.name
        assert is_finished(f.path)  # finish() at every rotation
        with f.path.open("rb") as fh:  # each file stands alone: config and schemas inside
            r = make_reader(fh)
            assert "reclaimer_gateway.config" in {m.name for m in r.iter_metadata()}
    # nothing lost across rotations except deleted files
    kept = sum(sum(1 for _ in RecordingReader(f.path).frames()) for f in on_disk)
    assert 0 < kept <= 12_000


def test_retention_never_deletes_the_active_file_or_foreign_files(tmp_path: Path) -> None:
    for i in range(4):
        (tmp_path / f"gw-2025010{i + 1}T000000Z.mcap").write_bytes(b"x" * 1000)
    (tmp_path / "notes.mcap").write_bytes(b"x" * 5000)
    (tmp_path / "other.txt").write_bytes(b"x" * 5000)
    active = tmp_path / "gw-20250101T000000Z.mcap"  # the oldest, yet active
    deleted = enforce_retention(tmp_path, 2500, active=active)
    assert [p.name for p in deleted] == ["gw-20250102T000000Z.mcap", "gw-20250103T000000Z.mcap"]
    assert active.exists() and (tmp_path / "notes.mcap").exists()


def test_settings_validation() -> None:
    with pytest.raises(RecordingError, match="flush_interval_s"):
        RecordingSettings(flush_interval_s=0)
    with pytest.raises(RecordingError, match="on_write_error"):
        RecordingSettings(on_write_error="explode")  # type: ignore[arg-type]
    with pytest.raises(RecordingError, match="unknown recording settings"):
        RecordingSettings.from_mapping({"directory": "x", "colour": "red"})
