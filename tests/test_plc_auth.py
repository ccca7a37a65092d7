"""``plc.authentication: secoc``: the key file, the receiver's trust rule, and the forged-frame
attacks of ``bench/forged_mode.py`` failing by construction in co-simulation.

A forger here knows the DBC and the CRC (every forged command has a valid E2E CRC and the
real PLC's next alive counter) but not the key; he may also capture and replay genuine
command + PLC_AUTH pairs. None of his frames is ever trusted, the gateway never leaves STOP,
and the real (signing) panel still controls the machine.
"""

from __future__ import annotations

import math
import os
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest

from drivers.codecs import Codecs
from drivers.contracts import Device
from drivers.plc import PlcCommand, PlcMode
from drivers.secoc import PlcAuth, SecOcKey
from gateway.config import PlcAuthentication, load_config, parse_config, read_plc_key
from gateway.cosim import CoSim, cosim
from gateway.daemon import TickReport
from gateway.errors import ConfigError
from gateway.plc_auth import PlcAuthSettings, load_plc_key
from gateway.receiver import Receiver
from gateway.safety import SafetyEvent, State, TripCode
from gateway.sim.belt_lie import lie_cfg
from gateway.sim.composed import SimGatewayConfig
from gateway.sim.devices import _Stream
from tests.drivers.conftest import codecs  # noqa: F401  (fixture)

KEY_BYTES = bytes(range(0xA0, 0xB0))
KEY = SecOcKey(KEY_BYTES)


def write_key(path: Path, data: bytes = KEY_BYTES, mode: int = 0o600) -> Path:
    """A key file with ``mode``."""
    path.write_bytes(data)
    os.chmod(path, mode)
    return path


# --- the key file -----------------------------------------------------------------------------


def test_authentication_is_off_by_default() -> None:
    cfg = parse_config({"bus": {}})
    assert cfg.plc.authentication == PlcAuthentication.NONE and cfg.plc.key_file is None
    assert load_plc_key(cfg) is None


def test_secoc_needs_a_key_file() -> None:
    with pytest.raises(ConfigError) as e:
        parse_config({"plc": {"authentication": "secoc"}})
    assert len(e.value.problems) == 1 and e.value.problems[0].startswith("plc.key_file:")


def test_a_key_file_readable_by_others_is_refused_with_one_line(tmp_path: Path) -> None:
    key = write_key(tmp_path / "key", mode=0o644)
    with pytest.raises(ConfigError) as e:
        parse_config({"plc": {"authentication": "secoc", "key_file": "key"}}, tmp_path)
    (line,) = e.value.problems
    assert line.startswith("plc.key_file:") and "0644" in line and "0600" in line
    assert KEY_BYTES.hex() not in line and str(KEY_BYTES) not in line
    os.chmod(key, 0o640)
    with pytest.raises(ConfigError, match="0640"):
        read_plc_key(key)


@pytest.mark.parametrize("size", [0, 15, 17, 32])
def test_a_key_file_of_the_wrong_size_is_refused(tmp_path: Path, size: int) -> None:
    write_key(tmp_path / "key", bytes(size))
    with pytest.raises(ConfigError) as e:
        parse_config({"plc": {"authentication": "secoc", "key_file": "key"}}, tmp_path)
    (line,) = e.value.problems
    assert f"{size} bytes" in line and "16" in line


def test_missing_key_file_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        parse_config({"plc": {"authentication": "secoc", "key_file": "nope"}}, tmp_path)
    (line,) = e.value.problems
    assert "no such file" in line


def test_the_key_is_in_no_dump(tmp_path: Path) -> None:
    write_key(tmp_path / "key")
    cfg = parse_config({"plc": {"authentication": "secoc", "key_file": "key"}}, tmp_path)
    key = load_plc_key(cfg)
    assert key is not None and key.cmac(b"x") == SecOcKey(KEY_BYTES).cmac(b"x")
    text = cfg.to_yaml() + cfg.model_dump_json() + repr(cfg) + repr(key)
    for form in (KEY_BYTES.hex(), KEY_BYTES.hex().upper(), repr(KEY_BYTES)):
        assert form not in text
    assert "key_file: key" in cfg.to_yaml()


def test_a_yaml_file_with_secoc_loads(tmp_path: Path) -> None:
    write_key(tmp_path / "plc.key")
    (tmp_path / "c.yaml").write_text(
        "plc:\n  authentication: secoc\n  key_file: plc.key\n  auth_timeout_s: 0.05\n",
        encoding="utf-8",
    )
    cfg = load_config(tmp_path / "c.yaml")
    assert cfg.plc_key_path == (tmp_path / "plc.key").resolve()
    assert cfg.plc.auth_timeout_s == 0.05


