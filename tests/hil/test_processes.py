"""The gateway, the simulated plant and a PLC stand-in as separate OS processes on vcan0.

One rig runs for the whole module (each Python process costs 10-120 s of imports in a TCG
guest): ``candump`` as the wire witness, ``reclaimer-gateway sim``, ``reclaimer-gateway panel``
(driven over its stdin) and ``reclaimer-gateway run``, plus a monitor socket in this process.
The tests run in file order on it: closed loop, second master, plug pulled, SIGTERM during
recording, the wire witness; then SIGKILL on a second gateway. They assert on states, counts
and exact frame matches; latencies are printed, with loose bounds only.
"""

from __future__ import annotations

import os
import shutil
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import pytest

from drivers.codecs import Codecs, build_codecs
from drivers.plc import GatewayStatus, GatewayStatus2
from drivers.valve import ValveCommand
from gateway.recording.canframe import FRAMES_TOPIC, Direction, decode_frame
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
    wait_until,
)

#: Each scenario waits on real processes in real time; in a TCG guest a process start alone
#: takes minutes (the suite-wide 300 s would cut the first test short).
pytestmark = pytest.mark.timeout(900)

RECORDINGS = ROOT / "logs" / "hil" / "recordings"
#: Density step of the simulated material (sim time s, factor): a disturbance to reject.
DENSITY_STEP = (360.0, 1.15)
SETTLE_TOL = 0.06  # |mean rate - set-point| / set-point over the settle window
SETTLE_WINDOW_S = 10.0
#: candump writes its log through stdio: line-buffer it so the tests see frames promptly.
_LINEBUF = ["stdbuf", "-oL"] if shutil.which("stdbuf") else []


@dataclass(frozen=True)
class Frame:
    """A frame seen by the monitor: kernel stamp (s, wall clock), id, data."""

    t: float
    id: int
    data: bytes


@dataclass
class Monitor:
    """Every frame on the bus with its kernel stamp, read from the candump witness's log
    (no Python receive loop competing for a slow guest's CPUs)."""

    channel: str
    codecs: Codecs
    log: Path
    frames: list[Frame] = field(default_factory=list)
    _offset: int = 0
    _partial: bytes = b""

    def snapshot(self, since: float = 0.0) -> list[Frame]:
        try:
            with open(self.log, "rb") as f:
                f.seek(self._offset)
                chunk = f.read()
        except FileNotFoundError:
            chunk = b""
        self._offset += len(chunk)
        data = self._partial + chunk
        lines = data.split(b"\n")
        self._partial = lines.pop()
        self.frames.extend(_candump(b"\n".join(lines).decode(errors="replace")))
        return [f for f in self.frames if f.t >= since]

    def close(self) -> None:
        pass

    def statuses(self, since: float = 0.0) -> list[tuple[float, GatewayStatus]]:
        out = []
        sid = self.codecs.gateway_status.frame_id
        for f in self.snapshot(since):
            if f.id == sid:
                r = self.codecs.gateway_status.decode(can.Message(arbitration_id=f.id, data=f.data))
                if isinstance(r, GatewayStatus):
                    out.append((f.t, r))
        return out

    def status2(self, since: float = 0.0) -> list[tuple[float, GatewayStatus2]]:
        out = []
        sid = self.codecs.gateway_status.frame_id2
        for f in self.snapshot(since):
            if f.id == sid:
                r = self.codecs.gateway_status.decode(can.Message(arbitration_id=f.id, data=f.data))
                if isinstance(r, GatewayStatus2):
                    out.append((f.t, r))
        return out

    def valve_commands(self, since: float = 0.0) -> list[tuple[float, ValveCommand]]:
        out = []
        cid = self.codecs.valve_command.frame_id
        for f in self.snapshot(since):
            if f.id == cid:
                r = self.codecs.valve_command.decode(can.Message(arbitration_id=f.id, data=f.data))
                if isinstance(r, ValveCommand):
                    out.append((f.t, r))
        return out

    def state(self) -> GatewayStatus | None:
        s = self.statuses(time.time() - 5.0)
        return s[-1][1] if s else None

    def wait_state(self, states: set[State], timeout_s: float) -> GatewayStatus:
        box: list[GatewayStatus] = []

        def ok() -> bool:
            st = self.state()
            if st is not None and State(st.state) in states:
                box.append(st)
                return True
            return False

        wait_until(ok, timeout_s, f"gateway state in {sorted(s.name for s in states)}")
        return box[-1]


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
    sim_started_wall: float
    foreign_frames: list[Frame] = field(default_factory=list)
    gateway_exit: int | None = None
    counters_after: dict[str, int] = field(default_factory=dict)

    def panel_says(self, command: str) -> None:
        stdin = self.panel.popen.stdin
        assert stdin is not None
        stdin.write(command + "\n")
        stdin.flush()
        self.panel.wait_for_line(rf"^panel: {command}$", 60.0)

    def recording(self) -> Path:
        files = sorted(RECORDINGS.glob("*.mcap"))
        assert files, f"no recording in {RECORDINGS}"
        return files[-1]


