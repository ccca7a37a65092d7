"""udp_multicast between processes of one host: own frames are not another master's.

Every test that sends runs in a network namespace of its own (:mod:`tests.netns`): the frames
never leave it. The ``case_*`` functions run inside it and return what they saw; the tests
assert on that.
"""

from __future__ import annotations

import os
import re
import select
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import pytest

from tests.netns import (
    BRIDGE6_SETUP,
    BRIDGE_SETUP,
    GROUP,
    LO_SETUP,
    ROOT,
    call_in_netns,
    popen_in_netns,
    require_netns,
)

PORT = 43113


GROUP6 = "ff15::7079:7468:6f6e"
"""An IPv6 site-local multicast group of the tests."""


def _bus(group: str = GROUP, **kwargs: Any) -> can.BusABC:
    from drivers.bus import open_bus
    from gateway.config import BusConfig

    return open_bus(BusConfig(interface="udp_multicast", channel=group), **kwargs)


def _frames(bus: can.BusABC, wait_s: float = 0.3) -> list[tuple[int, str, bool]]:
    """Every frame ``bus`` receives within ``wait_s`` s: (id, data hex, is_rx)."""
    out = []
    end = time.monotonic() + wait_s
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is not None:
            out.append((msg.arbitration_id, bytes(msg.data).hex(), msg.is_rx))
    return out


def case_own_frames(group: str = GROUP) -> dict[str, Any]:
    """Three buses on one group: who receives what."""
    a, b, c = _bus(group), _bus(group), _bus(group, receive_own_messages=True)
    try:
        a.send(can.Message(arbitration_id=0x201, data=b"\x01\x02", is_extended_id=False))
        seen_a1, seen_b1, seen_c1 = _frames(a), _frames(b), _frames(c)
        c.send(can.Message(arbitration_id=0x202, data=b"\x03", is_extended_id=False))
        seen_b2, seen_c2 = _frames(b), _frames(c)
        # a non-blocking drain goes on past an own frame queued before the others' frames
        b.send(can.Message(arbitration_id=0x203, data=b"\x04", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x204, data=b"\x05", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x205, data=b"\x06", is_extended_id=False))
        time.sleep(0.2)
        drained = []
        while (msg := b.recv(timeout=0.0)) is not None:
            drained.append(msg.arbitration_id)
        return {
            "a_own": seen_a1,
            "b": seen_b1,
            "c": seen_c1,
            "b_from_c": seen_b2,
            "c_own": seen_c2,
            "b_drained": drained,
            "addresses": [list(getattr(x, "own_address", ())) for x in (a, b, c)],
        }
    finally:
        for x in (a, b, c):
            x.shutdown()


def case_own_frames_ipv6() -> dict[str, Any]:
    """:func:`case_own_frames` on an IPv6 group."""
    return case_own_frames(GROUP6)


@pytest.mark.parametrize(
    ("case", "setup"),
    [("case_own_frames", LO_SETUP), ("case_own_frames_ipv6", BRIDGE6_SETUP)],
    ids=["ipv4-lo", "ipv6"],
)
def test_a_bus_never_reads_its_own_frames_and_every_other_member_does(
    case: str, setup: str
) -> None:
    r = call_in_netns(f"{__name__}:{case}", setup)
    assert r["a_own"] == []  # the sender: its frame is not looped back to it
    assert r["b"] == [[0x201, "0102", True]]
    assert r["c"] == [[0x201, "0102", True]]
    assert r["b_from_c"] == [[0x202, "03", True]]
    assert r["c_own"] == [[0x202, "03", False]]  # receive_own_messages: python-can's is_rx
    assert r["b_drained"] == [0x204, 0x205]  # its own 0x203 skipped, the drain went on
    ports = [addr[1] for addr in r["addresses"]]
    assert len(set(ports)) == 3  # a sending port of its own per bus