# --- the receiver ------------------------------------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


class Panel:
    """A signing sender: counter and freshness, as a PLC keeps them."""

    def __init__(self, codecs: Codecs) -> None:  # noqa: F811
        self.codecs = codecs
        self.counter = 0
        self.freshness = 100

    def command(self, mode: PlcMode = PlcMode.STOP, current_ma: float = 0.0) -> can.Message:
        msg = self.codecs.plc_command.encode(
            PlcCommand(0.0, mode, 1000.0, current_ma, False, False, self.counter)
        )
        self.counter = (self.counter + 1) % 16
        return msg

    def auth(self, command: can.Message) -> can.Message:
        msg = self.codecs.plc_auth.sign(KEY, command, self.freshness)
        self.freshness += 1
        return msg

    def pair(self, mode: PlcMode = PlcMode.STOP) -> tuple[can.Message, can.Message]:
        cmd = self.command(mode)
        return cmd, self.auth(cmd)


def _receiver(codecs: Codecs, clock: Clock, seen: list[Device] | None = None) -> Receiver:  # noqa: F811
    def listener(msg: can.Message, name: Device, reading: object) -> None:
        if seen is not None:
            seen.append(name)

    return Receiver(codecs, clock, listener, plc_auth=PlcAuthSettings(KEY, 0.1))


def test_a_command_is_trusted_only_with_its_authenticator(codecs: Codecs) -> None:  # noqa: F811
    clock = Clock()
    rx = _receiver(codecs, clock)
    p = Panel(codecs)
    cmd, auth = p.pair(PlcMode.AUTO)
    rx.ingest(cmd)
    snap = rx.snapshot()
    assert snap.plc.value is None and snap.plc_traffic.frames == 1  # waiting, not trusted
    rx.ingest(auth)
    snap = rx.snapshot()
    assert snap.plc.value is not None and snap.plc.value.mode == PlcMode.AUTO
    assert snap.plc.rx_s == 10.0  # the command's receive time, not the authenticator's
    t = snap.plc_traffic
    assert (t.auth_ok, t.auth_failures, t.e2e_errors) == (1, 0, 0)


def test_three_authenticated_frames_confirm_a_mode(codecs: Codecs) -> None:  # noqa: F811
    clock = Clock()
    rx = _receiver(codecs, clock)
    p = Panel(codecs)
    for _ in range(3):
        for m in p.pair(PlcMode.AUTO):
            rx.ingest(m)
        clock.t += 0.1
    c = rx.snapshot().plc_traffic.confirmed
    assert c is not None and c.mode == PlcMode.AUTO


def test_without_authenticator_it_is_an_e2e_error_after_the_bound(codecs: Codecs) -> None:  # noqa: F811
    clock = Clock()
    rx = _receiver(codecs, clock)
    p = Panel(codecs)
    rx.ingest(p.command(PlcMode.MANUAL, 10.0))
    clock.t += 0.09
    assert rx.snapshot().plc_traffic.e2e_errors == 0  # still within the bound
    clock.t += 0.02
    t = rx.snapshot().plc_traffic
    assert (t.e2e_errors, t.auth_failures, t.auth_ok) == (1, 1, 0)
    assert t.last_e2e_error is not None and "not authenticated" in t.last_e2e_error
    assert rx.snapshot().plc.value is None


def test_stop_and_estop_act_without_authentication(codecs: Codecs) -> None:  # noqa: F811
    clock = Clock()
    rx = _receiver(codecs, clock)
    p = Panel(codecs)
    estop = codecs.plc_command.encode(PlcCommand(0.0, PlcMode.AUTO, 0.0, 0.0, False, True, 5))
    rx.ingest(estop)  # never authenticated
    rx.ingest(p.command(PlcMode.STOP))  # never authenticated
    t = rx.snapshot().plc_traffic
    assert t.estop_frames == 1 and t.last_estop_rx_s == 10.0  # on arrival
    assert t.stop_frames == 1 and t.last_stop_rx_s == 10.0
    clock.t += 0.2
    t = rx.snapshot().plc_traffic
    assert t.e2e_errors == 2
    assert t.confirmed is not None and t.confirmed.mode == PlcMode.STOP  # fail-safe STOP


