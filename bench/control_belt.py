"""Belt-speed benchmark -> logs/bench/control_belt.json, logs/bench/control_belt.png.

Units: rate in t/h, time in s (simulated unless named wall), speed in m/s, IAE in (t/h) s.

The transport delay is the belt's length over its speed. The simulator's belt speed follows a
schedule (:mod:`gateway.sim.belt`: the rate at the scale is the cut rate one belt length back,
times ``v_now / v_cut``), the belt scale reports the speed with every frame, and the true belt
is 5 % longer than the model's (``sim.belt.delay_s = 1.05 plant.delay_s`` at the nominal
speed), so the belt-length trim has something to learn. Scenarios (homogeneous pile, boom from
57 deg slewing towards the centre, no reversal within the run):

* ``steps``: belt at 0.75x from 10 s, set-point 2000 -> 2500 t/h at 25 s, belt at 1.25x from
  60 s, set-point 2500 -> 2000 t/h at 70 s (the delay moves 8.19 -> 10.9 -> 6.55 s), 100 s;
* ``drift``: belt speed drifting +-25 % (sinusoid, 60 s period), the same set-point steps;
* ``speed_lost``: as ``steps``, but the belt scale's speed is missing from 40 to 55 s
  (the distance-based line falls back to the time-based one with an alarm).

Controllers (all with the shipped primary and limits, the shipped sequencer):
``distance_sp``: the shipped predictor, distance-based delay line with the belt-length trim
and gain adaptation; ``time_sp``: the same predictor with the time-based line and its online
delay estimate (+-2 s), i.e. the predictor before the belt speed was used; ``pid``: the same-run
baseline, a PID without predictor tuned here for minimum ITAE with <= 10 % overshoot on the
nominal model *with* the 0.7 s measurement lag and the nominal delay at 45 deg (no angle
schedule: see the README's limits). The pure delay is the hard floor of any settling time.

Metrics on the noise-free *cut* rate (the reclaiming rate the set-point is for; at a changing
belt speed the scale's rate differs from it while a belt length passes): 2 % settling after
each set-point step (null if it does not settle before the next event), IAE against the
set-point from 10 s, the largest error from then on, and ``stable``: over the last 20 s the
cut rate's peak-to-peak <= 10 % of the set-point. The runs are short (the 1 ms nonlinear
simulator is the cost) and use two worker processes.

Also the delay line's cost per tick at 1 kHz with a 30 s delay (30 000 samples): the ring
buffer against the tuple-copying line it replaced (same run).

Run: ``python -m bench.control_belt`` (about 3 minutes on 2 idle cores).
"""

from __future__ import annotations

import json
import math
import platform
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.control import (
    TRUE_DELAY_FACTOR,
    Setpoint,
    _variant,
    tune_pid_without_predictor,
)
from gateway.control.model import DelaySpec, NominalModel, delay_line_init, delay_line_step
from gateway.control.reclaim import ReclaimController, ReclaimParams
from gateway.control.smith import SmithParams
from gateway.sim.closedloop import ClosedLoopTrace, ReclaimAdapter, run_closed_loop, with_params
from gateway.sim.composed import SimGatewayConfig, load_sim_config
from gateway.sim.plant import SimulatedReclaimer

OUT_JSON = Path("logs/bench/control_belt.json")
OUT_PNG = Path("logs/bench/control_belt.png")
THETA_OP_DEG = 45.0
BAND = 0.02
TAIL_S = 20.0
DURATION_S = 100.0
IAE_FROM_S = 10.0
R0, R1 = 2000.0, 2500.0
SP_STEPS = ((0.0, R0), (25.0, R0), (25.0, R1), (70.0, R1), (70.0, R0))
SP_WINDOWS = ((25.0, 60.0, R1), (70.0, DURATION_S, R0))
STEPS_PROFILE = ((10.0, 1.0), (10.0, 0.75), (60.0, 0.75), (60.0, 1.25))
SPEED_LOST = (40.0, 55.0)
DRIFT_PERIOD_S = 60.0
CONTROLLERS = ("distance_sp", "time_sp", "pid")


