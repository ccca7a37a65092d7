"""The gateway, the simulated plant and a PLC stand-in as separate OS processes on vcan0.

One rig runs for the whole module (each Python process costs 10-120 s of imports in a TCG
guest): ``candump`` as the wire witness, ``reclaimer-gateway sim`` and ``reclaimer-gateway
panel`` (both driven over their stdin) and ``reclaimer-gateway run``; this process only reads
the witness's log. The tests run in file order on it: closed loop, second master, plug pulled,
SIGTERM during recording, the wire witness; then SIGKILL on a second gateway. They assert on
states, counts and exact frame matches; latencies are printed, with loose bounds only.

Where this process may (root, as in the guest), the plant and the PLC run at nice -10 and the
gateway at nice -5: a field device is never late, and on a starved machine the gateway is the
one under test. candump runs SCHED_FIFO with an 8 MiB receive buffer and writes its log to a
local temporary folder (one write per frame; over the guest's 9p share that is slow).
"""

from __future__ import annotations

import bisect
import math
import os
import shutil
import signal
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from operator import attrgetter
from pathlib import Path
from typing import TypeVar

import can
import pytest

from drivers.codecs import Codecs, build_codecs
from drivers.plc import GatewayStatus
from drivers.valve import ValveCommand
from gateway.recording.canframe import Direction
from gateway.recording.reader import RecordingReader, is_finished
from gateway.recording.schemas import EVENTS_TOPIC, SAFETY_EVENT_SCHEMA
from gateway.safety import COMMANDING, State, TripCode
from gateway.sim.composed import SimGatewayConfig, load_sim_config
from tests.hil.conftest import (
    HIL_CONFIG,
    ROOT,
    START_TIMEOUT_S,
    Proc,
    Procs,
    hil_logdir,
    link_counters,
    priority_prefix,
    wait_until,
)

#: Each scenario waits on real processes in real time; in a TCG guest a process start alone
#: takes minutes (the suite-wide 300 s would cut the first test short).
pytestmark = pytest.mark.timeout(900)

RECORDINGS = ROOT / "logs" / "hil" / "recordings"
T = TypeVar("T")
DENSITY_FACTOR = 1.15  # the material change: a disturbance to reject
SETTLE_TOL = 0.06  # |mean rate - set-point| / set-point over the settle window
SETTLE_WINDOW_S = 10.0
#: A kernel stamp read by python-can (a float of s since the epoch: ~0.24 us resolution) and
#: the same stamp printed by candump (whole us, truncated) agree to within this, in ns.
STAMP_SLACK_NS = 300
#: candump writes its log through stdio: line-buffer it so the tests see frames promptly.
_LINEBUF = ["stdbuf", "-oL"] if shutil.which("stdbuf") else []


@dataclass(frozen=True)
class Frame:
    """A frame on the wire: kernel stamp (``t`` s and ``us`` whole us, wall clock), id, data."""

    t: float
    us: int
    id: int
    data: bytes


def _candump(text: str) -> list[Frame]:
    """Frames of ``candump -L`` lines: ``(SEC.USEC) IFACE ID#DATA``."""
    out = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) != 3 or not parts[0].startswith("("):
            continue
        sec, _, usec = parts[0][1:-1].partition(".")
        ident, _, data = parts[2].partition("#")
        us = int(sec) * 1_000_000 + int(usec)
        out.append(Frame(us * 1e-6, us, int(ident, 16), bytes.fromhex(data)))
    return out


