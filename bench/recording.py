"""Recorder benchmark -> logs/bench/recording.json.

Everything is fed from a python-can virtual bus, and every recorder variant sees the same
frames on the same feed in the same run:

1. **Throughput and CPU.** For each run, N frames (8-byte CANopen-like traffic with changing
   sensor values) are queued on a virtual bus, then drained by one thread at a paced rate R
   (frames/s), each received frame handed to the recorder under test, as python-can's
   Notifier would. Variants:

   - ``feed_only``: receive and drop (the feed's own cost, subtracted from the others);
   - ``blf``: python-can's ``BLFWriter`` as the Listener (the baseline);
   - ``mcap_recorder``: :class:`gateway.recording.Recorder`, the gateway's recorder (producer
     in the draining thread, writer in its own process);
   - ``mcap_plugin``: :class:`gateway.recording.canio.McapWriter`, our python-can plugin,
     writing synchronously in the draining thread (for reference);
   - ``mcap_format1``: the recorder's file layout before frame batching (one
     ``reclaimer_msgs/msg/CanFrame`` message per frame, same chunk size and zstd level),
     written synchronously: the *before* of the bytes-per-frame change, on the same feed.

   CPU per frame = (process CPU of the drain - feed_only's at the same rate + the writer
   process's CPU) / N, in us. A run is *lossless* when the file holds all N frames and
   nothing was dropped; its rate is measured until the writer has every frame. The
   recorder is stepped up through rates until it loses frames or the feed cannot go faster;
   the sustained lossless rate is the highest lossless step.

2. **Loop lateness.** :mod:`bench.loop`'s gateway-shaped load (feeder thread at the 1 Mbit/s
   full-bus rate, receive thread, 50 Hz loop) with the recorder off and on (it records every
   received and sent frame and one ``/gateway/control`` message per tick), with CPython's
   default 5 ms switch interval and the gateway's 0.5 ms fix, plus the recorder with its
   writer in a *thread* (the GIL cost of not using a process). Configurations run
   interleaved in 1 s segments with bench.loop's witnesses; p99 is reported on all ticks and
   stall-free (ticks on which the VM host stalled the machine dropped, see bench.loop).

Targets: >= 74,000 frames/s lossless; CPU per frame <= 4x BLF's; the recorder raises loop
p99 lateness by <= 20 %; bytes per frame on disk <= BLF's (standard MCAP that Foxglove and
the mcap / mcap_ros2 readers read). Run: ``python -m bench.recording [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import struct
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from bench.loop import (
    ENCODER_ID,
    FIX_SWITCH_INTERVAL_S,
    FULL_BUS_FRAMES_S,
    LOADCELL_ID,
    PLC_ID,
    RATE_HZ,
    STALL_NS,
    VALVE_COMMAND_ID,
    VALVE_STATUS_ID,
    BenchParams,
    CanLoadSut,
    Config,
    Grid,
    SystemUnderTest,
    _hist,
    run_segment,
    start_witnesses,
    stop_witnesses,
)
from gateway.loop import Tick, period_ns_from_rate
from gateway.realtime import RealtimeOptions, apply_realtime
from gateway.recording import Direction, Recorder, RecordingReader, RecordingSettings
from gateway.recording.canframe import (
    CAN_FRAME_MSGDEF,
    CAN_FRAME_SCHEMA_NAME,
    FRAMES_TOPIC,
    FrameRecordEncoder,
)
from gateway.recording.canio import McapWriter
from gateway.recording.mcapfile import McapFileWriter
from gateway.recording.schemas import CONTROL_TICK_SCHEMA, CONTROL_TOPIC

OUT = Path("logs/bench/recording.json")
TMP = Path("logs/bench/tmp-recording")
TARGET_FRAMES_S = 74_000.0
TARGET_CPU_RATIO = 4.0
TARGET_LATENESS_RATIO = 1.2
TARGET_BYTES_RATIO = 1.0
RATES = (74_000.0, 100_000.0, 150_000.0, 200_000.0, 300_000.0, 400_000.0)


# ------------------------------------------------------------------------------------------
# Part 1: throughput and CPU
# ------------------------------------------------------------------------------------------


def make_traffic(n: int) -> list[tuple[int, bytes]]:
    """(arbitration id, 8-byte payload) of CANopen-like traffic whose values change."""
    ids = [0x190] * 6 + [0x1A0, 0x1B0, 0x1C0, 0x710, 0x720, 0x730, 0x740, 0x230, 0x181, 0x281]
    out: list[tuple[int, bytes]] = []
    pos, state = 0, 12345
    for i in range(n):
        state = (state * 1103515245 + 12345) & 0x7FFFFFFF  # LCG noise
        arb = ids[i % len(ids)]
        if arb == 0x190:  # encoder: position counts, speed counts/s
            pos += 90 + (state & 7)
            data = struct.pack("<ii", pos, 5400 + (state >> 8 & 63))
        elif arb == 0x1A0:  # load cell: mass flow 0.01 t/h, belt load, bits
            data = struct.pack("<IHBB", 200_000 + (state >> 4 & 1023), 830 + (state & 15), 0, 0)
        elif arb >= 0x700:  # heartbeat
            data = b"\x05" + bytes(7)
        else:
            data = struct.pack("<HHI", state & 0xFFFF, i & 0xFFFF, state >> 3)
        out.append((arb, data))
    return out


@dataclass
class Run:
    """One drain of N frames at a paced rate through one variant."""

    variant: str
    target_rate: float | None
    frames: int
    wall_s: float = 0.0
    main_cpu_s: float = 0.0
    writer_cpu_s: float = 0.0
    dropped: int = 0
    frames_in_file: int = 0
    file_bytes: int = 0

    @property
    def rate(self) -> float:
        """Achieved rate until the writer had every frame (frames/s)."""
        return self.frames / self.wall_s if self.wall_s else 0.0

    @property
    def lossless(self) -> bool:
        """Every frame in the file, nothing dropped."""
        return self.dropped == 0 and self.frames_in_file == self.frames


class Variant:
    """A recorder under test: ``open`` -> (listener, ``close`` -> writer CPU s, drops)."""

    name = "?"

    def open(self, directory: Path) -> Callable[[can.Message], None]:
        raise NotImplementedError

    def settle(self, frames: int) -> None:
        """Block until the writer has received ``frames`` (asynchronous writers)."""

    def close(self) -> tuple[float, int]:
        raise NotImplementedError

    def count(self, directory: Path) -> tuple[int, int]:
        """(frames in the file(s), bytes on disk)."""
        raise NotImplementedError


class FeedOnly(Variant):
    name = "feed_only"

    def open(self, directory: Path) -> Callable[[can.Message], None]:
        self.n = 0

        def listener(msg: can.Message) -> None:
            self.n += 1

        return listener

    def close(self) -> tuple[float, int]:
        return 0.0, 0

    def count(self, directory: Path) -> tuple[int, int]:
        return self.n, 0


class Blf(Variant):
    name = "blf"

    def open(self, directory: Path) -> Callable[[can.Message], None]:
        self.path = directory / "baseline.blf"
        self.w = can.BLFWriter(self.path)
        return self.w.on_message_received

    def close(self) -> tuple[float, int]:
        self.w.stop()
        return 0.0, 0

    def count(self, directory: Path) -> tuple[int, int]:
        with can.BLFReader(self.path) as r:
            n = sum(1 for _ in r)
        return n, self.path.stat().st_size


class McapPlugin(Variant):
    name = "mcap_plugin"

    def open(self, directory: Path) -> Callable[[can.Message], None]:
        self.path = directory / "plugin.mcap"
        self.w = McapWriter(self.path)
        return self.w.on_message_received

    def close(self) -> tuple[float, int]:
        self.w.stop()
        return 0.0, 0

    def count(self, directory: Path) -> tuple[int, int]:
        return sum(1 for _ in RecordingReader(self.path).frames(ordered=False)), (
            self.path.stat().st_size
        )


class McapFormat1(Variant):
    """The layout before batching: one CanFrame message (and index entry) per frame."""

    name = "mcap_format1"

    def open(self, directory: Path) -> Callable[[can.Message], None]:
        self.path = directory / "format1.mcap"
        self.f = self.path.open("wb")
        w = McapFileWriter(self.f, compression_level=RecordingSettings.compression_level)
        w.start()
        w.add_schema(1, CAN_FRAME_SCHEMA_NAME, "ros2msg", CAN_FRAME_MSGDEF.encode())
        w.add_channel(1, FRAMES_TOPIC, "cdr", 1)
        self.w = w
        enc = FrameRecordEncoder(1)
        index = w.index[1]
        limit = RecordingSettings.chunk_size_bytes
        seq = 0

        def listener(msg: can.Message) -> None:
            nonlocal seq
            log_ns, rec = enc.pack(
                msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame,
                msg.is_error_frame, msg.is_fd, msg.bitrate_switch, msg.error_state_indicator,
                Direction.RX, msg.dlc, bytes(msg.data), "can0", seq,
            )  # fmt: skip
            seq += 1
            index.append(log_ns)
            index.append(len(w.chunk))
            w.chunk += rec
            if len(w.chunk) >= limit:
                w.finalize_chunk()

        return listener

    def close(self) -> tuple[float, int]:
        self.w.finish()
        self.f.close()
        return 0.0, 0

    def count(self, directory: Path) -> tuple[int, int]:
        return sum(1 for _ in RecordingReader(self.path).frames(ordered=False)), (
            self.path.stat().st_size
        )


class McapRecorder(Variant):
    name = "mcap_recorder"

    def open(self, directory: Path) -> Callable[[can.Message], None]:
        self.dir = directory / "recorder"
        # status every 20 ms: the run's end is when the writer reports the last frame
        settings = RecordingSettings(directory=self.dir, host="bench", status_interval_s=0.02)
        self.rec = Recorder(settings)
        self.rec.start()
        self.cpu0 = self.rec.stats().writer_cpu_s
        record = self.rec.record_frame
        rx = Direction.RX

        def listener(msg: can.Message) -> None:
            record(msg, rx, "can0")

        return listener

    def settle(self, frames: int) -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # an idle producer keeps flushing its lane
            self.rec.flush()
            done = self.rec.wait_status(
                lambda st: st["frames_received"] + self.rec.dropped >= frames, 0.02
            )
            if done is not None:
                return

    def close(self) -> tuple[float, int]:
        stats = self.rec.stop()
        return stats.writer_cpu_s - self.cpu0, stats.dropped

    def count(self, directory: Path) -> tuple[int, int]:
        files = sorted(self.dir.glob("*.mcap"))
        n = sum(sum(1 for _ in RecordingReader(f).frames(ordered=False)) for f in files)
        return n, sum(f.stat().st_size for f in files)


def drain(variant: Variant, traffic: list[tuple[int, bytes]], rate: float | None) -> Run:
    """Queue the traffic on a virtual bus, then drain it through ``variant`` at ``rate``."""
    channel = f"bench-rec-{uuid.uuid4().hex}"
    run = Run(variant.name, rate, len(traffic))
    directory = TMP / f"{variant.name}-{uuid.uuid4().hex[:8]}"
    directory.mkdir(parents=True)
    with (
        can.Bus(interface="virtual", channel=channel, ignore_config=True) as rx,
        can.Bus(interface="virtual", channel=channel, ignore_config=True) as tx,
    ):
        for arb, data in traffic:
            tx.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        listener = variant.open(directory)
        recv = rx.recv
        n = 0
        t0 = time.perf_counter()
        c0 = time.process_time()
        while True:
            msg = recv(0)
            if msg is None:
                break
            listener(msg)
            n += 1
            if rate is not None and not n & 255:
                ahead = n / rate - (time.perf_counter() - t0)
                if ahead > 0.001:
                    time.sleep(ahead)
        variant.settle(n)
        run.wall_s = time.perf_counter() - t0
        run.main_cpu_s = time.process_time() - c0
    run.writer_cpu_s, run.dropped = variant.close()
    run.frames_in_file, run.file_bytes = variant.count(directory)
    shutil.rmtree(directory, ignore_errors=True)
    return run


def _us(x: float) -> float:
    return round(x * 1e6, 4)


def throughput(frames_per_run: int, rates: Sequence[float]) -> dict[str, Any]:
    """Part 1 (see module doc)."""
    traffic = make_traffic(frames_per_run)
    at = rates[0]
    print(f"  throughput/CPU at {at:.0f} frames/s, {frames_per_run} frames per run", flush=True)
    runs: dict[str, Run] = {}
    # the three CPU comparisons, interleaved twice; keep each variant's lower CPU figure
    for _ in range(2):
        for v in (FeedOnly(), Blf(), McapRecorder(), McapPlugin(), McapFormat1()):
            r = drain(v, traffic, at)
            old = runs.get(v.name)
            if old is None or r.main_cpu_s + r.writer_cpu_s < old.main_cpu_s + old.writer_cpu_s:
                runs[v.name] = r
    feed = runs["feed_only"]

    def net_us(r: Run) -> float:
        return (r.main_cpu_s - feed.main_cpu_s + r.writer_cpu_s) / r.frames

    per_variant = {}
    for name, r in runs.items():
        per_variant[name] = {
            "frames": r.frames,
            "rate_frames_s": round(r.rate),
            "lossless": r.lossless,
            "dropped": r.dropped,
            "frames_in_file": r.frames_in_file,
            "cpu_us_per_frame_gross": _us((r.main_cpu_s + r.writer_cpu_s) / r.frames),
            "cpu_us_per_frame_net_of_feed": _us(net_us(r)) if name != "feed_only" else 0.0,
            "producer_cpu_us_per_frame_net": _us((r.main_cpu_s - feed.main_cpu_s) / r.frames),
            "writer_process_cpu_us_per_frame": _us(r.writer_cpu_s / r.frames),
            "bytes_per_frame_on_disk": round(r.file_bytes / r.frames, 2) if r.file_bytes else None,
        }
    blf_net = net_us(runs["blf"])
    rec_net = net_us(runs["mcap_recorder"])
    # sustained lossless rate: step up until frames are lost or the feed cannot keep up
    steps = []
    best = 0.0
    for rate in [*rates, None]:
        n = frames_per_run if rate is None else min(frames_per_run * 2, int(rate * 2.5))
        r = drain(McapRecorder(), make_traffic(n), rate)
        steps.append(
            {
                "target_frames_s": rate,
                "achieved_frames_s": round(r.rate),
                "frames": n,
                "lossless": r.lossless,
                "dropped": r.dropped,
            }
        )
        print(
            f"  recorder at {rate or 'max'}: {r.rate:.0f} frames/s, dropped {r.dropped}", flush=True
        )
        if r.lossless:
            best = max(best, r.rate if rate is None else min(r.rate, rate))
        if not r.lossless or (rate is not None and r.rate < 0.95 * rate):
            break
    return {
        "cpu_at_frames_s": at,
        "variants": per_variant,
        "cpu_ratio_recorder_to_blf": round(rec_net / blf_net, 3),
        "cpu_ratio_plugin_to_blf": round(net_us(runs["mcap_plugin"]) / blf_net, 3),
        "rate_steps": steps,
        "sustained_lossless_frames_s": round(best),
    }


# ------------------------------------------------------------------------------------------
# Part 2: loop lateness with the recorder off / on
# ------------------------------------------------------------------------------------------


class RecordingLoadSut(CanLoadSut):
    """bench.loop's load, recording every rx/tx frame and one control tick per loop tick."""

    recorder: Recorder

    def _receive(self, bus: can.BusABC) -> None:
        record = self.recorder.record_frame
        received = 0
        while not self._stop.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is None:
                self.recorder.flush()
                continue
            record(msg, Direction.RX, "can0")
            received += 1
            rx_ns = time.monotonic_ns()
            arb = msg.arbitration_id  # the same decoding as CanLoadSut._receive
            if arb in (ENCODER_ID, PLC_ID):
                values: tuple[int, ...] = struct.unpack_from("<ii", msg.data)
            elif arb in (LOADCELL_ID, VALVE_STATUS_ID):
                values = struct.unpack_from("<HHHH", msg.data)
            else:
                values = (msg.data[0],)
            with self._lock:
                self._slots[arb] = (rx_ns, values)
        self.recorder.flush()
        self._received = received

    def _write(self, tick: Tick) -> None:
        data = struct.pack("<BBh", 1, 0, round(self._command_ma * 1000))
        msg = can.Message(arbitration_id=VALVE_COMMAND_ID, data=data, is_extended_id=False)
        self._gateway.send(msg)
        self.recorder.record_frame(msg, Direction.TX, "can0")
        self.recorder.record(
            CONTROL_TOPIC,
            {
                "time_s": tick.wake_ns / 1e9,
                "tick": tick.index,
                "state": "AUTO",
                "trip_code": 0,
                "setpoint_t_h": 2000.0,
                "measured_t_h": 1990.0,
                "predicted_t_h": 2001.0,
                "predicted_delayed_t_h": 1995.0,
                "command_ma": self._command_ma,
                "enable": True,
                "angle_deg": 12.0,
                "speed_deg_s": 0.3,
                "lateness_ns": tick.wake_ns - tick.deadline_ns,
                "compute_ns": 0,
                "alarms": 0,
            },
            tick.wake_ns,
        )


