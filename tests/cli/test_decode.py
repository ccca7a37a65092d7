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
from gateway.cli.decode import view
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
