"""``log export --format``: CSV, the analysis's CSV form and CAN frame logs through
python-can's writers, read back with python-can's readers (issue 20, finding 4)."""

from __future__ import annotations

import csv
import io
import itertools
from pathlib import Path

import can
import pytest

from gateway.cli.log import FORMATS as CLI_FORMATS
from gateway.cli.main import main
from gateway.recording import RecordingSettings
from gateway.recording.export import FORMATS, FRAME_FORMATS
from gateway.recording.reader import RecordingReader
from tests.recording.conftest import FakeClock
from tests.recording.test_cli_log import _recording

#: python-can's reader of each frame format, and whether its timestamps are absolute (ASC's
#: reader gives them relative to the first frame).
READERS: dict[str, tuple[type[can.io.generic.MessageReader], bool]] = {
    "blf": (can.BLFReader, True),
    "asc": (can.ASCReader, False),
    "trc": (can.TRCReader, True),
    "candump": (can.CanutilsLogReader, True),
    "mf4": (can.MF4Reader, True),
}


def _has_asammdf() -> bool:
    import importlib.util

    return importlib.util.find_spec("asammdf") is not None


def test_cli_lists_every_format() -> None:
    assert CLI_FORMATS == FORMATS
    assert set(READERS) == set(FRAME_FORMATS)


def _round_trip(fmt: str, src: Path, out: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["log", "export", str(src), "--format", fmt, "-o", str(out)]) == 0
    printed = capsys.readouterr()
    suffix = FRAME_FORMATS[fmt][0]
    target = out / f"{src.stem}{suffix}"
    assert f"-> {target}" in printed.out
    recorded = list(RecordingReader(src).frames())
    assert len(recorded) == 1000
    expected = recorded
    if fmt == "trc":  # TRC holds classic data frames only; the rest is counted, not lost
        expected = [m for m in recorded if not (m.is_fd or m.is_remote_frame or m.is_error_frame)]
        assert f"warning: {len(recorded) - len(expected)} frames not written" in printed.err
    reader_class, absolute = READERS[fmt]
    with reader_class(target) as reader:
        back = list(reader)
    assert len(back) == len(expected) > 500
    t0_exp, t0_back = expected[0].timestamp, back[0].timestamp
    for e, b in zip(expected, back, strict=True):
        assert (b.arbitration_id, b.is_extended_id) == (e.arbitration_id, e.is_extended_id)
        assert b.is_error_frame == e.is_error_frame
        if not (e.is_remote_frame or e.is_error_frame):
            assert bytes(b.data) == bytes(e.data)
            assert b.is_fd == e.is_fd
        if absolute:
            assert b.timestamp == pytest.approx(e.timestamp, abs=2e-6)
        else:
            assert b.timestamp - t0_back == pytest.approx(e.timestamp - t0_exp, abs=2e-6)
    # the 3 s hole of the recording is in the file
    gaps = [b2.timestamp - b1.timestamp for b1, b2 in itertools.pairwise(back)]
    assert max(gaps) == pytest.approx(3.0, abs=0.01)


@pytest.mark.parametrize("fmt", ["blf", "asc", "trc", "candump"])
def test_frame_log_round_trip(
    fmt: str,
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _round_trip(fmt, _recording(settings, clocks), tmp_path / "out", capsys)


@pytest.mark.skipif(not _has_asammdf(), reason="needs asammdf (the mf4 extra; make test-mf4)")
def test_mf4_round_trip(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _round_trip("mf4", _recording(settings, clocks), tmp_path / "out", capsys)


def test_mf4_without_asammdf_is_one_line(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import importlib.util

    src = _recording(settings, clocks)
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "asammdf" else real(name)
    )
    out = tmp_path / "out"
    assert main(["log", "export", str(src), "--format", "mf4", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'reclaimer-gateway[mf4]'" in err[0]
    assert not out.exists() or not any(out.iterdir())


def test_csv_alias_and_format_csv_agree(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    src = _recording(settings, clocks)
    assert main(["log", "export", str(src), "--csv", "-o", str(tmp_path / "a")]) == 0
    assert main(["log", "export", str(src), "--format", "csv", "-o", str(tmp_path / "b")]) == 0
    a = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert a == sorted(p.name for p in (tmp_path / "b").iterdir()) and len(a) >= 2
    for name in a:
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()


def test_export_needs_a_format(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["log", "export", str(tmp_path / "x.mcap")])
    assert e.value.code == 2
    assert "--format" in capsys.readouterr().err


def test_topic_only_with_csv(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    src = _recording(settings, clocks)
    assert main(["log", "export", str(src), "-f", "blf", "-t", "/can/frames"]) == 2
    assert "--topic: only with --format csv" in capsys.readouterr().err


def test_analyze_csv_is_read_back_by_analyze(tmp_path: Path) -> None:
    """The analysis's CSV form of a demo recording: one row per control tick, the values the
    analysis reads from the recording itself."""
    from gateway import demo
    from gateway.analysis.inputs import read_csv, read_mcap
    from gateway.recording.recorder import open_recorder
    from gateway.sim.composed import load_sim_config

    base = load_sim_config()
    base = base.model_copy(
        update={"recording": base.recording.model_copy(update={"directory": str(tmp_path)})}
    )
    cfg = demo.demo_config(base, 8.0, realtime=False)
    recorder = open_recorder(cfg)
    try:
        demo.run_fast(cfg, 8.0, io.StringIO(), recorder)
    finally:
        recorder.close()
    assert recorder.path is not None
    src = Path(recorder.path)
    out = tmp_path / "out"
    assert main(["log", "export", str(src), "--format", "analyze-csv", "-o", str(out)]) == 0
    target = out / f"{src.stem}.csv"
    with target.open() as fh:
        rows = list(csv.DictReader(fh))
    rec = read_mcap(src)
    ticks = [t for t in rec.current_ma.time_s if t >= rec.start_s]
    assert len(rows) == len(ticks) > 100
    assert list(rows[0])[:5] == ["time_s", "current_ma", "speed_deg_s", "angle_deg", "rate_tph"]
    back = read_csv(target)
    assert back.current_ma.value.size == len(rows)
    # the commanded current at each tick is the recording's, exactly
    k = len(rec.current_ma.time_s) - len(ticks)
    assert list(back.current_ma.value) == pytest.approx(list(rec.current_ma.value[k:]))
    # the load cell and encoder values are the latest sample at or before each tick
    import bisect

    for ch, col in ((rec.rate_t_h, "rate_tph"), (rec.angle_deg, "angle_deg")):
        times = list(ch.time_s)
        for r in rows[:: max(1, len(rows) // 50)]:
            i = max(0, bisect.bisect_right(times, float(r["time_s"])) - 1)
            assert float(r[col]) == pytest.approx(float(ch.value[i])), col
    assert {r["commanding"] for r in rows} <= {"0", "1"}