@dataclass
class Monitor:
    """Every frame on the bus with its kernel stamp, read incrementally from the candump
    witness's log (no Python receive loop competing for a slow guest's CPUs).

    ``frames`` are kept in kernel-stamp order, which candump's reading order can break: the
    kernel loops each sent frame back through netif_rx, onto the backlog of the CPU that
    sent it, so two senders racing on the guest's two CPUs, or one sender that moved
    between them, can be read in the other order (CI once read a status frame before the
    valve command sent just ahead of it)."""

    codecs: Codecs
    log: Path
    frames: list[Frame] = field(default_factory=list)
    _offset: int = 0
    _partial: bytes = b""
    #: the same frames per id, and each decoded once: the tests poll the same seconds of
    #: frames ten times a second, and a slow guest's CPUs are the rig's (a cantools decode
    #: costs ~0.3 ms there)
    _by_id: dict[int, list[Frame]] = field(default_factory=dict)
    _decoded_cache: dict[Frame, object] = field(default_factory=dict)

    def poll(self) -> None:
        """Parse what candump wrote since the last call."""
        try:
            with open(self.log, "rb") as f:
                f.seek(self._offset)
                chunk = f.read()
        except FileNotFoundError:
            return
        self._offset += len(chunk)
        lines = (self._partial + chunk).split(b"\n")
        self._partial = lines.pop()
        new = _candump(b"\n".join(lines).decode(errors="replace"))
        for frame in new:  # nearly always at the end: stable, equal stamps keep candump's order
            bisect.insort_right(self.frames, frame, key=attrgetter("us"))
            bisect.insort_right(self._by_id.setdefault(frame.id, []), frame, key=attrgetter("us"))

    def since(self, t: float = 0.0) -> list[Frame]:
        """Frames stamped at or after ``t`` (s, wall clock), in order."""
        self.poll()
        return self.frames[bisect.bisect_left(self.frames, t, key=attrgetter("t")) :]

    def _decoded(
        self, frame_id: int, decode: Callable[[can.Message], object], since: float
    ) -> list[tuple[float, object]]:
        self.poll()
        frames = self._by_id.get(frame_id, [])
        cache = self._decoded_cache
        out: list[tuple[float, object]] = []
        for f in frames[bisect.bisect_left(frames, since, key=attrgetter("t")) :]:
            got = cache.get(f)
            if got is None:
                msg = can.Message(arbitration_id=f.id, data=f.data, is_extended_id=False)
                got = cache[f] = decode(msg)
            out.append((f.t, got))
        return out

    def statuses(self, since: float = 0.0) -> list[tuple[float, GatewayStatus]]:
        """The gateway's status frames (state, trip, rates) since ``since``."""
        codec = self.codecs.gateway_status
        got = self._decoded(codec.frame_id, codec.decode, since)
        return [(t, r) for t, r in got if isinstance(r, GatewayStatus)]

    def valve_commands(self, since: float = 0.0) -> list[tuple[float, ValveCommand]]:
        """Valve command frames (the gateway's, or a foreign master's) since ``since``."""
        codec = self.codecs.valve_command
        got = self._decoded(codec.frame_id, codec.decode, since)
        return [(t, r) for t, r in got if isinstance(r, ValveCommand)]

    def state(self) -> GatewayStatus | None:
        """The latest status frame of the last 5 s."""
        s = self.statuses(time.time() - 5.0)
        return s[-1][1] if s else None

    def wait_state(self, states: set[State], timeout_s: float) -> GatewayStatus:
        """Block until the gateway's status says one of ``states``; the status frame."""
        box: list[GatewayStatus | None] = [None]

        def ok() -> bool:
            box[0] = self.state()
            return box[0] is not None and State(box[0].state) in states

        try:
            wait_until(ok, timeout_s, f"gateway state in {sorted(s.name for s in states)}")
        except AssertionError as e:
            last = box[0]
            seen = "no status frame" if last is None else f"{State(last.state).name} {last}"
            raise AssertionError(f"{e}; last seen: {seen}") from None
        assert box[0] is not None
        return box[0]


@dataclass
class Rig:
    cfg: SimGatewayConfig
    codecs: Codecs
    procs: Procs
    monitor: Monitor
    witness: Proc
    sim: Proc
    panel: Proc
    gateway: Proc
    counters_before: dict[str, int]
    foreign_frames: list[Frame] = field(default_factory=list)
    gateway_exit: int | None = None
    counters_after: dict[str, int] = field(default_factory=dict)
    after_read_s: tuple[float, float] = (0.0, 0.0)  # wall clock around the read, s
    started_s: float = field(default_factory=time.time)  # wall clock, s

    def say(self, proc: Proc, command: str, ack: str, timeout_s: float = 60.0) -> str:
        """Write ``command`` to ``proc``'s stdin; its acknowledgement line (regex ``ack``)."""
        stdin = proc.popen.stdin
        assert stdin is not None
        seen = len(proc.text().splitlines())
        stdin.write(command + "\n")
        stdin.flush()
        return proc.wait_for_line(ack, timeout_s, after_line=seen)

    def panel_says(self, command: str) -> None:
        self.say(self.panel, command, rf"^panel: {command}$")

    def recording(self) -> Path:
        files = sorted(RECORDINGS.glob("*.mcap"))
        assert files, f"no recording in {RECORDINGS}"
        return files[-1]


