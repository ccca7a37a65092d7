"""Write/read round trip: every field of every channel survives, standard readers agree."""

from __future__ import annotations

import json
import math
import os
import threading
from collections.abc import Sequence
from pathlib import Path

import can
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from drivers.encoder import EncoderReading
from drivers.plc import PlcCommand, PlcMode
from gateway.recording import Direction, Recorder, RecordingReader, RecordingSettings, wire
from gateway.recording.canframe import FRAMES_TOPIC
from gateway.recording.schemas import (
    CONTROL_TICK_SCHEMA,
    CONTROL_TOPIC,
    EVENTS_TOPIC,
    SAFETY_EVENT_SCHEMA,
    register_standard_topics,
)
from gateway.recording.sink import STATUS_TOPIC
from tests.recording.conftest import (
    FakeClock,
    LaneEncoder,
    frame_key,
    make_frames,
    new_sink,
    standard_frame_keys,
)

CONFIG = {
    "plant": {"delay_s": 7.8, "arx": {"a1": -0.2592, "a0": 0.2166, "b0": 0.1429}},
    "controller": {"kp_ma_per_t_h": 0.0004},
    "loop": {"rate_hz": 50},
}


def _tick(i: int) -> dict[str, object]:
    return {
        "time_s": 10.0 + i * 0.02,
        "tick": i,
        "state": "AUTO",
        "trip_code": 0,
        "setpoint_t_h": 2000.0 + i,
        "measured_t_h": 1990.5,
        "predicted_t_h": 2001.25,
        "predicted_delayed_t_h": 1995.0,
        "command_ma": 2.2,
        "enable": True,
        "angle_deg": 45.0,
        "speed_deg_s": math.nan,
        "lateness_ns": 12_345 + i,
        "compute_ns": 250_000,
        "alarms": 3,
        "phase": "SLEW",
    }


def _event(i: int) -> dict[str, object]:
    return {
        "time_s": 3.5,
        "kind": "trip",
        "code": "STALE_ENCODER",
        "code_value": 7 + i,
        "from_state": "AUTO",
        "to_state": "TRIPPED",
        "detail": f"encoder stale {i} s",
    }


def _message_record(tid: int, log_ns: int, payload: bytes) -> bytes:
    return wire.MESSAGE_STRUCT.pack(wire.MESSAGE, tid, log_ns, len(payload)) + payload


def _topic_record(tid: int, topic: str, schema_name: str, msgdef: str) -> bytes:
    raw = json.dumps({"topic": topic, "schema": schema_name, "msgdef": msgdef}).encode()
    return wire.TOPIC_STRUCT.pack(wire.TOPIC, tid, len(raw)) + raw


