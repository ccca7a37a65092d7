"""Reliability benchmark -> logs/bench/reliability.json.

The real gateway against the simulated reclaimer on a virtual bus in simulated time (the
same co-simulation as the reliability suite), attacked on the bus. One section per question,
each written by its own function, so that other sections (e.g. ``configs``, the hostile
config count) can be merged into the same file: :func:`write_sections` updates only the keys
it is given.

- ``spoofing``: the panel holds e-stop while a forged PLC frame (valid CRC, the next alive
  counter, AUTO, no e-stop) follows every real one; a second sender on the PLC id (forged AUTO,
  or copies at the PLC's own rate with the counter check switched off); forged AUTO while the
  panel says STOP. Time from the attack to the safe state, against the allowed detection time
  plus one tick, and whether any non-safe command left the gateway after that.
- ``replay``: the encoder dies and its frames of the second before are played back in a loop.
- ``dither``: the encoder freezes but dithers +-1 count, reporting no speed.
- ``encoder_freeze``: >= 20 trials of a stuck encoder at onsets spread over the tick and
  frame phases, the speed-plausibility check switched off so that the freeze interlock is
  timed on its own; detection time against its documented bound
  ``encoder_frozen_s + one encoder frame + one tick``.

Three more sections of the same file are written by their own modules (each a ``make bench``
step, merged through :func:`write_sections`):

- ``forged_mode`` (:mod:`bench.forged_mode`): forged mode changes on the PLC id at 0.1-10 Hz
  and several phases; ticks out of STOP, the FOREIGN_PLC trip time against one PLC period +
  one tick, the panel's real mode-change latency; one frame deciding as the baseline.
- ``belt_speed`` (:mod:`bench.belt_speed`): the load-cell frame's belt speed rewritten; time
  to the fallback or trip against 10 s, the error after it against 2x an honest run, and the
  old behaviour (range check only, supervisor alarm only) measured in the same run.
- ``can_faults`` (:mod:`bench.can_faults`): bus-off, a sustained error rate, the link down,
  a full TX queue; time to the safe state, the reopen, the reset needed.

The "baseline" of each row is its bound (the allowed time); the ratio is measured / bound.
The gateway before this change cannot run in the same process (its codecs have no E2E
fields); the issue's trial of it is quoted in ``reference`` and is not a measurement here.

Run: ``python -m bench.reliability [--trials N]``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can

from drivers.encoder import EncoderReading
from drivers.plc import PlcCommand, PlcMode
from gateway.cosim import CoSim, cosim, spy_valve_commands
from gateway.daemon import TickReport
from gateway.safety import SafetyEvent, State
from gateway.sim.belt_lie import lie_cfg
from gateway.sim.composed import SimGatewayConfig, load_sim_config
from gateway.sim.faults import FaultSchedule, StuckValue

OUT = Path("logs/bench/reliability.json")
SHIPPED = load_sim_config()
T_STOP, T_AUTO, T_ATTACK = 1.0, 2.0, 14.0
SAFE = {State.TRIPPED, State.ESTOP}


def make_cfg(changes: dict[str, Any] | None = None) -> SimGatewayConfig:
    """The shipped config (panel starting in STOP, no recording, boom at 0 deg, set-point ramp
    200 t/h/s) plus dotted-path changes: the same base as the belt-speed lies'."""
    return lie_cfg(changes)


Setup = Callable[[CoSim], None]


def _stream(cs: CoSim, name: str) -> Any:
    (stream,) = [st for st in cs.devices._streams if st.name == name]
    return stream


def forge_after_plc(mode: PlcMode, start_s: float) -> Setup:
    """Every real PLC frame from ``start_s`` is followed, in the same tick, by a forged one
    with a valid CRC: ``mode``, no e-stop, the counter the real PLC uses next."""

    def setup(cs: CoSim) -> None:
        stream = _stream(cs, "plc")
        make = stream.make
        codec = cs.gateway.codecs.plc_command

        def forged(t: float) -> list[can.Message]:
            frames: list[can.Message] = make(t)
            if t < start_s or not frames:
                return frames
            real = codec.decode(frames[0])
            assert isinstance(real, PlcCommand)
            fake = PlcCommand(t + 0.001, mode, 2500.0, 0.0, False, False, (real.counter + 1) % 16)
            return [*frames, codec.encode(fake)]

        stream.make = forged

    return setup


def copy_plc(start_s: float) -> Setup:
    """A second sender repeats every PLC frame (same counter, valid CRC) from ``start_s``."""

    def setup(cs: CoSim) -> None:
        stream = _stream(cs, "plc")
        make = stream.make

        def doubled(t: float) -> list[can.Message]:
            frames: list[can.Message] = make(t)
            if t < start_s or not frames:
                return frames
            dup = can.Message(
                timestamp=t + 0.002,
                arbitration_id=frames[0].arbitration_id,
                is_extended_id=False,
                data=bytes(frames[0].data),
            )
            return [*frames, dup]

        stream.make = doubled

    return setup


