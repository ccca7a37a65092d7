"""Foreign inputs (issue 17, finding 8): ``analyze`` reads what plants already record.

One of our own recordings is written the way the daemon writes it (``open_recorder``: the
``/gateway/control`` ticks, the ``/devices/*`` readings and every frame on ``/can/frames``)
from a known signal: a second-order boom (the poles of the config's ARX) under a PRBS, the
load cell seeing the speed through the config's delay and lag. Its frames, read back with the
project's python-can plugin (``McapReader``), are written with python-can's writers (BLF, ASC,
TRC, candump ``-L``, CSV, MCAP through the plugin, MF4 through asammdf); ``log export --csv``
exports it. Each must give the same channels (within the DBC's resolution and the format's
time resolution) and the same ARX model (within its standard errors) as the recording itself.
Hostile files give one clear line or a counted warning.
"""

from __future__ import annotations

import importlib.util
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import scipy.signal

from drivers.codecs import Codecs, build_codecs
from drivers.e2e import next_counter
from drivers.encoder import EncoderReading
from drivers.loadcell import LoadCellReading
from drivers.valve import ValveCommand, ValveStatus
from gateway.analysis import inputs
from gateway.analysis.gain import nominal_gain
from gateway.analysis.pipeline import AnalysisOptions, analyze_file
from gateway.cli.main import main
from gateway.config import GatewayConfig
from gateway.control.model import NominalModel
from gateway.errors import AnalysisError
from gateway.recording.canframe import Direction
from gateway.recording.canio import McapReader
from gateway.recording.export import export_csv
from gateway.recording.recorder import open_recorder
from gateway.sim.composed import load_sim_config

HAVE_ASAMMDF = importlib.util.find_spec("asammdf") is not None
T0_S = 1_767_000_000.0  # UNIX time of the first frame, s
DURATION_S = 150.0
ENCODER_HZ = 100.0  # the frame schedule: encoder 100 Hz, valve command/status 50 Hz,
TICK_EVERY = 2  # load cell 20 Hz (every 5th encoder frame), heartbeats 5 Hz
LOADCELL_EVERY = 5
ENABLE_AT_S = 5.0  # the valve is disabled (zero current) before this
FORMATS = [".blf", ".asc", ".trc", ".log", ".csv", ".mcap", ".mf4"]
# analyze_file on two of them (the channel test shows every format gives the same channels):
# BLF (binary, absolute times) and ASC (text, times relative to its start).
MODEL_FORMATS = [".blf", ".asc"]
NO_RETUNE = AnalysisOptions(retune=False)


@dataclass(frozen=True)
class Truth:
    """Our own recording and the signals it was made from (times in s from ``T0_S``)."""

    mcap: Path
    cfg: GatewayConfig
    codecs: Codecs
    frames: list[can.Message]
    cmd_t: np.ndarray[Any, Any]
    cmd_ma: np.ndarray[Any, Any]
    enable: np.ndarray[Any, Any]
    enc_t: np.ndarray[Any, Any]
    speed: np.ndarray[Any, Any]