def case_garbage_datagrams() -> dict[str, Any]:
    """Datagrams that are no CAN frame on the group port (truncated, random, empty), then a
    frame: the bus drops and counts them and reads the frame."""
    import socket as so

    b = _bus()
    sender = _bus()
    raw = so.socket(so.AF_INET, so.SOCK_DGRAM)
    try:
        port = b._multicast.port  # type: ignore[attr-defined]  # python-can's group port
        good = can.Message(arbitration_id=0x321, data=b"\x07\x08", is_extended_id=False)
        from can.interfaces.udp_multicast.utils import pack_message

        for junk in (b"", b"\x00" * 3, bytes(range(256)), pack_message(good)[:-2]):
            raw.sendto(junk, (GROUP, port))
        sender.send(good)
        got = _frames(b)
        return {"got": got, "malformed": b.malformed_datagrams}  # type: ignore[attr-defined]
    finally:
        raw.close()
        b.shutdown()
        sender.shutdown()


def test_a_datagram_that_is_no_frame_is_dropped_and_counted_not_fatal() -> None:
    r = call_in_netns(f"{__name__}:case_garbage_datagrams")
    assert r["got"] == [[0x321, "0708", True]]
    assert r["malformed"] == 4  # empty, 3 bytes, 256 random bytes, a frame cut short


def case_gateway_receiver() -> dict[str, Any]:
    """The gateway's receive path on udp_multicast: its own valve commands, then a second
    master's (an exact replay of one, and another command)."""
    from drivers.codecs import build_codecs
    from drivers.valve import ValveCommand
    from gateway.receiver import Receiver
    from gateway.sim.composed import load_sim_config

    cfg = load_sim_config(str(ROOT / "config" / "reclaimer.yaml"))
    codecs = build_codecs(cfg)
    rx = Receiver(codecs, now_s=time.monotonic)
    gw = _bus(interface="udp_multicast", channel=GROUP, can_filters=codecs.filters())
    other = _bus()
    try:
        sent = []
        for k in range(10):
            cmd = ValveCommand(
                time.time(), enable=True, fault_reset=False, current_ma=1.0, counter=k
            )
            msg = codecs.valve_command.encode(cmd)
            gw.send(msg)
            sent.append(msg)
            time.sleep(0.005)
        time.sleep(0.2)
        own_read = rx.drain(gw)
        after_own = rx.snapshot().health.foreign_commands
        other.send(sent[-1])  # an exact copy of the gateway's last command
        evil = ValveCommand(time.time(), enable=True, fault_reset=False, current_ma=9.0, counter=10)
        other.send(codecs.valve_command.encode(evil))
        time.sleep(0.2)
        foreign_read = rx.drain(gw)
        return {
            "own_read": own_read,
            "after_own": after_own,
            "foreign_read": foreign_read,
            "after_foreign": rx.snapshot().health.foreign_commands,
        }
    finally:
        gw.shutdown()
        other.shutdown()


def test_the_gateway_counts_a_second_master_but_not_its_own_commands() -> None:
    r = call_in_netns(f"{__name__}:case_gateway_receiver")
    assert r["own_read"] == 0  # its 10 commands never came back
    assert r["after_own"] == 0
    assert r["foreign_read"] == 2
    assert r["after_foreign"] == 2  # the exact replay of its own frame counts too