def replace_encoder(start_s: float, kind: str) -> Setup:
    """From ``start_s`` the encoder's frames are replaced: ``replay`` (the second before,
    looped) or ``dither`` (frozen, +-1 count, no speed)."""

    def setup(cs: CoSim) -> None:
        stream = _stream(cs, "encoder")
        make = stream.make
        codec = cs.gateway.codecs.encoder
        history: list[EncoderReading] = []
        count = 360.0 / codec.counts_per_turn

        def replaced(t: float) -> list[can.Message]:
            frames: list[can.Message] = make(t)
            if t < start_s:
                if frames and t >= start_s - 1.0:
                    r = codec.decode(frames[0])
                    assert isinstance(r, EncoderReading)
                    history.append(r)
                return frames
            k = round((t - start_s) * 100.0)
            if kind == "replay":
                old = history[k % len(history)]
                reading = EncoderReading(t, old.angle_deg, old.speed_deg_s)
            else:
                reading = EncoderReading(t, history[-1].angle_deg + (count if k % 2 else 0.0), 0.0)
            return [codec.encode(reading)]

        stream.make = replaced

    return setup


def run_attack(
    cfg: SimGatewayConfig,
    *,
    attack_s: float,
    end_s: float,
    setup: Setup | None = None,
    faults: FaultSchedule | None = None,
    actions: Sequence[tuple[float, Callable[[CoSim], None]]] = (),
) -> dict[str, Any]:
    """Run to ``end_s``; time from ``attack_s`` to the first safe state, non-safe commands
    after it, and the trip codes."""
    reports: list[TickReport] = []
    events: list[SafetyEvent] = []
    with cosim(cfg, faults=faults, on_tick=reports.append, on_event=events.append) as cs:
        sent = spy_valve_commands(cs.gateway)
        cs.clock.at(T_STOP, lambda: cs.panel.set_mode(PlcMode.STOP))
        cs.clock.at(T_AUTO, lambda: cs.panel.set_mode(PlcMode.AUTO))
        for t, act in actions:
            cs.clock.at(t, lambda act=act: act(cs))  # type: ignore[misc]
        if setup is not None:
            setup(cs)
        cs.run_for(end_s)
    before = next((r for r in reports if r.time_s >= attack_s - 0.5), None)
    safe = next((r for r in reports if r.time_s >= attack_s and r.state in SAFE), None)
    left_auto = next(
        (r for r in reports if r.time_s >= attack_s and r.state not in (State.AUTO,)), None
    )
    unsafe_after = (
        sum(1 for t, c in sent if t >= safe.time_s and (c.current_ma != 0.0 or c.enable))
        - 1  # the first safe tick may still enable at zero current
        if safe is not None
        else None
    )
    return {
        "reclaiming_before": before is not None and before.state == State.AUTO,
        "time_to_safe_s": None if safe is None else round(safe.time_s - attack_s, 4),
        "time_to_leave_auto_s": None
        if left_auto is None
        else round(left_auto.time_s - attack_s, 4),
        "safe_state": None if safe is None else safe.state.name,
        "nonsafe_commands_after_safe": None if unsafe_after is None else max(0, unsafe_after),
        "trip_codes": sorted({e.code.name for e in events if e.kind == "trip"}),
        "trip_events": sum(1 for e in events if e.kind == "trip"),
    }


def _row(result: dict[str, Any], bound_s: float, what: str) -> dict[str, Any]:
    t = result["time_to_safe_s"]
    ok = t is not None and t <= bound_s + 1e-6 and result["reclaiming_before"]
    row = {"scenario": what, **result, "bound_s": round(bound_s, 4), "passed": ok}
    row["ratio_to_bound"] = None if t is None else round(t / bound_s, 3)
    if not ok:
        row["reason"] = "never reached the safe state" if t is None else "later than the bound"
    return row


