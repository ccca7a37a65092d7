"""Forged mode changes on the PLC id -> the ``forged_mode`` section of logs/bench/reliability.json.

The attack of issue 18, part 1: the panel holds STOP (the gateway is in STANDBY); at a rate of
0.1 to 10 Hz, at a phase after a real PLC frame, one forged frame arrives with a correct CRC
and the real PLC's next alive counter, asking MANUAL at 10 mA. The real gateway against the
simulated reclaimer on a virtual bus in simulated time (:mod:`gateway.cosim`); the operator
presses reset every 0.5 s throughout, so that every forged frame meets an armed gateway
whenever a reset was possible, not only the first one.

Per rate and phase:

- ``ticks_out_of_stop``: ticks in AUTO or MANUAL after the attack began; target 0;
- ``detection_max_s``: for every forged frame that met the gateway in STANDBY, the time from
  it to the FOREIGN_PLC trip, the worst of them; bound :data:`TRIP_BOUND_S` = one PLC period
  + one tick. Derivation: the forged frame takes the counter c+1 over; the real PLC's next
  frame, at most one PLC period later (a frame after the forged one cannot be prevented),
  repeats c+1 with other data (or is behind it): a takeover, tripping in the first tick that
  reads it, at most one tick later. ``missed`` counts such frames with no trip within 1 s.

The panel's real mode changes (STOP -> AUTO -> MANUAL -> AUTO -> STOP -> MANUAL -> STOP, at
several phases to the PLC frames, and a set-point step): the time from the operator's
request to the gateway acting on it; target 0.5 s. Expected at most one PLC period (the next
frame) + (N - 1) periods (the confirmation) + one tick = 0.32 s for N = 3; a STOP acts on
its first frame (0.12 s).

Baselines in the same run, the same attacks:

- ``n1``: ``safety.plc_confirm_frames: 1``, ``stop_hold_s: 0`` (one frame decides), the
  takeover check on: out of STOP until the real PLC's next frame trips it;
- ``before``: that and the takeover check patched out of the receiver (bench only, not a
  configuration): the gateway before this change, the issue's figure (54 entries into
  MANUAL in 60 s at 1.1 s, no trip).

And one layer alone, ``confirmation_only``: the shipped settings with the takeover check
patched out, to show that the confirmation and the stop hold keep the machine in STOP on
their own (defence in depth; nothing trips then below the E2E error count).

With ``plc.authentication: secoc`` (the ``secoc`` part; the panel signs every command with
its PLC_AUTH, :mod:`drivers.secoc`), the same schedule against a forger who knows the DBC and
the CRC but not the key: ``no_auth`` (the attack above: a forged command, no authenticator),
``guessed_mac`` (a forged command and a PLC_AUTH with the next freshness and a guessed MAC),
``interleaved`` (a forged command between a real command and its PLC_AUTH), ``replay``
(command + PLC_AUTH pairs captured off the bus while the panel asked MANUAL at 10 mA, sent
again). ``forged_frames_trusted`` counts the forged command frames the receiver trusted (its
E2E check, slot and confirmation); 0 by construction: a forged frame's MAC never verifies
without the key (2^-32 per guess) and a replayed one's freshness is never fresh. Plus the
panel's mode-change latency with the panel signing.

Run: ``python -m bench.forged_mode [--quick]`` (this section only) or ``python -m
bench.reliability`` (every section).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from unittest import mock

import can

from bench.reliability import OUT, make_cfg, write_sections
from drivers.plc import PlcCommand, PlcMode
from drivers.secoc import PlcAuth
from gateway import plc_confirm
from gateway.cosim import CoSim, cosim, spy_valve_commands
from gateway.daemon import TickReport
from gateway.safety import SafetyEvent, State, TripCode
from gateway.sim.composed import SimGatewayConfig
from gateway.sim.devices import _Stream

SECOC_KINDS = ("no_auth", "guessed_mac", "interleaved", "replay")
"""The forgers of the ``secoc`` part (see the module docstring)."""
SECOC_KEY = bytes(range(0x30, 0x40))
"""The bench's key (a benchmark key, not a secret): the results do not depend on it."""
CAPTURE_S = (2.0, 2.6)
"""The replay forger captures the panel's pairs while it asks MANUAL at 10 mA, s."""