def _plant(cfg: GatewayConfig, n: int, rng: np.random.Generator) -> tuple[Any, ...]:
    fs = ENCODER_HZ
    t = np.arange(n) / fs
    enable = t >= ENABLE_AT_S
    prbs = np.repeat(rng.choice([-1.5, 1.5], n // 20 + 1), 20)[:n]  # 0.2 s clock
    u = np.where(enable, 2.0 + prbs, 0.0)
    u = np.round(u[::TICK_EVERY], 3).repeat(TICK_EVERY)[:n]  # held over each 50 Hz tick
    arx = cfg.plant.arx
    s = np.log(np.roots([1.0, arx.a1, arx.a0]).astype(complex)) * arx.sample_rate_hz
    den = np.real(np.poly(s))
    k = arx.b0 / (1.0 + arx.a1 + arx.a0)
    bd, ad, _ = scipy.signal.cont2discrete(([k * den[-1]], den), 1.0 / fs, method="zoh")
    w = scipy.signal.lfilter(np.ravel(bd), ad, u) + 0.005 * rng.standard_normal(n)
    theta = np.cumsum(w) / fs
    kd = round(cfg.plant.delay_s * fs)
    x = nominal_gain(NominalModel.from_config(cfg), theta) * np.abs(w)
    x = np.concatenate([np.zeros(kd), x[:-kd]])
    a = math.exp(-1.0 / (fs * cfg.plant.measurement_lag_s))
    q = scipy.signal.lfilter([1.0 - a], [1.0, -a], x) + 2.0 * rng.standard_normal(n)
    return t, enable, u, w, theta, q


def _tick(i: int, t: float, on: bool, u: float, q: float, theta: float, w: float) -> dict[str, Any]:
    return {
        "time_s": t, "tick": i, "state": "MANUAL" if on else "STANDBY", "trip_code": 0,
        "setpoint_t_h": 0.0, "measured_t_h": q, "predicted_t_h": 0.0,
        "predicted_delayed_t_h": 0.0, "command_ma": u, "enable": on, "angle_deg": theta,
        "speed_deg_s": w, "lateness_ns": 0, "compute_ns": 0, "alarms": 0, "phase": "SLEW",
    }  # fmt: skip


@pytest.fixture(scope="module")
def truth(tmp_path_factory: pytest.TempPathFactory) -> Truth:
    cfg = load_sim_config()
    codecs = build_codecs(cfg)
    out = tmp_path_factory.mktemp("own")
    n = round(DURATION_S * ENCODER_HZ)
    t, enable, u, w, theta, q = _plant(cfg, n, np.random.default_rng(7))
    rec = open_recorder(cfg, writer="thread", fsync=False, directory=out)
    counter = 0
    for i in range(n):
        ts = T0_S + t[i]
        if i % TICK_EVERY == 0:
            cmd = ValveCommand(ts, bool(enable[i]), False, float(u[i]), counter)
            counter = next_counter(counter)
            rec.record_frame(codecs.valve_command.encode(cmd), Direction.TX, "can0")
            tick = _tick(i // 2, t[i], bool(enable[i]), float(u[i]), q[i], theta[i], w[i])
            rec.record("/gateway/control", tick, round(ts * 1e9))
            st = ValveStatus(ts + 0.002, True, bool(enable[i]), False, float(u[i]))
            rec.record_frame(codecs.valve_status.encode(st), Direction.RX, "can0")
            rec.record("/devices/valve", st, round(st.timestamp_s * 1e9))
        m = codecs.encoder.encode(EncoderReading(ts + 0.001, float(theta[i]), float(w[i])))
        rec.record_frame(m, Direction.RX, "can0")
        rec.record("/devices/encoder", codecs.encoder.decode(m), round(m.timestamp * 1e9))
        if i % LOADCELL_EVERY == 0:
            lc = LoadCellReading(ts + 0.003, float(q[i]), 500.0, belt_speed_m_s=4.0)
            m = codecs.loadcell.encode(lc)
            rec.record_frame(m, Direction.RX, "can0")
            rec.record("/devices/loadcell", codecs.loadcell.decode(m), round(m.timestamp * 1e9))
        if i % 20 == 0:  # the heartbeats (known ids the analysis does not use)
            hb = codecs.heartbeat["encoder"]
            rec.record_frame(
                can.Message(
                    timestamp=ts + 0.004,
                    arbitration_id=hb.frame_id,
                    is_extended_id=False,
                    data=b"\x05",
                ),
                Direction.RX,
                "can0",
            )
        if i % 500 == 0:
            rec.flush()
            time.sleep(0.002)  # let the writer thread drain (no drops)
    rec.close()
    (mcap,) = sorted(out.glob("*.mcap"))
    frames = list(McapReader(str(mcap)))
    assert len(frames) == n + 2 * (n // TICK_EVERY) + n // LOADCELL_EVERY + n // 20
    ticks = slice(0, n, TICK_EVERY)
    return Truth(mcap, cfg, codecs, frames, t[ticks], u[ticks], enable[ticks], t + 0.001, w)


def _write_mf4(frames: list[can.Message], path: Path) -> Path:
    """An MF4 with CAN bus logging, as python-can's MF4Writer lays it out (``CAN_DataFrame``
    of its ``STD_DTYPE``), written with asammdf in one go (the writer takes ~0.5 ms a frame)."""
    from datetime import UTC, datetime

    from asammdf import MDF, Signal
    from asammdf.blocks.v4_blocks import SourceInformation
    from asammdf.blocks.v4_constants import BUS_TYPE_CAN, SOURCE_BUS
    from can.io.mf4 import STD_DTYPE

    start = frames[0].timestamp
    rec = np.zeros(len(frames), dtype=STD_DTYPE)
    for k, m in enumerate(frames):
        rec[k]["CAN_DataFrame.ID"] = m.arbitration_id
        rec[k]["CAN_DataFrame.IDE"] = int(m.is_extended_id)
        rec[k]["CAN_DataFrame.DLC"] = m.dlc
        rec[k]["CAN_DataFrame.DataLength"] = len(m.data)
        rec[k]["CAN_DataFrame.DataBytes"][: len(m.data)] = list(m.data)
        rec[k]["CAN_DataFrame.Dir"] = 0 if m.is_rx else 1
    mdf = MDF(version="4.10")
    mdf.header.start_time = datetime.fromtimestamp(start, UTC)
    times = np.array([m.timestamp - start for m in frames])
    source = SourceInformation(source_type=SOURCE_BUS, bus_type=BUS_TYPE_CAN)
    mdf.append(Signal(name="CAN_DataFrame", samples=rec, timestamps=times, source=source))
    mdf.save(path, overwrite=True)
    mdf.close()
    return path


def _write(frames: list[can.Message], path: Path) -> Path:
    if path.suffix == ".mf4":
        return _write_mf4(frames, path)
    with can.Logger(str(path)) as log:
        for m in frames:
            log.on_message_received(m)
    return path


@pytest.fixture(scope="module")
def logs(truth: Truth, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("logs")
    out = {}
    for suffix in FORMATS:
        if suffix == ".mf4" and not HAVE_ASAMMDF:
            continue
        out[suffix] = _write(truth.frames, d / f"plant{suffix}")
    return out


def _resolution(codecs: Codecs, message: str, signal: str) -> float:
    return float(codecs.db.get_message_by_name(message).get_signal_by_name(signal).scale)


def _same(a: inputs.Channel, b: inputs.Channel, dt_s: float, dv: float, what: str) -> None:
    assert len(a) == len(b), what
    assert np.max(np.abs(a.time_s - b.time_s)) <= dt_s, what
    assert np.max(np.abs(a.value - b.value)) <= dv, what


def _format(suffix: str) -> str:
    if suffix == ".mf4" and not HAVE_ASAMMDF:
        pytest.skip("asammdf is not installed (the 'mf4' extra): MF4 cannot be read")
    return suffix


# ----------------------------------------------------------------------------- same channels


@pytest.mark.parametrize("suffix", FORMATS)
def test_a_frame_log_gives_the_recordings_channels(
    truth: Truth, logs: dict[str, Path], suffix: str
) -> None:
    own = inputs.read_mcap(truth.mcap)
    rec = inputs.read_any(logs[_format(suffix)], truth.cfg)
    c = truth.codecs
    d_ma = _resolution(c, "VALVE_RPDO1", "CurrentSetpoint") / 2
    d_deg = 360.0 / truth.cfg.plant.encoder_counts_per_turn
    dt = 2e-6  # the coarsest time stamp of these formats: 1 us (ASC, TRC, candump)
    _same(rec.current_ma, own.current_ma, dt, d_ma + 1e-9, "current")
    _same(rec.speed_deg_s, own.speed_deg_s, dt, 1e-9, "speed")
    _same(rec.angle_deg, own.angle_deg, dt, 1e-9, "angle")
    _same(rec.rate_t_h, own.rate_t_h, dt, 1e-9, "rate")
    assert own.commanding is not None and rec.commanding is not None
    _same(rec.commanding, own.commanding, dt, 0.0, "commanding")
    # against the signal itself: the valve command and its Enable, the encoder's speed
    np.testing.assert_allclose(rec.current_ma.time_s, truth.cmd_t, atol=dt)
    np.testing.assert_allclose(rec.current_ma.value, truth.cmd_ma, atol=d_ma + 1e-9)
    np.testing.assert_array_equal(rec.commanding.value, truth.enable.astype(float))
    np.testing.assert_allclose(rec.speed_deg_s.time_s, truth.enc_t, atol=dt)
    np.testing.assert_allclose(rec.speed_deg_s.value, truth.speed, atol=d_deg)
    # the applied current and the amplifier's Enabled, from the valve status frames
    assert rec.applied_current_ma is not None and rec.valve_enabled is not None
    np.testing.assert_allclose(rec.applied_current_ma.time_s, truth.cmd_t + 0.002, atol=dt)
    np.testing.assert_allclose(rec.applied_current_ma.value, truth.cmd_ma, atol=d_ma + 1e-9)
    np.testing.assert_array_equal(rec.valve_enabled.value, truth.enable.astype(float))
    assert rec.config is None  # the config came from the command line
    assert not [w for w in rec.warnings if "skipped" in w or "unreadable" in w], rec.warnings


def _arx(row: dict[str, Any]) -> dict[str, float]:
    assert row["status"] == "ok", row.get("reason")
    return {k: float(row["arx"][k]) for k in ("a1", "a0", "b0", "a1_std", "a0_std", "b0_std")}


@pytest.fixture(scope="module")
def own_arx(truth: Truth) -> dict[str, float]:
    return _arx(analyze_file(truth.mcap, truth.cfg, NO_RETUNE))


@pytest.mark.parametrize("suffix", MODEL_FORMATS)
def test_a_frame_log_gives_the_recordings_model(
    truth: Truth, logs: dict[str, Path], own_arx: dict[str, float], suffix: str
) -> None:
    row = analyze_file(logs[suffix], truth.cfg, NO_RETUNE)
    got = _arx(row)
    assert row["config_source"] == "command line"
    for k in ("a1", "a0", "b0"):
        assert abs(got[k] - own_arx[k]) <= own_arx[f"{k}_std"], (k, got[k], own_arx[k])


# ----------------------------------------------------------------------------- log export


@pytest.fixture(scope="module")
def exported(truth: Truth, tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("export")
    result = export_csv(truth.mcap, d)
    assert result.problem is None
    return d


def test_log_export_csv_round_trip(truth: Truth, exported: Path, own_arx: dict[str, float]) -> None:
    files = sorted(exported.glob("*.csv"))
    assert len(files) >= 5  # control, events, encoder, loadcell, valve, heartbeat, frames
    # the folder (or every file of it) is one input
    (one,) = inputs.expand_inputs([exported])
    assert inputs.expand_inputs(files) == [files[0]]
    own = inputs.read_mcap(truth.mcap)
    rec = inputs.read_any(one)  # the decoded topics need no config
    for name in ("current_ma", "speed_deg_s", "angle_deg", "rate_t_h", "commanding"):
        a, b = getattr(rec, name), getattr(own, name)
        np.testing.assert_array_equal(a.time_s, b.time_s, err_msg=name)
        np.testing.assert_array_equal(a.value, b.value, err_msg=name)
    assert rec.applied_current_ma is not None and rec.valve_enabled is not None
    np.testing.assert_array_equal(rec.valve_enabled.value, truth.enable.astype(float))
    assert _arx(analyze_file(one, truth.cfg, NO_RETUNE)) == pytest.approx(own_arx, rel=1e-9)


def test_log_export_of_a_frame_only_file_decodes_its_frames(
    truth: Truth, logs: dict[str, Path], tmp_path: Path
) -> None:
    export_csv(logs[".mcap"], tmp_path)
    (one,) = inputs.expand_inputs([tmp_path])
    assert one.name.endswith("__can_frames.csv")
    with pytest.raises(AnalysisError, match="--config"):
        inputs.read_any(one)
    rec = inputs.read_any(one, truth.cfg)
    own = inputs.read_mcap(truth.mcap)
    _same(rec.speed_deg_s, own.speed_deg_s, 2e-6, 1e-9, "speed")
    _same(rec.current_ma, own.current_ma, 2e-6, 1e-3, "current")


def test_log_export_missing_topics_is_one_line(exported: Path, tmp_path: Path) -> None:
    for f in exported.glob("*__devices_encoder.csv"):
        (tmp_path / f.name).write_bytes(f.read_bytes())
    (one,) = inputs.expand_inputs([tmp_path])
    with pytest.raises(AnalysisError, match=r"lacks .*__gateway_control\.csv"):
        inputs.read_any(one)


def test_log_export_garbage_names_its_line(exported: Path, tmp_path: Path) -> None:
    for f in exported.glob("*.csv"):
        (tmp_path / f.name).write_bytes(f.read_bytes())
    (enc,) = tmp_path.glob("*__devices_encoder.csv")
    lines = enc.read_text().splitlines()
    header = lines[0].split(",")
    row = lines[41].split(",")
    row[header.index("speed_deg_s")] = "fast"
    lines[41] = ",".join(row)
    enc.write_text("\n".join(lines) + "\n")
    (one,) = inputs.expand_inputs([tmp_path])
    with pytest.raises(AnalysisError, match=r"line 42: speed_deg_s is not a number \('fast'\)"):
        inputs.read_any(one)


# ----------------------------------------------------------------------------- hostile


def test_a_frame_log_needs_a_config(logs: dict[str, Path]) -> None:
    with pytest.raises(AnalysisError, match="pass --config"):
        inputs.read_any(logs[".blf"])
    # a frame-only MCAP too: read_mcap finds no gateway topics, its frames need the config
    with pytest.raises(AnalysisError, match="pass --config"):
        inputs.read_any(logs[".mcap"])


def test_other_node_ids_decode_nothing_and_say_so(truth: Truth, logs: dict[str, Path]) -> None:
    nodes = truth.cfg.nodes.model_copy(update={"encoder_id": 17, "valve_id": 49})
    other = truth.cfg.model_copy(update={"nodes": nodes})
    with pytest.raises(AnalysisError) as e:
        inputs.read_any(logs[".log"], other)
    msg = str(e.value)
    assert "\n" not in msg and "valve command" in msg and "encoder" in msg
    assert f"0x{truth.codecs.encoder.frame_id:X}" in msg  # the ids it does hold
    assert "node ids" in msg


def test_a_truncated_blf_is_analysed_up_to_the_cut(
    truth: Truth, logs: dict[str, Path], tmp_path: Path
) -> None:
    data = logs[".blf"].read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) // 2])
    rec = inputs.read_any(cut, truth.cfg)
    assert any("truncated BLF" in w for w in rec.warnings), rec.warnings
    assert 0 < len(rec.speed_deg_s) < len(truth.speed)
    stub = tmp_path / "stub.blf"
    stub.write_bytes(data[:10])
    with pytest.raises(AnalysisError, match=r"stub\.blf: not a readable BLF file"):
        inputs.read_any(stub, truth.cfg)


def test_garbage_in_an_asc(truth: Truth, logs: dict[str, Path], tmp_path: Path) -> None:
    lines = logs[".asc"].read_text().splitlines()
    k = len(lines) // 2
    lines.insert(k, " 12.000000 1  1B0             Rx   d 8 00 zz 02 03 04 05 06 07")
    bad = tmp_path / "bad.asc"
    bad.write_text("\n".join(lines) + "\n")
    rec = inputs.read_any(bad, truth.cfg)
    (w,) = [w for w in rec.warnings if "unreadable after frame" in w]
    assert "analysed the" in w
    noise = tmp_path / "noise.asc"
    noise.write_bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(AnalysisError, match=r"noise\.asc: not a readable ASC file"):
        inputs.read_any(noise, truth.cfg)


def test_a_garbage_trc_line_is_counted(truth: Truth, logs: dict[str, Path], tmp_path: Path) -> None:
    lines = logs[".trc"].read_text().splitlines()
    k = len(lines) // 2
    lines.insert(k, "     17)     12.3")  # too few columns
    lines.insert(k + 5, "     18)     12.4 XX 1 01B0 Rx - 8 00 01 02 03 04 05 06 07")  # a type
    bad = tmp_path / "bad.trc"
    bad.write_text("\n".join(lines) + "\n")
    rec = inputs.read_any(bad, truth.cfg)
    assert any("skipped 2 line(s)" in w for w in rec.warnings), rec.warnings
    assert len(rec.speed_deg_s) == len(truth.speed)  # nothing else lost


BAD = 100  # frames of each kind of trouble


def _with_bad_frames(truth: Truth) -> list[can.Message]:
    """The recording's frames with BAD frames of two unknown ids (one extended), BAD encoder
    frames cut to 6 bytes, BAD valve commands with a broken E2E CRC and one error frame."""
    frames = list(truth.frames)
    enc = truth.codecs.encoder.frame_id
    cmd = truth.codecs.valve_command.frame_id
    extra = []
    for i in range(BAD):
        t = frames[1000 + 3 * i].timestamp
        extra.append(can.Message(timestamp=t, arbitration_id=0x5A5, is_extended_id=False))
        extra.append(can.Message(timestamp=t, arbitration_id=0x1ABCDE, is_extended_id=True))
    encs = [i for i, m in enumerate(frames) if m.arbitration_id == enc][2000 : 2000 + BAD]
    cmds = [i for i, m in enumerate(frames) if m.arbitration_id == cmd][3000 : 3000 + BAD]
    for i in encs:
        m = frames[i]
        frames[i] = can.Message(
            timestamp=m.timestamp, arbitration_id=enc, is_extended_id=False, data=m.data[:6]
        )
    for i in cmds:
        m = frames[i]
        data = bytearray(m.data)
        data[0] ^= 0xFF  # the E2E CRC byte (Profile 2: byte 0)
        frames[i] = can.Message(
            timestamp=m.timestamp, arbitration_id=cmd, is_extended_id=False, data=bytes(data)
        )
    frames.append(can.Message(timestamp=frames[-1].timestamp, is_error_frame=True))
    return sorted(frames + extra, key=lambda m: m.timestamp)


def test_unknown_ids_and_malformed_frames_are_counted(truth: Truth, tmp_path: Path) -> None:
    rec = inputs.read_any(_write(_with_bad_frames(truth), tmp_path / "bad.blf"), truth.cfg)
    text = "\n".join(rec.warnings)
    assert f"{2 * BAD} frame(s) of 2 id(s) the config does not know" in text
    assert f"0x5A5 ({BAD})" in text and f"0x1ABCDE ext ({BAD})" in text
    assert f"{BAD} malformed encoder frame(s) skipped (first: ENCODER_TPDO1: DLC 6" in text
    assert f"{BAD} malformed valve_command frame(s) skipped (first: VALVE_RPDO1: E2E CRC" in text
    assert "1 CAN error frame(s) skipped" in text
    # every frame is either used or counted
    assert len(truth.speed) - len(rec.speed_deg_s) == BAD
    assert len(truth.cmd_ma) - len(rec.current_ma) == BAD


def test_mf4_without_can_bus_logging(truth: Truth, tmp_path: Path) -> None:
    if not HAVE_ASAMMDF:
        pytest.skip("asammdf is not installed (the 'mf4' extra): MF4 cannot be written")
    from asammdf import MDF, Signal

    f = tmp_path / "signals.mf4"
    mdf = MDF(version="4.10")
    t = np.arange(100) * 0.01
    mdf.append([Signal(np.sin(t), t, name="EngineSpeed", unit="rpm")])
    mdf.save(f, overwrite=True)
    mdf.close()
    with pytest.raises(AnalysisError, match=r"signals\.mf4: MF4 file holds no CAN bus logging"):
        inputs.read_any(f, truth.cfg)


def test_a_damaged_mf4_is_one_line_without_traceback(
    truth: Truth, logs: dict[str, Path], tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    data = logs[_format(".mf4")].read_bytes()
    f = tmp_path / "cut.mf4"
    f.write_bytes(data[: len(data) // 3])
    with pytest.raises(AnalysisError, match=r"cut\.mf4: not a readable MF4 file"):
        inputs.read_any(f, truth.cfg)
    assert "Traceback" not in capfd.readouterr().err


def test_the_cli_says_one_line_for_a_bad_frame_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "x.blf"
    f.write_bytes(b"garbage" * 40)
    code = main(["analyze", str(f), "--out", str(tmp_path / "o"), "--no-report"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and "x.blf" in err


def test_suffixes_and_folders(logs: dict[str, Path], tmp_path: Path) -> None:
    found = inputs.expand_inputs([logs[".blf"].parent])
    assert sorted(p.suffix for p in found) == sorted(logs)
    with pytest.raises(AnalysisError, match=r"unknown file type \(need .mcap, .csv, .blf"):
        inputs.read_any(tmp_path / "x.txt")


def test_mf4_export_decodes_with_asammdf_like_the_recordings_devices(
    truth: Truth, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``log export --format mf4`` and asammdf's own bus-logging decoder with the DBC give the
    values the gateway recorded on ``/devices/*`` (the plant's MF4 tools read our frames)."""
    if not HAVE_ASAMMDF:
        pytest.skip("asammdf is not installed (the 'mf4' extra): MF4 cannot be written")
    from asammdf import MDF

    from gateway.recording.reader import RecordingReader

    out = tmp_path / "out"
    assert main(["log", "export", str(truth.mcap), "--format", "mf4", "-o", str(out)]) == 0
    capsys.readouterr()
    (mf4,) = sorted(out.glob("*.mf4"))
    dbc = truth.cfg.dbc_path
    with MDF(mf4) as mdf:
        decoded = mdf.extract_bus_logging({"CAN": [(str(dbc), 0)]})
        by_name = {name: decoded.get(name) for name in
                   ("MassFlow", "BeltSpeed", "BeltLoad", "ActualCurrent", "Enabled")}  # fmt: skip
    recorded: dict[str, list[dict[str, Any]]] = {"/devices/loadcell": [], "/devices/valve": []}
    for ch, _, payload in RecordingReader(truth.mcap).decoded(list(recorded)):
        recorded[ch.topic].append(payload)
    pairs = {
        "MassFlow": ("/devices/loadcell", "mass_flow_t_h"),
        "BeltSpeed": ("/devices/loadcell", "belt_speed_m_s"),
        "BeltLoad": ("/devices/loadcell", "belt_load_kg_m"),
        "ActualCurrent": ("/devices/valve", "current_ma"),
        "Enabled": ("/devices/valve", "enabled"),
    }
    for name, (topic, key) in pairs.items():
        sig = by_name[name]
        want = np.array([float(p[key]) for p in recorded[topic]])
        assert len(sig.samples) == len(want) > 100, name
        np.testing.assert_allclose(np.asarray(sig.samples, dtype=float), want, atol=1e-9)
        # the same instants: the MF4's relative times against the recorded frame stamps
        t_rec = np.array([float(p["timestamp_s"]) for p in recorded[topic]])
        np.testing.assert_allclose(sig.timestamps - sig.timestamps[0], t_rec - t_rec[0], atol=2e-6)
