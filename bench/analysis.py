"""Analysis benchmark -> logs/bench/analysis.json.

1. **Likelihood** (Eq 26) at N = 2000, m = 30, p = 5: the naive evaluation (H and Sigma
   formed explicitly, O(N^3)) against the efficient one (Woodbury + determinant lemma after an
   O(N m^2) precomputation), same data, same parameters, in one run; the ratio and their
   relative difference.
2. **Full ML fit** at N = 9000, m = 30 (Laguerre filtering, precomputation, differential
   evolution + polish): target <= 1 s. Baseline in the same run: the same optimiser calling
   the efficient likelihood one candidate at a time (not batched).
3. **End-to-end analyze** of a one-hour recording at the shipped rates (encoder 100 Hz,
   load cell 20 Hz, control ticks 50 Hz, and no CAN-frame topic), target <= 30 s, with the
   time per stage. The recording is made by the simulated plant and sensors
   (:class:`gateway.sim.plant.SimulatedReclaimer`) driven open loop in MANUAL with a PRBS on a
   slow slew, written by the gateway's recorder; the co-simulation with the full gateway
   runs at about 2.5x real time on this machine, so it is not used for an hour of data. The
   file is cached in logs/bench/ (generation time reported when it is made). Baseline for the
   read stage: the per-message reader (:class:`gateway.recording.reader.RecordingReader`).

Run: ``python -m bench.analysis [--quick]`` (--quick: a 10-minute recording).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal

from gateway.analysis import embedding, laguerre

OUT = Path("logs/bench/analysis.json")
CACHE = Path("logs/bench")
B28, A28 = [0.0, 0.1429], [1.0, -0.2592, 0.2166]
B32 = [0.0, -0.0334, -0.1726, 0.2284, -0.0224]
A32 = [1.0, -0.6567, 0.4550, -0.1212, 0.0293]
XI, P, M = 0.13, 5, 30


def synthetic(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = rng.standard_normal(n)
    y = (
        scipy.signal.lfilter(B28, A28, u)
        + scipy.signal.lfilter(B32, A32, u)
        + 0.1 * rng.standard_normal(n)
    )
    return u, y


def bench_likelihood(n: int = 2000) -> dict[str, Any]:
    u, y = synthetic(n + M, 1)
    phi = laguerre.filter_input(u, XI, P)[M:]
    psi = embedding.lagged(u, M)[M:]
    yy = y[M:]
    params = (0.41, 0.79, 0.12)
    t0 = time.perf_counter()
    naive = embedding.naive_loglik(phi, psi, yy, *params)
    t_naive = time.perf_counter() - t0
    t0 = time.perf_counter()
    data = embedding.prepare(phi, psi, yy)
    t_pre = time.perf_counter() - t0
    reps = 2000
    t0 = time.perf_counter()
    for _ in range(reps):
        eff = embedding.loglik(data, *params)
    t_eff = (time.perf_counter() - t0) / reps
    return {
        "N": n,
        "m": M,
        "p": P,
        "naive_s": t_naive,
        "efficient_per_evaluation_s": t_eff,
        "efficient_precompute_s": t_pre,
        "ratio_naive_over_efficient": t_naive / t_eff,
        "ratio_naive_over_efficient_including_precompute": t_naive / (t_eff + t_pre),
        "relative_difference": abs(naive - eff) / abs(naive),
    }


def bench_fit(n: int = 9000) -> dict[str, Any]:
    u, y = synthetic(n, 2)
    t0 = time.perf_counter()
    data = embedding.build([u], [y], xi=XI, p=P, m=M)
    fit = embedding.fit(data, xi=XI, basis="undelayed", rate_hz=15.0, u_rms=1.0)
    t_fit = time.perf_counter() - t0

    # Baseline: the same search, one candidate per call.
    import scipy.optimize

    t0 = time.perf_counter()
    v = data.rr / data.n
    ls = np.log10(np.sqrt(v))
    lm = np.log10(v)
    bounds = [(lm - 8.0, lm + 2.0), (0.01, 0.999), (ls - 4.0, ls + np.log10(1.5))]

    def neg(x: np.ndarray) -> float:
        return -embedding.loglik(data, 10.0 ** x[0], x[1], 10.0 ** x[2])

    de = scipy.optimize.differential_evolution(
        neg, bounds, seed=0, maxiter=40, popsize=8, tol=1e-10, polish=True, init="sobol"
    )
    t_base = time.perf_counter() - t0
    target = 1.0
    return {
        "N": n,
        "m": M,
        "fit_s": t_fit,
        "target_s": target,
        "passed": t_fit <= target,
        "evaluations": fit.evaluations,
        "M": fit.m_var,
        "zeta": fit.zeta,
        "sigma_v": fit.sigma_v,
        "baseline_unbatched_s": t_base,
        "baseline_loglik": -float(de.fun),
        "loglik": fit.loglik,
        "ratio_baseline_over_fit": t_base / t_fit,
    }


def make_recording(duration_s: float, path: Path) -> float:
    """Write the simulated recording (see the module doc); returns the wall time, s."""
    from drivers.encoder import EncoderReading
    from drivers.loadcell import LoadCellReading
    from gateway.experiment import EXPERIMENT_SCHEMA, EXPERIMENT_TOPIC, Excitation
    from gateway.recording.recorder import open_recorder
    from gateway.sim.composed import load_sim_config, parse_sim_config
    from gateway.sim.plant import SimulatedReclaimer

    t_start = time.perf_counter()
    base = load_sim_config()
    tmp = Path(tempfile.mkdtemp(prefix="bench-analysis-"))
    data = base.model_dump(mode="json")
    data["recording"]["directory"] = str(tmp)
    data["recording"]["rotate_duration_s"] = 2 * duration_s + 60
    data["recording"]["rotate_size_mb"] = 4096.0
    cfg = parse_sim_config(data, base_dir=base.base_dir)
    rec = open_recorder(cfg, start=False)
    rec.register(EXPERIMENT_TOPIC, EXPERIMENT_SCHEMA)
    rec.start()
    plant = SimulatedReclaimer(cfg.sim)
    exc = Excitation("prbs", 1.5, clock_s=0.2)
    seq = list(exc.sequence())
    t0 = plant.t_s + 1.0
    plant.advance_to(t0)
    tick_s = 1.0 / cfg.loop.rate_hz
    n_ticks = round(duration_s / tick_s)
    lc_period = 1.0 / cfg.sim.devices.loadcell_rate_hz
    next_lc = t0
    enc_per_tick = round(cfg.sim.devices.encoder_rate_hz * tick_s)
    s = cfg.safety
    direction, base_ma = 1.0, 2.0
    mark = {"segment": "prbs-1", "signal": "prbs", "excitation_ma": 0.0, "reason": ""}
    try:
        rec.record(EXPERIMENT_TOPIC, {**mark, "time_s": t0, "active": True}, round(t0 * 1e9))
        for k in range(n_ticks):
            now = t0 + k * tick_s
            theta = plant.state.theta_deg
            if direction > 0 and theta > s.soft_limit_max_deg - 6.0:
                direction = -1.0
            elif direction < 0 and theta < s.soft_limit_min_deg + 6.0:
                direction = 1.0
            cur = direction * base_ma + exc.value(k * tick_s, seq)
            plant.command_valve(True, False, cur)
            rec.record(
                "/gateway/control",
                {
                    "time_s": now,
                    "tick": k,
                    "state": "MANUAL",
                    "trip_code": 0,
                    "setpoint_t_h": 0.0,
                    "measured_t_h": 0.0,
                    "predicted_t_h": 0.0,
                    "predicted_delayed_t_h": 0.0,
                    "command_ma": cur,
                    "enable": True,
                    "angle_deg": theta,
                    "speed_deg_s": plant.state.omega_deg_s,
                    "lateness_ns": 0,
                    "compute_ns": 0,
                    "alarms": 0,
                    "phase": "SLEW",
                },
                round(now * 1e9),
            )
            for j in range(enc_per_tick):
                plant.advance_to(now + (j + 1) * tick_s / enc_per_tick)
                e = plant.read_encoder()
                if e is not None:
                    rec.record(
                        "/devices/encoder",
                        EncoderReading(e.timestamp_s, e.angle_deg, e.speed_deg_s),
                        round(plant.t_s * 1e9),
                    )
            if plant.t_s >= next_lc - 1e-9:
                next_lc += lc_period
                lc = plant.read_loadcell()
                if lc is not None:
                    rec.record(
                        "/devices/loadcell",
                        LoadCellReading(lc.timestamp_s, lc.mass_flow_t_h, lc.belt_load_kg_m),
                        round(plant.t_s * 1e9),
                    )
        end = t0 + n_ticks * tick_s
        rec.record(EXPERIMENT_TOPIC, {**mark, "time_s": end, "active": False}, round(end * 1e9))
    finally:
        rec.close()
    (made,) = sorted(tmp.glob("*.mcap"))
    path.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(made), path)
    shutil.rmtree(tmp, ignore_errors=True)
    return time.perf_counter() - t_start


def bench_end_to_end(duration_s: float) -> dict[str, Any]:
    from gateway.analysis.run import run
    from gateway.recording.reader import RecordingReader
    from gateway.sim.composed import load_sim_config

    path = CACHE / f"analysis-sim-{round(duration_s)}s.mcap"
    generated_s = None
    if not path.exists():
        generated_s = make_recording(duration_s, path)
    out = Path(tempfile.mkdtemp(prefix="bench-analysis-out-"))
    try:
        t0 = time.perf_counter()
        outcome = run([path], load_sim_config(), out, report=True, stream=sys.stderr)
        total = time.perf_counter() - t0
        row = outcome.rows[0]
        t0 = time.perf_counter()
        n = 0
        for _ in RecordingReader(path, strict=False).decoded(
            ["/gateway/control", "/devices/encoder", "/devices/loadcell"]
        ):
            n += 1
        t_base_read = time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    target = 30.0 if duration_s >= 3600 else None
    stages = outcome.stage_times_s
    return {
        "recording_s": duration_s,
        "file_mb": path.stat().st_size / 1e6,
        "generated_wall_s": generated_s,
        "status": row["status"],
        "reason": row.get("reason"),
        "total_s": total,
        "target_s": target,
        "passed": (total <= target) if target is not None else None,
        "stage_times_s": stages,
        "read_baseline_per_message_reader_s": t_base_read,
        "read_ratio_baseline_over_columnar": t_base_read / max(stages.get("read", 1e-9), 1e-9),
        "messages": n,
        "delay_s": row.get("delay", {}).get("delay_s"),
        "lag_s": row.get("delay", {}).get("lag_s"),
        "arx": {k: row.get("arx", {}).get(k) for k in ("a1", "a0", "b0")},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 10-minute recording")
    args = ap.parse_args(argv)
    result: dict[str, Any] = {
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
    }
    result["likelihood"] = bench_likelihood()
    print(json.dumps(result["likelihood"]), file=sys.stderr)
    result["ml_fit"] = bench_fit()
    print(json.dumps(result["ml_fit"]), file=sys.stderr)
    result["end_to_end"] = bench_end_to_end(600.0 if args.quick else 3600.0)
    print(json.dumps(result["end_to_end"]), file=sys.stderr)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=1))
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