def _cpu_s(proc: Proc) -> float | None:
    """CPU time (user + system, s) of a running process, or None once it has exited."""
    try:
        fields = Path(f"/proc/{proc.popen.pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.fixture(scope="module")
def rig(vcan: str) -> Iterator[Rig]:
    if shutil.which("candump") is None:
        pytest.skip("candump not installed (apt-get install can-utils)")
    cfg = load_sim_config(HIL_CONFIG)
    codecs = build_codecs(cfg)
    procs = Procs(hil_logdir("rig"))
    if RECORDINGS.exists():
        for f in RECORDINGS.glob("*"):
            f.unlink()
    local = Path(tempfile.mkdtemp(prefix="reclaimer-hil-"))
    before = link_counters(vcan)
    witness = procs.start(
        "candump",
        [*priority_prefix(fifo=10), *_LINEBUF, "candump", "-d", "-r", str(8 << 20), "-L", vcan],
        log=local / "candump.log",
    )
    monitor = Monitor(codecs, witness.log)
    cpu: dict[str, float] = {}
    try:
        cfgp = str(HIL_CONFIG)
        device = priority_prefix(nice=-10)
        sim = procs.cli("sim", "sim", "--config", cfgp, "--stdin", stdin=True, prefix=device)
        panel = procs.cli(
            "panel", "panel", "stop", "--config", cfgp, "--stdin", stdin=True, prefix=device
        )
        gateway = procs.cli("gateway", "run", "--config", cfgp, prefix=priority_prefix(nice=-5))
        rig = Rig(cfg, codecs, procs, monitor, witness, sim, panel, gateway, before)
        yield rig
    finally:
        for p in procs.started:
            c = _cpu_s(p)
            if c is not None:
                cpu[p.name] = c
        procs.close()
        (procs.logdir / "cpu.txt").write_text(
            "".join(f"{k}: {v:.1f} s CPU while running\n" for k, v in cpu.items())
        )
        if witness.log.exists():
            shutil.copy(witness.log, procs.logdir / "candump.log")
        shutil.rmtree(local, ignore_errors=True)


def _settled(rig: Rig, setpoint: float, after: float) -> bool:
    """The rate over the last SETTLE_WINDOW_S, all of it after ``after`` (wall s), is within
    SETTLE_TOL of ``setpoint``, in AUTO throughout."""
    start = time.time() - SETTLE_WINDOW_S
    if start < after:
        return False
    recent = rig.monitor.statuses(start)
    if len(recent) < SETTLE_WINDOW_S * 5:  # status frames at 10 Hz; allow a slow guest
        return False
    if any(State(s.state) != State.AUTO for _, s in recent):
        return False
    mean = sum(s.measured_t_h for _, s in recent) / len(recent)
    return abs(mean - setpoint) <= SETTLE_TOL * setpoint


def _cpu_line(rig: Rig) -> str:
    """CPU time of each rig process and of the tests since the rig started (a starved guest
    shows here: the sum near 2 s per s of wall time)."""
    up = time.time() - rig.started_s
    cpu = ", ".join(
        f"{p.name} {c:.0f} s" for p in rig.procs.started if (c := _cpu_s(p)) is not None
    )
    own = os.times()
    tests = own.user + own.system
    return f"CPU in the {up:.0f} s since the rig started: {cpu}, the tests {tests:.0f} s"


def _loop_context(rig: Rig, since: float) -> str:
    """What a failed closed-loop wait saw: the last window's status frames (how many, the
    states, the mean rate) and the gateway's log lines other than INFO since ``since``."""
    recent = rig.monitor.statuses(time.time() - SETTLE_WINDOW_S)
    states = sorted({State(s.state).name for _, s in recent})
    mean = sum(s.measured_t_h for _, s in recent) / len(recent) if recent else math.nan
    stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(since))
    lines = [
        ln for ln in rig.gateway.text().splitlines() if ln[:19] >= stamp and " INFO " not in ln
    ]
    return (
        f"last {SETTLE_WINDOW_S:g} s: {len(recent)} status frames, states {states}, mean rate "
        f"{mean:.0f} t/h; {_cpu_line(rig)}; gateway warnings "
        "since: " + ("; ".join(lines[-12:]) or "none")
    )