def scenario_config(cfg: SimGatewayConfig, name: str) -> SimGatewayConfig:
    """The bench's config for scenario ``name``: true belt 5 % long, the speed schedule."""

    def edit(d: dict[str, Any]) -> None:
        belt = d["sim"]["belt"]
        belt["delay_s"] = TRUE_DELAY_FACTOR * cfg.plant.delay_s
        if name in ("steps", "speed_lost"):
            belt["speed_profile"] = [list(p) for p in STEPS_PROFILE]
        else:
            belt["speed_drift_rel"] = 0.25
            belt["speed_drift_period_s"] = DRIFT_PERIOD_S
        d["sim"]["geometry"]["initial_angle_deg"] = 57.0
        d["sim"]["pile"]["density_variation_rel"] = 0.0
        d["sim"]["pile"]["bench_height_variation_rel"] = 0.0

    return _variant(cfg, edit)


def controllers(cfg: SimGatewayConfig) -> tuple[dict[str, SmithParams], dict[str, Any]]:
    """The three controllers' parameters and the PID tuning record."""
    shipped = SmithParams.from_config(cfg)
    time_based = replace(shipped, belt_length_m=0.0)
    tuning = tune_pid_without_predictor(
        NominalModel.from_config(cfg),
        shipped.pid,
        THETA_OP_DEG,
        lag_s=float(cfg.plant.measurement_lag_s),
    )
    from gateway.sim.closedloop import without_predictor

    pid = without_predictor(replace(time_based, pid=tuning.params))
    g = tuning.params.gains
    info = {
        "kp_ma_per_t_h": g.kp_ma_per_t_h,
        "ki_ma_per_t_h_s": g.ki_ma_per_t_h_s,
        "kd_ma_s_per_t_h": g.kd_ma_s_per_t_h,
        "derivative_filter_s": g.derivative_filter_s,
        "nominal_overshoot": round(tuning.step.overshoot, 4),
        "nominal_settling_s": round(tuning.step.settling_s, 2),
        "tuning_wall_s": round(tuning.wall_s, 1),
    }
    return {"distance_sp": shipped, "time_sp": time_based, "pid": pid}, info


def _settling(t: np.ndarray, y: np.ndarray, target: float) -> float | None:
    outside = np.nonzero(np.abs(y - target) > BAND * abs(target))[0]
    if not outside.size:
        return 0.0
    if outside[-1] >= y.size - 1:
        return None
    return float(t[outside[-1] + 1] - t[0])


def metrics(tr: ClosedLoopTrace, rate_hz: float) -> dict[str, Any]:
    """Settling per set-point step, IAE, peak deviations, stability of the cut rate."""
    t, y, r = tr.t_s, tr.cut_rate_t_h, tr.setpoint_t_h
    h = 1.0 / rate_hz
    settle = []
    for a, b, target in SP_WINDOWS:
        sel = (t >= a - 1e-9) & (t < b - 1e-9)
        s = _settling(t[sel], y[sel], target)
        settle.append(None if s is None else round(s, 2))
    sel = t >= IAE_FROM_S
    tail = t >= t[-1] - TAIL_S
    ptp = float(np.ptp(y[tail]))
    return {
        "settling_s": settle,
        "iae_t_h_s": round(float(np.sum(np.abs(r[sel] - y[sel])) * h), 1),
        "max_abs_error_t_h": round(float(np.max(np.abs(r[sel] - y[sel]))), 1),
        "tail_ptp_t_h": round(ptp, 1),
        "stable": bool(ptp <= 0.10 * abs(r[-1])),
    }


