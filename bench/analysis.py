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

4. **Coverage** over Monte-Carlo data sets with known truth (:mod:`bench._known_truth`: the
   boom an ARX(2,1), the load cell the nominal output map delayed and lagged; delay, lags,
   density, noise colour, excitation and time-stamp rounding drawn per set): how often the
   stated 95 % intervals of a1, a0, b0 and the delay interval hold the truth (target >= 90 %
   each), and how often the delay is within 0.1 s, the lag sum within 10 % and the DC gain
   within 3 % (the issue's accuracy bounds). Baseline in the same run: the plain
   least-squares intervals on the same resampled rows (white-residual standard errors).
5. **Grid-shift sensitivity** on the simulated recording of 3.: the ARX coefficients
   identified on grids shifted by 0..1 sample, their spread (max - min) in units of the
   reported standard error (target <= 1), for the native-rate fit ``analyze`` chooses on such
   a file (:mod:`gateway.analysis.native`, its fine grid shifted by the same offsets) and,
   beside it, for least squares on the 15 Hz grid with the intersample input. Baseline in
   the same run: the resampling of the previous release (current held at the grid times,
   speed interpolated), least squares.

Run: ``python -m bench.analysis [--quick]`` (--quick: a 10-minute recording, 12 data sets).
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


def draw_truth(i: int) -> Any:
    """The i-th Monte-Carlo plant: delay +-20 %, lags x0.7..1.4, density and drive gain
    x0.85..1.15 / x0.75..1.25, and one of three noise classes (white equation error; plus
    coloured AR(1) output noise; rounded time stamps with a multisine)."""
    from bench._known_truth import EQ28, Truth

    rng = np.random.default_rng(1000 + i)
    kind = i % 3
    return Truth(
        b0=EQ28[2] * float(rng.uniform(0.75, 1.25)),
        delay_s=7.8 * float(rng.uniform(0.8, 1.2)),
        lag1_s=0.5 * float(rng.uniform(0.7, 1.4)),
        lag2_s=0.2 * float(rng.uniform(0.7, 1.4)),
        density_ratio=float(rng.uniform(0.85, 1.15)),
        duration_s=float(rng.choice([600.0, 900.0])),
        signal="multisine" if kind == 2 else "prbs",
        equation_noise_deg_s=0.02,
        output_noise_deg_s=0.03 if kind == 1 else 0.0,
        output_noise_ar=0.8 if kind == 1 else 0.0,
        round_s=0.001 if kind == 2 else 0.0,
        seed=i,
    )


def _coverage_one(i: int) -> dict[str, Any]:
    from bench._known_truth import make, write_csv
    from gateway.analysis import arx as arxmod
    from gateway.analysis.pipeline import AnalysisOptions, analyze_file
    from gateway.control.model import NominalModel
    from gateway.sim.composed import load_sim_config

    cfg = load_sim_config()
    tr = draw_truth(i)
    tmp = Path(tempfile.mkdtemp(prefix="bench-coverage-"))
    try:
        path = write_csv(make(tr, NominalModel.from_config(cfg)), tmp / f"set{i}.csv")
        t0 = time.perf_counter()
        row = analyze_file(path, cfg, AnalysisOptions(retune=False))
        wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out: dict[str, Any] = {"set": i, "truth": tr.as_dict(), "status": row["status"], "wall_s": wall}
    if row["status"] != "ok":
        out["reason"] = row.get("reason")
        return out
    a, d = row["arx"], row.get("delay", {})
    truth = {"a1": tr.a1, "a0": tr.a0, "b0": tr.b0}
    out["chosen"] = a.get("chosen")
    out["covered"] = {
        k: bool(abs(float(a[k]) - v) <= 1.96 * float(a[f"{k}_std"])) for k, v in truth.items()
    }
    out["z"] = {k: (float(a[k]) - v) / float(a[f"{k}_std"]) for k, v in truth.items()}
    if "delay_interval_s" in d:
        lo, hi = (float(v) for v in d["delay_interval_s"])
        out["covered"]["delay"] = bool(lo <= tr.delay_s <= hi)
        out["delay_interval_width_s"] = hi - lo
        out["delay_error_s"] = float(d["delay_s"]) - tr.delay_s
        out["lag_rel_error"] = float(d["lag_s"]) / tr.lag_s - 1.0
    dc = float(a["b0"]) / (1.0 + float(a["a1"]) + float(a["a0"]))
    out["dc_gain_rel_error"] = dc / tr.dc_gain_deg_s_per_ma - 1.0
    # Baseline: plain LS with white-residual standard errors on the same resampled rows.
    arrays = row.get("_arrays", {}).get("arx", {})
    mask = row.get("_arrays", {}).get("ident_mask")
    if "y" in arrays and "u" in arrays and mask is not None:
        ls = arxmod.arx_ls(arrays["y"], arrays["u"], mask, float(a["sample_rate_hz"]))
        iid = ls.cov_iid if ls.cov_iid is not None else ls.cov
        se = np.sqrt(np.maximum(np.diag(iid), 0.0))
        out["baseline_ls_covered"] = {
            k: bool(abs(float(ls.theta[j]) - v) <= 1.96 * float(se[j]))
            for j, (k, v) in enumerate(truth.items())
        }
    return out


def bench_coverage(n_sets: int) -> dict[str, Any]:
    """Coverage of the stated 95 % intervals over ``n_sets`` data sets (see the module doc)."""
    from concurrent.futures import ProcessPoolExecutor

    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=2) as pool:
        sets = list(pool.map(_coverage_one, range(n_sets)))
    wall = time.perf_counter() - t0
    ok = [s for s in sets if s["status"] == "ok"]
    target = 0.90

    def rate(key: str, field: str = "covered") -> float | None:
        vals = [s[field][key] for s in ok if key in s.get(field, {})]
        return sum(vals) / len(vals) if vals else None

    coverage = {k: rate(k) for k in ("a1", "a0", "b0", "delay")}
    baseline = {k: rate(k, "baseline_ls_covered") for k in ("a1", "a0", "b0")}

    def within(key: str, bound: float) -> float | None:
        vals = [abs(s[key]) <= bound for s in ok if key in s]
        return sum(vals) / len(vals) if vals else None

    accuracy = {
        "delay_within_0p1_s": within("delay_error_s", 0.1),
        "lag_within_10_percent": within("lag_rel_error", 0.10),
        "dc_gain_within_3_percent": within("dc_gain_rel_error", 0.03),
    }
    failed = [k for k, v in coverage.items() if v is None or v < target]
    failed += [k for k, v in accuracy.items() if v is None or v < 1.0]
    not_ok = [s["set"] for s in sets if s["status"] != "ok"]
    return {
        "data_sets": n_sets,
        "analysed_ok": len(ok),
        "not_ok_sets": not_ok,
        "coverage_95": coverage,
        "coverage_target": target,
        "baseline_plain_ls_white_se_coverage_95": baseline,
        "accuracy_fraction": accuracy,
        "passed": not failed and not not_ok,
        "failed_parts": failed + ([f"{len(not_ok)} set(s) not analysed"] if not_ok else []),
        "wall_s": wall,
        "sets": sets,
    }


