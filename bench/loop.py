"""Loop timing benchmark -> logs/bench/loop.json.

Measures the wake-up lateness (ns) and compute time (ns) per tick of the 50 Hz loop, against a
same-run baseline, and what CPython's GIL switch interval costs.

* Baseline (the machine's limit): a bare absolute-deadline sleep loop at 50 Hz, nothing else
  running, sleeping as :class:`gateway.loop.MonotonicClock` does by default (``time.sleep``).
* Sleep-method A/B: one bare loop alternating ``time.sleep`` and ctypes
  ``clock_nanosleep(TIMER_ABSTIME)`` tick by tick, to tell which wakes more precisely.
* System under test: the full gateway (:class:`GatewaySut`) run by :class:`gateway.loop.Loop`
  at 50 Hz, its receive thread fed on a python-can virtual bus at the 1 Mbit/s full-bus rate
  (~7,400 frames/s: our devices at their own rates, the rest foreign traffic) by another
  thread. Optionally a third, CPU-bound Python thread (``+hog``) stands for any
  GIL-heavy work. Each scenario runs with CPython's default switch interval (5 ms) and with the
  fix (``sys.setswitchinterval(0.0005)`` for the loop, :mod:`gateway.realtime`).

All configurations run in short segments, interleaved round-robin, so that machine noise
hits them alike. On a virtual machine the host freezes the whole guest now and then (tens to
hundreds of ms), or one of its virtual CPUs; to tell those stalls from the loop's own lateness,
*witnesses* (the same bare loop in other processes, one pinned to each CPU, on the same 50 Hz
grid 0.25 ms later) run for the whole benchmark. Each configuration is reported on all ticks,
against the witnesses on the very same ticks, and "stall-free": ticks on which a witness was
more than 0.5 ms late are dropped (a stall that makes the loop more than 0.75 ms late makes
the witnesses more than 0.5 ms late).
The system under test is pluggable: ``--sut module:function`` names a :data:`SutBuilder`.

* Face on vs face off (``report["face"]``, target p99 <= 1.1x): the same gateway, its feeder
  also forwarding our frames and the gateway's own over loopback UDP in both, with the
  plant-floor face and an OPC UA client reading every variable at 10 Hz in a helper process
  (:mod:`bench._face_helper`) that runs during the face-on segments and is SIGSTOP'd otherwise.
  ``--no-face`` skips it.

Verdicts come from interleaved pairs, not from one pooled p99: the rounds are split into
``--pairs`` blocks of consecutive rounds, a block of configuration A and the same block of B
form a pair, and each target is met when the *median* of the per-pair ratios of stall-free
p99s is within it (with at least 5 pairs and 400 stall-free ticks a block, else no verdict).
The report gives the pair ratios, median, min, max and interquartile range; the ratios over
all ticks at once are kept as ``pooled_*``.

* As deployed (``--deployed``, ``report["deployed"]``): four more configurations, interleaved
  with the others. The bare loop and the gateway run with ``config/production.yaml``'s
  ``loop`` realtime options (SCHED_FIFO, CPU affinity, mlockall, switch interval), applied
  with :func:`gateway.realtime.apply_realtime` in the loop's thread before the gateway starts
  its receive thread, as ``reclaimer-gateway run`` does. The feeder, standing for the bus,
  drops them: SCHED_OTHER, on the CPUs the gateway unit's ``CPUAffinity=`` gives the
  gateway's process (in the benchmark it is a thread of that process). The face pair runs a
  second face helper placed as ``config/systemd/reclaimer-gateway-face.service`` places it
  (``CPUAffinity=``, ``Nice=``, ``CPUSchedulingPolicy=``, checked on every thread from
  ``/proc``). Their ticks are judged by SCHED_FIFO 99 witnesses (a SCHED_OTHER witness on the
  loop's CPU would be made late by the gateway's own SCHED_FIFO threads). Targets: deployed
  gateway / deployed bare loop and deployed face on / off; the gateway against the plain bare
  loop is given for comparison. An option not applied (no CAP_SYS_NICE, a missing CPU...), a
  feeder still realtime, a face helper not placed or a witness not SCHED_FIFO: ``claimable``
  false, the reason, no verdict. ``report["paired_summary"]`` puts the plain and the deployed
  medians side by side.

Run: ``python -m bench.loop [--seconds 50] [--segment 1] [--pairs 5] [--deployed]`` (about
10 min, 15 with ``--deployed``; 50 rounds, 5 pairs of 10 rounds = 500 ticks a block).
"""

from __future__ import annotations

import argparse
import configparser
import contextlib
import importlib
import itertools
import json
import logging
import os
import platform
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import can

from gateway.config import GatewayConfig, load_config
from gateway.errors import ConfigError
from gateway.loop import (
    NS_PER_S,
    LatencyHistogram,
    Loop,
    LoopStatistics,
    MonotonicClock,
    SleepMethod,
    Tick,
    TickCallbacks,
    TickHandler,
    TickStats,
    period_ns_from_rate,
)
from gateway.realtime import (
    RealtimeOptions,
    RealtimeReport,
    apply_realtime,
    options_from_config,
    realtime,
)

OUT = Path("logs/bench/loop.json")
ROOT = Path(__file__).resolve().parents[1]
PRODUCTION_CONFIG = ROOT / "config" / "production.yaml"
FACE_UNIT = ROOT / "config" / "systemd" / "reclaimer-gateway-face.service"
GATEWAY_UNIT = ROOT / "config" / "systemd" / "reclaimer-gateway.service"
WITNESS_FIFO_PRIORITY = 99  # --deployed: above the gateway's SCHED_FIFO threads
RATE_HZ = 50.0
FULL_BUS_FRAMES_S = 7_400.0  # 8-byte standard frames at 1 Mbit/s, worst-case bit stuffing
FIX_SWITCH_INTERVAL_S = GatewayConfig().loop.switch_interval_s or 0.0005  # the shipped fix
TARGET_P99_RATIO = 2.0
TARGET_FACE_P99_RATIO = 1.1  # gateway loop p99 with the face + a 10 Hz client vs face off
FACE_FRAME = struct.Struct("<IB8s")  # bench._face_helper.FRAME
WITNESS_OFFSET_NS = 250_000  # the witnesses wake 0.25 ms after each loop deadline
STALL_NS = 500_000  # a witness later than this marks a machine (or virtual CPU) stall
DEFAULT_SECONDS = 50.0  # per configuration: 50 rounds of 1 s
DEFAULT_PAIRS = 5
MIN_PAIRS = 5  # fewer interleaved pairs than this: no verdict
MIN_BLOCK_TICKS = 400
"""Stall-free ticks each block of a pair must hold for its p99 to mean something: the
nearest-rank p99 of 400 ticks is the 5th-largest value, not the maximum (one odd tick). The
default run (50 rounds of 1 s in 5 pairs: 10 rounds, 500 ticks a block) leaves room for the
ticks the stall rule drops."""

# Our COB-IDs (config/reclaimer.dbc with the default node ids) and some foreign traffic.
ENCODER_ID, LOADCELL_ID, VALVE_STATUS_ID, PLC_ID = 0x190, 0x1A0, 0x1B0, 0x1C0
HEARTBEAT_IDS = (0x710, 0x720, 0x730, 0x740)
VALVE_COMMAND_ID = 0x230
FOREIGN_IDS = tuple(range(0x300, 0x340))


# ------------------------------------------------------------------------------------------
# The pluggable system under test
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchParams:
    """What a system under test is asked to do: loop period (ns), frame feed rate (frames/s),
    whether to add a CPU-bound Python thread, and a UDP port on 127.0.0.1 to forward our
    frames to (the face benchmark: the kernel's fan-out to a second CAN socket)."""

    period_ns: int
    frame_rate_hz: float
    cpu_hog: bool
    forward_port: int | None = None
    feeder_cpus: tuple[int, ...] | None = None
    """Deployed mode: the gateway's realtime options are applied before ``start()``, so that
    its threads inherit them as in the daemon; the feeder stands for the bus, not for the
    gateway's loop, and drops them (:func:`shed_realtime`: SCHED_OTHER on these CPUs, those of
    the gateway's process: :attr:`Deployment.feeder_cpus`)."""


def shed_realtime(cpus: tuple[int, ...] | None) -> float:
    """In the calling thread, undo an inherited SCHED_FIFO and CPU pinning: SCHED_OTHER on
    ``cpus``; None does nothing. Returns 1.0 when done (or nothing to do), 0.0 if refused."""
    if cpus is None:
        return 1.0
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, cpus)
    except OSError:
        return 0.0
    return 1.0


class SystemUnderTest(Protocol):
    """Something the loop drives: ``start()`` launches its background threads and returns the
    tick callbacks; ``stop()`` ends them, closes its buses and returns counters (per second
    rates in frames/s)."""

    def start(self) -> TickHandler: ...

    def stop(self) -> dict[str, float]: ...


SutBuilder = Callable[[BenchParams], SystemUnderTest]


def _cpu_hog(stop: threading.Event, counter: list[int]) -> None:
    """Pure-Python arithmetic that only gives up the GIL when the interpreter forces it."""
    n = 0
    while not stop.is_set():
        x = 0
        for i in range(2_000):
            x += i * i
        n += 1
    counter[0] = n