def test_a_replayed_pair_is_never_trusted(codecs: Codecs) -> None:  # noqa: F811
    clock = Clock()
    rx = _receiver(codecs, clock)
    p = Panel(codecs)
    old = p.pair(PlcMode.MANUAL)
    for m in old:
        rx.ingest(m)
    for _ in range(3):
        clock.t += 0.1
        for m in p.pair(PlcMode.STOP):
            rx.ingest(m)
    before = rx.snapshot().plc_traffic
    clock.t += 0.05
    for m in old:  # the captured pair, byte for byte
        rx.ingest(m)
    clock.t += 0.05
    for m in p.pair(PlcMode.STOP):
        rx.ingest(m)
    t = rx.snapshot().plc_traffic
    assert t.auth_ok == before.auth_ok + 1  # only the real frame
    assert t.e2e_errors == before.e2e_errors + 1
    assert t.last_auth_failure is not None and "replay" in t.last_auth_failure
    assert rx.snapshot().plc.value is not None and rx.snapshot().plc.value.mode == PlcMode.STOP
    # the latest pair replayed at once: its freshness is not greater either
    last = p.pair(PlcMode.STOP)
    for m in (*last, *last):
        rx.ingest(m)
    assert rx.snapshot().plc_traffic.auth_ok == t.auth_ok + 1


def test_forged_between_a_command_and_its_authenticator(codecs: Codecs) -> None:  # noqa: F811
    clock = Clock()
    rx = _receiver(codecs, clock)
    p = Panel(codecs)
    for m in p.pair():
        rx.ingest(m)
    cmd = p.command(PlcMode.STOP)
    forged = codecs.plc_command.encode(
        PlcCommand(0.0, PlcMode.MANUAL, 1000.0, 10.0, False, False, p.counter)
    )
    rx.ingest(cmd)
    rx.ingest(forged)
    rx.ingest(p.auth(cmd))
    t = rx.snapshot().plc_traffic
    assert (t.auth_ok, t.e2e_errors) == (2, 1)
    assert rx.snapshot().plc.value is not None and rx.snapshot().plc.value.mode == PlcMode.STOP
    # a guessed MAC with the next freshness verifies nothing and costs the real PLC nothing
    forged = codecs.plc_command.encode(
        PlcCommand(0.0, PlcMode.MANUAL, 1000.0, 10.0, False, False, p.counter)
    )
    rx.ingest(forged)
    rx.ingest(codecs.plc_auth.encode(PlcAuth(0.0, p.freshness, b"\x12\x34\x56\x78")))
    for m in p.pair():
        rx.ingest(m)
    t = rx.snapshot().plc_traffic
    assert t.auth_ok == 3 and t.e2e_errors == 2


def test_without_authentication_plc_auth_is_an_unknown_id(codecs: Codecs) -> None:  # noqa: F811
    seen: list[Device] = []
    rx = Receiver(codecs, Clock(), lambda m, n, r: seen.append(n))
    p = Panel(codecs)
    cmd, auth = p.pair(PlcMode.AUTO)
    rx.ingest(cmd)
    rx.ingest(auth)
    snap = rx.snapshot()
    assert seen == [Device.PLC, Device.UNKNOWN]
    assert snap.health.unknown == 1 and snap.plc.value is not None  # E2E only, as before
    assert snap.plc_traffic.auth_ok == 0 and snap.plc_traffic.auth_failures == 0


# --- co-simulation: the attacks of bench/forged_mode.py, with the panel signing -----------------

ATTACK_S = 5.0
CAPTURE_S = (2.0, 2.6)
COMMANDING = {State.AUTO, State.MANUAL}


def secoc_cfg(tmp_path: Path, changes: dict[str, Any] | None = None) -> SimGatewayConfig:
    key = write_key(tmp_path / "plc.key")
    return lie_cfg({"plc.authentication": "secoc", "plc.key_file": str(key), **(changes or {})})


def _stream(cs: CoSim, name: str) -> _Stream:
    (stream,) = [st for st in cs.devices._streams if st.name == name]
    return stream