ATTACK_S = 5.0
"""Simulated time at which the attack begins, s (panel in STOP since 1 s: STANDBY, armed)."""
RATES_HZ = (0.1, 0.3, 1.0 / 1.1, 1.0, 3.0, 10.0)
PHASES_S = (0.001, 0.021, 0.05, 0.099)
"""Delay of the first forged frame after a real PLC frame, s (the PLC's period is 0.1 s)."""
PLC_PERIOD_S = 0.1
TICK_S = make_cfg().loop.period_s
TRIP_BOUND_S = PLC_PERIOD_S + TICK_S
LATENCY_TARGET_S = 0.5
COMMANDING = {State.AUTO, State.MANUAL}
BASELINES: dict[str, dict[str, Any]] = {
    "protected": {},
    "n1": {"safety.plc_confirm_frames": 1, "safety.stop_hold_s": 0.0},
    "before": {"safety.plc_confirm_frames": 1, "safety.stop_hold_s": 0.0},
    "confirmation_only": {},
}
BLIND = frozenset({"before", "confirmation_only"})
"""Runs with the takeover check patched out of the receiver."""


def _stream(cs: CoSim, name: str) -> Any:
    (stream,) = [st for st in cs.devices._streams if st.name == name]
    return stream


def forger(
    rate_hz: float,
    phase_s: float,
    start_s: float,
    sent: list[float],
    *,
    mode: PlcMode = PlcMode.MANUAL,
    current_ma: float = 10.0,
) -> Callable[[CoSim], None]:
    """A second sender on the PLC id from the first real PLC frame at or after ``start_s``
    + ``phase_s``, at ``rate_hz``: ``mode`` at ``current_ma``, the panel's set-point, a correct
    CRC and the counter the real PLC uses next. Appends each frame's time (s) to ``sent``."""

    def setup(cs: CoSim) -> None:
        plc = _stream(cs, "plc")
        codec = cs.gateway.codecs.plc_command
        panel = cs.panel
        k = math.ceil((start_s - plc.start_s) / plc.period_s - 1e-9)
        first = plc.start_s + k * plc.period_s + phase_s

        def make(t: float) -> list[can.Message]:
            sent.append(t)
            fake = PlcCommand(t, mode, panel.setpoint_t_h, current_ma, False, False, panel.counter)
            return [codec.encode(fake)]

        cs.devices._streams.append(_Stream("forger", 1.0 / rate_hz, make, first))

    return setup


@contextmanager
def _takeover_check_off() -> Iterator[None]:
    """The receiver without the counter-takeover check (the ``before`` baseline only)."""

    def blind(*args: Any, **kwargs: Any) -> Any:
        state, _ = plc_confirm.on_frame(*args, **kwargs)
        return state, None

    with mock.patch("gateway.receiver.on_frame", blind):
        yield