def _wait_settled(rig: Rig, setpoint: float, after: float, what: str) -> float:
    """Wait (up to 300 s) for :func:`_settled`; returns how long it took from ``after``."""
    try:
        wait_until(lambda: _settled(rig, setpoint, after), 300.0, what)
    except AssertionError as e:
        raise AssertionError(f"{e}; {_loop_context(rig, after)}") from None
    took = time.time() - after
    print(f"closed loop: {what}: {took:.1f} s")
    return took


def test_closed_loop_setpoint_step_and_density_change(rig: Rig) -> None:
    rig.gateway.wait_for_line(r"INIT -> STANDBY")
    rig.monitor.wait_state({State.STANDBY}, 60.0)
    t_auto = time.time()
    rig.panel_says("auto")
    rig.monitor.wait_state({State.AUTO}, 60.0)
    sp0 = rig.cfg.sim.panel.setpoint_t_h
    _wait_settled(rig, sp0, t_auto, f"settled at {sp0:g} t/h")
    sp1 = sp0 * 1.25
    t_step = time.time()
    rig.panel_says(f"setpoint {sp1:g}")
    _wait_settled(rig, sp1, t_step, f"settled at {sp1:g} t/h after the set-point step")
    # the material changes: the rate rises once the denser cut reaches the load cell (the
    # belt's delay), then the controller brings it back
    t_density = time.time()
    rig.say(rig.sim, f"density {DENSITY_FACTOR:g}", rf"^sim: density {DENSITY_FACTOR:g} at ")
    high = sp1 * (1.0 + SETTLE_TOL)
    seen: list[float] = []

    def disturbed() -> bool:
        seen[:] = [t for t, s in rig.monitor.statuses(t_density) if s.measured_t_h > high]
        return bool(seen)

    wait_until(disturbed, 60.0, f"the denser material to raise the rate above {high:g} t/h")
    print(f"closed loop: the density step reached the load cell after {seen[0] - t_density:.1f} s")
    _wait_settled(rig, sp1, seen[0], f"settled at {sp1:g} t/h after the density step")
    trips = [s for _, s in rig.monitor.statuses(t_auto) if s.trip_code != 0]
    codes = sorted({TripCode(s.trip_code).name for s in trips})
    assert trips == [], f"tripped: {codes}; {_loop_context(rig, t_auto)}"
    assert all(State(s.state) == State.AUTO for _, s in rig.monitor.statuses(t_auto + 30.0))
    print(f"closed loop: {_cpu_line(rig)}")


def test_second_master_on_the_command_id_trips(rig: Rig) -> None:
    # INIT has no TRIP transition: wait until the gateway is up
    rig.monitor.wait_state({State.STANDBY, State.AUTO}, START_TIMEOUT_S)
    t0 = time.time()
    with can.Bus(interface="socketcan", channel=rig.cfg.bus.channel, ignore_config=True) as bus:
        msg = rig.codecs.valve_command.encode(ValveCommand(0.0, True, False, 2.5))
        bus.send(msg)
        rig.foreign_frames.append(Frame(0.0, 0, msg.arbitration_id, bytes(msg.data)))
    st = rig.monitor.wait_state({State.TRIPPED}, 60.0)
    assert TripCode(st.trip_code) == TripCode.FOREIGN_MASTER
    time.sleep(1.0)
    after = [c for t, c in rig.monitor.valve_commands(t0) if not (c.enable and c.current_ma == 2.5)]
    tripped_at = next(t for t, s in rig.monitor.statuses(t0) if State(s.state) == State.TRIPPED)
    late = [c for t, c in rig.monitor.valve_commands(tripped_at + 0.5)]
    assert after and late and all(not c.enable and c.current_ma == 0.0 for c in late)
    # the cause is gone: a reset brings it back to STANDBY
    rig.panel_says("reset")
    rig.monitor.wait_state({State.STANDBY}, 60.0)


