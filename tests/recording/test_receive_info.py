"""``log info`` shows the gateway's receive counters (/gateway/receive): finding 3."""

from __future__ import annotations

import pytest

from gateway.cli.main import main
from gateway.recording import MessageSchema, RecordingSettings
from gateway.recording.schemas import RECEIVE_HEALTH_SCHEMA, RECEIVE_TOPIC
from tests.recording.conftest import T0_S, FakeClock, new_sink
from tests.recording.test_roundtrip import _message_record, _topic_record

#: /gateway/receive as recorded before the ``reordered`` counter existed
OLD_RECEIVE_HEALTH_SCHEMA = MessageSchema(
    RECEIVE_HEALTH_SCHEMA.name,
    [f for f in RECEIVE_HEALTH_SCHEMA.fields if f.name != "reordered"],
    RECEIVE_HEALTH_SCHEMA.doc,
)


@pytest.mark.parametrize("schema", [RECEIVE_HEALTH_SCHEMA, OLD_RECEIVE_HEALTH_SCHEMA])
def test_log_info_shows_kernel_drops_backlog_and_rcvbuf(
    settings: RecordingSettings,
    clocks: tuple[FakeClock, FakeClock],
    capsys: pytest.CaptureFixture[str],
    schema: MessageSchema,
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
        "reordered": 4,
    }
    values = {k: v for k, v in values.items() if k in schema.field_names}
    sink = new_sink(settings, clocks, None)
    sink.open()
    # each file is read by the schema it carries
    data = _topic_record(0, RECEIVE_TOPIC, schema.name, schema.msgdef())
    earlier = dict(values, rx_overflows=7, frames=20)
    data += _message_record(0, int(T0_S * 1e9), schema.encode(earlier))
    data += _message_record(0, int((T0_S + 1) * 1e9), schema.encode(values))
    sink.feed(1, data)
    sink.close()
    path = sink.stats.files[0]
    assert main(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "kernel_dropped=1989 (SO_RXQ_OVFL)" in out
    assert "startup_backlog=555" in out and "late=3" in out and "foreign_commands=1" in out
    assert "rcvbuf=425984 B" in out
    assert ("reordered=4" in out) == ("reordered" in schema.field_names)