def test_sink_round_trip_every_field_of_every_channel(
    settings: RecordingSettings, clocks: tuple[FakeClock, FakeClock]
) -> None:
    frames = make_frames(3000, seed=3)
    sink = new_sink(settings, clocks, CONFIG)
    assert sink.open()
    lane0, lane1 = LaneEncoder(), LaneEncoder()
    defs = _topic_record(0, CONTROL_TOPIC, CONTROL_TICK_SCHEMA.name, CONTROL_TICK_SCHEMA.msgdef())
    defs += _topic_record(1, EVENTS_TOPIC, SAFETY_EVENT_SCHEMA.name, SAFETY_EVENT_SCHEMA.msgdef())
    ticks = [_tick(i) for i in range(40)]
    events = [_event(i) for i in range(3)]
    t0 = round(frames[0].timestamp * 1e9)
    msgs = defs + b"".join(
        _message_record(0, t0 + i * 20_000_000, CONTROL_TICK_SCHEMA.encode(v))
        for i, v in enumerate(ticks)
    )
    msgs += b"".join(
        _message_record(1, t0 + 5 + i, SAFETY_EVENT_SCHEMA.encode(e)) for i, e in enumerate(events)
    )
    # two lanes interleaved in batches, split at awkward byte boundaries
    s0 = lane0.frames(frames[:1500])
    s1 = msgs + lane1.frames(frames[1500:])
    for stream, lane in ((s0, 0), (s1, 1)):
        pos = 0
        rest = b""
        for cut in range(0, len(stream), 997):
            buf = rest + stream[cut : cut + 997]
            used = sink.feed(lane, buf)
            rest = buf[used:]
            pos += used
        assert rest == b""
    sink.close()
    assert sink.stats.frames_received == 3000 and sink.stats.messages_received == 43
    path = Path(sink.stats.files[0])

    # ours
    reader = RecordingReader(path)
    got = [frame_key(m) for m in reader.frames()]
    assert got == sorted((frame_key(m) for m in frames), key=lambda k: k[0])
    # file order: each bus's frames in the order the writer got them (batched per bus)
    unordered = [frame_key(m) for m in RecordingReader(path).frames(ordered=False)]
    for bus in {k[10] for k in unordered}:
        mine = [k for k in unordered if k[10] == bus]
        sent = [frame_key(m) for m in frames if str(m.channel) == bus]
        assert sorted(mine, key=lambda k: k[0]) == sorted(sent, key=lambda k: k[0])
    assert reader.scanner is not None and reader.scanner.finished and reader.scanner.problem is None
    decoded: dict[str, list[object]] = {}
    for ch, _m, value in RecordingReader(path).decoded([CONTROL_TOPIC, EVENTS_TOPIC]):
        decoded.setdefault(ch.topic, []).append(value)
    assert _nan_eq(decoded[CONTROL_TOPIC], ticks)
    assert decoded[EVENTS_TOPIC] == events

    # the standard mcap reader with the standard ROS 2 decoder, through the summary/index
    with path.open("rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = r.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {
            summary.channels[c].topic: n
            for c, n in summary.statistics.channel_message_counts.items()
        }
        # /can/frames: one CanFrameBatch per bus and up to frames_per_message frames
        assert counts[CONTROL_TOPIC] == 40
        assert counts[FRAMES_TOPIC] <= 3000 // 64  # batched, not one message per frame
        assert counts[EVENTS_TOPIC] == 3 and counts[STATUS_TOPIC] >= 1
        times = [
            m.log_time for _s, _ch, m in r.iter_messages(topics=[FRAMES_TOPIC], log_time_order=True)
        ]
        assert times == sorted(times)
    std_frames = standard_frame_keys(path)
    assert sorted(std_frames) == sorted(frame_key(m) for m in frames)
    with path.open("rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        std_ticks = [
            {k: getattr(d, k) for k in CONTROL_TICK_SCHEMA.field_names}
            for _s, _c, _m, d in r.iter_decoded_messages(topics=[CONTROL_TOPIC])
        ]
        assert _nan_eq(std_ticks, ticks)
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        assert meta["reclaimer_gateway.config"]["plant.delay_s"] == "7.8"
        assert meta["reclaimer_gateway.config"]["plant.arx.a1"] == "-0.2592"
        assert meta["reclaimer_gateway.recording"]["host"] == "testhost"
        (att,) = list(r.iter_attachments())
        assert att.name == "config.yaml" and yaml.safe_load(att.data) == CONFIG
    # CRCs verified by the standard stream reader too
    with path.open("rb") as f:
        from mcap.stream_reader import StreamReader

        assert sum(1 for _ in StreamReader(f, validate_crcs=True).records) > 0


def _nan_eq(a: Sequence[object], b: Sequence[object]) -> bool:
    def norm(v: object) -> object:
        if isinstance(v, dict):
            return {
                k: ("nan" if isinstance(x, float) and math.isnan(x) else x) for k, x in v.items()
            }
        return v

    return [norm(x) for x in a] == [norm(x) for x in b]