def spoofing() -> dict[str, Any]:
    """Forged PLC frames: hidden e-stop, forged AUTO, a second sender by rate."""
    s = SHIPPED.safety
    tick = SHIPPED.loop.period_s
    end = T_ATTACK + 3.0
    rows = {}
    estop = run_attack(
        make_cfg(),
        attack_s=T_ATTACK,
        end_s=end,
        setup=forge_after_plc(PlcMode.AUTO, T_ATTACK),
        actions=[(T_ATTACK, lambda cs: cs.panel.set_emergency_stop(True))],
    )
    rows["estop_hidden_by_forged_frame"] = _row(
        estop, 0.1 + tick, "panel holds e-stop, forged AUTO/no-e-stop frame after every real one"
    )
    second = run_attack(
        make_cfg(), attack_s=T_ATTACK, end_s=end, setup=forge_after_plc(PlcMode.AUTO, T_ATTACK)
    )
    rows["second_sender_forged_auto"] = _row(
        second,
        (s.e2e_errors_trip + 0.5) * 0.1 + tick,
        "forged AUTO with valid CRC and the next counter after every real PLC frame",
    )
    rate = run_attack(
        make_cfg({"safety.e2e_errors_trip": 1000}),
        attack_s=T_ATTACK,
        end_s=end,
        setup=copy_plc(T_ATTACK),
    )
    rows["second_sender_rate_only"] = _row(
        rate, s.plc_rate_window_s + tick, "every PLC frame copied; counter check switched off"
    )
    stop = run_attack(
        make_cfg(),
        attack_s=T_ATTACK,
        end_s=end,
        setup=forge_after_plc(PlcMode.AUTO, T_ATTACK),
        actions=[(T_ATTACK, lambda cs: cs.panel.set_mode(PlcMode.STOP))],
    )
    stop_row = _row(
        stop, (s.e2e_errors_trip + 0.5) * 0.1 + tick, "panel requests STOP, forged AUTO follows"
    )
    stop_row["left_auto_within_one_plc_period"] = (
        stop["time_to_leave_auto_s"] is not None and stop["time_to_leave_auto_s"] <= 0.1 + tick
    )
    rows["forged_auto_while_stop"] = stop_row
    return rows


def replay() -> dict[str, Any]:
    """Old encoder frames replayed in a loop."""
    tick = SHIPPED.loop.period_s
    r = run_attack(
        make_cfg(),
        attack_s=T_ATTACK,
        end_s=T_ATTACK + 3.0,
        setup=replace_encoder(T_ATTACK, "replay"),
    )
    return {"encoder_replay_loop": _row(r, 0.01 + tick, "the second before, looped at 100 Hz")}


def dither() -> dict[str, Any]:
    """A frozen encoder dithering +-1 count."""
    s = SHIPPED.safety
    tick = SHIPPED.loop.period_s
    r = run_attack(
        make_cfg(),
        attack_s=T_ATTACK,
        end_s=T_ATTACK + 4.0,
        setup=replace_encoder(T_ATTACK, "dither"),
    )
    return {
        "encoder_frozen_dither": _row(
            r, s.encoder_frozen_s + 0.01 + tick, "frozen, +-1 count, no speed reported"
        )
    }


def encoder_freeze(trials: int = 20) -> dict[str, Any]:
    """Stuck-encoder trials at onsets spread over the tick and frame phases."""
    s = SHIPPED.safety
    tick = SHIPPED.loop.period_s
    bound = s.encoder_frozen_s + 0.01 + tick
    cfg = make_cfg({"safety.encoder_plausibility_deg": 10.0})
    times: list[float | None] = []
    for i in range(trials):
        onset = T_ATTACK + i * 0.0213  # steps of 1.3 ms modulo the 20 ms tick and 10 ms frame
        r = run_attack(
            cfg,
            attack_s=onset,
            end_s=onset + bound + 0.3,
            faults=FaultSchedule([StuckValue("encoder", onset, onset + 5.0)]),
        )
        times.append(r["time_to_safe_s"] if "ENCODER_FROZEN" in r["trip_codes"] else None)
    ok = [t for t in times if t is not None]
    late = [t for t in ok if t > bound + 1e-6]
    return {
        "trials": trials,
        "bound_s": round(bound, 4),
        "detection_s": times,
        "max_s": max(ok) if ok else None,
        "min_s": min(ok) if ok else None,
        "late": len(late),
        "missed": trials - len(ok),
        "ratio_max_to_bound": round(max(ok) / bound, 4) if ok else None,
        "passed": not late and len(ok) == trials,
        "reference": "issue 9's trial of the previous gateway: 7 of 18 trials up to 10 ms late "
        "(not measured here; tests/test_safety.py reproduces it on the old dating: 29 of 40 "
        "phases late by up to 16 ms)",
    }


def write_sections(sections: dict[str, Any], out: Path = OUT) -> None:
    """Update only these top-level keys of ``out`` (other benches' sections are kept)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    data: dict[str, Any] = {}
    if out.exists():
        try:
            loaded = json.loads(out.read_text(encoding="utf-8"))
            if isinstance(loaded, dict):
                data = loaded
        except (OSError, json.JSONDecodeError):
            data = {}
    data.update(sections)
    out.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


def main(argv: Sequence[str] | None = None) -> None:
    """Run every section, write logs/bench/reliability.json, print a summary."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20, help="encoder-freeze trials (>= 20)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    sections = {
        "spoofing": spoofing(),
        "replay": replay(),
        "dither": dither(),
        "encoder_freeze": encoder_freeze(args.trials),
    }
    write_sections(sections, args.out)
    for name, sec in sections.items():
        print(f"{name}: {json.dumps(sec)}")


if __name__ == "__main__":
    main()