def test_plug_pulled_trips_within_the_stale_timeout(rig: Rig) -> None:
    c, s = rig.codecs, rig.cfg.safety
    # each stale trip: the frame whose absence it detects, and its limit (s)
    watched = {
        TripCode.ENCODER_STALE: (c.encoder.frame_id, s.encoder_stale_s),
        TripCode.LOADCELL_STALE: (c.loadcell.frame_id, s.loadcell_stale_s),
        TripCode.VALVE_STALE: (c.valve_status.frame_id, s.valve_stale_s),
        TripCode.HEARTBEAT_ENCODER: (c.heartbeat["encoder"].frame_id, s.heartbeat_timeout_s),
        TripCode.HEARTBEAT_LOADCELL: (c.heartbeat["loadcell"].frame_id, s.heartbeat_timeout_s),
        TripCode.HEARTBEAT_VALVE: (c.heartbeat["valve"].frame_id, s.heartbeat_timeout_s),
    }
    rig.panel_says("auto")
    rig.monitor.wait_state({State.AUTO}, 60.0)
    t_kill = time.time()
    rig.sim.popen.send_signal(signal.SIGKILL)
    rig.sim.popen.wait(30.0)
    st = rig.monitor.wait_state({State.TRIPPED}, 60.0)
    code = TripCode(st.trip_code)
    assert code in watched, code
    frame_id, limit = watched[code]
    last = max(f.t for f in rig.monitor.since(t_kill - 30.0) if f.id == frame_id)
    trip_t = next(t for t, x in rig.monitor.statuses(last) if State(x.state) == State.TRIPPED)
    latency = trip_t - last
    print(f"plug pulled: {code.name} {latency:.3f} s after its last frame (limit {limit:g} s)")
    # timed on kernel stamps: never before the limit; the bound above is loose (a slow guest)
    assert latency > limit - 0.05, "tripped before the data was stale"
    assert latency < limit + 3.0, "the trip came far later than the stale timeout"
    time.sleep(1.0)
    late = [c for t, c in rig.monitor.valve_commands(trip_t + 0.5)]
    assert late and all(not c.enable and c.current_ma == 0.0 for c in late)


def test_sigterm_during_recording_leaves_a_finished_file_and_a_safe_valve(rig: Rig) -> None:
    print(f"gateway: {_cpu_s(rig.gateway)} s CPU before SIGTERM")
    rig.gateway_exit = rig.gateway.stop(signal.SIGTERM)
    time.sleep(1.0)
    t_read = time.time()
    rig.counters_after = link_counters(rig.cfg.bus.channel)
    rig.after_read_s = (t_read, time.time())
    assert rig.gateway_exit == 0, rig.gateway.text()[-3000:]
    path = rig.recording()
    assert is_finished(path)
    cmds = rig.monitor.valve_commands()
    assert cmds and not cmds[-1][1].enable and cmds[-1][1].current_ma == 0.0
    statuses = rig.monitor.statuses()
    assert State(statuses[-1][1].state) not in COMMANDING
    events = [
        SAFETY_EVENT_SCHEMA.decode(m.data)
        for _, m in RecordingReader(path).messages([EVENTS_TOPIC])
    ]
    trips = {e["code"] for e in events if e["kind"] == "trip"}
    assert "FOREIGN_MASTER" in trips
    assert trips & {c.name for c in TripCode if "STALE" in c.name or "HEARTBEAT" in c.name}


