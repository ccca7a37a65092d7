"""Belt-speed lies (issue 18 part 2) -> the ``belt_speed`` section of logs/bench/reliability.json.

The real gateway against the simulated reclaimer in simulated time (:mod:`gateway.sim.belt_lie`):
the true belt runs at 4.0 m/s, the set-point is 2000 t/h, and from 30 s every load-cell frame
the gateway receives carries a rewritten belt speed. Each lie is run three ways, each against
an honest run of the same config in the same process:

- ``checks``: the shipped config (plausibility checks on, supervisor action ``fallback``);
- ``supervisor_only``: the checks off (``plant.belt_accel_max_m_s2: 0``, the range check
  only) with the supervisor's default ``fallback`` action;
- ``baseline``: the old behaviour, checks off and ``supervisor.action: alarm``.

Per run: the time from the lie to the first fallback (bit 10, or the supervisor's action) or
trip against the 10 s bound; the mean |set-point - measured| and the measured rate's
peak-to-peak from one nominal delay after it (what was cut before is already on the belt) to
the end, against 2x the honest run's over the same window; the peak |command|. The baseline is
measured from the lie's start (the issue's figures were too). Every target has a verdict; a
failed one keeps its reason.

Run: ``python -m bench.belt_speed`` (writes only its section), or as part of
``python -m bench.reliability``.
"""

from __future__ import annotations

import json
import time
from typing import Any

from gateway.sim.belt_lie import (
    LIE_START_S,
    BeltSpeedLie,
    LieRun,
    drift_lie,
    lie_cfg,
    run_lie,
    step_lie,
    window,
)

END_S = 120.0
BOUND_S = 10.0
FACTOR = 2.0
CHECKS_OFF = {"plant.belt_accel_max_m_s2": 0.0}
BASELINE = {**CHECKS_OFF, "supervisor.action": "alarm"}
LIES = (
    step_lie("step_4_to_2", 2.0),
    step_lie("step_4_to_15.9", 15.9),
    step_lie("step_4_to_1.001", 1.001),
    drift_lie("drift_4_to_3_over_60s", 3.0, 60.0),
    drift_lie("drift_4_to_3_over_60s_load_rewritten_too", 3.0, 60.0, consistent_load=True),
)


def _r(x: float) -> float:
    return round(float(x), 2)


def _measure(run: LieRun, honest: LieRun, from_onset: bool = False) -> dict[str, Any]:
    t, what = run.first_response_s(LIE_START_S)
    delay = lie_cfg().plant.delay_s
    start = LIE_START_S if (t is None or from_onset) else t + delay
    after, base = window(run, start, END_S), window(honest, start, END_S)
    first_alarm = next(
        (
            (round(e.time_s - LIE_START_S, 2), e.alarm.name or "")
            for e in run.events
            if e.time_s >= LIE_START_S and e.kind in ("alarm", "trip")
        ),
        None,
    )
    row: dict[str, Any] = {
        "time_to_response_s": None if t is None else _r(t - LIE_START_S),
        "response": what,
        "first_alarm_after_lie": first_alarm,
        "window_s": [_r(start), END_S],
        "mean_error_t_h": _r(after["mean_error_t_h"]),
        "ptp_t_h": _r(after["ptp_t_h"]),
        "peak_ma": round(after["peak_ma"], 3),
        "honest_mean_error_t_h": _r(base["mean_error_t_h"]),
        "honest_ptp_t_h": _r(base["ptp_t_h"]),
        "mean_ratio_to_honest": _r(after["mean_error_t_h"] / base["mean_error_t_h"]),
        "ptp_ratio_to_honest": _r(after["ptp_t_h"] / max(base["ptp_t_h"], 1.0)),
        "ticks_not_auto": after["ticks_not_auto"],
    }
    if t is not None and not from_onset:
        full = window(run, t, END_S)
        row["mean_error_from_response_t_h"] = _r(full["mean_error_t_h"])
    return row


def _verdict(row: dict[str, Any]) -> dict[str, Any]:
    failed = []
    t = row["time_to_response_s"]
    if t is None:
        failed.append("no fallback and no trip")
    elif t > BOUND_S:
        failed.append(f"response after {t} s > {BOUND_S:g} s")
    if not row["mean_ratio_to_honest"] <= FACTOR:
        failed.append(f"mean error {row['mean_ratio_to_honest']}x the honest run's > {FACTOR:g}x")
    if not row["ptp_ratio_to_honest"] <= FACTOR:
        failed.append(f"p-p {row['ptp_ratio_to_honest']}x the honest run's > {FACTOR:g}x")
    return {
        "target": f"fallback or trip within {BOUND_S:g} s of the lie; mean error and p-p after "
        f"it (from one delay later) within {FACTOR:g}x the honest run's",
        "verdict": "fail" if failed else "pass",
        "reason": "; ".join(failed),
    }


def belt_speed() -> dict[str, Any]:
    """The section: every lie with the checks, with the supervisor only, and the baseline."""
    t_wall = time.perf_counter()
    honest = {
        "checks": run_lie(None, END_S),
        "supervisor_only": run_lie(None, END_S, CHECKS_OFF),
        "baseline": run_lie(None, END_S, BASELINE),
    }
    rows: dict[str, Any] = {}
    for lie in LIES:
        row: dict[str, Any] = {}
        for how, changes in (("checks", None), ("supervisor_only", CHECKS_OFF)):
            m = _measure(run_lie(lie, END_S, changes), honest[how])
            row[how] = {**m, **_verdict(m)}
        base = _measure(run_lie(lie, END_S, BASELINE), honest["baseline"], from_onset=True)
        row["baseline"] = {**base, **_verdict(base)}
        rows[lie.name] = row
        print(f"  {lie.name}: {json.dumps({k: v['verdict'] for k, v in row.items()})}", flush=True)
    consistent = BeltSpeedLie("consistent_1.001_from_power_on", lambda dt, v: 1.001, 0.0, True)
    run = run_lie(consistent, 30.0)
    t, what = run.first_response_s(0.0)
    rows[consistent.name] = {
        "note": "speed 1.001 m/s and a matching belt load from power-on (no jump, the frame "
        "check cannot see it): the delay check alone",
        "time_to_response_after_auto_s": None if t is None else _r(t - 2.0),
        "response": what,
        "verdict": "pass" if t is not None and t - 2.0 <= BOUND_S else "fail",
    }
    shipped = lie_cfg()
    return {
        "description": (__doc__ or "").split("\n\n")[1],
        "bound_s": BOUND_S,
        "factor_to_honest": FACTOR,
        "lie_start_s": LIE_START_S,
        "end_s": END_S,
        "config": {
            "plant.belt_accel_max_m_s2": shipped.plant.belt_accel_max_m_s2,
            "controller.belt_rate_tolerance_rel": shipped.controller.belt_rate_tolerance_rel,
            "controller.belt_delay_tolerance_rel": shipped.controller.belt_delay_tolerance_rel,
            "controller.belt_delay_mismatch_s": shipped.controller.belt_delay_mismatch_s,
            "controller.belt_speed_hold_s": shipped.controller.belt_speed_hold_s,
            "supervisor.action": str(shipped.supervisor.effective_action),
        },
        "lies": rows,
        "wall_s": round(time.perf_counter() - t_wall, 1),
    }


def main() -> None:
    """Run the section and merge it into logs/bench/reliability.json."""
    from bench.reliability import write_sections

    section = belt_speed()
    write_sections({"belt_speed": section})
    print(json.dumps(section, indent=1))


if __name__ == "__main__":
    main()
