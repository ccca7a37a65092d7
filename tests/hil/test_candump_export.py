"""A ``log export --format candump`` file replays onto a real kernel bus with can-utils'
``canplayer`` (issue 20, "Standard formats out"): the plant's own tools take our recordings.

A recording of classic data frames (standard and extended ids, 0-8 bytes, 2 ms apart) is
written with the project's ``.mcap`` writer, exported through the CLI, and played onto vcan
by ``canplayer -I``; a raw socket on vcan must see every frame, in order, with its id, flags
and bytes, and the replay must keep the recording's timing (canplayer sleeps between frames).
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import can
import pytest

from gateway.cli.main import main
from gateway.recording.canio import McapWriter

FRAMES = 200
SPACING_S = 0.002
T0_S = 1_767_000_000.0


def _frames() -> list[can.Message]:
    out = []
    for i in range(FRAMES):
        extended = i % 7 == 0
        out.append(
            can.Message(
                timestamp=T0_S + i * SPACING_S,
                arbitration_id=(0x1ABC000 + i) if extended else 0x100 + i % 0x80,
                is_extended_id=extended,
                data=bytes((i + k) % 256 for k in range(i % 9)),
                channel="can0",
            )
        )
    return out


def test_a_candump_export_replays_onto_vcan_with_canplayer(
    vcan: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if shutil.which("canplayer") is None:
        pytest.skip("canplayer not installed (apt-get install can-utils)")
    sent = _frames()
    writer = McapWriter(str(tmp_path / "rec.mcap"))
    for m in sent:
        writer.on_message_received(m)
    writer.stop()
    out = tmp_path / "out"
    assert main(["log", "export", str(tmp_path / "rec.mcap"), "--format", "candump",
                 "-o", str(out)]) == 0  # fmt: skip
    capsys.readouterr()
    log = out / "rec.log"
    first = log.read_text(encoding="ascii").splitlines()[0]
    recorded_iface = first.split()[1]  # "(SEC.USEC) IFACE ID#DATA"

    with can.Bus(interface="socketcan", channel=vcan, ignore_config=True) as bus:
        t0 = time.monotonic()
        player = subprocess.run(
            ["canplayer", "-I", str(log), f"{vcan}={recorded_iface}"],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        played_s = time.monotonic() - t0
        assert player.returncode == 0, player.stderr
        got: list[can.Message] = []
        deadline = time.monotonic() + 10.0
        while len(got) < FRAMES and time.monotonic() < deadline:
            m = bus.recv(timeout=0.5)
            if m is not None:
                got.append(m)
    assert len(got) == FRAMES
    for s, g in zip(sent, got, strict=True):
        assert (g.arbitration_id, g.is_extended_id, bytes(g.data)) == (
            s.arbitration_id,
            s.is_extended_id,
            bytes(s.data),
        )
    # canplayer keeps the log's timing: the replay lasts at least the recorded span.
    span = (FRAMES - 1) * SPACING_S
    assert played_s >= 0.9 * span
    assert got[-1].timestamp - got[0].timestamp >= 0.9 * span