def _socket_ready_s(gateway_log: str) -> float:
    """Wall time (s) by which the gateway's socket was bound and receiving: its log line on
    the receive buffer, written once the bus is open (asctime: local time, whole ms)."""
    for line in gateway_log.splitlines():
        if "CAN receive buffer on" in line:
            stamp, ms = line[:23].split(",")
            return time.mktime(time.strptime(stamp, "%Y-%m-%d %H:%M:%S")) + (int(ms) + 1) / 1e3
    raise AssertionError("no 'CAN receive buffer on' line in the gateway log")


def test_wire_witness_matches_counters_and_the_recording(rig: Rig) -> None:
    assert rig.gateway_exit == 0, "needs the SIGTERM test's finished recording"
    rig.witness.stop(signal.SIGINT, 30.0)
    wire = rig.monitor.since(0.0)
    before, after = rig.counters_before, rig.counters_after
    # vcan: every frame sent is one rx packet of the interface; candump saw each of those
    # counted between the two reads (and the frames after them), none dropped
    assert after["rx_dropped"] == before["rx_dropped"]
    in_window = after["rx_packets"] - before["rx_packets"]
    read_start, read_end = rig.after_read_s
    assert in_window > 0
    assert sum(f.t <= read_start for f in wire) <= in_window <= sum(f.t <= read_end for f in wire)

    path = rig.recording()
    rx: list[tuple[int, int, bytes]] = []  # (kernel stamp ns, id, data)
    tx: list[tuple[int, bytes]] = []
    for f in RecordingReader(path).decoded_frames():  # batches expanded, in frame order
        if f.direction == Direction.RX:
            rx.append((f.sec * 1_000_000_000 + f.nanosec, f.id, f.data))
        else:
            tx.append((f.id, f.data))
    assert rx and tx
    ids = set(rig.codecs.routes)
    gw_ids = {  # what the gateway sends
        rig.codecs.valve_command.frame_id,
        rig.codecs.gateway_status.frame_id,
        rig.codecs.gateway_status.frame_id2,
        rig.codecs.heartbeat["gateway"].frame_id,
        rig.codecs.gateway_diag.frame_id,
    }
    foreign = {(f.id, f.data) for f in rig.foreign_frames}

    def own(f: Frame) -> bool:
        return f.id in gw_ids and (f.id, f.data) not in foreign

    def received(f: Frame) -> bool:
        """The gateway's receive filter passes it, and it is not the gateway's own frame (a
        socket does not receive what it sent; the filter has the gateway's own ids too, the
        command id for a second master)."""
        return f.id in ids and not own(f)

    passed = [f for f in wire if received(f)]  # in kernel-stamp order (see Monitor)

    def same(w: Frame, r: tuple[int, int, bytes]) -> bool:
        return (
            w.id == r[1]
            and w.data == r[2]
            and -STAMP_SLACK_NS <= r[0] - w.us * 1000 < 1000 + STAMP_SLACK_NS
        )

    start = next((i for i, w in enumerate(passed) if same(w, rx[0])), None)
    assert start is not None, f"the first recorded frame {rx[0]} is not on the wire"
    # from the socket's opening on: nothing before the first recorded frame was missed
    ready = _socket_ready_s(rig.gateway.text())
    missed = [w for w in passed[:start] if w.t >= ready]
    assert not missed, f"{len(missed)} frames after the socket opened are not recorded"
    # every frame the filter passes, frame for frame by kernel stamp, id, data and order
    window = passed[start : start + len(rx)]
    # two frames stamped within a microsecond (candump's resolution) may be read either way
    diff = _first_difference(window, rx, same, lambda a, b: True)
    assert diff is None and len(window) == len(rx), (
        f"recorded {len(rx)} frames, wire {len(window)} from the first; "
        + ("" if diff is None else f"first difference at {diff}: {rx[diff]} vs {window[diff]}")
    )
    print(f"wire witness: {len(wire)} frames, {len(rx)} received and {len(tx)} sent recorded")
    # the gateway's own frames, one for one and in send order (its kernel stamps' order)
    sent = [f for f in wire if own(f)]
    head = _find([(f.id, f.data) for f in sent], tx[:20])
    assert head >= 0, "the recording's first transmitted frames are not on the wire"
    window = sent[head : head + len(tx)]
    diff = _first_difference(
        window, tx, lambda w, r: (w.id, w.data) == r, lambda a, b: a.us == b.us
    )
    assert diff is None and len(window) == len(tx), (
        f"sent {len(tx)} frames recorded, wire {len(window)} from the first; "
        + ("" if diff is None else f"first difference at {diff}: {_around(tx, window, diff)}")
    )