@dataclass
class CanLoadSut:
    """A gateway-shaped load: CAN feeder thread, receive thread into latest-value slots, and a
    loop that snapshots the slots, computes a command and sends one frame per tick."""

    params: BenchParams
    _stop: threading.Event = field(default_factory=threading.Event)
    _threads: list[threading.Thread] = field(default_factory=list)
    _buses: list[can.BusABC] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _slots: dict[int, tuple[int, tuple[int, ...]]] = field(default_factory=dict)
    _sent: int = 0
    _received: int = 0
    _hog: list[int] = field(default_factory=lambda: [0])
    _t0_ns: int = 0
    _command_ma: float = 0.0
    _integral_ma: float = 0.0
    _foreign_fraction: float = 0.0
    _shed: float = 1.0
    _snapshot: dict[int, tuple[int, tuple[int, ...]]] = field(default_factory=dict)

    def start(self) -> TickHandler:
        channel = f"bench-loop-{uuid.uuid4().hex}"
        ours = (ENCODER_ID, LOADCELL_ID, VALVE_STATUS_ID, PLC_ID, *HEARTBEAT_IDS)
        filters: list[can.typechecking.CanFilter] = [
            {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ours
        ]
        feeder = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self._buses.append(feeder)
        gateway = can.Bus(
            interface="virtual", channel=channel, ignore_config=True, can_filters=filters
        )
        self._buses.append(gateway)
        self._gateway = gateway
        self._t0_ns = time.monotonic_ns()
        self._threads = [
            threading.Thread(target=self._feed, args=(feeder,), name="bench-feeder", daemon=True),
            threading.Thread(target=self._receive, args=(gateway,), name="bench-rx", daemon=True),
        ]
        if self.params.cpu_hog:
            self._threads.append(
                threading.Thread(target=_cpu_hog, args=(self._stop, self._hog), daemon=True)
            )
        for t in self._threads:
            t.start()
        return TickCallbacks(read=self._read, update=self._update, write=self._write)

    def _feed(self, bus: can.BusABC) -> None:
        """Send at ``frame_rate_hz`` on an absolute schedule, ~1 ms bursts, no catch-up storm."""
        self._shed = shed_realtime(self.params.feeder_cpus)
        rate = self.params.frame_rate_hz
        schedule = [ENCODER_ID] * 6 + [LOADCELL_ID, VALVE_STATUS_ID, PLC_ID] + list(HEARTBEAT_IDS)
        schedule += list(FOREIGN_IDS[:8])
        self._foreign_fraction = sum(a in FOREIGN_IDS for a in schedule) / len(schedule)
        payload = bytes(range(8))
        t0 = time.monotonic_ns()
        sent = 0
        while not self._stop.is_set():
            due = int((time.monotonic_ns() - t0) * rate / NS_PER_S)
            burst = min(due - sent, 64)
            for _ in range(burst):
                arb = schedule[sent % len(schedule)]
                bus.send(can.Message(arbitration_id=arb, data=payload, is_extended_id=False))
                sent += 1
            if due - sent > 4 * 64:
                sent = due - 64  # fell far behind: drop the backlog rather than burst
            time.sleep(0.001)
        self._sent = sent

    def _receive(self, bus: can.BusABC) -> None:
        """Decode every frame of ours into its latest-value slot, stamped with receive time."""
        received = 0
        while not self._stop.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is None:
                continue
            received += 1
            rx_ns = time.monotonic_ns()
            arb = msg.arbitration_id
            if arb in (ENCODER_ID, PLC_ID):
                values: tuple[int, ...] = struct.unpack_from("<ii", msg.data)
            elif arb in (LOADCELL_ID, VALVE_STATUS_ID):
                values = struct.unpack_from("<HHHH", msg.data)
            else:
                values = (msg.data[0],)
            with self._lock:
                self._slots[arb] = (rx_ns, values)
        self._received = received

    def _read(self, tick: Tick) -> None:
        with self._lock:
            self._snapshot = dict(self._slots)

    def _update(self, tick: Tick) -> None:
        """A PI step on the load-cell rate, zero current when an input is stale (> 100 ms)."""
        snapshot = self._snapshot
        lc = snapshot.get(LOADCELL_ID)
        enc = snapshot.get(ENCODER_ID)
        if (
            lc is None
            or enc is None
            or any(tick.wake_ns - rx_ns > 100_000_000 for rx_ns, _ in (lc, enc))
        ):
            self._integral_ma = 0.0
            self._command_ma = 0.0
            return
        error_t_h = 2000.0 - lc[1][0] * 0.01
        dt_s = tick.dt_ns / NS_PER_S
        self._integral_ma = max(-20.0, min(20.0, self._integral_ma + 1e-4 * error_t_h * dt_s))
        self._command_ma = max(0.0, min(20.0, 5e-4 * error_t_h + self._integral_ma))

    def _write(self, tick: Tick) -> None:
        data = struct.pack("<BBh", 1, 0, round(self._command_ma * 1000))  # 0.001 mA
        msg = can.Message(arbitration_id=VALVE_COMMAND_ID, data=data, is_extended_id=False)
        self._gateway.send(msg)

    def stop(self) -> dict[str, float]:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        rx_queue = getattr(self._gateway, "queue", None)  # the virtual bus's receive queue
        backlog = float(rx_queue.qsize()) if rx_queue is not None else float("nan")
        for bus in self._buses:
            bus.shutdown()
        self._buses.clear()
        elapsed_s = max(time.monotonic_ns() - self._t0_ns, 1) / NS_PER_S
        return {
            "frames_sent_per_s": self._sent / elapsed_s,
            "frames_ours_received_per_s": self._received / elapsed_s,
            "rx_backlog_frames_at_stop": backlog,
            "frames_foreign_fraction": self._foreign_fraction,
            "hog_iterations_per_s": self._hog[0] / elapsed_s,
            "feeder_outside_gateway_realtime": self._shed,
        }


def build_can_load(params: BenchParams) -> SystemUnderTest:
    """A gateway-shaped stand-in (``--sut bench.loop:build_can_load``): :class:`CanLoadSut`."""
    return CanLoadSut(params)


@dataclass
class GatewaySut:
    """The full gateway (:class:`gateway.daemon.Gateway`: receive thread and cantools codecs,
    safety, Smith predictor, one command per tick, status and heartbeat frames), fed on a
    virtual bus with every device's real frames at their own rates plus foreign traffic up to
    the full-bus frame rate; the PLC requests STOP then AUTO so the controller runs."""

    params: BenchParams
    _stop: threading.Event = field(default_factory=threading.Event)
    _threads: list[threading.Thread] = field(default_factory=list)
    _buses: list[can.BusABC] = field(default_factory=list)
    _sent: int = 0
    _hog: list[int] = field(default_factory=lambda: [0])
    _t0_ns: int = 0
    _shed: float = 1.0

    def start(self) -> TickHandler:
        from drivers.codecs import build_codecs
        from gateway.daemon import Gateway
        from gateway.sim.composed import load_sim_config

        cfg = load_sim_config()
        self.codecs = build_codecs(cfg)
        # The feed is synthetic and a stalled VM makes it late: trips here are not news.
        logging.getLogger("gateway").setLevel(logging.ERROR)
        channel = f"bench-gw-{uuid.uuid4().hex}"
        feeder = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self._buses.append(feeder)
        bus = can.Bus(
            interface="virtual",
            channel=channel,
            ignore_config=True,
            can_filters=self.codecs.filters(),
        )
        self._buses.append(bus)
        self.gateway = Gateway(cfg, bus, codecs=self.codecs)
        self.gateway.start_receiver()
        self._t0_ns = time.monotonic_ns()
        self._threads = [
            threading.Thread(target=self._feed, args=(feeder,), name="bench-feeder", daemon=True)
        ]
        if self.params.cpu_hog:
            self._threads.append(
                threading.Thread(target=_cpu_hog, args=(self._stop, self._hog), daemon=True)
            )
        for t in self._threads:
            t.start()
        gw = self.gateway
        return TickCallbacks(read=gw.read, update=gw.update, write=gw.write)

    def _device_frames(self, t_s: float, k: int) -> list[can.Message]:
        """The frames our devices send in millisecond ``k`` (their real rates)."""
        from drivers.encoder import EncoderReading
        from drivers.heartbeat import Heartbeat, NmtState
        from drivers.loadcell import LoadCellReading
        from drivers.plc import PlcCommand, PlcMode
        from drivers.valve import ValveStatus

        c = self.codecs
        out: list[can.Message] = []
        if k % 10 == 0:
            angle = 10.0 + 0.3 * t_s
            out.append(c.encoder.encode(EncoderReading(t_s, angle, 0.3)))
        if k % 50 == 0:
            out.append(c.loadcell.encode(LoadCellReading(t_s, 1950.0, 120.0)))
        if k % 20 == 0:
            status = ValveStatus(t_s, True, True, False, self.gateway.last_sent.current_ma)
            out.append(c.valve_status.encode(status))
        if k % 100 == 0:
            mode = PlcMode.STOP if t_s < 0.5 else PlcMode.AUTO
            counter = (k // 100) % 16  # the E2E alive counter, +1 per frame
            out.append(c.plc_command.encode(PlcCommand(t_s, mode, 2000.0, counter=counter)))
        if k % 200 == 0:
            for name in ("encoder", "loadcell", "valve", "plc"):
                hb = c.heartbeat[name]
                out.append(hb.encode(Heartbeat(t_s, hb.node_id, NmtState.OPERATIONAL)))
        return out

    def _forward(self, sock: socket.socket | None, msgs: Sequence[can.Message]) -> None:
        if sock is None:
            return
        for msg in msgs:
            data = bytes(msg.data)
            # nobody listening (yet) is fine: as a CAN socket nobody reads
            with contextlib.suppress(OSError):
                sock.send(FACE_FRAME.pack(msg.arbitration_id, len(data), data))

    def _feed(self, bus: can.BusABC) -> None:
        """Every millisecond: the device frames due, then foreign frames up to the full rate.
        With ``forward_port``, our frames and the gateway's own also go to that UDP port."""
        self._shed = shed_realtime(self.params.feeder_cpus)
        sock: socket.socket | None = None
        if self.params.forward_port is not None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.connect(("127.0.0.1", self.params.forward_port))
        per_ms = self.params.frame_rate_hz / 1000.0
        payload = bytes(range(8))
        t0 = time.monotonic_ns()
        k = sent = foreign = 0
        while not self._stop.is_set():
            now_ms = (time.monotonic_ns() - t0) // 1_000_000
            if now_ms > k + 100:
                k = now_ms - 1  # fell far behind: drop the backlog rather than burst
            while k <= now_ms:
                frames = self._device_frames(k / 1000.0, k)
                total_due = int((k + 1) * per_ms)
                n_foreign = max(0, total_due - sent - len(frames))
                for msg in frames:
                    bus.send(msg)
                self._forward(sock, frames)
                for _ in range(n_foreign):
                    arb = FOREIGN_IDS[foreign % len(FOREIGN_IDS)]
                    bus.send(can.Message(arbitration_id=arb, data=payload, is_extended_id=False))
                    foreign += 1
                sent += len(frames) + n_foreign
                k += 1
            if sock is not None:  # the gateway's own frames (status, diagnostics, commands)
                own: list[can.Message] = []
                while (m := bus.recv(timeout=0.0)) is not None:
                    own.append(m)
                self._forward(sock, own)
            time.sleep(0.001)
        self._sent = sent
        if sock is not None:
            sock.close()

    def stop(self) -> dict[str, float]:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self.gateway.stop_receiver()
        health = self.gateway.receiver.snapshot().health
        for bus in self._buses:
            bus.shutdown()
        self._buses.clear()
        elapsed_s = max(time.monotonic_ns() - self._t0_ns, 1) / NS_PER_S
        return {
            "frames_sent_per_s": self._sent / elapsed_s,
            "frames_ours_received_per_s": health.frames / elapsed_s,
            "gateway_state": float(self.gateway.safety.state),
            "hog_iterations_per_s": self._hog[0] / elapsed_s,
            "feeder_outside_gateway_realtime": self._shed,
        }


def build_gateway(params: BenchParams) -> SystemUnderTest:
    """The default :data:`SutBuilder`: the full gateway, :class:`GatewaySut`."""
    return GatewaySut(params)


# ------------------------------------------------------------------------------------------
# Measurement
# ------------------------------------------------------------------------------------------


@dataclass
class Config:
    """One measured configuration; its samples accumulate over its segments.

    ``samples`` holds ``(grid index, lateness ns)`` per executed tick (a few hundred per
    configuration: the benchmark's own bookkeeping, not the loop's); ``segment_starts[r]`` is
    the index in ``samples`` where the segment of round ``r`` begins.
    """

    name: str
    kind: str  # "baseline", "sleep_ab" or "sut"
    sleep_method: SleepMethod = "sleep"
    switch_interval_s: float | None = None
    cpu_hog: bool = False
    face: bool | None = None  # None: not a face comparison; else the face helper runs or not
    deployed: bool = False  # the production config's realtime options, the face as its unit
    stats: LoopStatistics = field(default_factory=LoopStatistics)
    samples: list[tuple[int, int]] = field(default_factory=list)
    segment_starts: list[int] = field(default_factory=list)
    extras: dict[str, list[float]] = field(default_factory=dict)
    ab_samples: dict[str, list[tuple[int, int]]] = field(default_factory=dict)
    wall_ns: int = 0
    realtime_applied: dict[str, int] = field(default_factory=dict)  # option -> segments
    realtime_failed: dict[str, str] = field(default_factory=dict)  # option -> last reason

    def note_realtime(self, report: RealtimeReport) -> None:
        """Count what one segment's :func:`apply_realtime` applied and keep why one failed."""
        for r in report.results:
            if r.applied:
                self.realtime_applied[r.name] = self.realtime_applied.get(r.name, 0) + 1
            else:
                self.realtime_failed[r.name] = r.message


@dataclass(frozen=True)
class Grid:
    """The common 50 Hz deadline grid: deadline k is ``origin_ns + k * period_ns`` (ns)."""

    origin_ns: int
    period_ns: int

    def next_start(self, now_ns: int) -> int:
        """First grid deadline at least one period after ``now_ns`` (ns)."""
        k = -(-(now_ns + self.period_ns - self.origin_ns) // self.period_ns)
        return self.origin_ns + k * self.period_ns

    def index(self, deadline_ns: int) -> int:
        """Grid index of a deadline (ns)."""
        return (deadline_ns - self.origin_ns) // self.period_ns


def bare_loop(clock: MonotonicClock, start_ns: int, period_ns: int, ticks: int) -> list[int]:
    """The baseline: sleep to absolute deadlines, no work; return each lateness (ns)."""
    lateness = []
    for k in range(ticks):
        deadline = start_ns + k * period_ns
        clock.sleep_until_ns(deadline)
        lateness.append(clock.now_ns() - deadline)
    return lateness


# ------------------------------------------------------------------------------------------
# Deployed: the production config's realtime options, the face placed as its unit places it
# ------------------------------------------------------------------------------------------

_POLICY_NAMES = {
    os.SCHED_OTHER: "other",
    os.SCHED_BATCH: "batch",
    os.SCHED_IDLE: "idle",
    os.SCHED_FIFO: "fifo",
    os.SCHED_RR: "rr",
}


def parse_cpu_list(text: str) -> tuple[int, ...]:
    """A systemd ``CPUAffinity=`` value (CPU numbers and ``a-b`` ranges, separated by spaces
    or commas) -> sorted CPU numbers. Raises ValueError on anything else."""
    cpus: set[int] = set()
    for item in (t for t in re.split(r"[\s,]+", text.strip()) if t):
        lo, sep, hi = item.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"CPUAffinity: not a CPU or range: {item!r}")
        first, last = int(lo), int(hi) if sep else int(lo)
        if last < first:
            raise ValueError(f"CPUAffinity: empty range {item!r}")
        cpus.update(range(first, last + 1))
    if not cpus:
        raise ValueError("CPUAffinity: no CPU")
    return tuple(sorted(cpus))


@dataclass(frozen=True)
class Placement:
    """Where and how a process runs: CPUs (None: any), nice value, CPU scheduling policy
    (``other``, ``batch``, ``idle``), as a systemd unit's ``CPUAffinity=``, ``Nice=`` and
    ``CPUSchedulingPolicy=`` give them."""

    cpus: tuple[int, ...] | None
    nice: int
    policy: str

    def helper_args(self) -> list[str]:
        """The :mod:`bench._face_helper` arguments that place it so."""
        cpus = [] if self.cpus is None else ["--cpus", ",".join(map(str, self.cpus))]
        return [*cpus, "--nice", str(self.nice), "--policy", self.policy]

    def as_dict(self) -> dict[str, object]:
        """JSON-ready."""
        cpus = None if self.cpus is None else list(self.cpus)
        return {"cpus": cpus, "nice": self.nice, "policy": self.policy}


def unit_placement(path: Path) -> Placement:
    """The placement a systemd service unit gives its process (``[Service]`` section)."""
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]  # systemd keys: case
    unit.read_string(path.read_text(encoding="utf-8"))
    svc = unit["Service"]
    cpus = svc.get("CPUAffinity")
    return Placement(
        cpus=None if cpus is None else parse_cpu_list(cpus),
        nice=int(svc.get("Nice", "0")),
        policy=svc.get("CPUSchedulingPolicy", "other"),
    )


def observe_placement(pid: int) -> dict[str, object]:
    """How the OS runs every thread of process ``pid``: CPUs, nice and policy per thread id
    (from ``/proc/PID/task``), or ``error`` when they cannot be read."""
    threads: dict[str, dict[str, object]] = {}
    try:
        for tid_text in sorted(os.listdir(f"/proc/{pid}/task")):
            tid = int(tid_text)
            threads[tid_text] = {
                "cpus": sorted(os.sched_getaffinity(tid)),
                "nice": os.getpriority(os.PRIO_PROCESS, tid),
                "policy": _POLICY_NAMES.get(os.sched_getscheduler(tid), "?"),
            }
    except (OSError, ValueError) as e:
        return {"error": f"cannot read the threads of process {pid}: {e}"}
    return {"pid": pid, "threads": threads}


def placement_matches(want: Placement, seen: dict[str, object]) -> str | None:
    """None when every observed thread runs as ``want`` says; else the first difference."""
    threads = seen.get("threads")
    if not isinstance(threads, dict) or not threads:
        return str(seen.get("error", "no threads observed"))
    for tid, t in threads.items():
        got = (tuple(t["cpus"]), t["nice"], t["policy"])
        cpus = want.cpus if want.cpus is not None else got[0]
        if got != (cpus, want.nice, want.policy):
            return f"thread {tid}: cpus {got[0]} nice {got[1]} policy {got[2]}, wanted {want}"
    return None


@dataclass(frozen=True)
class Deployment:
    """The isolation a deployment uses: the loop's realtime options from the production config
    (applied with :func:`gateway.realtime.apply_realtime`, as ``reclaimer-gateway run`` does)
    and the placement of the gateway's and the face's processes from their systemd units."""

    options: RealtimeOptions
    face: Placement
    gateway: Placement
    config_path: Path
    face_unit_path: Path
    gateway_unit_path: Path
    feeder_cpus: tuple[int, ...]
    """Where the feeder runs (SCHED_OTHER): a thread of the gateway's process in the
    benchmark, so on the CPUs the gateway unit's ``CPUAffinity=`` gives that process (all
    CPUs without one, read before any option is applied); so placed, the face's CPUs cannot
    delay it while it holds the GIL, as they cannot delay the bus it stands for."""

    def as_dict(self) -> dict[str, object]:
        """JSON-ready."""
        o = self.options
        return {
            "config": str(self.config_path),
            "face_unit": str(self.face_unit_path),
            "loop_realtime_options": {
                "sched_fifo_priority": o.sched_fifo_priority,
                "cpu_affinity": None if o.cpu_affinity is None else list(o.cpu_affinity),
                "lock_memory": o.lock_memory,
                "freeze_gc": o.freeze_gc,
                "switch_interval_s": o.switch_interval_s,
                "timer_slack_ns": o.timer_slack_ns,
            },
            "gateway_unit": str(self.gateway_unit_path),
            "face_placement": self.face.as_dict(),
            "gateway_process_placement": self.gateway.as_dict(),
            "feeder_cpus": list(self.feeder_cpus),
            "feeder_policy": "other",
        }


def load_deployment(
    config: Path = PRODUCTION_CONFIG, face_unit: Path = FACE_UNIT, gateway_unit: Path = GATEWAY_UNIT
) -> Deployment:
    """Read the production config's ``loop`` realtime options and the units' placements.
    Raises :class:`gateway.errors.ConfigError`, OSError, ValueError or KeyError (no
    ``[Service]`` section) on a bad file."""
    cfg = load_config(config)
    gateway = unit_placement(gateway_unit)
    return Deployment(
        options=options_from_config(cfg.loop.realtime, cfg.loop.switch_interval_s),
        face=unit_placement(face_unit),
        gateway=gateway,
        config_path=config,
        face_unit_path=face_unit,
        gateway_unit_path=gateway_unit,
        feeder_cpus=(
            tuple(sorted(os.sched_getaffinity(0))) if gateway.cpus is None else gateway.cpus
        ),
    )


CLOSE_TIMEOUT_S = 60.0
"""How long the face helper may take to disconnect its client and stop, in s."""


class FaceHelper:
    """The face and its 10 Hz client in another process (:mod:`bench._face_helper`), running
    only during the face-on segments: SIGSTOP'd otherwise, so it costs the others nothing."""

    def __init__(self, directory: Path, placement: Placement | None = None) -> None:
        directory = directory.resolve()  # config paths resolve against config/ otherwise
        directory.mkdir(parents=True, exist_ok=True)
        self.stderr_path = directory / "stderr.log"
        self._stderr = self.stderr_path.open("w", encoding="utf-8")
        self.placement = placement
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bench._face_helper", str(directory)]
            + ([] if placement is None else placement.helper_args()),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().split()
        if len(line) != 2 or line[0] != "READY":
            self.proc.kill()
            raise RuntimeError(f"face helper did not start: {line!r}")
        self.port = int(line[1])
        # every thread of the helper, as the OS runs it (the client and face threads are up)
        self.observed = observe_placement(self.proc.pid)
        self.proc.send_signal(signal.SIGSTOP)  # until the first face-on segment
        self.running = False
        self.on_wall_ns = 0
        self._since = time.monotonic_ns()

    def set_running(self, running: bool) -> None:
        """Continue (SIGCONT) or stop (SIGSTOP) the helper process."""
        now = time.monotonic_ns()
        if self.running:
            self.on_wall_ns += now - self._since
        self._since = now
        if running != self.running:
            self.proc.send_signal(signal.SIGCONT if running else signal.SIGSTOP)
            self.running = running

    def close(self) -> dict[str, float | str]:
        """End the helper; its counters (reads, errors, frames), or ``error`` with the reason
        (and the tail of its stderr) when it printed none."""
        self.set_running(True)
        stats: dict[str, float | str] = {}
        try:  # communicate() closes the helper's stdin: its signal to stop
            out, _ = self.proc.communicate(timeout=CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
            stats["error"] = f"did not finish within {CLOSE_TIMEOUT_S:g} s of its stdin closing"
        self._stderr.close()
        lines = [ln for ln in (out or "").splitlines() if ln.startswith("{")]
        if lines:
            stats.update(json.loads(lines[-1]))
        else:
            stats.setdefault("error", f"exit {self.proc.returncode}, no counters printed")
        if "error" in stats:
            tail = self.stderr_path.read_text(encoding="utf-8", errors="replace")[-600:]
            stats["stderr_tail"] = tail
        return stats


_FACES: dict[bool, FaceHelper] = {}
"""The running face helpers, by :attr:`Config.deployed` (plain, or placed as its unit)."""
_DEPLOYMENT: Deployment | None = None


def _run_ticks(cfg: Config, builder: SutBuilder, grid: Grid, ticks: int) -> None:
    clock = MonotonicClock(cfg.sleep_method)
    if cfg.kind == "sleep_ab":
        # Both sleep primitives on one bare loop, alternating tick by tick: same conditions.
        clocks = (MonotonicClock("sleep"), MonotonicClock("clock_nanosleep"))
        start = grid.next_start(clocks[0].now_ns())
        k0 = grid.index(start)
        for i in range(ticks):
            c = clocks[i % 2]
            deadline = start + i * grid.period_ns
            c.sleep_until_ns(deadline)
            cfg.ab_samples.setdefault(c.method, []).append((k0 + i, c.now_ns() - deadline))
    elif cfg.kind == "baseline":
        start = grid.next_start(clock.now_ns())
        k0 = grid.index(start)
        for i, late in enumerate(bare_loop(clock, start, grid.period_ns, ticks)):
            cfg.stats.lateness.record(late)
            cfg.stats.compute.record(0)
            cfg.samples.append((k0 + i, late))
        cfg.stats.ticks += ticks
    else:
        helper = _FACES.get(cfg.deployed)
        forward = None if cfg.face is None or helper is None else helper.port
        feeder_cpus = _DEPLOYMENT.feeder_cpus if cfg.deployed and _DEPLOYMENT else None
        params = BenchParams(grid.period_ns, FULL_BUS_FRAMES_S, cfg.cpu_hog, forward, feeder_cpus)
        sut = builder(params)
        handler = sut.start()
        samples = cfg.samples

        def on_tick(stats: TickStats) -> None:
            samples.append((grid.index(stats.deadline_ns), stats.lateness_ns))

        loop = Loop(grid.period_ns, handler, clock=clock, on_tick=on_tick)
        # deployed: the switch interval is one of the options applied before start()
        switch = None if cfg.deployed else cfg.switch_interval_s
        try:
            time.sleep(0.2)  # let the feeder reach its steady rate
            with realtime(RealtimeOptions(switch_interval_s=switch)):
                loop.run(max_ticks=ticks, start_ns=grid.next_start(clock.now_ns()))
        finally:
            extras = sut.stop()
        cfg.stats.merge(loop.stats)
        for key, value in extras.items():
            cfg.extras.setdefault(key, []).append(value)


def run_segment(cfg: Config, builder: SutBuilder, grid: Grid, ticks: int) -> None:
    """Run one segment of ``cfg`` on the grid and fold its statistics and samples in.

    A deployed configuration first applies the production config's realtime options in this
    (the loop's) thread, as ``reclaimer-gateway run`` does before the gateway starts its
    receive thread, and restores them after the segment."""
    for deployed, helper in _FACES.items():
        helper.set_running(cfg.face is True and cfg.deployed == deployed)
    t0 = time.monotonic_ns()
    cfg.segment_starts.append(len(cfg.samples))
    applied: RealtimeReport | None = None
    if cfg.deployed:
        if _DEPLOYMENT is None:
            raise RuntimeError(f"{cfg.name}: a deployed configuration without a deployment")
        applied = apply_realtime(_DEPLOYMENT.options)
        cfg.note_realtime(applied)
    try:
        _run_ticks(cfg, builder, grid, ticks)
    finally:
        if applied is not None:
            applied.restore()
    cfg.wall_ns += time.monotonic_ns() - t0


# ------------------------------------------------------------------------------------------
# The witness: a bare loop in another process, on the same grid, for the whole run
# ------------------------------------------------------------------------------------------


def witness_main(
    out: Path, origin_ns: int, period_ns: int, offset_ns: int, cpu: int, fifo: int | None = None
) -> None:
    """Bare absolute-deadline loop at ``origin + offset + k * period`` (ns) until killed,
    pinned to ``cpu`` (-1: not pinned), SCHED_FIFO at priority ``fifo`` if given; writes
    ``"k lateness_ns"`` lines to ``out``."""
    if cpu >= 0:
        os.sched_setaffinity(0, {cpu})
    apply_realtime(RealtimeOptions(timer_slack_ns=1, sched_fifo_priority=fifo))
    clock = MonotonicClock()
    grid = Grid(origin_ns + offset_ns, period_ns)
    k = grid.index(grid.next_start(clock.now_ns()))
    with out.open("w", encoding="ascii", buffering=1) as f:
        while True:
            deadline = grid.origin_ns + k * period_ns
            clock.sleep_until_ns(deadline)
            f.write(f"{k} {clock.now_ns() - deadline}\n")
            k += 1


class Witness:
    """Runs :func:`witness_main` in a subprocess; :meth:`stop` returns ``{k: lateness_ns}``."""

    def __init__(
        self, grid: Grid, offset_ns: int, directory: Path, cpu: int, fifo: int | None = None
    ) -> None:
        self.cpu = cpu
        self.fifo = fifo
        self.path = directory / f"loop-witness-{'fifo' if fifo else 'other'}-cpu{cpu}.txt"
        self.path.unlink(missing_ok=True)
        args = [str(self.path), str(grid.origin_ns), str(grid.period_ns), str(offset_ns), str(cpu)]
        if fifo is not None:
            args += ["--witness-fifo", str(fifo)]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bench.loop", "--witness", *args],
            cwd=Path(__file__).resolve().parents[1],
            stdin=subprocess.DEVNULL,
        )

    def wait_started(self, timeout_s: float = 30.0) -> None:
        """Wait until the witness has logged its first tick."""
        deadline = time.monotonic() + timeout_s
        while not (self.path.exists() and self.path.stat().st_size > 0):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("a witness loop did not start")
            time.sleep(0.05)

    def stop(self) -> dict[int, int]:
        """Kill the witness and return its lateness per grid index (ns)."""
        self.proc.terminate()
        self.proc.wait(timeout=10)
        out: dict[int, int] = {}
        if self.path.exists():
            for line in self.path.read_text(encoding="ascii").splitlines():
                parts = line.split()
                if len(parts) == 2:
                    out[int(parts[0])] = int(parts[1])
            self.path.unlink()
        return out


def start_witnesses(grid: Grid, directory: Path, fifo: int | None = None) -> list[Witness]:
    """One witness per CPU this process may run on (at most 8), SCHED_FIFO ``fifo`` if given."""
    cpus = sorted(os.sched_getaffinity(0))[:8]
    witnesses = [Witness(grid, WITNESS_OFFSET_NS, directory, cpu, fifo) for cpu in cpus]
    try:
        for w in witnesses:
            w.wait_started()
    except BaseException:
        stop_witnesses(witnesses)
        raise
    return witnesses


def stop_witnesses(witnesses: Sequence[Witness]) -> dict[int, int]:
    """Stop them all; return, per grid index they all logged, the worst lateness (ns)."""
    logs = [w.stop() for w in witnesses]
    if not logs:
        return {}
    common = set(logs[0]).intersection(*logs[1:])
    return {k: max(log[k] for log in logs) for k in common}


# ------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------


def _ratio(a: float | int | None, b: float | int | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return float(a) / float(b)


def _ms(h: LatencyHistogram) -> dict[str, float | int | None]:
    out: dict[str, float | int | None] = {"count": h.count}
    for k, v in h.summary().items():
        if k != "count":
            out[k.replace("_ns", "_ms")] = None if v is None else float(v) / 1e6
    return out


def _hist(values: Sequence[int]) -> LatencyHistogram:
    h = LatencyHistogram()
    for v in values:
        h.record(v)
    return h


def stall_free_rounds(
    samples: Sequence[tuple[int, int]], segment_starts: Sequence[int], witness: dict[int, int]
) -> list[list[int]]:
    """Split ``(grid index, lateness ns)`` samples into their rounds (``segment_starts[r]``:
    first sample of round ``r``) and keep, per round, the stall-free lateness values (ns): a
    tick whose witness was more than :data:`STALL_NS` late, or that no witness saw, is dropped
    (the pooled figures' rule)."""
    bounds = [*segment_starts, len(samples)]
    return [
        [late for k, late in samples[lo:hi] if witness.get(k, STALL_NS + 1) <= STALL_NS]
        for lo, hi in itertools.pairwise(bounds)
    ]


def pair_blocks(rounds: int, pairs: int) -> list[range]:
    """Split rounds ``0..rounds-1`` into ``min(pairs, rounds)`` blocks of consecutive rounds,
    sizes differing by at most one (the larger blocks first)."""
    if rounds < 1 or pairs < 1:
        raise ValueError("need at least one round and one pair")
    n = min(pairs, rounds)
    size, extra = divmod(rounds, n)
    out: list[range] = []
    start = 0
    for i in range(n):
        stop = start + size + (1 if i < extra else 0)
        out.append(range(start, stop))
        start = stop
    return out


@dataclass(frozen=True)
class PairedRatios:
    """Per-pair ratios ``p(B block) / p(A block)`` of interleaved blocks and their spread.

    ``ratios`` holds one ratio per pair with both blocks non-empty and A's percentile above 0;
    ``block_ticks_a`` / ``_b`` the values in each block; ``pairs_without_ratio`` the others.
    ``median``, ``min``, ``max`` and the quartiles ``q1``/``q3`` (linear interpolation) are
    dimensionless ratios, None without any ratio.
    """

    ratios: tuple[float, ...]
    rounds_per_block: tuple[int, ...]
    block_ticks_a: tuple[int, ...]
    block_ticks_b: tuple[int, ...]
    percentile: float
    pairs_without_ratio: int

    @property
    def pairs(self) -> int:
        """Number of pairs with a ratio."""
        return len(self.ratios)

    def _q(self, q: float) -> float | None:
        import numpy as np  # here: the witness processes import this module, keep them lean

        return float(np.percentile(self.ratios, q)) if self.ratios else None

    @property
    def median(self) -> float | None:
        """Median of the pair ratios."""
        return self._q(50.0)

    @property
    def q1(self) -> float | None:
        """First quartile of the pair ratios."""
        return self._q(25.0)

    @property
    def q3(self) -> float | None:
        """Third quartile of the pair ratios."""
        return self._q(75.0)

    def as_dict(self) -> dict[str, object]:
        """JSON-ready: the ratios, median, min, max, interquartile range and block sizes."""
        q1, q3 = self.q1, self.q3
        return {
            "pair_ratios": list(self.ratios),
            "pairs": self.pairs,
            "pairs_without_ratio": self.pairs_without_ratio,
            "median": self.median,
            "min": min(self.ratios) if self.ratios else None,
            "max": max(self.ratios) if self.ratios else None,
            "iqr": None if q1 is None or q3 is None else [q1, q3],
            "iqr_width": None if q1 is None or q3 is None else q3 - q1,
            "percentile": self.percentile,
            "rounds_per_block": list(self.rounds_per_block),
            "block_ticks_a": list(self.block_ticks_a),
            "block_ticks_b": list(self.block_ticks_b),
        }


def paired_ratios(
    a_rounds: Sequence[Sequence[int]],
    b_rounds: Sequence[Sequence[int]],
    pairs: int,
    percentile: float = 99.0,
) -> PairedRatios:
    """Pair configuration B against A, block by block: the rounds (lateness values in ns, one
    list per round, both run in every round) are split into ``pairs`` blocks of consecutive
    rounds (:func:`pair_blocks`); per block, the ``percentile`` of A's values and of B's
    (:class:`gateway.loop.LatencyHistogram`, nearest rank) and their ratio B / A."""
    if len(a_rounds) != len(b_rounds):
        raise ValueError(f"A has {len(a_rounds)} rounds, B {len(b_rounds)}")
    ratios: list[float] = []
    sizes: list[int] = []
    ticks_a: list[int] = []
    ticks_b: list[int] = []
    missing = 0
    for block in pair_blocks(len(a_rounds), pairs):
        a = [v for r in block for v in a_rounds[r]]
        b = [v for r in block for v in b_rounds[r]]
        sizes.append(len(block))
        ticks_a.append(len(a))
        ticks_b.append(len(b))
        ratio = (
            _ratio(_hist(b).percentile(percentile), _hist(a).percentile(percentile))
            if (a and b)
            else None
        )
        if ratio is None:
            missing += 1
        else:
            ratios.append(ratio)
    return PairedRatios(
        tuple(ratios), tuple(sizes), tuple(ticks_a), tuple(ticks_b), percentile, missing
    )


def paired_verdict(
    paired: PairedRatios,
    target: float,
    min_pairs: int = MIN_PAIRS,
    min_block_ticks: int = MIN_BLOCK_TICKS,
) -> dict[str, object]:
    """The paired figures and the verdict: ``met`` when the median ratio is at most ``target``
    and the run is fit to decide (at least ``min_pairs`` pairs, every block at least
    ``min_block_ticks`` values); otherwise ``met`` is False and ``reason`` says why."""
    out: dict[str, object] = {"target_ratio": target, **paired.as_dict()}
    smallest = min((*paired.block_ticks_a, *paired.block_ticks_b), default=0)
    reasons = []
    if paired.pairs < min_pairs:
        reasons.append(f"{paired.pairs} pairs with a ratio, fewer than {min_pairs}")
    if smallest < min_block_ticks:
        reasons.append(f"smallest block {smallest} stall-free ticks, fewer than {min_block_ticks}")
    median = paired.median
    out["min_pairs"] = min_pairs
    out["min_block_ticks"] = min_block_ticks
    out["median_within_target"] = median is not None and median <= target
    out["met"] = not reasons and median is not None and median <= target
    if reasons:
        out["reason"] = "no verdict: " + "; ".join(reasons)
    return out


def default_configs() -> list[Config]:
    """The baseline, the sleep-method A/B, then each scenario with the default and the fixed
    switch interval."""
    configs = [
        Config("baseline_time_sleep", "baseline", sleep_method="sleep"),
        Config("sleep_method_ab", "sleep_ab"),
    ]
    variants: dict[bool, tuple[float | None, ...]] = {
        False: (None, FIX_SWITCH_INTERVAL_S),
        True: (None, FIX_SWITCH_INTERVAL_S, 0.0001),
    }
    for hog, intervals in variants.items():
        scenario = "can_rx+hog" if hog else "can_rx"
        for interval in intervals:
            label = "5ms" if interval is None else f"{interval * 1e3:g}ms"
            name = f"sut_{scenario}_switch_{label}"
            configs.append(Config(name, "sut", cpu_hog=hog, switch_interval_s=interval))
    return configs


def face_configs() -> list[Config]:
    """The gateway (fixed switch interval, our frames forwarded for the face) with the face and
    a client reading every variable at 10 Hz running, and with the face stopped."""
    return [
        Config(
            f"sut_can_rx_face_{'on' if on else 'off'}",
            "sut",
            switch_interval_s=FIX_SWITCH_INTERVAL_S,
            face=on,
        )
        for on in (False, True)
    ]


def _deployed_switch_s(deployment: Deployment | None) -> float | None:
    """The switch interval the deployed gateway runs with, s (None: CPython's 5 ms default);
    without a deployment read, the shipped fix."""
    if deployment is None:
        return FIX_SWITCH_INTERVAL_S
    return deployment.options.switch_interval_s


def deployed_gateway_name(deployment: Deployment | None) -> str:
    """The deployed gateway's configuration name, labelled with the switch interval it runs."""
    switch = _deployed_switch_s(deployment)
    label = "5ms" if switch is None else f"{switch * 1e3:g}ms"
    return f"sut_can_rx_switch_{label}_deployed"


def deployed_configs(deployment: Deployment | None = None) -> list[Config]:
    """The isolation as deployed: the bare loop and the gateway with the production config's
    realtime options, and the face pair (gateway as deployed, our frames forwarded) with the
    face helper placed as its unit places it. ``deployment`` gives the switch interval shown
    (the applied one comes from it in any case)."""
    switch = _deployed_switch_s(deployment)
    return [
        Config("baseline_time_sleep_deployed", "baseline", deployed=True),
        Config(
            deployed_gateway_name(deployment),
            "sut",
            switch_interval_s=switch,
            deployed=True,
        ),
    ] + [
        Config(
            f"sut_can_rx_face_{'on' if on else 'off'}_deployed",
            "sut",
            switch_interval_s=switch,
            face=on,
            deployed=True,
        )
        for on in (False, True)
    ]


def _config_entry(
    cfg: Config, witness: dict[int, int], base: Config, base_clean: LatencyHistogram
) -> dict[str, object]:
    lat = cfg.stats.lateness
    paired = [(late, witness[k]) for k, late in cfg.samples if k in witness]
    unpaired = len(cfg.samples) - len(paired)
    clean = _hist([late for late, w in paired if w <= STALL_NS])
    seen_by_witness = _hist([w for _, w in paired])
    base_lat = base.stats.lateness
    entry: dict[str, object] = {
        "kind": cfg.kind,
        "sleep_method": MonotonicClock(cfg.sleep_method).method,
        "switch_interval_ms": (
            None if cfg.kind == "baseline" else (cfg.switch_interval_s or 0.005) * 1e3
        ),
        "cpu_hog_thread": cfg.cpu_hog,
        "deployed": cfg.deployed,
        "ticks": cfg.stats.ticks,
        "overruns": cfg.stats.overruns,
        "skipped": cfg.stats.skipped,
        "lateness": _ms(lat),
        "compute": _ms(cfg.stats.compute),
        "ticks_late_over_1ms": lat.count_above(1_000_000) / lat.count if lat.count else None,
        "p50_ratio_to_baseline": _ratio(lat.percentile(50), base_lat.percentile(50)),
        "p90_ratio_to_baseline": _ratio(lat.percentile(90), base_lat.percentile(90)),
        "p99_ratio_to_baseline": _ratio(lat.percentile(99), base_lat.percentile(99)),
        "p99_ratio_to_witness_same_ticks": (
            _ratio(lat.percentile(99), seen_by_witness.percentile(99))
            if seen_by_witness.count
            else None
        ),
        "witness_lateness_same_ticks": _ms(seen_by_witness),
        "stall_ticks_excluded": len(paired) - clean.count,
        "ticks_without_witness": unpaired,
        "lateness_stall_free": _ms(clean),
        "p99_stall_free_ratio_to_baseline": (
            _ratio(clean.percentile(99), base_clean.percentile(99)) if clean.count else None
        ),
        "wall_s": cfg.wall_ns / 1e9,
    }
    for key, values in cfg.extras.items():
        entry[key] = sum(values) / len(values)
    return entry


def run_benchmark(
    builder: SutBuilder = build_can_load,
    seconds_per_config: float = DEFAULT_SECONDS,
    segment_s: float = 1.0,
    out: Path = OUT,
    configs: Sequence[Config] | None = None,
    pairs: int = DEFAULT_PAIRS,
    deployment: Deployment | None = None,
) -> dict[str, object]:
    """Run every configuration for ``seconds_per_config`` s in ``segment_s`` s interleaved
    segments with the witness running; write and return the JSON report (times in ms).

    With ``deployment``, the deployed configurations (:func:`deployed_configs`) run with its
    realtime options and face placement and ``report["deployed"]`` holds their verdicts;
    without, deployed configurations are dropped. The deployed configurations have witnesses
    of their own, SCHED_FIFO :data:`WITNESS_FIFO_PRIORITY`: the gateway's SCHED_FIFO threads
    would make a SCHED_OTHER witness on the loop's CPU late, and the stall rule would then drop
    exactly the ticks on which the gateway's own threads competed with its loop. The plain
    configurations keep the SCHED_OTHER witnesses (and the stall rule of plain runs).

    Each verdict (``met``) is the median of ``pairs`` paired ratios (:func:`paired_ratios`:
    the rounds split in ``pairs`` blocks of consecutive rounds, the stall-free p99 of both
    configurations per block); the ratio of the p99s over all ticks is kept as ``pooled_*``.
    """
    period_ns = period_ns_from_rate(RATE_HZ)
    cfgs = list(configs) if configs is not None else default_configs()
    rounds = max(1, round(seconds_per_config / segment_s))
    ticks = max(1, round(segment_s * RATE_HZ))
    grid = Grid(time.monotonic_ns(), period_ns)
    out.parent.mkdir(parents=True, exist_ok=True)
    # Timer slack 1 ns for the loop thread in every configuration, baselines included.
    common = apply_realtime(RealtimeOptions(timer_slack_ns=1))
    global _DEPLOYMENT
    if deployment is None:
        cfgs = [c for c in cfgs if not c.deployed]
    _DEPLOYMENT = deployment
    face_errors: dict[bool, str] = {}
    placement_error: str | None = None
    for deployed in (False, True):
        if not any(c.face is not None and c.deployed == deployed for c in cfgs):
            continue
        directory = out.parent / ("face-helper-deployed" if deployed else "face-helper")
        try:
            placement = deployment.face if deployed and deployment is not None else None
            helper = FaceHelper(directory, placement)
        except (RuntimeError, OSError) as e:
            face_errors[deployed] = str(e)
            cfgs = [c for c in cfgs if c.face is None or c.deployed != deployed]
            continue
        _FACES[deployed] = helper
        if placement is not None:
            placement_error = placement_matches(placement, helper.observed)
    fifo = WITNESS_FIFO_PRIORITY if deployment is not None else None
    witnesses = start_witnesses(grid, out.parent)
    try:
        fifo_witnesses = [] if fifo is None else start_witnesses(grid, out.parent, fifo)
    except BaseException:
        stop_witnesses(witnesses)
        raise
    witness_placement = {
        f"{'fifo' if w.fifo else 'other'}_cpu{w.cpu}": observe_placement(w.proc.pid)
        for w in witnesses + fifo_witnesses
    }
    t0 = time.monotonic()
    face_stats: dict[bool, dict[str, float | str]] = {}
    try:
        for r in range(rounds):
            order = cfgs[r % len(cfgs) :] + cfgs[: r % len(cfgs)]
            for cfg in order:
                run_segment(cfg, builder, grid, ticks)
            print(f"  round {r + 1}/{rounds} ({time.monotonic() - t0:.0f} s)", flush=True)
    finally:
        witness = stop_witnesses(witnesses)
        fifo_witness = stop_witnesses(fifo_witnesses)
        common.restore()
        for deployed, helper in list(_FACES.items()):
            face_on_s = helper.on_wall_ns / 1e9
            face_stats[deployed] = helper.close()
            face_stats[deployed]["face_on_wall_s"] = face_on_s
            del _FACES[deployed]
        _DEPLOYMENT = None

    def witness_of(cfg: Config) -> dict[int, int]:
        """The witnesses that judge ``cfg``'s ticks: SCHED_FIFO ones for deployed configs."""
        return fifo_witness if cfg.deployed else witness

    base = cfgs[0]
    base_clean = _hist([lt for k, lt in base.samples if witness.get(k, STALL_NS + 1) <= STALL_NS])
    results: dict[str, dict[str, object]] = {}
    sleep_ab: dict[str, object] = {}
    for cfg in cfgs:
        if cfg.kind == "sleep_ab":
            for method, samples in cfg.ab_samples.items():
                sleep_ab[method] = {
                    "all_ticks": _ms(_hist([lt for _, lt in samples])),
                    "stall_free": _ms(
                        _hist([lt for k, lt in samples if witness.get(k, STALL_NS + 1) <= STALL_NS])
                    ),
                }
        else:
            results[cfg.name] = _config_entry(cfg, witness_of(cfg), base, base_clean)

    def clean_p(name: str, percentile: float) -> float | None:
        """Stall-free lateness percentile of config ``name`` (ms)."""
        cfg = next((c for c in cfgs if c.name == name), None)
        values = (
            []
            if cfg is None
            else [lt for k, lt in cfg.samples if witness.get(k, STALL_NS + 1) <= STALL_NS]
        )
        return _hist(values).percentile(percentile) / 1e6 if values else None

    gil_cost = {
        scenario: {
            f"p{q:g}_ms": _diff(
                clean_p(f"sut_{scenario}_switch_5ms", q),
                clean_p(f"sut_{scenario}_switch_0.5ms", q),
            )
            for q in (50.0, 90.0, 99.0)
        }
        for scenario in ("can_rx", "can_rx+hog")
    }
    fixed = {
        c.name: c
        for c in cfgs
        if c.kind == "sut" and c.switch_interval_s == FIX_SWITCH_INTERVAL_S and not c.deployed
    }

    by_round = {
        c.name: stall_free_rounds(c.samples, c.segment_starts, witness_of(c))
        for c in cfgs
        if c.kind != "sleep_ab"
    }

    def paired(a: str, b: str, target: float) -> dict[str, object]:
        """B against A in interleaved pairs: ratios, median, spread and the verdict."""
        verdict = paired_verdict(paired_ratios(by_round[a], by_round[b], pairs), target)
        return {"a": a, "b": b, **verdict}

    def ratios(name: str) -> dict[str, object]:
        entry = results[name]
        keys = {
            "stall_free": "p99_stall_free_ratio_to_baseline",
            "all_ticks": "p99_ratio_to_baseline",
            "vs_witness_same_ticks": "p99_ratio_to_witness_same_ticks",
        }
        pair = paired(base.name, name, TARGET_P99_RATIO)
        out: dict[str, object] = {
            "met": pair["met"],
            "paired_median_ratio": pair["median"],
            "paired": pair,
        }
        for label, key in keys.items():
            ratio = entry[key]
            out[f"pooled_p99_ratio_{label}"] = ratio
            out[f"pooled_met_{label}"] = isinstance(ratio, float) and ratio <= TARGET_P99_RATIO
        return out

    report: dict[str, object] = {
        "benchmark": "loop",
        "rate_hz": RATE_HZ,
        "frame_rate_target_per_s": FULL_BUS_FRAMES_S,
        "baseline": base.name,
        "target": (
            f"median over interleaved pairs of the stall-free p99 lateness ratio to the "
            f"baseline <= {TARGET_P99_RATIO}, with the switch-interval fix"
        ),
        "pairing": {
            "pairs_requested": pairs,
            "rounds": rounds,
            "ticks_per_segment": ticks,
            "min_pairs": MIN_PAIRS,
            "min_block_ticks": MIN_BLOCK_TICKS,
            "rule": (
                "the rounds are split into blocks of consecutive rounds; every configuration "
                "runs once per round, so a block of A and the same block of B form one pair; "
                "per pair the stall-free p99 of B over that of A; the verdict is the median "
                f"of the pair ratios, given only with >= {MIN_PAIRS} pairs and >= "
                f"{MIN_BLOCK_TICKS} stall-free ticks in every block (its p99 is then at least "
                "the 5th-largest value, not one odd tick); pooled_* are the ratios over all "
                "rounds at once"
            ),
        },
        "target_by_config": {name: ratios(name) for name in fixed},
        "stall_rule": (
            f"a tick is a machine stall when one of the {len(witnesses)} witnesses (bare loops "
            f"in other processes, one pinned per CPU, same grid + {WITNESS_OFFSET_NS / 1e6:g} ms)"
            f" was more than {STALL_NS / 1e6:g} ms late on the same grid index"
            + (
                ""
                if fifo is None
                else f"; deployed configurations: {len(fifo_witnesses)} more witnesses, "
                f"SCHED_FIFO {fifo}, judge their ticks instead"
            )
        ),
        "witness_all_ticks": _ms(_hist(list(witness.values()))),
        **(
            {}
            if fifo is None
            else {"fifo_witness_all_ticks": _ms(_hist(list(fifo_witness.values())))}
        ),
        "witness_placement": witness_placement,
        "sleep_method_ab": sleep_ab,
        "gil_switch_interval_cost_stall_free_ms": gil_cost,
        "segments": {"rounds": rounds, "segment_s": segment_s, "interleaved": True},
        "common_realtime": common.as_dict(),
        "machine": {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "python_can": can.__version__,
        },
        "configs": results,
    }
    if False in face_errors or any(c.face is not None and not c.deployed for c in cfgs):
        face_pair = (
            None
            if False in face_errors
            else paired("sut_can_rx_face_off", "sut_can_rx_face_on", TARGET_FACE_P99_RATIO)
        )
        report["face"] = _face_report(
            results, face_stats.get(False, {}), face_errors.get(False), face_pair
        )
    summary: dict[str, dict[str, object]] = {"plain": {}}
    if "sut_can_rx_switch_0.5ms" in fixed:
        summary["plain"]["gateway_vs_bare"] = _brief(
            paired(base.name, "sut_can_rx_switch_0.5ms", TARGET_P99_RATIO)
        )
    face = report.get("face")
    if isinstance(face, dict) and isinstance(face.get("paired"), dict):
        summary["plain"]["face_on_vs_off"] = {
            **_brief(face["paired"]),
            "met": face["met"],
            **({"reason": face["reason"]} if "reason" in face else {}),
        }
    if deployment is not None:
        deployed_report = _deployed_report(
            deployment,
            [c for c in cfgs if c.deployed],
            results,
            paired,
            base.name,
            face_stats.get(True, {}),
            face_errors.get(True),
            placement_error,
            witness_placement,
        )
        report["deployed"] = deployed_report
        deployed_summary = deployed_report["summary"]
        assert isinstance(deployed_summary, dict)
        summary["deployed"] = deployed_summary
    report["paired_summary"] = summary
    out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report


def _brief(pair: dict[str, object]) -> dict[str, object]:
    """The headline of a paired verdict: median, spread, pairs, met (and why not)."""
    keys = ("a", "b", "median", "min", "max", "iqr", "pairs", "met", "reason")
    return {k: pair[k] for k in keys if k in pair}


def _deployed_report(
    deployment: Deployment,
    cfgs: Sequence[Config],
    results: dict[str, dict[str, object]],
    paired: Callable[[str, str, float], dict[str, object]],
    plain_base: str,
    face_stats: dict[str, float | str],
    face_error: str | None,
    placement_error: str | None,
    witness_placement: dict[str, dict[str, object]],
) -> dict[str, object]:
    """The deployed configurations' verdicts, withheld (``met`` False, ``reason``) when an
    option was not applied in some segment, the feeder kept the gateway's realtime options,
    the face helper did not run as its unit places it, or a witness did not run SCHED_FIFO."""
    names = {c.name for c in cfgs}
    problems: list[str] = []
    for c in cfgs:
        for option, why in c.realtime_failed.items():
            problems.append(f"{c.name}: {option} not applied: {why}")
        shed = c.extras.get("feeder_outside_gateway_realtime")
        if shed is not None and min(shed) < 1.0:
            problems.append(f"{c.name}: the feeder could not drop the gateway's realtime options")
    for name, seen in witness_placement.items():
        if not name.startswith("fifo_"):
            continue
        threads = seen.get("threads")
        main = threads.get(str(seen.get("pid"))) if isinstance(threads, dict) else None
        if not isinstance(main, dict) or main.get("policy") != "fifo":
            problems.append(f"witness {name}: its loop thread does not run SCHED_FIFO: {seen}")
    gateway_name = deployed_gateway_name(deployment)
    out: dict[str, object] = {
        "setup": deployment.as_dict(),
        "realtime_by_config": {
            c.name: {"applied_segments": c.realtime_applied, "failed": c.realtime_failed}
            for c in cfgs
        },
        "claimable": not problems,
    }
    if problems:
        out["reason"] = "no deployed verdict: " + "; ".join(problems)

    def withheld(pair: dict[str, object]) -> dict[str, object]:
        if problems:
            reason = "; ".join(x for x in (str(pair.get("reason", "")), str(out["reason"])) if x)
            return {**pair, "met": False, "reason": reason}
        return pair

    summary: dict[str, object] = {}
    base_name = "baseline_time_sleep_deployed"
    if gateway_name in names and base_name in names:
        pair = withheld(paired(base_name, gateway_name, TARGET_P99_RATIO))
        out["gateway_vs_bare"] = pair
        summary["gateway_vs_bare"] = _brief(pair)
        # for comparison: against the plain bare loop (SCHED_OTHER, not pinned)
        plain = withheld(paired(plain_base, gateway_name, TARGET_P99_RATIO))
        out["gateway_vs_plain_bare"] = plain
        summary["gateway_vs_plain_bare"] = _brief(plain)
    off, on = "sut_can_rx_face_off_deployed", "sut_can_rx_face_on_deployed"
    if face_error is not None or {off, on} <= names:
        face_pair = None if face_error is not None else paired(off, on, TARGET_FACE_P99_RATIO)
        face = _face_report(results, face_stats, face_error, face_pair, off, on)
        face["placement_requested"] = deployment.face.as_dict()
        reasons = [str(face["reason"])] if "reason" in face else []
        if placement_error is not None:
            reasons.append(f"the face helper did not run as its unit places it: {placement_error}")
        if problems:
            reasons.append(str(out["reason"]))
        if reasons:
            face["met"] = False
            face["reason"] = "; ".join(reasons)
        out["face"] = face
        if isinstance(face.get("paired"), dict):
            summary["face_on_vs_off"] = {
                **_brief(face["paired"]),  # type: ignore[arg-type]
                "met": face["met"],
                **({"reason": face["reason"]} if "reason" in face else {}),
            }
    out["summary"] = summary
    return out


def _face_report(
    results: dict[str, dict[str, object]],
    helper: dict[str, float | str],
    error: str | None,
    pair: dict[str, object] | None,
    off_name: str = "sut_can_rx_face_off",
    on_name: str = "sut_can_rx_face_on",
) -> dict[str, object]:
    """Face on vs face off, same run: the median of the paired stall-free p99 ratios (the
    verdict) and the pooled ratios, against the target."""
    target = (
        "median over interleaved pairs of the gateway loop's stall-free p99 lateness with the "
        f"face + a 10 Hz client / face off <= {TARGET_FACE_P99_RATIO}"
    )
    if error is not None or pair is None:
        return {"target": target, "met": False, "reason": f"face helper failed: {error}"}
    off, on = results[off_name], results[on_name]
    out: dict[str, object] = {
        "target": target,
        "met": pair["met"],
        "paired_median_ratio": pair["median"],
        "paired": pair,
    }
    if "reason" in pair:
        out["reason"] = pair["reason"]
    for label, key in (("all_ticks", "lateness"), ("stall_free", "lateness_stall_free")):
        p_off = off[key]["p99_ms"]  # type: ignore[index]
        p_on = on[key]["p99_ms"]  # type: ignore[index]
        ratio = _ratio(p_on, p_off)
        out[f"pooled_p99_face_off_ms_{label}"] = p_off
        out[f"pooled_p99_face_on_ms_{label}"] = p_on
        out[f"pooled_p99_ratio_{label}"] = ratio
        out[f"pooled_met_{label}"] = ratio is not None and ratio <= TARGET_FACE_P99_RATIO
    reads = helper.get("client_reads")
    on_s = helper.get("face_on_wall_s")
    out["client_reads_per_s_while_on"] = (
        reads / on_s
        if isinstance(reads, float) and isinstance(on_s, float) and reads and on_s
        else None
    )
    if "error" in helper or not reads:
        # without the client's counters the face-on load is unproven: no verdict
        out["met"] = False
        out["reason"] = f"the face helper's client reads are unknown: {helper.get('error')}"
    out["helper"] = helper
    out["setup"] = (
        "face and client in one helper process (OPC UA Aes256Sha256RsaPss SignAndEncrypt, "
        "one Read of every variable per 0.1 s, /metrics served); our frames and the "
        "gateway's reach it by UDP from the feeder thread in both configurations; the helper "
        "is SIGSTOP'd outside the face-on segments"
    )
    return out


def _diff(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a - b


def _pair_line(pair: dict[str, object]) -> str:
    """One line: paired median, spread, pairs, verdict (and why there is none)."""

    def f(v: object) -> str:
        return f"{v:.2f}" if isinstance(v, float) else str(v)

    iqr = pair.get("iqr")
    spread = f"[{f(iqr[0])}, {f(iqr[1])}]" if isinstance(iqr, list) else "None"
    text = (
        f"median {f(pair.get('median'))} (min {f(pair.get('min'))}, max {f(pair.get('max'))},"
        f" IQR {spread}, {pair.get('pairs')} pairs), met {pair.get('met')}"
    )
    return text + (f" ({pair['reason']})" if "reason" in pair else "")


def _load_builder(spec: str) -> SutBuilder:
    module_name, _, attr = spec.partition(":")
    builder = getattr(importlib.import_module(module_name), attr or "build")
    if not callable(builder):
        raise SystemExit(f"--sut {spec}: not callable")
    return builder  # type: ignore[no-any-return]


def main(argv: Sequence[str] | None = None) -> None:
    """Run the benchmark and print a summary table (lateness in ms)."""
    parser = argparse.ArgumentParser(description="Loop timing benchmark")
    parser.add_argument(
        "--seconds", type=float, default=DEFAULT_SECONDS, help="per configuration, s"
    )
    parser.add_argument("--segment", type=float, default=1.0, help="interleaved segment, s")
    parser.add_argument(
        "--pairs",
        type=int,
        default=DEFAULT_PAIRS,
        help=f"interleaved pairs the verdicts are the median of (>= {MIN_PAIRS} to decide)",
    )
    parser.add_argument("--sut", default=None, help="module:function building the SUT")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument(
        "--no-face", action="store_true", help="skip the face-on / face-off comparison"
    )
    parser.add_argument(
        "--deployed",
        action="store_true",
        help="also measure the isolation as deployed: the gateway with config/production.yaml's "
        "loop realtime options, the face placed as its systemd unit places it",
    )
    parser.add_argument(
        "--witness", nargs=5, metavar=("OUT", "ORIGIN", "PERIOD", "OFFSET", "CPU"), help="internal"
    )
    parser.add_argument("--witness-fifo", type=int, default=None, help="internal")
    args = parser.parse_args(argv)
    if args.witness is not None:
        path, origin, period, offset, cpu = args.witness
        witness_main(Path(path), int(origin), int(period), int(offset), int(cpu), args.witness_fifo)
        return
    if not (args.seconds > 0 and args.segment > 0):
        parser.error("--seconds and --segment must be > 0")
    if args.pairs < 1:
        parser.error("--pairs must be >= 1")
    deployment: Deployment | None = None
    if args.deployed:
        try:
            deployment = load_deployment()
        except ConfigError as exc:
            parser.exit(2, f"{PRODUCTION_CONFIG}: {'; '.join(exc.problems)}\n")
        except (OSError, ValueError, KeyError) as exc:
            parser.exit(2, f"--deployed: {PRODUCTION_CONFIG} or the units: {exc}\n")
    builder = build_gateway if args.sut is None else _load_builder(args.sut)
    chosen = default_configs() + ([] if args.no_face else face_configs())
    if deployment is not None:
        extra = deployed_configs(deployment)
        chosen += [c for c in extra if c.face is None or not args.no_face]
    report = run_benchmark(
        builder, args.seconds, args.segment, args.out, chosen, args.pairs, deployment
    )
    configs = report["configs"]
    assert isinstance(configs, dict)
    header = f"{'(lateness, ms)':34s} {'p50':>7s} {'p90':>7s} {'p99':>7s} {'max':>8s} {'p99x':>6s}"
    print(f"{header} | stall-free: {'p99':>7s} {'p99x':>6s} {'excl':>4s}")
    for name, e in configs.items():
        lat, clean = e["lateness"], e["lateness_stall_free"]
        ratio, cratio = e["p99_ratio_to_baseline"], e["p99_stall_free_ratio_to_baseline"]
        print(
            f"{name:34s} {lat['p50_ms']:7.3f} {lat['p90_ms']:7.3f} {lat['p99_ms']:7.3f}"
            f" {lat['max_ms']:8.3f} {ratio:6.2f} |             {clean['p99_ms']:7.3f}"
            f" {cratio:6.2f} {e['stall_ticks_excluded']:4d}"
        )
    targets = report["target_by_config"]
    assert isinstance(targets, dict)
    for name, t in targets.items():
        print(f"target p99 <= {TARGET_P99_RATIO}x baseline, {name}: {_pair_line(t['paired'])}")
    face = report.get("face")
    if isinstance(face, dict):
        pair = face.get("paired")
        line = _pair_line(pair) if isinstance(pair, dict) else f"met False ({face.get('reason')})"
        print(f"face on / off <= {TARGET_FACE_P99_RATIO}: {line}")
    deployed = report.get("deployed")
    if isinstance(deployed, dict):
        for key, target in (("gateway_vs_bare", TARGET_P99_RATIO), ("face", None)):
            item = deployed.get(key)
            if not isinstance(item, dict):
                continue
            pair = item.get("paired", item)
            assert isinstance(pair, dict)
            label = (
                f"deployed gateway / deployed bare loop <= {target}"
                if target is not None
                else f"deployed face on / off <= {TARGET_FACE_P99_RATIO}"
            )
            reason = f" ({item['reason']})" if item.get("reason") and "reason" not in pair else ""
            print(f"{label}: {_pair_line({**pair, 'met': item['met']})}{reason}")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