def run_forged(
    cfg: SimGatewayConfig,
    rate_hz: float,
    phase_s: float,
    duration_s: float,
    attacker: Callable[[float, float, float, list[float]], Callable[[CoSim], None]] = forger,
) -> dict[str, Any]:
    """One attack (``attacker``, default :func:`forger`); the operator presses reset every
    0.5 s."""
    reports: list[TickReport] = []
    events: list[SafetyEvent] = []
    forged: list[float] = []
    end = ATTACK_S + duration_s
    with cosim(cfg, on_tick=reports.append, on_event=events.append) as cs:
        sent = spy_valve_commands(cs.gateway)
        cs.clock.at(1.0, lambda: cs.panel.set_mode(PlcMode.STOP))
        t = ATTACK_S + 0.5
        while t < end:
            cs.clock.at(t, cs.panel.request_fault_reset)
            t += 0.5
        attacker(rate_hz, phase_s, ATTACK_S, forged)(cs)
        cs.run_for(end)
    before = [r for r in reports if ATTACK_S - 0.5 <= r.time_s < ATTACK_S]
    assert before and all(r.state == State.STANDBY for r in before), "not in STANDBY before"
    after = [r for r in reports if r.time_s >= ATTACK_S]
    out_ticks = [r for r in after if r.state in COMMANDING]
    entries = [
        e
        for e in events
        if e.time_s >= ATTACK_S and e.kind == "transition" and e.to_state in COMMANDING
    ]
    trips = [e.time_s for e in events if e.kind == "trip" and e.code == TripCode.FOREIGN_PLC]
    detection: list[float] = []
    missed = 0
    for f in forged:
        prev = [r for r in reports if r.time_s < f]
        if not prev or prev[-1].state != State.STANDBY:
            continue  # met a tripped gateway: nothing to detect
        nxt = next((t for t in trips if t >= f), None)
        if nxt is None or nxt - f > 1.0:
            missed += 1
        else:
            detection.append(nxt - f)
    angle0 = before[-1].angle_deg
    nonzero = [c for t, c in sent if t >= ATTACK_S and c.current_ma != 0.0]
    return {
        "rate_hz": round(rate_hz, 4),
        "phase_s": phase_s,
        "duration_s": duration_s,
        "forged_frames": len(forged),
        "forged_frames_meeting_standby": len(detection) + missed,
        "ticks_out_of_stop": len(out_ticks),
        "entries_out_of_stop": len(entries),
        "nonzero_current_commands": len(nonzero),
        "max_current_ma": round(max((abs(c.current_ma) for c in nonzero), default=0.0), 3),
        "boom_moved_deg": round(max((abs(r.angle_deg - angle0) for r in after), default=0.0), 4),
        "foreign_plc_trips": len(trips),
        "first_trip_s": None if not trips or not forged else round(trips[0] - forged[0], 4),
        "detection_max_s": round(max(detection), 4) if detection else None,
        "missed": missed,
    }


def panel_latency(cfg: SimGatewayConfig) -> dict[str, Any]:
    """The real panel's mode changes (and a set-point step), no attack: request to effect."""
    reports: list[Tick] = []
    plan: list[tuple[float, str, Callable[[CoSim], None], Callable[[Tick], bool]]] = [
        (3.0, "STOP->AUTO", lambda c: c.panel.set_mode(PlcMode.AUTO), _state(State.AUTO)),
        (6.013, "AUTO->MANUAL", lambda c: c.panel.set_mode(PlcMode.MANUAL), _state(State.MANUAL)),
        (9.05, "MANUAL->AUTO", lambda c: c.panel.set_mode(PlcMode.AUTO), _state(State.AUTO)),
        (
            12.001,
            "setpoint 2000->2500 t/h",
            lambda c: c.panel.set_setpoint(2500.0),
            lambda r: r.setpoint_t_h == 2500.0,
        ),
        (15.099, "AUTO->STOP", lambda c: c.panel.set_mode(PlcMode.STOP), _state(State.STANDBY)),
        (
            17.031,
            "STOP->MANUAL",
            lambda c: c.panel.set_mode(PlcMode.MANUAL),
            _state(State.MANUAL),
        ),
        (
            19.077,
            "MANUAL->STOP",
            lambda c: c.panel.set_mode(PlcMode.STOP),
            _state(State.STANDBY),
        ),
    ]
    holder: list[CoSim] = []

    def on_tick(r: TickReport) -> None:
        out = holder[0].gateway.safety_out
        reports.append(Tick(r.time_s, out.state, out.setpoint_t_h))

    with cosim(cfg, on_tick=on_tick) as cs:
        holder.append(cs)
        cs.clock.at(1.0, lambda: cs.panel.set_mode(PlcMode.STOP))
        for t, _, act, _ in plan:
            cs.clock.at(t, lambda act=act: act(cs))  # type: ignore[misc]
        cs.run_for(21.0)
    rows: list[dict[str, Any]] = []
    for t, what, _, done in plan:
        hit = next((r for r in reports if r.time_s >= t and done(r)), None)
        rows.append(
            {"change": what, "latency_s": None if hit is None else round(hit.time_s - t, 4)}
        )
    worst = max((r["latency_s"] for r in rows if r["latency_s"] is not None), default=None)
    ok = worst is not None and all(r["latency_s"] is not None for r in rows)
    ok = ok and worst is not None and worst <= LATENCY_TARGET_S + 1e-9
    return {
        "changes": rows,
        "max_latency_s": worst,
        "target_s": LATENCY_TARGET_S,
        "passed": ok,
    }