def _first_difference(
    window: list[Frame],
    recorded: Sequence[T],
    same: Callable[[Frame, T], bool],
    tied: Callable[[Frame, Frame], bool],
) -> int | None:
    """Index of the first recorded frame that the wire's ``window`` does not match, or None.
    Two neighbours on the wire that ``tied`` says were stamped alike may match swapped."""
    i = 0
    while i < min(len(window), len(recorded)):
        if same(window[i], recorded[i]):
            i += 1
        elif (
            i + 1 < min(len(window), len(recorded))
            and tied(window[i], window[i + 1])
            and same(window[i], recorded[i + 1])
            and same(window[i + 1], recorded[i])
        ):
            i += 2
        else:
            return i
    return None


def _around(recorded: Sequence[tuple[int, bytes]], window: list[Frame], i: int) -> str:
    """The recording and the wire around index ``i``, for a failure message."""
    lo = max(0, i - 3)
    rec = [(hex(r[0]), r[1].hex()) for r in recorded[lo : i + 4]]
    got = [(f.us, hex(f.id), f.data.hex()) for f in window[lo : i + 4]]
    return f"recorded {rec}, wire (us, id, data) {got}"


def _find(seq: list[tuple[int, bytes]], head: list[tuple[int, bytes]]) -> int:
    for i in range(len(seq) - len(head) + 1):
        if seq[i : i + len(head)] == head:
            return i
    return -1


def _count_frames(channel: str, frame_id: int, n: int, timeout_s: float) -> int:
    """Frames with ``frame_id`` read on a fresh socket, until ``n`` or the timeout."""
    got = 0
    end = time.monotonic() + timeout_s
    flt: list[can.typechecking.CanFilter] = [{"can_id": frame_id, "can_mask": 0x7FF}]
    with can.Bus(interface="socketcan", channel=channel, ignore_config=True, can_filters=flt) as b:
        while got < n and time.monotonic() < end:
            if b.recv(timeout=1.0) is not None:
                got += 1
    return got


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_sigkill_leaves_a_recording_that_recovers(rig: Rig, vcan: str) -> None:
    from gateway.recording.recover import recover

    earlier = set(RECORDINGS.glob("*.mcap"))  # the first gateway's, kept for a post-mortem
    gw = rig.procs.cli(
        "gateway2", "run", "--config", str(HIL_CONFIG), prefix=priority_prefix(nice=-5)
    )
    # the witness has stopped: count its status frames on a socket of this process
    sid = rig.codecs.gateway_status.frame_id
    n = _count_frames(vcan, sid, 20, START_TIMEOUT_S)
    assert n == 20, f"{n} status frames from the second gateway:\n{gw.text()[-3000:]}"
    time.sleep(2.0 * rig.cfg.recording.flush_interval_s)
    # Killed alone, the gateway's writer process would finish the file (its pipes close).
    # Kill the writer with it, as a SIGKILL of the whole unit's control group (systemd's
    # final kill) does, so that nothing finishes the file.
    children = [
        int(c)
        for t in Path(f"/proc/{gw.popen.pid}/task").iterdir()
        for c in (t / "children").read_text().split()
    ]
    writers = [c for c in children if "writer_main" in _cmdline(c)]
    assert len(writers) == 1, [_cmdline(c) for c in children]
    os.kill(writers[0], signal.SIGKILL)
    gw.stop(signal.SIGKILL)
    (path,) = set(RECORDINGS.glob("*.mcap")) - earlier
    assert not is_finished(path)
    report = recover(path)
    assert is_finished(path), report.summary()
    frames = list(RecordingReader(path).decoded_frames())
    assert len(frames) > 0
