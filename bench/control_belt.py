"""Belt-speed benchmark -> logs/bench/control_belt.json, logs/bench/control_belt.png.

Units: rate in t/h, time in s (simulated unless named wall), speed in m/s, IAE in (t/h) s.

The transport delay is the belt's length over its speed. The simulator's belt speed follows a
schedule (:mod:`gateway.sim.belt`: the rate at the scale is the cut rate one belt length back,
times ``v_now / v_cut``), the belt scale reports the speed with every frame, and the true belt
is 5 % longer than the model's (``sim.belt.delay_s = 1.05 plant.delay_s`` at the nominal
speed), so the belt-length trim has something to learn. Scenarios (homogeneous pile, boom from
57 deg slewing towards the centre, no reversal within the run):

* ``steps``: belt ramped to 0.75x over 10..14 s, set-point 2000 -> 2500 t/h at 25 s, belt
  ramped to 1.25x over 60..66 s, set-point 2500 -> 2000 t/h at 70 s (the delay moves
  8.19 -> 10.9 -> 6.55 s), 100 s; the ramps are ones a loaded belt can make (0.25 and
  0.33 m/s^2), under the gateway's belt-acceleration plausibility check;
* ``drift``: belt speed drifting +-25 % (sinusoid, 60 s period), the same set-point steps;
* ``speed_lost``: as ``steps``, but the belt scale's speed is missing from 40 to 55 s
  (the distance-based line falls back to the time-based one with an alarm).

Controllers (all with the shipped limits and sequencer; the predictors with the shipped
primary): ``distance_sp``: the shipped predictor, distance-based delay line with the belt-length
trim and gain adaptation; ``time_sp``: the same predictor with the time-based line and its
online delay estimate (+-2 s), i.e. the predictor before the belt speed was used; ``pid`` and
``pid_eq18``: the fair comparison's rows 1 and 2 (:func:`bench.control.build_pid_specs`, the
same tuner and the same plant knowledge): a PID without predictor, ITAE-tuned with <= 10 %
overshoot on the nominal model with the 0.7 s measurement lag and the nominal delay at 45 deg,
gain-scheduled on the measured angle with k(theta)
(:class:`~gateway.sim.closedloop.GainScheduledPidAdapter`); row 2 also under Eq 18
(``max|T Delta| <= controller.design_margin`` over +-``design_delay_mismatch_s``). Neither PID
uses the belt speed: the true delay they meet (6.55-10.9 s) is -16..+40 % off the nominal
7.8 s, far beyond the +-0.39 s row 2's bound covers. The pure delay is the hard floor of the
*scale's* settling.

Metrics on the noise-free *cut* rate (the reclaiming rate the set-point is for; at a changing
belt speed the scale's rate differs from it while a belt length passes): 2 % settling after
each set-point step (null if it does not settle before the next event), IAE against the
set-point from 10 s, the largest error from then on, and ``stable``: over the last 20 s the
cut rate's peak-to-peak <= 10 % of the set-point. Beside them, ``delivered``: the IAE and the
tail's peak-to-peak of the noise-free rate at the scale, which is what the speed-blind
controllers (``time_sp``, the PIDs) regulate; under the drift no controller can hold both
constant. The runs are short and use two worker processes.

Also the delay line's cost per tick at 1 kHz with a 30 s delay (30 000 samples): the ring
buffer against the tuple-copying line it replaced (same run).

Run: ``python -m bench.control_belt`` (the wall time is in the JSON: 43 s on the quiet 2-core
host, about 85 s on a loaded one, of which about 65 s were the two PID tunings).
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.control import (
    TRUE_DELAY_FACTOR,
    ControllerSpec,
    Setpoint,
    _pid_info,
    _robust_info,
    _variant,
    add_noise_to_current,
    build_pid_specs,
    make_step,
)
from gateway.control.model import DelaySpec, NominalModel, delay_line_init, delay_line_step
from gateway.control.reclaim import ReclaimController, ReclaimParams
from gateway.control.smith import SmithParams
from gateway.sim.closedloop import ClosedLoopTrace, run_closed_loop
from gateway.sim.composed import SimGatewayConfig, load_sim_config
from gateway.sim.plant import SimulatedReclaimer

OUT_JSON = Path("logs/bench/control_belt.json")
OUT_PNG = Path("logs/bench/control_belt.png")
BAND = 0.02
TAIL_S = 20.0
DURATION_S = 100.0
IAE_FROM_S = 10.0
R0, R1 = 2000.0, 2500.0
SP_STEPS = ((0.0, R0), (25.0, R0), (25.0, R1), (70.0, R1), (70.0, R0))
SP_WINDOWS = ((25.0, 60.0, R1), (70.0, DURATION_S, R0))
# Ramps a loaded belt can make (0.25 and 0.33 m/s^2 at the nominal 4 m/s, under the gateway's
# plausibility limit ``plant.belt_accel_max_m_s2``): an instant step is physically impossible
# and the gateway rejects it as a lie (issue 18).
STEPS_PROFILE = ((10.0, 1.0), (14.0, 0.75), (60.0, 0.75), (66.0, 1.25))
SPEED_LOST = (40.0, 55.0)
DRIFT_PERIOD_S = 60.0
CONTROLLERS = ("distance_sp", "time_sp", "pid", "pid_eq18")
PIDS = ("pid", "pid_eq18")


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


def controllers(cfg: SimGatewayConfig) -> dict[str, ControllerSpec]:
    """The four controllers: the two predictors and bench/control.py's rows 1 and 2 (tuned and
    built by :func:`bench.control.build_pid_specs`, the same tuner and the same plant
    knowledge as the fair comparison)."""
    shipped = SmithParams.from_config(cfg)
    time_based = replace(shipped, belt_length_m=0.0)
    info = {
        **_pid_info(shipped.pid),
        "measurement_lag_s": shipped.measurement_lag_s,
        "gain_adaptation_s": shipped.gain_adaptation_s,
        "delay_adaptation_range_s": shipped.delay_adaptation_range_s,
    }
    specs = {
        "distance_sp": ControllerSpec(
            name="distance_sp",
            row=4,
            description="the shipped predictor: distance-based delay line with the belt-length "
            "trim, gain adaptation, the robust primary",
            smith=shipped,
            scheduled=False,
            lags=(),
            robust=None,
            info={**info, "belt_length_m": shipped.belt_length_m},
        ),
        "time_sp": ControllerSpec(
            name="time_sp",
            row=0,
            description="the same predictor with the time-based delay line and its online "
            "delay estimate (the predictor before the belt speed was used)",
            smith=time_based,
            scheduled=False,
            lags=(),
            robust=None,
            info={**info, "belt_length_m": 0.0},
        ),
        **build_pid_specs(cfg, shipped),
    }
    add_noise_to_current(specs, NominalModel.from_config(cfg), shipped)
    return specs


def _settling(t: np.ndarray, y: np.ndarray, target: float) -> float | None:
    outside = np.nonzero(np.abs(y - target) > BAND * abs(target))[0]
    if not outside.size:
        return 0.0
    if outside[-1] >= y.size - 1:
        return None
    return float(t[outside[-1] + 1] - t[0])


def metrics(tr: ClosedLoopTrace, rate_hz: float) -> dict[str, Any]:
    """Settling per set-point step, IAE, peak deviations, stability of the cut rate; and, as
    ``delivered``, the IAE and the tail's peak-to-peak of the noise-free rate at the scale
    (what a speed-blind controller regulates: at a changing belt speed it differs from the
    cut rate by ``v_now / v_cut``)."""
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
    q = tr.rate_t_h
    return {
        "settling_s": settle,
        "iae_t_h_s": round(float(np.sum(np.abs(r[sel] - y[sel])) * h), 1),
        "max_abs_error_t_h": round(float(np.max(np.abs(r[sel] - y[sel]))), 1),
        "tail_ptp_t_h": round(ptp, 1),
        "stable": bool(ptp <= 0.10 * abs(r[-1])),
        "delivered": {
            "iae_t_h_s": round(float(np.sum(np.abs(r[sel] - q[sel])) * h), 1),
            "tail_ptp_t_h": round(float(np.ptp(q[tail])), 1),
        },
    }


def run(
    cfg: SimGatewayConfig, spec: ControllerSpec, scenario: str
) -> tuple[ClosedLoopTrace, dict[str, Any]]:
    """One closed-loop run of controller ``spec`` in ``scenario`` (the set-point ramp limiter
    off, so that a step is a step; the PIDs gain-scheduled on the measured angle)."""
    scfg = scenario_config(cfg, scenario)
    sim = SimulatedReclaimer(scfg.sim)
    base = ReclaimController(ReclaimParams.from_config(scfg))
    step, state = make_step(
        spec, base, auto_from_s=2.0, manual_current_ma=-1.6, ramp_limit=False, angle_deg=57.0
    )
    valid: Callable[[float], bool] | None = None
    if scenario == "speed_lost":
        valid = lambda t: not (SPEED_LOST[0] <= t < SPEED_LOST[1])  # noqa: E731
    rate = cfg.loop.rate_hz
    _, tr = run_closed_loop(
        sim,
        step,
        state,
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
    colours = {"distance_sp": "C2", "time_sp": "C1", "pid": "C0", "pid_eq18": "C4"}
    for i, s in enumerate(scen):
        ax, ax2 = axes[0][i], axes[1][i]
        for c in CONTROLLERS:
            tr = traces[(s, c)]
            ax.plot(tr.t_s, tr.cut_rate_t_h, colours[c], lw=0.9 if c != "pid" else 0.6, label=c)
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


def comparison_target(scenario: str, res: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The three-way target of ``scenario``: the distance-based predictor settles after every
    set-point step, is stable, and has a lower IAE than the time-based predictor and than
    *each* PID row (rows 1 and 2 of the fair comparison); the reason names every part that
    fails."""
    d = res["distance_sp"]
    failed = []
    if any(s is None for s in d["settling_s"]):
        failed.append(f"distance_sp does not settle after every step ({d['settling_s']})")
    if not d["stable"]:
        failed.append(f"distance_sp not stable (tail p-p {d['tail_ptp_t_h']} t/h)")
    for c in CONTROLLERS[1:]:
        if not d["iae_t_h_s"] < res[c]["iae_t_h_s"]:
            failed.append(f"IAE {d['iae_t_h_s']} not below {c}'s {res[c]['iae_t_h_s']}")
    best_pid = min(PIDS, key=lambda c: res[c]["iae_t_h_s"])
    return {
        "target": f"{scenario}: the distance-based predictor settles after every set-point "
        "step, is stable, and has a lower IAE than the time-based predictor and than each "
        "fair PID (rows 1 and 2)",
        "measured": {
            c: {
                "settling_s": res[c]["settling_s"],
                "iae_t_h_s": res[c]["iae_t_h_s"],
                "stable": res[c]["stable"],
                "tail_ptp_t_h": res[c]["tail_ptp_t_h"],
                "delivered": res[c]["delivered"],
            }
            for c in CONTROLLERS
        },
        "best_pid_by_iae": best_pid,
        **{
            f"iae_ratio_to_{c}": round(d["iae_t_h_s"] / res[c]["iae_t_h_s"], 3)
            for c in CONTROLLERS[1:]
        },
        "time_sp_unstable_where_distance_stable": bool(
            d["stable"] and not res["time_sp"]["stable"]
        ),
        "verdict": "fail" if failed else "pass",
        "reason": "; ".join(failed) if failed else "",
    }


def main() -> None:
    """Run the benchmark and write the JSON and the figure."""
    t_wall = time.perf_counter()
    cfg = load_sim_config(Path("config/reclaimer.yaml"))
    specs = controllers(cfg)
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
    for name in CONTROLLERS[1:]:  # the speed-lost panel shows them from the steps run
        traces[("speed_lost", name)] = traces[("steps", name)]
    floor = TRUE_DELAY_FACTOR * cfg.plant.delay_s
    targets = [comparison_target(scenario, results[scenario]) for scenario in ("steps", "drift")]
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
        "controllers": {
            name: {
                "description": spec.description,
                **spec.info,
                **(
                    {"eq18_shipped_uncertainty": _robust_info(spec.robust)}
                    if spec.robust is not None
                    else {}
                ),
            }
            for name, spec in specs.items()
        },
        "pid_note": "pid and pid_eq18 are bench/control.py's rows 1 and 2 (build_pid_specs: "
        "the same tuner, the nominal model with the measurement lag, the nominal delay at "
        "45 deg, gain-scheduled on the measured angle with k(theta)); they do not use the "
        "belt speed, so the delay they meet here (6.55-10.9 s true) is outside the "
        "+-design_delay_mismatch_s that pid_eq18's Eq 18 bound covers",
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