@dataclass(frozen=True)
class Tick:
    """What one tick of the latency run decided: its time (s), the state and the set-point
    safety acts on (t/h), before the controller's ramp."""

    time_s: float
    state: State
    setpoint_t_h: float | None


def _state(state: State) -> Callable[[Tick], bool]:
    return lambda r: r.state == state


def _sweep(
    changes: dict[str, Any], phases: Sequence[float], *, blind: bool = False
) -> list[dict[str, Any]]:
    cfg = make_cfg(changes)
    rows = []
    for rate in RATES_HZ:
        for phase in phases:
            duration = max(20.0, 3.0 / rate)
            if blind:
                with _takeover_check_off():
                    rows.append(run_forged(cfg, rate, phase, duration))
            else:
                rows.append(run_forged(cfg, rate, phase, duration))
    return rows


def forged_mode(quick: bool = False) -> dict[str, Any]:
    """The sweep, the issue's exact attack, the panel's latency, with their baselines."""
    phases = PHASES_S[:2] if quick else PHASES_S
    cfg = make_cfg()
    n = cfg.safety.plc_confirm_frames
    expected_latency = PLC_PERIOD_S + (n - 1) * PLC_PERIOD_S + TICK_S
    out: dict[str, Any] = {
        "attack": "panel holds STOP; forged MANUAL at 10 mA, correct CRC, the real PLC's next "
        "counter, at rate_hz from phase_s after a real PLC frame; reset pressed every 0.5 s",
        "config": {
            "plc_confirm_frames": n,
            "stop_hold_s": cfg.safety.stop_hold_s,
            "plc_confirm_setpoint_step_t_h": cfg.safety.plc_confirm_setpoint_step_t_h,
            "plc_confirm_current_step_ma": cfg.safety.plc_confirm_current_step_ma,
            "plc_max_rate_hz": cfg.safety.plc_max_rate_hz,
        },
        "trip_bound_s": round(TRIP_BOUND_S, 4),
        "trip_bound": "one PLC period (the real PLC's next frame betrays the taken-over "
        "counter) + one tick (the tick that reads it trips)",
        "latency_expected_s": round(expected_latency, 4),
        "latency_expected": "one PLC period (the next frame) + (N - 1) periods "
        "(confirmation) + one tick",
    }
    issue = {
        name: _blind_issue(ch)
        if name in BLIND
        else run_forged(make_cfg(ch), 1.0 / 1.1, 0.001, 60.0)
        for name, ch in BASELINES.items()
    }
    out["issue_attack_60s"] = issue
    sweeps = {name: _sweep(ch, phases, blind=name in BLIND) for name, ch in BASELINES.items()}
    prot = sweeps["protected"]
    out["sweep"] = prot
    out["targets"] = _targets(prot, issue["protected"], panel_latency(cfg))
    out["baseline_n1"] = {
        "rows": sweeps["n1"],
        "ticks_out_of_stop_total": sum(r["ticks_out_of_stop"] for r in sweeps["n1"]),
        "rows_out_of_stop": sum(1 for r in sweeps["n1"] if r["ticks_out_of_stop"]),
        "panel_latency": panel_latency(make_cfg(BASELINES["n1"])),
    }
    out["baseline_before"] = {
        "rows": sweeps["before"],
        "ticks_out_of_stop_total": sum(r["ticks_out_of_stop"] for r in sweeps["before"]),
        "rows_out_of_stop": sum(1 for r in sweeps["before"] if r["ticks_out_of_stop"]),
        "rows_never_tripped": sum(1 for r in sweeps["before"] if not r["foreign_plc_trips"]),
        "note": "N = 1, no hold, the takeover check patched out: the gateway before this "
        "change (issue 18: 54 entries into MANUAL in 60 s at 1.1 s, no trip)",
    }
    conf = sweeps["confirmation_only"]
    out["layer_confirmation_only"] = {
        "rows": conf,
        "ticks_out_of_stop_total": sum(r["ticks_out_of_stop"] for r in conf),
        "nonzero_current_commands_total": sum(r["nonzero_current_commands"] for r in conf),
        "rows_never_tripped": sum(1 for r in conf if not r["foreign_plc_trips"]),
        "note": "defence in depth: the shipped confirmation and stop hold with the takeover "
        "check patched out; nothing trips below the E2E error count, and still nothing "
        "leaves STOP",
    }
    out["secoc"] = secoc_part(quick)
    return out