@pytest.fixture(scope="module")
def rig(vcan: str) -> Iterator[Rig]:
    if os.environ.get("RECLAIMER_HIL_PROCESSES") != "1":
        pytest.skip(
            "the process rig (sim, panel, run, candump; ~10 min) is opt-in with "
            "RECLAIMER_HIL_PROCESSES=1: in a TCG guest on a loaded 2-core host its gateway "
            "overran 116 of 120 ticks and stayed in INIT, so it is not yet in CI's 15 min"
        )
    cfg = load_sim_config(HIL_CONFIG)
    codecs = build_codecs(cfg)
    procs = Procs(hil_logdir("rig"))
    if RECORDINGS.exists():
        for f in RECORDINGS.glob("*"):
            f.unlink()
    for tool in ("candump", "chrt"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not installed (apt-get install can-utils util-linux)")
    before = link_counters(vcan)
    witness = procs.start(
        "candump",
        ["chrt", "-f", "10", *_LINEBUF, "candump", "-d", "-r", str(8 << 20), "-L", vcan],
    )
    monitor = Monitor(vcan, codecs, witness.log)
    try:
        cfgp = str(HIL_CONFIG)
        at, factor = DENSITY_STEP
        sim = procs.cli("sim", "sim", "--config", cfgp, "--density-step", f"{at}:{factor}")
        panel = procs.cli("panel", "panel", "stop", "--config", cfgp, "--stdin", stdin=True)
        gateway = procs.cli("gateway", "run", "--config", cfgp)
        sim.wait_for_line(r"^sim: running")
        rig = Rig(cfg, codecs, procs, monitor, witness, sim, panel, gateway, before, time.time())
        yield rig
    finally:
        monitor.close()
        procs.close()


def _settled(rig: Rig, setpoint: float) -> bool:
    recent = rig.monitor.statuses(time.time() - SETTLE_WINDOW_S)
    if len(recent) < SETTLE_WINDOW_S * 5:  # status frames at 10 Hz; allow a slow guest
        return False
    if any(State(s.state) != State.AUTO for _, s in recent):
        return False
    mean = sum(s.measured_t_h for _, s in recent) / len(recent)
    return abs(mean - setpoint) <= SETTLE_TOL * setpoint


def test_closed_loop_setpoint_step_and_density_change(rig: Rig) -> None:
    rig.gateway.wait_for_line(r"INIT -> STANDBY")
    rig.monitor.wait_state({State.STANDBY}, 60.0)
    t_auto = time.time()
    rig.panel_says("auto")
    rig.monitor.wait_state({State.AUTO}, 60.0)
    sp0 = rig.cfg.sim.panel.setpoint_t_h
    wait_until(lambda: _settled(rig, sp0), 300.0, f"the rate to settle at {sp0:g} t/h")
    sp1 = sp0 * 1.25
    rig.panel_says(f"setpoint {sp1:g}")
    wait_until(lambda: _settled(rig, sp1), 300.0, f"the rate to settle at {sp1:g} t/h")
    # the material changes (sim time ~ wall time since the sim started); then settle again
    at, _ = DENSITY_STEP
    wait_until(lambda: time.time() - rig.sim_started_wall > at + 5.0, at + 60.0, "the density step")
    wait_until(lambda: _settled(rig, sp1), 300.0, "the rate to settle after the density step")
    trips = [s for _, s in rig.monitor.statuses(t_auto) if s.trip_code != 0]
    assert trips == [], f"tripped: {trips[:3]}"
    assert all(State(s.state) == State.AUTO for _, s in rig.monitor.statuses(t_auto + 30.0))


def test_second_master_on_the_command_id_trips(rig: Rig) -> None:
    # INIT has no TRIP transition: wait until the gateway is up
    rig.monitor.wait_state({State.STANDBY, State.AUTO}, START_TIMEOUT_S)
    t0 = time.time()
    with can.Bus(interface="socketcan", channel=rig.monitor.channel, ignore_config=True) as bus:
        msg = rig.codecs.valve_command.encode(ValveCommand(0.0, True, False, 2.5))
        bus.send(msg)
        rig.foreign_frames.append(Frame(0.0, msg.arbitration_id, bytes(msg.data)))
    st = rig.monitor.wait_state({State.TRIPPED}, 60.0)
    assert TripCode(st.trip_code) == TripCode.FOREIGN_MASTER
    time.sleep(1.0)
    after = [c for t, c in rig.monitor.valve_commands(t0) if not (c.enable and c.current_ma == 2.5)]
    tripped_at = next(t for t, s in rig.monitor.statuses(t0) if State(s.state) == State.TRIPPED)
    late = [c for t, c in after if t > tripped_at + 0.5]
    assert late and all(not c.enable and c.current_ma == 0.0 for c in late)
    # the cause is gone: a reset brings it back to STANDBY
    rig.panel_says("reset")
    rig.monitor.wait_state({State.STANDBY}, 60.0)


def test_plug_pulled_trips_within_the_stale_timeout(rig: Rig) -> None:
    sim_ids = {
        rig.codecs.encoder.frame_id,
        rig.codecs.loadcell.frame_id,
        rig.codecs.valve_status.frame_id,
    }
    rig.panel_says("auto")
    rig.monitor.wait_state({State.AUTO}, 60.0)
    rig.sim.popen.send_signal(signal.SIGKILL)
    rig.sim.popen.wait(30.0)
    t_kill = time.time()
    st = rig.monitor.wait_state({State.TRIPPED}, 60.0)
    stale = {
        TripCode.ENCODER_STALE,
        TripCode.LOADCELL_STALE,
        TripCode.VALVE_STALE,
        TripCode.HEARTBEAT_ENCODER,
        TripCode.HEARTBEAT_LOADCELL,
        TripCode.HEARTBEAT_VALVE,
    }
    assert TripCode(st.trip_code) in stale
    frames = rig.monitor.snapshot(t_kill - 30.0)
    last_sim = max(f.t for f in frames if f.id in sim_ids)
    trip_t = next(t for t, s in rig.monitor.statuses(last_sim) if State(s.state) == State.TRIPPED)
    limit = min(rig.cfg.safety.encoder_stale_s, rig.cfg.safety.valve_stale_s)
    latency = trip_t - last_sim
    print(f"plug pulled: trip {latency:.3f} s after the last plant frame (limit {limit:g} s)")
    assert latency > limit - 0.05, "tripped before the data was stale"
    assert latency < limit + 3.0, "the trip came far later than the stale timeout"
    time.sleep(1.0)
    late = [c for t, c in rig.monitor.valve_commands(trip_t + 0.5)]
    assert late and all(not c.enable and c.current_ma == 0.0 for c in late)


def test_sigterm_during_recording_leaves_a_finished_file_and_a_safe_valve(rig: Rig) -> None:
    rig.gateway_exit = rig.gateway.stop(signal.SIGTERM)
    time.sleep(1.0)
    rig.counters_after = link_counters(rig.monitor.channel)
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


def _candump(text: str) -> list[Frame]:
    out = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) != 3 or not parts[0].startswith("("):
            continue
        ident, _, data = parts[2].partition("#")
        out.append(Frame(float(parts[0][1:-1]), int(ident, 16), bytes.fromhex(data)))
    return out