def _member() -> socket.socket:
    """A socket as python-can's udp_multicast opens it: the group's port, joined."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    s.bind(("", PORT))
    req = socket.inet_aton(GROUP) + struct.pack("@I", socket.INADDR_ANY)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, req)
    return s


def _got(s: socket.socket) -> int:
    n = 0
    while select.select([s], [], [], 0.2)[0]:
        s.recv(64)
        n += 1
    return n


def case_multicast_loop_off() -> dict[str, int]:
    """IP_MULTICAST_LOOP off on the sending member: who still receives its datagram."""
    sender, other = _member(), _member()
    try:
        sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 0)
        sender.sendto(b"x", (GROUP, PORT))
        return {"sender": _got(sender), "other": _got(other)}
    finally:
        sender.close()
        other.close()


def test_multicast_loop_off_cannot_drop_only_ones_own_frames() -> None:
    """Why the bus tells its frames by source address: IP_MULTICAST_LOOP off takes the frame
    from every local process on an Ethernet-like interface, and from none on lo."""
    ether = call_in_netns(f"{__name__}:case_multicast_loop_off", BRIDGE_SETUP)
    assert ether == {"sender": 0, "other": 0}
    lo = call_in_netns(f"{__name__}:case_multicast_loop_off", LO_SETUP)
    assert lo == {"sender": 1, "other": 1}


UDP_CONFIG = ROOT / "config" / "udp_multicast.yaml"


def _cli(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "gateway", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


def test_check_config_accepts_the_shipped_udp_multicast_config() -> None:
    r = _cli("check-config", str(UDP_CONFIG))
    assert r.returncode == 0, r.stderr
    assert "interface: udp_multicast\n  channel: 239.74.163.2\n" in r.stdout
    assert "face:\n  enabled: true\n" in r.stdout


def test_udp_multicast_config_differs_from_the_default_only_in_bus_and_face() -> None:
    from gateway.sim.composed import load_sim_config

    udp = load_sim_config(str(UDP_CONFIG))
    default = load_sim_config(str(ROOT / "config" / "reclaimer.yaml"))
    assert udp.bus.interface == "udp_multicast"
    same = (
        "nodes",
        "dbc",
        "loop",
        "plant",
        "controller",
        "safety",
        "supervisor",
        "recording",
        "plc",
    )
    for section in same:
        assert getattr(udp, section) == getattr(default, section), section
    assert udp.sim == default.sim
    assert udp.bus.model_copy(update={"interface": "virtual", "channel": "reclaimer0"}) == (
        default.bus
    )
    assert udp.face.enabled and not udp.face.opcua.enabled and udp.face.prometheus.enabled


def test_a_udp_multicast_channel_must_be_a_multicast_group() -> None:
    from gateway.preflight import channel_problems
    from gateway.sim.composed import load_sim_config

    cfg = load_sim_config(str(UDP_CONFIG))
    assert channel_problems(cfg) == []
    assert channel_problems(cfg, channel="ff15::1") == []
    (line,) = channel_problems(cfg, channel="reclaimer0")
    assert line.startswith("--channel: interface='udp_multicast' channel='reclaimer0': not a")
    (line,) = channel_problems(cfg, channel="10.0.0.1")
    assert "not a multicast group address" in line


def test_sim_refuses_a_negative_panel_stop_time() -> None:
    r = _cli("sim", "--config", str(UDP_CONFIG), "--panel-stop-s", "-1")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == ["--panel-stop-s: must be in 0..3600 s (got -1.0)"]


def _metrics(port: int = 9464) -> dict[str, float]:
    """The face's /metrics (inside the namespace): sample name with labels -> value."""
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2.0) as r:
        text = r.read().decode()
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = float(value)
    return out


