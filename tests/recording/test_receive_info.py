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
    [
        f
        for f in RECEIVE_HEALTH_SCHEMA.fields
        if f.name != "reordered"
        and f.name.split("_")[0] not in ("can", "link", "load", "reopens", "plc")
    ],
    RECEIVE_HEALTH_SCHEMA.doc,
)
#: what the CAN error, link and bus-load fields hold in the test recording
CAN_VALUES: dict[str, object] = {
    **{f.name: 0 for f in RECEIVE_HEALTH_SCHEMA.fields if f.type == "uint64"},
    "can_bus_off": 1,
    "can_restarted": 1,
    "can_tx_passive": 2,
    "can_protocol": 7,
    "can_state": "ACTIVE",
    "can_tec": 0,
    "can_rec": 0,
    "can_last": "restarted",
    "link_down": "",
    "link_faults": 1,
    "reopens": 1,
    "load_window_s": 1.0,
    "load_bits_s": 125000.0,
    "load_worst_bits_s": 135000.0,
    "load": 0.25,
    "load_worst": 0.27,
    "load_ids": [0x190, 0x80000123],
    "load_id_bits_s": [100000.0, 25000.0],
    "load_id_worst_bits_s": [108000.0, 27000.0],
    "plc_e2e_errors": 5,
    "plc_takeovers": 2,
    "plc_confirm_restarts": 3,
    "plc_auth_ok": 40,
    "plc_auth_failures": 1,
    "plc_last_auth_failure": "no PLC_AUTH within 0.1 s",
}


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
    values = {**CAN_VALUES, **values}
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
    if "can_state" in schema.field_names:
        assert "can:       state=ACTIVE tec=0 rec=0 bus_off=1 restarted=1 error_passive=2" in out
        assert "protocol=7" in out and "link:      faults=1 reopens=1 up" in out
        assert "bus load:  125000 bit/s (25.0 %)" in out and "0x190=100000, 0x123x=25000" in out
        assert "plc:       e2e_errors=5 takeovers=2 confirm_restarts=3 auth_ok=40" in out
        assert "auth_failures=1 last='no PLC_AUTH within 0.1 s'" in out
    else:
        assert "can:" not in out and "plc:" not in out