def test_wire_witness_matches_counters_and_the_recording(rig: Rig) -> None:
    assert rig.gateway_exit == 0, "needs the SIGTERM test's finished recording"
    rig.witness.stop(signal.SIGINT, 30.0)
    wire = _candump(rig.witness.text())
    before, after = rig.counters_before, rig.counters_after
    # vcan: every frame sent is one rx packet of the interface; candump saw each one
    assert after["rx_dropped"] == before["rx_dropped"]
    in_window = after["rx_packets"] - before["rx_packets"]
    assert len(wire) >= in_window > 0
    assert len([f for f in wire if f.t <= rig.monitor.snapshot()[-1].t]) >= in_window - 10

    path = rig.recording()
    rx, tx = [], []
    for _, m in RecordingReader(path).messages([FRAMES_TOPIC]):
        f = decode_frame(m.data)
        item = Frame(f.timestamp_s, f.id, f.data)
        (rx if f.direction == Direction.RX else tx).append(item)
    assert rx and tx
    ids = set(rig.codecs.routes)
    # every frame the gateway's filter passes, for the whole time its socket received
    seen = [f for f in wire if f.id in ids and rx[0].t <= f.t <= rx[-1].t]
    key = [(round(f.t, 6), f.id, f.data) for f in seen]
    got = [(round(f.t, 6), f.id, f.data) for f in rx]
    assert got == key, _first_difference(got, key)
    # the gateway's own frames, one for one and in order
    gw_ids = {
        rig.codecs.valve_command.frame_id,
        rig.codecs.gateway_status.frame_id,
        rig.codecs.gateway_status.frame_id2,
        rig.codecs.heartbeat["gateway"].frame_id,
    }
    foreign = {(f.id, f.data) for f in rig.foreign_frames}
    wire_tx = [(f.id, f.data) for f in wire if f.id in gw_ids and (f.id, f.data) not in foreign]
    rec_tx = [(f.id, f.data) for f in tx]
    start = _find(wire_tx, rec_tx[:20])
    assert start >= 0, "the recording's first transmitted frames are not on the wire"
    assert wire_tx[start : start + len(rec_tx)] == rec_tx