def _recorder_builder(recorder: Recorder) -> Callable[[BenchParams], SystemUnderTest]:
    def build(params: BenchParams) -> SystemUnderTest:
        sut = RecordingLoadSut(params)
        sut.recorder = recorder
        return sut

    return build


def _plain_builder(params: BenchParams) -> SystemUnderTest:
    return CanLoadSut(params)


def lateness(seconds_per_config: float) -> dict[str, Any]:
    """Part 2 (see module doc)."""
    TMP.mkdir(parents=True, exist_ok=True)
    period_ns = period_ns_from_rate(RATE_HZ)
    recorders = {
        "process": Recorder(RecordingSettings(directory=TMP / "lat-process", host="lat")),
        "thread": Recorder(
            RecordingSettings(directory=TMP / "lat-thread", host="lat", writer="thread")
        ),
    }
    for r in recorders.values():
        r.register(CONTROL_TOPIC, CONTROL_TICK_SCHEMA)
        r.start()
    plain = _plain_builder
    with_process = _recorder_builder(recorders["process"])
    with_thread = _recorder_builder(recorders["thread"])
    fix = FIX_SWITCH_INTERVAL_S
    configs: list[tuple[Config, Callable[[BenchParams], SystemUnderTest]]] = [
        (Config("recorder_off_switch_5ms", "sut"), plain),
        (Config("recorder_on_switch_5ms", "sut"), with_process),
        (Config("recorder_thread_writer_switch_5ms", "sut"), with_thread),
        (Config("recorder_off_switch_0.5ms", "sut", switch_interval_s=fix), plain),
        (Config("recorder_on_switch_0.5ms", "sut", switch_interval_s=fix), with_process),
    ]
    segment_s = 1.0
    rounds = max(1, round(seconds_per_config / segment_s))
    ticks = round(segment_s * RATE_HZ)
    grid = Grid(time.monotonic_ns(), period_ns)
    common = apply_realtime(RealtimeOptions(timer_slack_ns=1))
    witnesses = start_witnesses(grid, TMP)
    t0 = time.monotonic()
    try:
        for k in range(rounds):
            order = configs[k % len(configs) :] + configs[: k % len(configs)]
            for cfg, builder in order:
                run_segment(cfg, builder, grid, ticks)
            print(f"  lateness round {k + 1}/{rounds} ({time.monotonic() - t0:.0f} s)", flush=True)
    finally:
        witness = stop_witnesses(witnesses)
        common.restore()
        rec_stats = {name: r.stop() for name, r in recorders.items()}

    def summary(cfg: Config) -> dict[str, Any]:
        all_ticks = _hist([late for _, late in cfg.samples])
        clean = _hist([late for k, late in cfg.samples if witness.get(k, STALL_NS + 1) <= STALL_NS])
        return {
            "ticks": len(cfg.samples),
            "stall_ticks_excluded": all_ticks.count - clean.count,
            "p50_ms": (all_ticks.percentile(50) or 0) / 1e6,
            "p99_ms": (all_ticks.percentile(99) or 0) / 1e6,
            "p99_stall_free_ms": (clean.percentile(99) or 0) / 1e6,
            "p999_stall_free_ms": (clean.percentile(99.9) or 0) / 1e6,
            "max_stall_free_ms": (clean.percentile(100) or 0) / 1e6,
            "frames_received_per_s": sum(cfg.extras.get("frames_ours_received_per_s", [0]))
            / max(len(cfg.extras.get("frames_ours_received_per_s", [1])), 1),
        }

    results = {cfg.name: summary(cfg) for cfg, _ in configs}

    def ratio(on: str, off: str, key: str) -> float | None:
        a, b = results[on][key], results[off][key]
        return round(a / b, 3) if b else None

    ratios = {}
    for label, on, off in (
        ("switch_5ms", "recorder_on_switch_5ms", "recorder_off_switch_5ms"),
        ("switch_0.5ms", "recorder_on_switch_0.5ms", "recorder_off_switch_0.5ms"),
        (
            "thread_writer_switch_5ms",
            "recorder_thread_writer_switch_5ms",
            "recorder_off_switch_5ms",
        ),
    ):
        ratios[label] = {
            "p99_ratio_stall_free": ratio(on, off, "p99_stall_free_ms"),
            "p99_ratio_all_ticks": ratio(on, off, "p99_ms"),
            "p99_increase_stall_free_ms": round(
                results[on]["p99_stall_free_ms"] - results[off]["p99_stall_free_ms"], 4
            ),
        }
    return {
        "frame_feed_per_s": FULL_BUS_FRAMES_S,
        "rate_hz": RATE_HZ,
        "seconds_per_config": seconds_per_config,
        "configs": results,
        "recorder_on_vs_off": ratios,
        "recorders": {
            name: {
                "frames": s.frames,
                "messages": s.messages,
                "dropped": s.dropped,
                "write_errors": s.write_errors,
            }
            for name, s in rec_stats.items()
        },
        "stall_rule": f"stall-free drops ticks on which a witness was > {STALL_NS / 1e6:g} ms late",
    }


