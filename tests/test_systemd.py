"""gateway.systemd against a real unix datagram socket, the watchdog policy, and the unit file."""

from __future__ import annotations

import itertools
import logging
import os
import re
import shutil
import socket
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from gateway.loop import Loop, SimClock, Tick, TickCallbacks, TickStats
from gateway.systemd import (
    Notifier,
    WatchdogPolicy,
    format_message,
    notify_socket_address,
    watchdog_interval_ns,
)

UNIT = Path(__file__).resolve().parents[1] / "config" / "systemd" / "reclaimer-gateway.service"
PERIOD = 20_000_000  # ns, 50 Hz
S = 1_000_000_000


@pytest.fixture
def listener() -> Iterator[tuple[socket.socket, str]]:
    """A bound AF_UNIX datagram socket playing systemd (short path: sun_path is 108 bytes)."""
    with tempfile.TemporaryDirectory(prefix="sdn-", dir="/tmp") as d:
        path = os.path.join(d, "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            sock.bind(path)
            sock.setblocking(False)  # unix datagrams are delivered synchronously
            yield sock, path
        finally:
            sock.close()


def received(sock: socket.socket) -> list[bytes]:
    out: list[bytes] = []
    while True:
        try:
            out.append(sock.recv(4096))
        except BlockingIOError:
            return out


def test_messages_have_the_sd_notify_format(listener: tuple[socket.socket, str]) -> None:
    sock, path = listener
    n = Notifier({"NOTIFY_SOCKET": path})
    try:
        assert n.enabled
        assert n.ready()
        assert n.ready(status="bus open, loop at 50 Hz")
        assert n.watchdog()
        assert n.status("AUTO 2000 t/h\nsecond line")
        assert n.stopping()
        assert n.stopping(status="SIGTERM: valve safe")
    finally:
        n.close()
    assert received(sock) == [
        b"READY=1",
        b"READY=1\nSTATUS=bus open, loop at 50 Hz",
        b"WATCHDOG=1",
        b"STATUS=AUTO 2000 t/h second line",
        b"STOPPING=1",
        b"STOPPING=1\nSTATUS=SIGTERM: valve safe",
    ]
    assert n.sent == 6 and n.failed == 0


def test_abstract_namespace_socket() -> None:
    name = f"reclaimer-gateway-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        sock.bind("\0" + name)
        sock.setblocking(False)
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        try:
            assert n.address == "\0" + name
            assert n.watchdog()
        finally:
            n.close()
        assert received(sock) == [b"WATCHDOG=1"]
    finally:
        sock.close()


def test_without_notify_socket_everything_is_a_noop() -> None:
    n = Notifier({})
    assert not n.enabled
    assert not n.ready() and not n.watchdog() and not n.stopping()
    assert n.sent == 0 and n.failed == 0
    assert notify_socket_address({"NOTIFY_SOCKET": ""}) is None


def test_unsupported_address_is_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="gateway.systemd"):
        assert notify_socket_address({"NOTIFY_SOCKET": "vsock:2:1234"}) is None
    assert "unsupported NOTIFY_SOCKET" in caplog.text


def test_environment_is_read_by_default(
    monkeypatch: pytest.MonkeyPatch, listener: tuple[socket.socket, str]
) -> None:
    sock, path = listener
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    n = Notifier()
    try:
        assert n.ready()
    finally:
        n.close()
    assert received(sock) == [b"READY=1"]


def test_missing_socket_fails_softly_and_warns_once(caplog: pytest.LogCaptureFixture) -> None:
    with tempfile.TemporaryDirectory(prefix="sdn-", dir="/tmp") as d:
        n = Notifier({"NOTIFY_SOCKET": os.path.join(d, "nobody-listens")})
        with caplog.at_level(logging.WARNING, logger="gateway.systemd"):
            assert not n.watchdog()
            assert not n.watchdog()
        n.close()
    assert n.failed == 2
    assert len([r for r in caplog.records if r.levelno == logging.WARNING]) == 1


def test_send_never_blocks_when_systemd_does_not_read(
    listener: tuple[socket.socket, str],
) -> None:
    sock, path = listener
    n = Notifier({"NOTIFY_SOCKET": path})
    try:
        results = [n.watchdog() for _ in range(2_000)]  # far beyond the receive queue
    finally:
        n.close()
    assert results[0] is True
    assert False in results  # EAGAIN returned instead of blocking the loop
    assert n.sent + n.failed == 2_000
    assert len(received(sock)) == n.sent


def test_format_message_rejects_bad_input() -> None:
    assert format_message({"READY": 1, "MAINPID": 42}) == b"READY=1\nMAINPID=42"
    with pytest.raises(ValueError):
        format_message({})
    with pytest.raises(ValueError):
        format_message({"ready": 1})
    with pytest.raises(ValueError):
        format_message({"READY=1\nX": 1})