def run(
    cfg: SimGatewayConfig, smith: SmithParams, scenario: str
) -> tuple[ClosedLoopTrace, dict[str, Any]]:
    """One closed-loop run."""
    scfg = scenario_config(cfg, scenario)
    sim = SimulatedReclaimer(scfg.sim)
    base = ReclaimController(ReclaimParams.from_config(scfg))
    smith = replace(smith, pid=replace(smith.pid, setpoint_ramp_t_h_s=math.inf))
    adapter = ReclaimAdapter(with_params(base, smith), auto_from_s=2.0, manual_current_ma=-1.6)
    valid: Callable[[float], bool] | None = None
    if scenario == "speed_lost":
        valid = lambda t: not (SPEED_LOST[0] <= t < SPEED_LOST[1])  # noqa: E731
    rate = cfg.loop.rate_hz
    _, tr = run_closed_loop(
        sim,
        adapter.step,
        adapter.initial_state(57.0),
        rate_hz=rate,
        duration_s=DURATION_S,
        setpoint=Setpoint(SP_STEPS),
        belt_speed_valid=valid,
    )
    return tr, metrics(tr, rate)


def delay_line_cost(
    delay_s: float = 30.0, rate_hz: float = 1000.0, n: int = 20000
) -> dict[str, Any]:
    """Wall time per tick of the ring delay line and of the tuple-copying one (us)."""
    spec = DelaySpec.from_seconds(delay_s, 1.0 / rate_hz)
    state = delay_line_init(spec, 0.0)
    t0 = time.perf_counter()
    for k in range(n):
        state, _ = delay_line_step(spec, state, float(k))
    ring_us = (time.perf_counter() - t0) / n * 1e6
    buf: tuple[float, ...] = (0.0,) * spec.buffer_length
    m = n // 10
    t0 = time.perf_counter()
    for k in range(m):
        buf = (*buf[1:], float(k))
        _ = buf[-1 - spec.ticks]
    copy_us = (time.perf_counter() - t0) / m * 1e6
    return {
        "delay_s": delay_s,
        "rate_hz": rate_hz,
        "samples": spec.buffer_length,
        "ring_us_per_tick": round(ring_us, 3),
        "tuple_copy_us_per_tick": round(copy_us, 2),
        "ratio_ring_to_copy": round(ring_us / copy_us, 4),
    }