def _previous_release_rows(rec: Any, rate_hz: float, offset_s: float) -> tuple[Any, Any, Any]:
    """The baseline: the previous release's resampling (the current held at the grid times
    with ``searchsorted(side="right")``, the speed interpolated), same grid, same mask rule."""
    from gateway.analysis.pipeline import identification_mask

    h = 1.0 / rate_hz
    t0 = rec.start_s + offset_s
    n = int((rec.end_s - t0) * rate_hz + 1e-9) + 1
    t = t0 + np.arange(n) * h
    ch = rec.current_ma
    idx = np.clip(np.searchsorted(ch.time_s, t, side="right") - 1, 0, len(ch) - 1)
    u = np.asarray(ch.value[idx], dtype=float)
    y = np.interp(t, rec.speed_deg_s.time_s, rec.speed_deg_s.value)
    usable = np.ones(n, dtype=bool)
    if rec.commanding is not None:
        c = rec.commanding
        ci = np.clip(np.searchsorted(c.time_s, t, side="right") - 1, 0, len(c) - 1)
        usable &= c.value[ci] > 0.5
    return y, u, identification_mask(rec, t, usable)


def bench_grid_shift(path: Path, shifts: int = 8) -> dict[str, Any]:
    """ARX coefficients on grids shifted by ``j / shifts`` of a sample (j = 0..shifts-1): their
    spread (max - min) over the shifts in units of the largest reported standard error."""
    from gateway.analysis import arx as arxmod
    from gateway.analysis import native
    from gateway.analysis.inputs import read_any
    from gateway.analysis.pipeline import identify_boom
    from gateway.sim.composed import load_sim_config

    cfg = load_sim_config()
    rate = float(cfg.plant.arx.sample_rate_hz)
    rec = read_any(path)
    offsets = [j / shifts / rate for j in range(shifts)]
    fine = native.native_rate_hz(rec, rate)
    if fine is None:
        raise SystemExit(f"{path}: no native-rate data")
    start = np.array([cfg.plant.arx.a1, cfg.plant.arx.a0, cfg.plant.arx.b0])
    new, grid15, old = [], [], []
    t0 = time.perf_counter()
    for off in offsets:
        new.append(native.fit_native(native.native_data(rec, fine, offset_s=off), rate, start))
    wall = time.perf_counter() - t0
    for off in offsets:
        grid15.append(identify_boom(rec, cfg, rate, off)[0])
    t0 = time.perf_counter()
    for off in offsets:
        y, u, m = _previous_release_rows(rec, rate, off)
        old.append(arxmod.arx_ls(y, u, m, rate))
    wall_old = time.perf_counter() - t0

    def spread(ests: list[Any]) -> dict[str, Any]:
        th = np.array([e.theta for e in ests])
        se = np.max(np.array([e.std_errors for e in ests]), axis=0)
        rng = th.max(axis=0) - th.min(axis=0)
        return {
            "coefficients": {k: [float(v) for v in th[:, j]] for j, k in enumerate(arxmod.PARAMS)},
            "std_error_max": {k: float(se[j]) for j, k in enumerate(arxmod.PARAMS)},
            "spread_in_std_errors": {k: float(rng[j] / se[j]) for j, k in enumerate(arxmod.PARAMS)},
            "worst_spread_in_std_errors": float(np.max(rng / se)),
        }

    target = 1.0
    out_new, out_old = spread(new), spread(old)
    return {
        "recording": str(path),
        "rate_hz": rate,
        "offsets_s": offsets,
        "estimator": f"native: output error at {fine:g} Hz, its fine grid shifted too",
        "system": out_new,
        "intersample_ls_on_the_15_hz_grid": spread(grid15),
        "baseline_previous_resampling": out_old,
        "target_spread_in_std_errors": target,
        "passed": out_new["worst_spread_in_std_errors"] <= target,
        "wall_s": wall,
        "baseline_wall_s": wall_old,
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
    sim_path = CACHE / f"analysis-sim-{round(600.0 if args.quick else 3600.0)}s.mcap"
    result["grid_shift"] = bench_grid_shift(sim_path)
    print(json.dumps({k: v for k, v in result["grid_shift"].items()}), file=sys.stderr)
    result["coverage"] = bench_coverage(12 if args.quick else 50)
    print(json.dumps({k: v for k, v in result["coverage"].items() if k != "sets"}), file=sys.stderr)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=1))
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