def _find(seq: list[tuple[int, bytes]], head: list[tuple[int, bytes]]) -> int:
    for i in range(len(seq) - len(head) + 1):
        if seq[i : i + len(head)] == head:
            return i
    return -1


def _first_difference(a: list[object], b: list[object]) -> str:
    for i, (x, y) in enumerate(zip(a, b, strict=False)):
        if x != y:
            return f"recorded {len(a)}, wire {len(b)}; first difference at {i}: {x} != {y}"
    return f"recorded {len(a)} frames, wire {len(b)}"


def test_sigkill_leaves_a_recording_that_recovers(rig: Rig, vcan: str) -> None:
    from gateway.recording.recover import recover

    for f in RECORDINGS.glob("*"):
        f.unlink()
    gw = rig.procs.cli("gateway2", "run", "--config", str(HIL_CONFIG))
    gw.wait_for_line(r"INIT|STANDBY|state|signal|started|recording|receive buffer", START_TIMEOUT_S)
    t0 = time.time()
    wait_until(lambda: len(rig.monitor.statuses(t0)) >= 20, 120.0, "gateway status frames")
    time.sleep(2.0 * rig.cfg.recording.flush_interval_s)
    gw.stop(signal.SIGKILL)
    path = rig.recording()
    assert not is_finished(path)
    report = recover(path)
    assert is_finished(path), report.summary()
    frames = list(RecordingReader(path).messages([FRAMES_TOPIC]))
    assert len(frames) > 0