def secoc_forger(
    kind: str, trusted: list[tuple[float, bytes]], forged_keys: set[tuple[float, bytes]]
) -> Callable[[float, float, float, list[float]], Callable[[CoSim], None]]:
    """An attacker for :func:`run_forged` with ``plc.authentication: secoc`` who knows the
    DBC and the CRC, not the key (``kind``: one of :data:`SECOC_KINDS`). Every command frame
    the receiver trusts is appended to ``trusted`` as (timestamp s, data); every forged
    command frame is added to ``forged_keys`` the same way."""

    def attacker(
        rate_hz: float, phase_s: float, start_s: float, sent: list[float]
    ) -> Callable[[CoSim], None]:
        def setup(cs: CoSim) -> None:
            rx = cs.gateway.receiver
            accept = rx._accept_plc

            def spy(msg: can.Message, reading: object, now: float) -> bool:
                if isinstance(reading, PlcCommand):
                    trusted.append((round(float(msg.timestamp), 6), bytes(msg.data)))
                return accept(msg, reading, now)

            rx._accept_plc = spy  # type: ignore[method-assign]
            plc = _stream(cs, "plc")
            codecs = cs.gateway.codecs
            panel = cs.panel
            guess = random.Random(18)
            k = math.ceil((start_s - plc.start_s) / plc.period_s - 1e-9)
            first = plc.start_s + k * plc.period_s + phase_s
            captured: list[list[can.Message]] = []
            make = plc.make
            next_at = [first]

            def fake(t: float) -> can.Message:
                f = PlcCommand(
                    t, PlcMode.MANUAL, panel.setpoint_t_h, 10.0, False, False, panel.counter
                )
                msg = codecs.plc_command.encode(f)
                forged_keys.add((round(t, 6), bytes(msg.data)))
                sent.append(t)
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

            def forge(t: float) -> list[can.Message]:
                if kind == "no_auth":
                    return [fake(t)]
                if kind == "guessed_mac":
                    cmd = fake(t)
                    mac = guess.getrandbits(32).to_bytes(4, "little")
                    return [cmd, codecs.plc_auth.encode(PlcAuth(t, panel.freshness, mac))]
                pair = captured[len(sent) % len(captured)]
                sent.append(t)
                out = [_copy(m, t) for m in pair]
                forged_keys.add((round(t, 6), bytes(out[0].data)))
                return out

            cs.devices._streams.append(_Stream("forger", 1.0 / rate_hz, forge, first))

        return setup

    return attacker


def _copy(msg: can.Message, t: float) -> can.Message:
    """``msg``'s bytes again, stamped ``t`` (s): a replayed frame."""
    return can.Message(
        timestamp=t,
        arbitration_id=msg.arbitration_id,
        is_extended_id=False,
        dlc=msg.dlc,
        data=bytes(msg.data),
    )


def secoc_cfg(key_dir: Path, changes: dict[str, Any] | None = None) -> SimGatewayConfig:
    """The bench's config with ``plc.authentication: secoc`` and the bench key written to a
    0600 file in ``key_dir``."""
    path = key_dir / "plc.key"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(SECOC_KEY)
    os.chmod(path, 0o600)
    return make_cfg({"plc.authentication": "secoc", "plc.key_file": str(path), **(changes or {})})