# ------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> None:
    """Run both parts, write logs/bench/recording.json, print the headline figures."""
    parser = argparse.ArgumentParser(description="Recorder benchmark")
    parser.add_argument("--frames", type=int, default=200_000, help="frames per CPU run")
    parser.add_argument("--seconds", type=float, default=16.0, help="lateness s per config")
    parser.add_argument("--quick", action="store_true", help="small run (smoke test)")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    frames, seconds = (30_000, 3.0) if args.quick else (args.frames, args.seconds)
    shutil.rmtree(TMP, ignore_errors=True)
    TMP.mkdir(parents=True)
    try:
        t0 = time.monotonic()
        part1 = throughput(frames, RATES)
        part2 = lateness(seconds)
    finally:
        shutil.rmtree(TMP, ignore_errors=True)
    rec = part1["variants"]["mcap_recorder"]
    lat = part2["recorder_on_vs_off"]
    # the gateway runs with the switch-interval fix; 5 ms is reported too
    lat_ratio = lat["switch_0.5ms"]["p99_ratio_stall_free"]
    rec_bytes = float(rec["bytes_per_frame_on_disk"])
    blf_bytes = float(part1["variants"]["blf"]["bytes_per_frame_on_disk"])
    report = {
        "benchmark": "recording",
        "baseline": "python-can BLFWriter as a Listener, same feed, same run",
        "targets": {
            "lossless_frames_s": {
                "target": TARGET_FRAMES_S,
                "measured": part1["sustained_lossless_frames_s"],
                "met": part1["sustained_lossless_frames_s"] >= TARGET_FRAMES_S,
            },
            "cpu_per_frame_ratio_to_blf": {
                "target": TARGET_CPU_RATIO,
                "measured": part1["cpu_ratio_recorder_to_blf"],
                "recorder_us": rec["cpu_us_per_frame_net_of_feed"],
                "blf_us": part1["variants"]["blf"]["cpu_us_per_frame_net_of_feed"],
                "met": part1["cpu_ratio_recorder_to_blf"] <= TARGET_CPU_RATIO,
            },
            "bytes_per_frame_ratio_to_blf": {
                "target": TARGET_BYTES_RATIO,
                "measured": round(rec_bytes / blf_bytes, 3),
                "recorder_bytes_per_frame": rec_bytes,
                "blf_bytes_per_frame": blf_bytes,
                "before_batching_bytes_per_frame": part1["variants"]["mcap_format1"][
                    "bytes_per_frame_on_disk"
                ],
                "met": rec_bytes <= TARGET_BYTES_RATIO * blf_bytes,
            },
            "loop_p99_lateness_ratio_on_off": {
                "target": TARGET_LATENESS_RATIO,
                "measured_stall_free_switch_0.5ms": lat_ratio,
                "measured_stall_free_switch_5ms": lat["switch_5ms"]["p99_ratio_stall_free"],
                "met": lat_ratio is not None and lat_ratio <= TARGET_LATENESS_RATIO,
            },
        },
        "bytes_per_frame_on_disk": {
            "mcap_recorder": rec["bytes_per_frame_on_disk"],
            "mcap_plugin": part1["variants"]["mcap_plugin"]["bytes_per_frame_on_disk"],
            "mcap_format1_before_batching": part1["variants"]["mcap_format1"][
                "bytes_per_frame_on_disk"
            ],
            "blf": part1["variants"]["blf"]["bytes_per_frame_on_disk"],
        },
        "throughput_and_cpu": part1,
        "loop_lateness": part2,
        "machine": {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "python_can": can.__version__,
        },
        "wall_s": round(time.monotonic() - t0, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    for name, t in report["targets"].items():  # type: ignore[attr-defined]
        print(f"{name}: {json.dumps(t)}")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
