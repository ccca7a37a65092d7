"""``reclaimer-gateway decode`` shows the decoded signals of frames sent on the same bus."""

from __future__ import annotations

import io
import threading

import can
import pytest

from drivers.codecs import Codecs
from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat, NmtState
from drivers.loadcell import LoadCellReading
from gateway.cli.decode import format_frame, view
from gateway.cli.main import main
from tests.drivers.conftest import codecs  # noqa: F401  (fixture)


def _bus(channel: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=channel, ignore_config=True)


def test_view_decodes_and_flags_invalid(codecs: Codecs) -> None:  # noqa: F811
    with _bus("decode-view") as rx, _bus("decode-view") as tx:
        tx.send(codecs.encoder.encode(EncoderReading(0.0, 45.0, 0.4)))
        tx.send(codecs.loadcell.encode(LoadCellReading(0.0, 2100.5, 120.0, overload=True)))
        tx.send(
            can.Message(
                arbitration_id=codecs.encoder.frame_id, data=b"\x01\x02", is_extended_id=False
            )
        )
        tx.send(can.Message(arbitration_id=0x555, data=b"\x00", is_extended_id=False))
        tx.send(codecs.heartbeat["valve"].encode(Heartbeat(0.0, 48, NmtState.OPERATIONAL)))
        out = io.StringIO()
        assert view(rx, codecs, out, count=4, duration_s=5.0) == 4
    lines = out.getvalue().splitlines()
    assert "encoder" in lines[0] and "angle_deg=45" in lines[0] and "speed_deg_s=0.3996" in lines[0]
    assert "mass_flow_t_h=2100.5" in lines[1] and "overload=1" in lines[1]
    assert "INVALID" in lines[2] and "DLC 2" in lines[2]
    assert "heartbeat.valve" in lines[3] and "state=OPERATIONAL" in lines[3]
    assert all("555" not in line for line in lines)


def test_cli_on_virtual_bus(codecs: Codecs, capsys: pytest.CaptureFixture[str]) -> None:  # noqa: F811
    """The real subcommand: a sender keeps publishing until decode has printed 3 frames."""
    done = threading.Event()

    def sender() -> None:
        with _bus("decode-cli") as tx:
            while not done.wait(0.01):
                tx.send(codecs.encoder.encode(EncoderReading(0.0, -22.5, 0.25)))

    t = threading.Thread(target=sender, daemon=True)
    t.start()
    try:
        code = main(
            [
                "decode",
                "--interface",
                "virtual",
                "--channel",
                "decode-cli",
                "--count",
                "3",
                "--duration-s",
                "20",
            ]
        )
    finally:
        done.set()
        t.join(5)
    assert code == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3
    assert all("angle_deg=-22.5" in line for line in lines)


def test_cli_missing_bus_is_clear(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        ["decode", "--interface", "socketcan", "--channel", "can_nonexistent0", "--count", "1"]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "socketcan" in err and "can_nonexistent0" in err and "Traceback" not in err


def test_cli_another_interface_needs_its_channel(capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 20: `--interface socketcan` alone used to open the config's virtual channel name
    ('reclaimer0') as a kernel device; now it is one line naming what is missing."""
    assert main(["decode", "--interface", "socketcan", "--count", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "'socketcan' needs a channel (--channel)" in err[0] and "reclaimer0" in err[0]


def _status_frames(codecs: Codecs) -> list[can.Message]:  # noqa: F811
    from drivers.diag import DiagCounters, DiagHistogram, DiagTiming
    from drivers.plc import GatewayStatus, GatewayStatus2

    frames = [
        codecs.gateway_status.encode(GatewayStatus(0.0, 4, 20, 2500.0, 2400.0, 2450.0)),
        codecs.gateway_status.encode(GatewayStatus2(0.0, 4.2, 0b101, 3, 77)),
        codecs.gateway_diag.encode(DiagTiming(0.0, 0.12, 0.9, 1, 100)),
        codecs.gateway_diag.encode(DiagHistogram(0.0, (10, 20, 30, 40), 50)),
        codecs.gateway_diag.encode(DiagCounters(0.0, 1, 2, 3, 4, False, True)),
        codecs.heartbeat["loadcell"].encode(Heartbeat(0.0, 32, NmtState.OPERATIONAL)),
    ]
    for i, m in enumerate(frames):
        m.timestamp = 1000.0 + i
    return frames


def test_enum_names_data_bytes_and_columns(codecs: Codecs) -> None:  # noqa: F811
    """Issue 20: the gateway status showed ``state=0 trip_code=20``; now names, the data
    bytes in hex, and the columns line up whatever the device name's length."""
    frames = _status_frames(codecs)
    lines = [format_frame(m, *codecs.decode(m)) for m in frames]
    assert "state=TRIPPED" in lines[0] and "trip_code=FOREIGN_MASTER" in lines[0]
    assert "alarms=RECORDING_DEGRADED|RX_OVERFLOW" in lines[1]
    for m, line in zip(frames, lines, strict=True):
        assert bytes(m.data).hex(" ") in line
    # the device column and the signals start at the same offsets on every line, the
    # longest device name (heartbeat.loadcell) included
    dev = lines[0].index("gateway_status")
    sig = lines[0].index("state=")
    names = ("gateway_status", "gateway_status", *["gateway_diag"] * 3, "heartbeat.loadcell")
    for line, name in zip(lines, names, strict=True):
        assert line[dev:].startswith(name), line
        assert line[sig - 2 : sig] == "  " and line[sig] != " ", line


def test_unknown_enum_value_stays_a_number(codecs: Codecs) -> None:  # noqa: F811
    from drivers.plc import GatewayStatus

    m = codecs.gateway_status.encode(GatewayStatus(0.0, 2, 200, 0.0, 0.0, 0.0))
    line = format_frame(m, *codecs.decode(m))
    assert "state=AUTO" in line and "trip_code=200" in line


def test_state_names_are_the_dbcs(codecs: Codecs) -> None:  # noqa: F811
    """The names shown for the state are the DBC's VAL_ table for GATEWAY_STATUS.State."""
    from gateway.safety import State

    choices = codecs.db.get_message_by_name("GATEWAY_STATUS").get_signal_by_name("State").choices
    assert choices is not None
    assert {int(k): str(v) for k, v in choices.items()} == {s.value: s.name for s in State}


def test_table_keeps_every_diag_page(codecs: Codecs) -> None:  # noqa: F811
    """The three GATEWAY_DIAG pages share one id; the table shows each, none overwrites."""
    with _bus("decode-table") as rx, _bus("decode-table") as tx:
        frames = _status_frames(codecs)
        for m in frames:
            tx.send(m)
        out = io.StringIO()
        assert view(rx, codecs, out, table=True, count=len(frames), duration_s=5.0) == 6
    last = out.getvalue().split("\x1b[H\x1b[2J")[-1].splitlines()
    assert len(last) == 6
    assert sum("gateway_diag" in line for line in last) == 3
    assert any("lateness_p99_ms=0.9" in line for line in last)
    assert any("buckets=" in line for line in last)
    assert any("receive_failed=1" in line for line in last)


def test_long_payload_is_cut_to_the_column() -> None:
    from gateway.cli.decode import DATA_WIDTH, format_data

    assert format_data(bytes(8)) == "00 " * 7 + "00"
    assert format_data(b"\x01") == "01".ljust(DATA_WIDTH)
    fd = format_data(bytes(range(64)))
    assert len(fd) == DATA_WIDTH and fd.startswith("00 01 02 03 04 05 06") and fd.endswith("..")