def test_watchdog_interval_is_half_of_watchdog_usec() -> None:
    assert watchdog_interval_ns({"WATCHDOG_USEC": "2000000"}) == 1 * S
    pid = str(os.getpid())
    assert watchdog_interval_ns({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": pid}) == S * 3 // 2
    assert watchdog_interval_ns({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_ns({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "x"}) is None
    assert watchdog_interval_ns({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_ns({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_interval_ns({}) is None


def tick_stats(deadline_ns: int, streak: int = 0) -> TickStats:
    return TickStats(
        index=deadline_ns // PERIOD,
        deadline_ns=deadline_ns,
        wake_ns=deadline_ns,
        lateness_ns=0,
        compute_ns=0,
        overrun=streak > 0,
        overruns=streak,
        overrun_streak=streak,
        skipped=0,
    )


def test_watchdog_policy_health_and_rate() -> None:
    policy = WatchdogPolicy(interval_ns=S, period_ns=PERIOD, max_silence_periods=3)
    assert not policy.healthy(0, None)  # no tick yet
    t0 = 10 * S
    assert policy.healthy(t0, tick_stats(t0 - 3 * PERIOD))
    assert not policy.healthy(t0, tick_stats(t0 - 3 * PERIOD - 1))  # loop silent
    assert policy.healthy(t0, tick_stats(t0, streak=4))
    assert not policy.healthy(t0, tick_stats(t0, streak=5))  # overrun streak
    assert policy.due(t0, tick_stats(t0))  # first ping at once
    assert not policy.due(t0 + S // 2, tick_stats(t0 + S // 2))  # rate-limited
    assert policy.due(t0 + S, tick_stats(t0 + S))
    assert not policy.due(t0 + 3 * S, tick_stats(t0))  # stale: no ping, not marked
    assert policy.last_ping_ns == t0 + S
    with pytest.raises(ValueError):
        WatchdogPolicy(interval_ns=0, period_ns=PERIOD)
    with pytest.raises(ValueError):
        WatchdogPolicy(interval_ns=S, period_ns=PERIOD, max_overrun_streak=0)


def test_loop_pings_only_while_on_time(listener: tuple[socket.socket, str]) -> None:
    """A simulated 50 Hz loop pings every 1 s, and stops pinging during an overrun streak."""
    sock, path = listener
    clock = SimClock()
    notifier = Notifier({"NOTIFY_SOCKET": path})
    policy = WatchdogPolicy(interval_ns=S, period_ns=PERIOD, max_overrun_streak=5)
    ping_times: list[int] = []

    def update(tick: Tick) -> None:
        if 4 * S <= tick.deadline_ns < 6 * S:
            clock.advance(PERIOD * 3 // 2)  # every tick overruns for 2 s

    def on_tick(stats: TickStats) -> None:
        now = clock.now_ns()
        if policy.due(now, stats):
            assert notifier.watchdog()
            ping_times.append(now)

    loop = Loop(PERIOD, TickCallbacks(update=update), clock=clock, on_tick=on_tick)
    try:
        loop.run(max_ticks=400, start_ns=0)
    finally:
        notifier.close()
    assert len(received(sock)) == len(ping_times)
    assert loop.stats.max_overrun_streak >= 5
    assert ping_times[:4] == [0, S, 2 * S, 3 * S]  # on time: one ping a second
    assert 4 * S <= ping_times[4] <= 4 * S + 2 * PERIOD  # first tick of the streak: healthy
    assert not [t for t in ping_times if 4 * S + 2 * PERIOD < t < 6 * S]  # none during the streak
    resumed = [t for t in ping_times if t >= 6 * S]
    assert resumed and resumed[0] < 6 * S + 4 * PERIOD  # back as soon as on time again
    gaps = [b - a for a, b in itertools.pairwise(ping_times)]
    assert min(gaps) >= S  # never faster than the interval


# --------------------------------------------------------------------------------------------
# The unit file
# --------------------------------------------------------------------------------------------


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """Parse a systemd unit into {section: {key: [values in order]}} (keys may repeat)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"assignment outside a section: {line!r}"
        assert not line.endswith("\\"), "continuation lines are not used in this unit"
        key, sep, value = line.partition("=")
        assert sep, f"not a key=value line: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def one(section: dict[str, list[str]], key: str) -> str:
    values = section.get(key)
    assert values is not None, f"{key}= missing"
    assert len(values) == 1, f"{key}= given {len(values)} times"
    return values[0]


def words(section: dict[str, list[str]], key: str) -> set[str]:
    return {w for v in section.get(key, []) for w in v.split()}


def test_unit_file_has_the_required_keys() -> None:
    unit = parse_unit(UNIT)
    svc = unit["Service"]
    assert one(svc, "Type") == "notify"
    assert one(svc, "NotifyAccess") == "main"
    watchdog = one(svc, "WatchdogSec")
    assert watchdog.endswith("s") and float(watchdog[:-1]) >= 1.0
    assert one(svc, "Restart") == "on-failure"
    assert one(svc, "ExecStart") == (
        "/opt/reclaimer-gateway/.venv/bin/reclaimer-gateway run"
        " --config /etc/reclaimer-gateway/reclaimer.yaml"
    )
    assert one(svc, "User") == "reclaimer"
    assert one(svc, "KillSignal") == "SIGTERM"
    assert one(svc, "TimeoutStopSec")
    assert one(svc, "NoNewPrivileges") == "yes"
    assert one(svc, "ProtectSystem") == "strict"
    assert one(svc, "ProtectHome") == "yes"
    assert one(svc, "PrivateTmp") == "yes"
    assert "/var/log/reclaimer-gateway" in words(svc, "ReadWritePaths")
    caps = {"CAP_NET_RAW", "CAP_SYS_NICE", "CAP_IPC_LOCK"}
    assert words(svc, "CapabilityBoundingSet") == caps
    assert words(svc, "AmbientCapabilities") == caps
    assert int(one(svc, "LimitRTPRIO")) >= 1
    assert one(svc, "LimitMEMLOCK") == "infinity"
    # No network listener: only CAN, unix (sd_notify) and netlink sockets.
    assert words(svc, "RestrictAddressFamilies") == {"AF_CAN", "AF_UNIX", "AF_NETLINK"}
    all_words = {w for sec in unit.values() for key in sec for w in words(sec, key)}
    assert not {w for w in all_words if w.startswith("AF_INET")}
    # Settings that would break the gateway must not be switched on.
    assert svc.get("RestrictRealtime", ["no"]) == ["no"]  # would forbid SCHED_FIFO
    assert svc.get("PrivateNetwork", ["no"]) == ["no"]  # would hide can0
    assert one(unit["Install"], "WantedBy") == "multi-user.target"


def systemd_verify(unit_path: Path, tmp_path: Path) -> None:
    """Run ``systemd-analyze verify`` on ``unit_path`` in a scratch root; fail on any output.

    verify checks that ExecStart is executable: the root holds the unit and a stand-in for it.
    Skips the calling test when systemd-analyze is not installed.
    """
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd)")
    exe = one(parse_unit(unit_path)["Service"], "ExecStart").split()[0]
    root = tmp_path / "root"
    fake = root / exe.lstrip("/")
    fake.parent.mkdir(parents=True)
    fake.write_text("#!/bin/sh\nexit 0\n", encoding="utf-8")
    fake.chmod(0o755)
    units = root / "etc" / "systemd" / "system"
    units.mkdir(parents=True)
    shutil.copy(unit_path, units / unit_path.name)
    proc = subprocess.run(
        [tool, "verify", f"--root={root}", "--recursive-errors=no", "--man=no", unit_path.name],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    output = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 0, output
    assert output == "", f"systemd-analyze warnings: {output}"


def test_unit_file_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    systemd_verify(UNIT, tmp_path)


EXPOSURE_LIMIT = 2.0
"""``systemd-analyze security`` exposure both units must stay at or below (0 best, 10 worst)."""


def systemd_exposure(unit_path: Path) -> float:
    """The overall exposure level ``systemd-analyze security --offline=yes`` gives the unit.

    Skips the calling test when systemd-analyze is not installed or too old for --offline.
    """
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd)")
    proc = subprocess.run(
        [tool, "security", "--offline=yes", "--no-pager", str(unit_path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    out = proc.stdout + proc.stderr
    if "--offline" in out and "unrecognized" in out:
        pytest.skip("this systemd-analyze has no --offline (systemd < 250)")
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", out)
    assert m, out
    return float(m.group(1))


@pytest.mark.parametrize(
    "unit", [UNIT, UNIT.with_name("reclaimer-gateway-face.service")], ids=lambda p: p.stem
)
def test_unit_exposure_is_at_most_the_limit(unit: Path) -> None:
    exposure = systemd_exposure(unit)
    assert exposure <= EXPOSURE_LIMIT, f"{unit.name}: exposure {exposure} > {EXPOSURE_LIMIT}"


def test_gateway_unit_filters_system_calls_and_keeps_what_the_loop_needs() -> None:
    svc = parse_unit(UNIT)["Service"]
    lines = svc["SystemCallFilter"]
    assert lines[0] == "@system-service"
    denied = {w for v in lines if v.startswith("~") for w in v[1:].split()}
    allowed = {w for v in lines if not v.startswith("~") for w in v.split()}
    assert {"@privileged", "@mount", "@debug", "@module", "@raw-io"} <= denied
    assert not denied & allowed
    # SCHED_FIFO, affinity and mlockall live in @resources and @memlock: never denied here.
    assert not {"@resources", "@memlock"} & denied
    assert one(svc, "MemoryDenyWriteExecute") == "yes"
    assert one(svc, "ProtectProc") == "invisible"