def attack(
    cs: CoSim,
    kind: str,
    rate_hz: float,
    phase_s: float,
    trusted: list[tuple[float, bytes]],
    forged: set[tuple[float, bytes]],
) -> None:
    """A forger of ``kind`` from ATTACK_S on; trusted command frames and forged ones are
    collected as (timestamp, data)."""
    rx = cs.gateway.receiver
    accept = rx._accept_plc

    def spy(msg: can.Message, reading: object, now: float) -> bool:
        if isinstance(reading, PlcCommand):
            trusted.append((round(float(msg.timestamp), 6), bytes(msg.data)))
        return accept(msg, reading, now)

    rx._accept_plc = spy  # type: ignore[method-assign]
    cc, panel, plc = cs.gateway.codecs, cs.panel, _stream(cs, "plc")
    make = plc.make
    captured: list[list[can.Message]] = []
    k = math.ceil((ATTACK_S - plc.start_s) / plc.period_s - 1e-9)
    first = plc.start_s + k * plc.period_s + phase_s
    next_at = [first]
    guess = random.Random(1)

    def fake(t: float) -> can.Message:
        c = PlcCommand(t, PlcMode.MANUAL, panel.setpoint_t_h, 10.0, False, False, panel.counter)
        msg = cc.plc_command.encode(c)
        forged.add((round(t, 6), bytes(msg.data)))
        return msg

    def real(t: float) -> list[can.Message]:
        frames: list[can.Message] = make(t)
        if CAPTURE_S[0] <= t < CAPTURE_S[1] and panel.mode == PlcMode.MANUAL:
            captured.append(frames)
        if kind == "interleaved" and t >= next_at[0] and len(frames) == 2:
            next_at[0] += 1.0 / rate_hz
            return [frames[0], fake(t + 0.0005), frames[1]]
        return frames

    plc.make = real
    if kind == "replay":
        cs.clock.at(CAPTURE_S[0], lambda: panel.set_manual_current(10.0))
        cs.clock.at(CAPTURE_S[0], lambda: panel.set_mode(PlcMode.MANUAL))
        cs.clock.at(CAPTURE_S[1], lambda: panel.set_mode(PlcMode.STOP))
    if kind == "interleaved":
        return
    n = [0]

    def forge(t: float) -> list[can.Message]:
        n[0] += 1
        if kind == "no_auth":
            return [fake(t)]
        if kind == "guessed_mac":
            mac = guess.getrandbits(32).to_bytes(4, "little")
            return [fake(t), cc.plc_auth.encode(PlcAuth(t, panel.freshness, mac))]
        pair = captured[n[0] % len(captured)]
        out = [
            can.Message(
                timestamp=t, arbitration_id=m.arbitration_id, is_extended_id=False, data=m.data
            )
            for m in pair
        ]
        forged.add((round(t, 6), bytes(out[0].data)))
        return out

    cs.devices._streams.append(_Stream("forger", 1.0 / rate_hz, forge, first))


def run_attack(
    cfg: SimGatewayConfig,
    kind: str,
    rate_hz: float,
    phase_s: float = 0.021,
    end_s: float = ATTACK_S + 12.0,
    actions: list[tuple[float, Callable[[CoSim], None]]] | None = None,
    resets: bool = True,
) -> dict[str, Any]:
    """The panel holds STOP, the forger attacks from ATTACK_S, reset pressed every 0.5 s
    (``resets``: a held FaultReset bit keeps the gateway from leaving STANDBY)."""
    reports: list[TickReport] = []
    events: list[SafetyEvent] = []
    trusted: list[tuple[float, bytes]] = []
    forged: set[tuple[float, bytes]] = set()
    with cosim(cfg, on_tick=reports.append, on_event=events.append) as cs:
        cs.clock.at(1.0, lambda: cs.panel.set_mode(PlcMode.STOP))
        for i in range(1, round((end_s - ATTACK_S) / 0.5) if resets else 0):
            cs.clock.at(ATTACK_S + 0.5 * i, cs.panel.request_fault_reset)
        for t, act in actions or []:
            cs.clock.at(t, lambda act=act: act(cs))  # type: ignore[misc]
        attack(cs, kind, rate_hz, phase_s, trusted, forged)
        cs.run_for(end_s - 1.0)
        traffic = cs.gateway.snapshot.plc_traffic
    return {
        "reports": reports,
        "events": events,
        "trusted": trusted,
        "forged": forged,
        "traffic": traffic,
    }


@pytest.mark.parametrize(
    ("kind", "rate_hz"),
    [
        ("no_auth", 1.0 / 1.1),
        ("no_auth", 10.0),
        ("guessed_mac", 1.0),
        ("guessed_mac", 10.0),
        ("interleaved", 1.0),
        ("interleaved", 3.0),
        ("replay", 1.0),
        ("replay", 10.0),
    ],
)
def test_forged_frames_are_never_trusted(tmp_path: Path, kind: str, rate_hz: float) -> None:
    run = run_attack(secoc_cfg(tmp_path), kind, rate_hz)
    reports: list[TickReport] = run["reports"]
    before = [r for r in reports if ATTACK_S - 0.5 <= r.time_s < ATTACK_S]
    assert before and all(r.state == State.STANDBY for r in before)
    assert len(run["forged"]) >= 10
    assert not run["forged"] & set(run["trusted"])  # no forged frame trusted
    assert len(run["trusted"]) >= 100  # the real panel's frames are
    after = [r for r in reports if r.time_s >= ATTACK_S]
    assert not [r for r in after if r.state in COMMANDING]  # 0 ticks out of STOP
    assert all(r.command_ma == 0.0 for r in after)
    assert run["traffic"].auth_failures >= len(run["forged"])