def case_three_processes() -> dict[str, Any]:
    """``run``, ``face`` and ``sim`` as separate processes on udp_multicast; once the
    gateway is in AUTO a fourth sender repeats one of its valve commands."""
    import tempfile

    from drivers.codecs import build_codecs
    from gateway.sim.composed import load_sim_config

    cfg = load_sim_config(str(UDP_CONFIG))
    codecs = build_codecs(cfg)
    logs = Path(tempfile.mkdtemp(prefix="udp3-"))
    procs: dict[str, subprocess.Popen[str]] = {}

    def start(name: str, *args: str) -> None:
        out = (logs / f"{name}.log").open("w")
        procs[name] = subprocess.Popen(
            [sys.executable, "-m", "gateway", *args, "--config", str(UDP_CONFIG)],
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
            text=True,
        )

    def log(name: str) -> str:
        return (logs / f"{name}.log").read_text()

    def wait_for(what: str, check: Any, timeout_s: float) -> Any:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            got = check()
            if got:
                return got
            for name, p in procs.items():
                if p.poll() is not None:
                    raise AssertionError(f"{name} exited {p.returncode}:\n{log(name)}")
            time.sleep(0.2)
        raise AssertionError(f"no {what} within {timeout_s:g} s:\n" + _all(procs, log))

    def face_view() -> dict[str, float] | None:
        try:
            m = _metrics()
        except OSError:
            return None
        return m if m.get('reclaimer_gateway_state_info{name="AUTO"}') == 1.0 else None

    result: dict[str, Any] = {}
    witness = None
    try:
        start("run", "run", "--no-record", "--duration", "40")
        start("face", "face", "--duration", "45")
        start("sim", "sim", "--panel-stop-s", "3", "--duration-s", "45")
        wait_for("AUTO", lambda: "STANDBY -> AUTO" in log("run"), 40.0)
        witness = _bus()
        seen = wait_for("the face in AUTO", face_view, 15.0)
        time.sleep(3.0)  # AUTO for a while: no trip from its own frames
        result["run_before"] = log("run")
        result["face"] = {k: v for k, v in seen.items() if "state_info" in k or "source_up" in k}
        command = wait_for(
            "a valve command",
            lambda: next(
                (
                    m
                    for m in iter(lambda: witness.recv(timeout=0.5), None)
                    if m.arbitration_id == codecs.valve_command.frame_id
                ),
                None,
            ),
            5.0,
        )
        witness.send(command)  # a second master: an exact copy of the gateway's own frame
        wait_for("the trip", lambda: "TRIP FOREIGN_MASTER" in log("run"), 10.0)
        for p in procs.values():
            p.terminate()
        result["codes"] = {n: p.wait(timeout=20) for n, p in procs.items()}
        result["run"] = log("run")
        result["sim"] = log("sim")
        return result
    finally:
        if witness is not None:
            witness.shutdown()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()


def _all(procs: dict[str, Any], log: Any) -> str:
    return "\n".join(f"--- {n}\n{log(n)}" for n in procs)


def test_sim_run_and_face_as_three_processes_reach_auto_without_a_trip() -> None:
    """The three-terminal setup of config/udp_multicast.yaml, in a namespace of its own."""
    r = call_in_netns(f"{__name__}:case_three_processes", timeout_s=90.0)
    before = r["run_before"]
    assert "transition INIT -> STANDBY" in before
    assert "transition STANDBY -> AUTO: PLC requests AUTO" in before
    assert "TRIP" not in before  # its own commands, looped back, are no second master
    face = r["face"]
    assert face['reclaimer_gateway_state_info{name="AUTO"}'] == 1.0
    for source in ("encoder", "loadcell", "valve", "valve_command", "plc", "gateway_status"):
        assert face[f'reclaimer_face_source_up{{source="{source}"}}'] == 1.0, source
    # a real second sender on the valve-command COB-ID still trips, even an exact copy
    assert "TRIP FOREIGN_MASTER: 1 frame(s) from another master" in r["run"]
    assert r["codes"] == {"run": 0, "face": 0, "sim": 0}
    assert re.search(r"^sim: panel requests AUTO at 3\.0\d\d s$", r["sim"], re.M), r["sim"]


def test_check_config_notes_that_virtual_is_one_process_only() -> None:
    from drivers.bus import IN_PROCESS_ONLY

    r = _cli("check-config", str(ROOT / "config" / "reclaimer.yaml"))
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[1] == f"# note: {IN_PROCESS_ONLY}"
    assert "# note:" not in _cli("check-config", str(UDP_CONFIG)).stdout


def test_decode_on_virtual_says_it_sees_only_its_own_process(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from drivers.bus import IN_PROCESS_ONLY
    from gateway.cli.main import main

    assert main(["decode", "--channel", "note-test", "--duration", "0.05"]) == 0
    assert capsys.readouterr().err.splitlines() == [f"decode: note: {IN_PROCESS_ONLY}"]


def test_no_route_for_the_group_is_one_line_and_exit_2() -> None:
    """A host without a route for the group (no network at all): run says so and how."""
    setup = "ip link set lo up"
    require_netns(setup)
    p = popen_in_netns(
        [sys.executable, "-m", "gateway", "run", "--config", str(UDP_CONFIG), "--no-record"],
        setup,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2, out + err
    (line,) = err.splitlines()
    assert line.startswith("bus: cannot open CAN bus interface='udp_multicast'"), line
    assert "ip route add 239.0.0.0/8 dev lo" in line
