"""``reclaimer-gateway log info|export|recover``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from gateway.cli.main import main
from gateway.recording import RecordingSettings
from gateway.recording.reader import is_finished
from gateway.recording.schemas import CONTROL_TICK_SCHEMA, CONTROL_TOPIC
from tests.recording.conftest import T0_S, FakeClock, LaneEncoder, make_frames, new_sink
from tests.recording.test_roundtrip import _message_record, _tick, _topic_record


def _recording(settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock]) -> Path:
    """Frames with a 3 s hole, 20 control ticks, 2 chunks."""
    mono, _ = clocks
    frames = make_frames(1000, seed=13)
    for i, m in enumerate(frames):
        m.timestamp = T0_S + i * 0.001 + (3.0 if i >= 600 else 0.0)
    sink = new_sink(settings, clocks, {"plant": {"delay_s": 7.8}})
    sink.open()
    lane = LaneEncoder()
    ticks = _topic_record(0, CONTROL_TOPIC, CONTROL_TICK_SCHEMA.name, CONTROL_TICK_SCHEMA.msgdef())
    ticks += b"".join(
        _message_record(0, int((T0_S + 0.05 * i) * 1e9), CONTROL_TICK_SCHEMA.encode(_tick(i)))
        for i in range(20)
    )
    sink.feed(1, ticks)
    sink.feed(0, lane.frames(frames[:600]))
    mono.advance_s(1.0)
    sink.poll()
    sink.feed(0, lane.frames(frames[600:]))
    sink.close()
    return Path(sink.stats.files[0])


def test_log_info_text(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = _recording(settings, clocks)
    assert main(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "status:    finished" in out
    assert "/can/frames" in out and "1000 frames in" in out
    assert "/gateway/control" in out and "20 msgs" in out
    assert "1 gaps > 1 s" in out and "gap 3.001 s" in out
    assert "queue_dropped=0" in out and "write_errors=0" in out
    assert "config.yaml" in out and "reclaimer_gateway.config" in out


def test_log_info_json_and_truncated(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
) -> None:
    path = _recording(settings, clocks)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 3 // 4])
    assert main(["log", "info", "--json", str(cut)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["finished"] is False and "data ends early" in info["problem"]
    frames = next(t for t in info["topics"] if t["topic"] == "/can/frames")
    assert 0 < frames["count"] < 1000
    damaged = cut.read_bytes()
    assert main(["log", "recover", str(cut)]) == 0
    out = tmp_path / "cut.recovered.mcap"
    assert f"-> {out}" in capsys.readouterr().out and is_finished(out)
    assert cut.read_bytes() == damaged  # the damaged file is left as it was
    assert main(["log", "recover", str(cut)]) == 2  # the copy is never overwritten
    assert f"{out}: exists, not overwritten" in capsys.readouterr().err
    assert main(["log", "recover", str(out)]) == 0
    assert "already finished" in capsys.readouterr().out
    assert not (tmp_path / "cut.recovered.recovered.mcap").exists()
    assert main(["log", "recover", str(cut), "--in-place"]) == 0
    assert "recovered" in capsys.readouterr().out and is_finished(cut)
    assert cut.read_bytes() != damaged
    assert main(["log", "recover", str(cut), "--in-place"]) == 0
    assert "already finished" in capsys.readouterr().out


def test_log_recover_output(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
) -> None:
    path = _recording(settings, clocks)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    dst = tmp_path / "sub" / "fixed.mcap"
    dst.parent.mkdir()
    assert main(["log", "recover", str(cut), "-o", str(dst)]) == 0
    assert is_finished(dst) and not is_finished(cut)
    assert not (tmp_path / "cut.recovered.mcap").exists()
    with pytest.raises(SystemExit):  # one or the other
        main(["log", "recover", str(cut), "-o", str(dst), "--in-place"])
    # -o naming FILE itself is --in-place
    assert main(["log", "recover", str(cut), "-o", str(cut)]) == 0
    assert is_finished(cut)


def test_log_export_csv(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = _recording(settings, clocks)
    out_dir = tmp_path / "csv"
    assert main(["log", "export", str(path), "--csv", "--out", str(out_dir)]) == 0
    files = {p.name: p for p in out_dir.glob("*.csv")}
    frames_csv = files[f"{path.stem}__can_frames.csv"]
    with frames_csv.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1000
    first = make_frames(1000, seed=13)[0]
    assert rows[0]["id"] == f"0x{first.arbitration_id:X}"
    assert rows[0]["data"] == bytes(first.data).hex()
    assert rows[0]["direction"] == ("rx" if first.is_rx else "tx")
    with files[f"{path.stem}__gateway_control.csv"].open() as f:
        ticks = list(csv.DictReader(f))
    assert len(ticks) == 20 and float(ticks[3]["setpoint_t_h"]) == 2003.0
    assert ticks[3]["state"] == "AUTO" and ticks[0]["log_time_utc"].endswith("Z")


def test_log_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["log", "info", str(tmp_path / "missing.mcap")]) == 2
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"definitely not an mcap file")
    assert main(["log", "info", str(junk)]) == 2
    assert main(["log", "recover", str(junk)]) == 2
    err = capsys.readouterr().err
    assert "no such file" in err and "not an MCAP file" in err
    assert "Traceback" not in err