def plot(traces: dict[tuple[str, str], ClosedLoopTrace], path: Path) -> None:
    """Cut rate per controller and belt speed, one panel per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scen = sorted({s for s, _ in traces})
    fig, axes = plt.subplots(2, len(scen), figsize=(5.5 * len(scen), 7), sharex=True)
    colours = {"distance_sp": "C2", "time_sp": "C1", "pid": "C0"}
    for i, s in enumerate(scen):
        ax, ax2 = axes[0][i], axes[1][i]
        for c in CONTROLLERS:
            tr = traces[(s, c)]
            ax.plot(tr.t_s, tr.cut_rate_t_h, colours[c], lw=0.9, label=c)
        tr0 = traces[(s, CONTROLLERS[0])]
        ax.plot(tr0.t_s, tr0.setpoint_t_h, "k--", lw=0.8, label="set-point")
        ax.set_title(s)
        ax.set_ylabel("cut rate, t/h")
        ax.set_ylim(0, 4000)
        ax.legend(fontsize=7)
        ax2.plot(tr0.t_s, tr0.belt_speed_m_s, "k", lw=0.9)
        ax2.set_ylabel("belt speed, m/s")
        ax2.set_xlabel("t, s")
        if s == "speed_lost":
            ax2.axvspan(*SPEED_LOST, color="r", alpha=0.15, label="speed missing")
            ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    """Run the benchmark and write the JSON and the figure."""
    t_wall = time.perf_counter()
    cfg = load_sim_config(Path("config/reclaimer.yaml"))
    specs, pid_info = controllers(cfg)
    results: dict[str, dict[str, Any]] = {}
    traces: dict[tuple[str, str], ClosedLoopTrace] = {}
    jobs = [
        (scenario, name)
        for scenario in ("steps", "drift", "speed_lost")
        for name in CONTROLLERS
        if scenario != "speed_lost" or name == "distance_sp"  # the others ignore the speed
    ]
    import multiprocessing

    with multiprocessing.get_context("fork").Pool(2) as pool:
        outs = pool.starmap(run, [(cfg, specs[name], scenario) for scenario, name in jobs])
    for (scenario, name), (tr, m) in zip(jobs, outs, strict=True):
        traces[(scenario, name)] = tr
        results.setdefault(scenario, {})[name] = m
        print(f"  {scenario} {name}: {m}", flush=True)
    for name in ("time_sp", "pid"):  # the speed-lost panel shows them from the steps run
        traces[("speed_lost", name)] = traces[("steps", name)]
    floor = TRUE_DELAY_FACTOR * cfg.plant.delay_s
    targets = []
    for scenario in ("steps", "drift"):
        d, ts, pid = (results[scenario][c] for c in CONTROLLERS)
        settles = all(s is not None for s in d["settling_s"])
        ok = settles and d["stable"] and d["iae_t_h_s"] < min(ts["iae_t_h_s"], pid["iae_t_h_s"])
        targets.append(
            {
                "target": f"{scenario}: the distance-based predictor settles after every "
                "set-point step, is stable, and has a lower IAE than the time-based predictor "
                "and the PID",
                "measured": {
                    c: {
                        "settling_s": results[scenario][c]["settling_s"],
                        "iae_t_h_s": results[scenario][c]["iae_t_h_s"],
                        "stable": results[scenario][c]["stable"],
                    }
                    for c in CONTROLLERS
                },
                "iae_ratio_to_time_sp": round(d["iae_t_h_s"] / ts["iae_t_h_s"], 3),
                "iae_ratio_to_pid": round(d["iae_t_h_s"] / pid["iae_t_h_s"], 3),
                "verdict": "pass" if ok else "fail",
            }
        )
    lost = results["speed_lost"]["distance_sp"]
    targets.append(
        {
            "target": f"speed_lost: with the belt speed missing for "
            f"{SPEED_LOST[1] - SPEED_LOST[0]:g} s the distance-based "
            "predictor (time-based fallback, alarmed) still settles and stays stable",
            "measured": lost,
            "verdict": "pass"
            if lost["stable"] and all(s is not None for s in lost["settling_s"])
            else "fail",
        }
    )
    cost = delay_line_cost()
    targets.append(
        {
            "target": "delay line O(1): ring cost per tick at 1 kHz / 30 s <= 0.1 x the "
            "tuple-copying line's",
            "measured": cost,
            "verdict": "pass" if cost["ratio_ring_to_copy"] <= 0.1 else "fail",
        }
    )
    OUT_JSON.parent.mkdir(parents=True, exist_ok=True)
    plot(traces, OUT_PNG)
    report = {
        "benchmark": "control_belt",
        "python": platform.python_version(),
        "description": __doc__.split("\n\n")[1] if __doc__ else "",
        "true_delay_at_nominal_speed_s": floor,
        "transport_delay_s": {
            "note": "the delivered (scale) rate cannot respond before this: the hard floor "
            "of its settling; the cut rate, which the metrics use, is not delayed (a "
            "predictor can settle it faster than the delay)",
            "first_step_belt_0.75x": round(floor / 0.75, 2),
            "second_step_belt_1.25x": round(floor / 1.25, 2),
        },
        "pid_tuning": pid_info,
        "results": results,
        "targets": targets,
        "figure": str(OUT_PNG),
        "figure_note": "the speed_lost panel repeats time_sp and pid from the steps run "
        "(they do not use the belt speed)",
        "wall_s": round(time.perf_counter() - t_wall, 1),
    }
    OUT_JSON.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({"targets": [(t["target"][:60], t["verdict"]) for t in targets]}, indent=1))
    print(f"wrote {OUT_JSON} and {OUT_PNG} in {report['wall_s']} s")


if __name__ == "__main__":
    main()