def test_recorder_process_round_trip(tmp_path: Path) -> None:
    """The real thing: producer threads -> pipes -> writer process -> file."""
    s = RecordingSettings(directory=tmp_path, fsync=False, host="rt")
    rec = Recorder(s, CONFIG)
    register_standard_topics(rec, {"encoder": EncoderReading, "plc": PlcCommand})
    rec.start()
    pid = rec.writer_pid
    assert pid is not None  # the writer never competes with the control loop on wake-up
    assert os.sched_getscheduler(pid) == os.SCHED_BATCH
    assert os.getpriority(os.PRIO_PROCESS, pid) == s.writer_nice == 10
    frames = make_frames(20_000, seed=5)
    rx = [m for m in frames if m.is_rx]
    tx = [m for m in frames if not m.is_rx]

    def produce(batch: list[can.Message], direction: Direction) -> None:
        for m in batch:
            rec.record_frame(m, direction, str(m.channel))
        rec.flush()

    threads = [
        threading.Thread(target=produce, args=(rx, Direction.RX)),
        threading.Thread(target=produce, args=(tx, Direction.TX)),
    ]
    for t in threads:
        t.start()
    for i in range(50):
        rec.record(CONTROL_TOPIC, _tick(i), 1_765_500_000_000_000_000 + i)
    rec.record("/devices/encoder", EncoderReading(12.5, 44.25, -0.33))
    rec.record("/devices/plc", PlcCommand(1.0, PlcMode.AUTO, 2100.0, 0.0, False, False))
    for t in threads:
        t.join()
    stats = rec.stop()
    assert stats.dropped == 0 and stats.rejected == 0 and not stats.alarm
    assert stats.frames == 20_000 and stats.frames_received == 20_000
    (path,) = tmp_path.glob("rt-*.mcap")
    assert rec.path == path
    reader = RecordingReader(path)
    got = sorted(frame_key(m) for m in reader.frames())
    assert got == sorted(frame_key(m) for m in frames)
    values = {
        ch.topic: v
        for ch, _m, v in RecordingReader(path).decoded(["/devices/encoder", "/devices/plc"])
    }
    assert values["/devices/encoder"] == {
        "timestamp_s": 12.5,
        "angle_deg": 44.25,
        "speed_deg_s": -0.33,
    }
    assert values["/devices/plc"]["mode"] == "AUTO"
    ticks = [(m.log_time, v) for _c, m, v in RecordingReader(path).decoded([CONTROL_TOPIC])]
    assert [t for t, _ in ticks] == [1_765_500_000_000_000_000 + i for i in range(50)]
    assert _nan_eq([v for _, v in ticks], [_tick(i) for i in range(50)])


def test_a_simulated_clock_is_dated_from_its_start_not_by_the_hosts_uptime(
    tmp_path: Path,
) -> None:
    """A run in simulated time (``experiment --sim``, ``demo --fast``) stamps its ticks on a
    clock that starts at 0: with the gateway's clock set as the log clock they are dated from
    the wall time at the start plus the simulated time, whatever the machine's uptime (they
    were shifted back by it, a day back once the host had been up longer than the hour of
    the day)."""
    import time

    sim_now = [0]
    wall0 = time.time_ns()
    rec = Recorder(RecordingSettings(directory=tmp_path, fsync=False, writer="thread"))
    rec.register(CONTROL_TOPIC, CONTROL_TICK_SCHEMA)
    rec.start()
    rec.set_log_clock(lambda: sim_now[0])
    sim_now[0] = 7_000_000_000
    rec.record(CONTROL_TOPIC, _tick(0), sim_now[0])
    rec.stop()
    (path,) = tmp_path.glob("*.mcap")
    (t,) = [m.log_time for _c, m in RecordingReader(path).messages([CONTROL_TOPIC])]
    assert abs(t - (wall0 + 7_000_000_000)) < 1_000_000_000


def test_monotonic_times_are_moved_to_the_unix_time_base(tmp_path: Path) -> None:
    """The daemon stamps tx frames and ticks with its monotonic clock: one time base in the file."""
    import time

    rec = Recorder(RecordingSettings(directory=tmp_path, fsync=False, writer="thread"))
    rec.register(CONTROL_TOPIC, CONTROL_TICK_SCHEMA)
    rec.start()
    mono_ns = time.monotonic_ns()
    before = time.time_ns()
    rec.record_frame(can.Message(timestamp=mono_ns / 1e9, arbitration_id=1), Direction.TX, "can0")
    rec.record_frame(can.Message(timestamp=0.0, arbitration_id=2), Direction.TX, "can0")
    rec.record(CONTROL_TOPIC, _tick(0), mono_ns)
    after = time.time_ns()
    rec.stop()
    (path,) = tmp_path.glob("*.mcap")
    reader = RecordingReader(path)
    times = [m.log_time for _c, m in reader.messages([CONTROL_TOPIC])]
    times += [round(m.timestamp * 1e9) for m in RecordingReader(path).frames()]
    assert len(times) == 3
    for t in times:
        assert before - 5_000_000 <= t <= after + 5_000_000
