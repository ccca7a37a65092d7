"""``log info`` shows the gateway's receive counters (/gateway/receive): finding 3."""

from __future__ import annotations

import pytest

from gateway.cli.main import main
from gateway.recording import RecordingSettings
from gateway.recording.schemas import RECEIVE_HEALTH_SCHEMA, RECEIVE_TOPIC
from tests.recording.conftest import T0_S, FakeClock, new_sink
from tests.recording.test_roundtrip import _message_record, _topic_record


def test_log_info_shows_kernel_drops_backlog_and_rcvbuf(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    capsys: pytest.CaptureFixture[str],
) -> None:
    values = {
        "time_s": 1.0,
        "frames": 2011,
        "rx_overflows": 1989,
        "backlog": 555,
        "late": 3,
        "unknown": 0,
        "foreign_commands": 1,
        "error_frames": 0,
        "receive_buffer_bytes": 425984,
    }
    sink = new_sink(settings, clocks, None)
    sink.open()
    data = _topic_record(
        0, RECEIVE_TOPIC, RECEIVE_HEALTH_SCHEMA.name, RECEIVE_HEALTH_SCHEMA.msgdef()
    )
    earlier = dict(values, rx_overflows=7, frames=20)
    data += _message_record(0, int(T0_S * 1e9), RECEIVE_HEALTH_SCHEMA.encode(earlier))
    data += _message_record(0, int((T0_S + 1) * 1e9), RECEIVE_HEALTH_SCHEMA.encode(values))
    sink.feed(1, data)
    sink.close()
    path = sink.stats.files[0]
    assert main(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "kernel_dropped=1989 (SO_RXQ_OVFL)" in out
    assert "startup_backlog=555" in out and "late=3" in out and "foreign_commands=1" in out
    assert "rcvbuf=425984 B" in out