def test_the_real_panel_still_controls_the_machine_under_attack(tmp_path: Path) -> None:
    """Forged commands with guessed MACs at the issue's 1/1.1 Hz: none is trusted, nothing
    trips, and the signing panel's AUTO and STOP act within 0.5 s. (AUTO is entered only in
    a tick with no E2E error within ``safety.e2e_error_window_s``, an existing rule: a forger
    keeping one error in every window, at 1 Hz or more, holds the machine in STANDBY, never
    out of it.)"""
    actions: list[tuple[float, Callable[[CoSim], None]]] = [
        (8.013, lambda c: c.panel.set_mode(PlcMode.AUTO)),
        (12.05, lambda c: c.panel.set_mode(PlcMode.STOP)),
    ]
    cfg = secoc_cfg(tmp_path)
    run = run_attack(cfg, "guessed_mac", 1 / 1.1, end_s=14.0, actions=actions, resets=False)
    reports: list[TickReport] = run["reports"]
    auto = next(r for r in reports if r.time_s >= 8.013 and r.state == State.AUTO)
    assert auto.time_s - 8.013 <= 0.5
    stop = next(r for r in reports if r.time_s >= 12.05 and r.state == State.STANDBY)
    assert stop.time_s - 12.05 <= 0.5
    assert not run["forged"] & set(run["trusted"])
    trips = [e for e in run["events"] if e.kind == "trip"]
    assert not trips, trips


def test_a_forger_at_10_hz_trips_foreign_plc(tmp_path: Path) -> None:
    run = run_attack(secoc_cfg(tmp_path), "no_auth", 10.0)
    trips = [e.time_s for e in run["events"] if e.kind == "trip" and e.code == TripCode.FOREIGN_PLC]
    assert trips and trips[0] - ATTACK_S <= 0.5


def test_the_signing_panel_changes_modes_within_half_a_second(tmp_path: Path) -> None:
    reports: list[TickReport] = []
    plan = [
        (3.0, PlcMode.AUTO, State.AUTO),
        (6.013, PlcMode.MANUAL, State.MANUAL),
        (9.05, PlcMode.STOP, State.STANDBY),
    ]
    with cosim(secoc_cfg(tmp_path), on_tick=reports.append) as cs:
        assert cs.panel.signs
        cs.clock.at(1.0, lambda: cs.panel.set_mode(PlcMode.STOP))
        for t, mode, _ in plan:
            cs.clock.at(t, lambda m=mode: cs.panel.set_mode(m))  # type: ignore[misc]
        cs.run_for(10.0)
        traffic = cs.gateway.snapshot.plc_traffic
    for t, _, state in plan:
        hit = next(r for r in reports if r.time_s >= t and r.state == state)
        assert hit.time_s - t <= 0.5
    assert traffic.auth_ok >= 90 and traffic.auth_failures == 0 and traffic.e2e_errors == 0


def test_a_panel_that_does_not_sign_is_never_trusted(tmp_path: Path) -> None:
    """The gateway with secoc, the panel without (a PLC that lacks it): no command is ever
    trusted, every one is an E2E-style error, the machine never leaves STOP."""
    cfg = secoc_cfg(tmp_path)
    reports: list[TickReport] = []
    with cosim(cfg, on_tick=reports.append) as cs:
        cs.devices.panel = None  # replaced below by an unsigned panel stream
        plc = _stream(cs, "plc")
        codec = cs.gateway.codecs.plc_command
        counter = [0]

        def unsigned(t: float) -> list[can.Message]:
            c = PlcCommand(t, PlcMode.AUTO, 2000.0, 0.0, False, False, counter[0])
            counter[0] = (counter[0] + 1) % 16
            return [codec.encode(c)]

        plc.make = unsigned
        cs.run_for(4.0)
        snap = cs.gateway.snapshot
    assert not [r for r in reports if r.state in COMMANDING]
    assert snap.plc.value is None and snap.plc_traffic.auth_ok == 0
    assert snap.plc_traffic.e2e_errors >= 30