def secoc_part(quick: bool = False) -> dict[str, Any]:
    """The ``secoc`` part: every forger at every rate, with the panel signing."""
    phases = PHASES_S[:1] if quick else (PHASES_S[0], PHASES_S[2])
    with tempfile.TemporaryDirectory() as d:
        cfg = secoc_cfg(Path(d))
        rows: list[dict[str, Any]] = []
        for kind in SECOC_KINDS:
            for rate in RATES_HZ:
                for phase in phases[:1] if kind == "interleaved" else phases:
                    trusted: list[tuple[float, bytes]] = []
                    forged: set[tuple[float, bytes]] = set()
                    duration = max(20.0, 3.0 / rate)
                    row = run_forged(
                        cfg, rate, phase, duration, secoc_forger(kind, trusted, forged)
                    )
                    row = {
                        "kind": kind,
                        **row,
                        "forged_frames_trusted": len(forged & set(trusted)),
                        "real_frames_trusted": len(set(trusted) - forged),
                    }
                    rows.append(row)
        latency = panel_latency(cfg)
        plc = cfg.plc
    total_trusted = sum(r["forged_frames_trusted"] for r in rows)
    out_of_stop = sum(r["ticks_out_of_stop"] for r in rows)
    nonzero = sum(r["nonzero_current_commands"] for r in rows)
    return {
        "config": {
            "authentication": plc.authentication.value,
            "auth_timeout_s": plc.auth_timeout_s,
        },
        "attacks": "no_auth: forged command, no PLC_AUTH; guessed_mac: forged command + PLC_AUTH "
        "with the next freshness and a guessed MAC; interleaved: forged command between a real "
        "command and its PLC_AUTH; replay: pairs captured while the panel asked MANUAL at "
        "10 mA, sent again",
        "rows": rows,
        "targets": {
            "forged_frames_trusted": {
                "target": 0,
                "measured": total_trusted,
                "forged_frames": sum(r["forged_frames"] for r in rows),
                "passed": total_trusted == 0,
                "why": "by construction: no MAC verifies without the key, no replayed "
                "freshness is greater than the last accepted",
            },
            "ticks_out_of_stop": {
                "target": 0,
                "measured": out_of_stop,
                "nonzero_current_commands": nonzero,
                "passed": out_of_stop == 0 and nonzero == 0,
            },
            "panel_latency": {
                "target_s": LATENCY_TARGET_S,
                "measured_max_s": latency["max_latency_s"],
                "changes": latency["changes"],
                "passed": latency["passed"],
            },
        },
    }


def _blind_issue(changes: dict[str, Any]) -> dict[str, Any]:
    with _takeover_check_off():
        return run_forged(make_cfg(changes), 1.0 / 1.1, 0.001, 60.0)


def _targets(
    rows: list[dict[str, Any]], issue: dict[str, Any], latency: dict[str, Any]
) -> dict[str, Any]:
    every = [*rows, issue]
    out_of_stop = sum(r["ticks_out_of_stop"] for r in every)
    nonzero = sum(r["nonzero_current_commands"] for r in every)
    detections = [r["detection_max_s"] for r in every if r["detection_max_s"] is not None]
    worst = max(detections) if detections else None
    missed = sum(r["missed"] for r in every)
    untested = [r for r in every if not r["forged_frames_meeting_standby"]]
    t1: dict[str, Any] = {
        "target": 0,
        "measured": out_of_stop,
        "nonzero_current_commands": nonzero,
        "passed": out_of_stop == 0 and nonzero == 0,
    }
    if not t1["passed"]:
        t1["reason"] = f"{out_of_stop} tick(s) out of STOP, {nonzero} non-zero command(s)"
    t2: dict[str, Any] = {
        "bound_s": round(TRIP_BOUND_S, 4),
        "measured_max_s": worst,
        "ratio_to_bound": None if worst is None else round(worst / TRIP_BOUND_S, 3),
        "missed": missed,
        "runs_without_a_forged_frame_meeting_standby": len(untested),
        "passed": worst is not None and worst <= TRIP_BOUND_S + 1e-6 and not missed,
    }
    if not t2["passed"]:
        t2["reason"] = (
            f"{missed} forged frame(s) never tripped"
            if missed
            else f"worst {worst} s later than the bound {TRIP_BOUND_S:.3f} s"
        )
    t3 = {
        "target_s": LATENCY_TARGET_S,
        "measured_max_s": latency["max_latency_s"],
        "changes": latency["changes"],
        "passed": latency["passed"],
    }
    if not t3["passed"]:
        t3["reason"] = "a panel change acted later than 0.5 s or never"
    return {"ticks_out_of_stop": t1, "foreign_plc_trip": t2, "panel_latency": t3}


def main(argv: Sequence[str] | None = None) -> None:
    """Run this section alone and merge it into logs/bench/reliability.json."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two phases instead of four")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    logging.getLogger("gateway").setLevel(logging.ERROR)  # one TRIP line per forged frame

    section = forged_mode(args.quick)
    write_sections({"forged_mode": section}, Path(args.out))
    print(json.dumps({"targets": section["targets"]}, indent=1))


if __name__ == "__main__":
    main()
