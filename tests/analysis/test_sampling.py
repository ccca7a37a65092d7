"""Sampling that does not move the answer (issue 17, finding 1).

- A 15 Hz CSV that *is* Eq 28 with its time stamps rounded to 1 ms is used row for row: the
  analysis gives the plain least-squares coefficients of its rows and ends ``ok``.
- A continuous plant recorded like the gateway records (a jittered 50 Hz command, a 100 Hz
  encoder): shifting the 15 Hz grid by 0..1 sample moves no coefficient by more than one
  reported standard error (the old ``searchsorted`` hold moved them by many).
- The applied current and the valve's enable state (``/devices/valve``) are used where recorded.
"""

from __future__ import annotations

import json
from pathlib import Path

import control
import numpy as np
import pytest
import scipy.signal

from gateway.analysis import arx, inputs, intersample
from gateway.analysis.boom import identify_boom
from gateway.analysis.pipeline import AnalysisOptions, analyze_file
from gateway.cli.main import main
from gateway.sim.composed import load_sim_config

EQ28 = np.array([-0.2592, 0.2166, 0.1429])
RATE = 15.0
H = 1.0 / RATE
HEADER = "time_s,current_ma,speed_deg_s,angle_deg,rate_tph"


def eq28_rows(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq 28 as an ARX(2,1) at 15 Hz: equation-error noise 0.05 deg/s, input a multisine plus
    0.3 mA white noise. Returns (time_s, current_ma, speed_deg_s)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * H
    u = 2.0 + 0.3 * rng.standard_normal(n)
    for f in (0.05, 0.2, 0.6):
        u += 0.5 * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    a = [1.0, EQ28[0], EQ28[1]]
    w = scipy.signal.lfilter([0.0, EQ28[2]], a, u)
    w += scipy.signal.lfilter([1.0], a, 0.05 * rng.standard_normal(n))
    return t, u, w


def write_rows(path: Path, t: np.ndarray, u: np.ndarray, w: np.ndarray) -> Path:
    rng = np.random.default_rng(1)
    angle = np.cumsum(w) * H
    delayed = np.concatenate([np.zeros(117), w[:-117]])
    rate = 60.0 * np.abs(delayed) + 5.0 * rng.standard_normal(t.size)
    lines = [HEADER] + [
        f"{a:.3f},{b:.5f},{c:.6f},{d:.5f},{e:.2f}"
        for a, b, c, d, e in zip(t, u, w, angle, rate, strict=True)
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_rounded_timestamps_give_the_rows_least_squares(tmp_path: Path) -> None:
    t, u, w = eq28_rows(9000, 0)
    f = write_rows(tmp_path / "eq28.csv", t, u, w)
    rec = inputs.read_csv(f)
    assert np.max(np.abs(np.diff(rec.current_ma.time_s) - H)) > 1e-4  # really rounded
    grid = inputs.uniform(rec, RATE)
    assert grid.on_rows and grid.input_source == "rows" and len(grid) == t.size
    # the rows as written (5 decimals), plain LS on them
    u5, w6 = np.round(u, 5), np.round(w, 6)
    plain = arx.arx_ls(w6, u5, np.ones(t.size, dtype=bool), RATE)
    assert np.all(np.abs(plain.theta - EQ28) < 3 * plain.std_errors)
    code = main(["analyze", str(f), "--out", str(tmp_path / "o"), "--no-retune", "--no-report"])
    row = json.loads((tmp_path / "o" / "result.json").read_text())["files"][0]
    assert code == 0 and row["status"] == "ok", row.get("reason")
    a = row["arx"]
    assert a["input"]["input_source"] == "rows"
    ls = a["ls_all_data"]
    for j, k in enumerate(arx.PARAMS):
        assert abs(ls[k] - plain.theta[j]) <= 2 * plain.std_errors[j]
        # the chosen model too, and it is the truth within its stated uncertainty
        assert abs(a[k] - plain.theta[j]) <= 2 * plain.std_errors[j] + 2 * a[f"{k}_std"]
        assert abs(a[k] - EQ28[j]) <= 3 * a[f"{k}_std"]
    assert a["continuous"]["available"]
    # white equation error: the residual tests pass over lags past the delay and the period
    r = a["residual_tests"]
    assert r["passed"] and r["max_lag_s"] >= 1.25 * 20.0  # the 0.05 Hz multisine's period


def continuous_recording(
    duration_s: float, seed: int, *, lag_s: float = 0.0, on_sim_grid: bool = False
) -> inputs.Recording:
    """The shipped boom model as a continuous plant (2.274 s + 75.41)/(s^2 + 22.95 s + 505.2),
    behind a first-order valve lag ``lag_s`` (s, 0 = none), driven by a 50 Hz command with 2 ms
    jitter (a 0.2 s PRBS of +-1.5 mA plus 0.3 mA white noise; its recorded times rounded to the
    1 ms simulation grid when ``on_sim_grid``, else the plant sees them rounded up) and, without
    a lag, an unmeasured 0.3 mA valve disturbance, simulated at 1 kHz; the encoder reports the
    speed at 100 Hz with 0.005 deg/s noise."""
    rng = np.random.default_rng(seed)
    fs, n50 = 1000, round(duration_s * 50)
    t50 = np.sort(np.arange(n50) / 50 + 0.002 * rng.standard_normal(n50))
    t50 -= t50[0]
    if on_sim_grid:
        t50 = np.round(t50 * fs) / fs
    prbs = np.repeat(rng.choice([-1.5, 1.5], n50 // 10 + 1), 10)[:n50]
    u50 = 2.0 + prbs + 0.3 * rng.standard_normal(n50)
    tf = np.arange(round(duration_s * fs)) / fs
    uf = u50[np.clip(np.searchsorted(t50, tf, side="right") - 1, 0, n50 - 1)]
    dist = np.repeat(0.3 * rng.standard_normal(n50), fs // 50)[: tf.size]
    plant = control.tf([2.274, 75.41], [1.0, 22.95, 505.2])
    if lag_s > 0:
        plant = plant * control.tf([1.0], [lag_s, 1.0])
        dist = np.zeros(tf.size)
    g = control.c2d(plant, 1.0 / fs, "zoh")
    den = np.squeeze(g.den[0][0])
    num = np.squeeze(g.num[0][0])
    num = np.concatenate([np.zeros(den.size - num.size), num])  # strictly proper: u(k-1)
    yf = scipy.signal.lfilter(num, den, uf + dist)
    t100, y100 = tf[::10], yf[::10] + 0.005 * rng.standard_normal(tf[::10].size)
    ch = inputs.Channel
    return inputs.Recording(
        "continuous plant",
        ch(t50, u50),
        ch(t100, y100),
        ch(t100, np.cumsum(y100) / 100.0),
        ch(t100, np.zeros(t100.size)),
    )


def test_grid_shift_moves_no_coefficient_by_more_than_a_standard_error() -> None:
    rec = continuous_recording(300.0, 1)
    cfg = load_sim_config()
    thetas, ses = [], []
    for off in np.arange(6) * H / 6:
        est, data = identify_boom(rec, cfg, RATE, float(off))
        assert data.sampling == "intersample" and data.converged
        thetas.append(est.theta)
        ses.append(est.std_errors)
    th, se = np.asarray(thetas), np.asarray(ses)
    spread = (th.max(axis=0) - th.min(axis=0)) / se.mean(axis=0)
    assert np.all(spread <= 1.0), spread
    # The old sampling (the current held from the last sample at or before each grid
    # point, the speed interpolated) on the same data moves them by many.
    old = []
    for off in np.arange(6) * H / 6:
        t = off + np.arange(round(299.0 * RATE)) * H
        idx = np.searchsorted(rec.current_ma.time_s, t, side="right") - 1
        u = rec.current_ma.value[idx]
        y = np.interp(t, rec.speed_deg_s.time_s, rec.speed_deg_s.value)
        old.append(arx.arx_ls(y, u, np.ones(t.size, dtype=bool), RATE).theta)
    old_spread = (np.ptp(np.asarray(old), axis=0)) / se.mean(axis=0)
    assert np.all(old_spread > 5.0), old_spread


def test_intersample_input_is_exact_for_the_model() -> None:
    """With the speed's interval means taken from a fine simulation, the effective input of
    the true model makes Eq 7 exact, at any grid offset (a 1 kHz encoder, no noise)."""
    rng = np.random.default_rng(3)
    g = control.tf([2.274, 75.41], [1.0, 22.95, 505.2])
    truth = control.c2d(g, H, "zoh")
    den = np.squeeze(truth.den[0][0])
    theta = np.array([den[1], den[2], float(np.squeeze(truth.num[0][0])[0])])
    fs, n50 = 1000, 50 * 120
    u50 = 2.0 + np.repeat(rng.choice([-1.5, 1.5], n50 // 10 + 1), 10)[:n50]
    u50 += 0.3 * rng.standard_normal(n50)
    uf = np.repeat(u50, fs // 50)
    gf = control.c2d(g, 1.0 / fs, "zoh")
    d = np.squeeze(gf.den[0][0])
    num = np.concatenate([[0.0], np.squeeze(gf.num[0][0])])
    yf = scipy.signal.lfilter(num, d, uf)
    tf = np.arange(uf.size) / fs
    ch = inputs.Channel
    rec = inputs.Recording(
        "fine", ch(np.arange(n50) / 50, u50), ch(tf, yf), ch(tf, yf), ch(tf, 0 * yf)
    )
    for off in (0.0, 0.021, 0.05):
        grid = inputs.uniform(rec, RATE, offset_s=off)
        assert grid.input_channel is not None and grid.speed_mean_deg_s is not None
        ue = intersample.effective_input(grid.input_channel, grid.time_s, H, theta, held=True)
        ok = grid.usable.copy()
        ok[:3] = False
        est = arx.arx_ls(grid.speed_mean_deg_s, ue, ok, RATE)
        assert np.allclose(est.theta, theta, atol=2e-4), est.theta


def test_interval_means_are_exact_and_move_continuously() -> None:
    ch = inputs.Channel(np.array([0.0, 0.1, 0.25, 0.4]), np.array([1.0, 3.0, -2.0, 5.0]))
    mean = inputs.interval_means(ch, np.array([0.05, 0.2]), 0.1, held=True)
    assert mean == pytest.approx([0.5 * 1.0 + 0.5 * 3.0, 0.5 * 3.0 + 0.5 * -2.0])
    lin = inputs.interval_means(ch, np.array([0.0]), 0.1, held=False)
    assert lin == pytest.approx([2.0])  # the mean of a ramp from 1 to 3
    # a grid point that moves across a sample moves the mean continuously
    eps = 1e-6
    a = inputs.interval_means(ch, np.array([0.1 - eps, 0.1 + eps]), 0.1, held=True)
    assert abs(a[1] - a[0]) < 1e-3


def _recording_with_valve(enabled: np.ndarray, applied_offset: float) -> inputs.Recording:
    rng = np.random.default_rng(5)
    n = 3000
    t = np.arange(n) / 50.0
    cmd = 2.0 + np.repeat(rng.choice([-1.5, 1.5], n // 10 + 1), 10)[:n]
    applied = cmd * enabled + applied_offset
    w = scipy.signal.lfilter([0.0, 0.1], [1.0, -0.5, 0.1], applied)
    ch = inputs.Channel
    return inputs.Recording(
        "valve",
        ch(t, cmd),
        ch(t, w),
        ch(t, np.cumsum(w) / 50),
        ch(t, 0 * w),
        applied_current_ma=ch(t + 0.004, applied),
        valve_enabled=ch(t + 0.004, enabled.astype(float)),
    )


def test_applied_current_and_a_disabled_valve() -> None:
    enabled = np.ones(3000)
    enabled[1000:1100] = 0.0  # the amplifier cut its output for 2 s
    rec = _recording_with_valve(enabled, 0.25)
    grid = inputs.uniform(rec, RATE)
    assert grid.input_source == "applied"
    inside = (grid.time_s > 20.2) & (grid.time_s < 21.8)
    assert not grid.usable[inside].any()
    assert grid.valve_disabled_samples >= int(inside.sum())
    assert grid.usable[(grid.time_s > 25) & (grid.time_s < 55)].all()
    # the applied current differs from the command by its offset; the command stays available
    ok = grid.usable & (grid.time_s > 1)
    assert grid.commanded_ma is not None
    assert np.median(grid.current_ma[ok] - grid.commanded_ma[ok]) == pytest.approx(0.25, abs=0.01)
    cmd = inputs.uniform(rec, RATE, input_current="commanded")
    assert cmd.input_source == "commanded"
    assert np.allclose(cmd.current_ma, grid.commanded_ma)


def test_the_row_says_which_input_was_used(tmp_path: Path) -> None:
    enabled = np.ones(3000)
    rec = _recording_with_valve(enabled, 0.0)
    t, u, w = rec.current_ma.time_s, rec.current_ma.value, rec.speed_deg_s.value
    f = write_rows(tmp_path / "fifty.csv", t, u, w)  # 50 Hz rows: not on the 15 Hz grid
    row = analyze_file(f, load_sim_config(), AnalysisOptions(retune=False))
    assert row["arx"]["input"]["input_source"] == "commanded"
    assert row["arx"]["input"]["sampling"] == "intersample"


def test_read_mcap_gives_the_valve_channels(tmp_path: Path) -> None:
    """A recording with ``/devices/valve`` fills the applied current and the enable state;
    the analysis uses them and leaves out the samples with the valve disabled."""
    import math

    from drivers.encoder import EncoderReading
    from drivers.loadcell import LoadCellReading
    from drivers.valve import ValveStatus
    from gateway.recording.recorder import open_recorder
    from gateway.sim.composed import parse_sim_config

    base = load_sim_config()
    data = base.model_dump(mode="json")
    data["recording"]["directory"] = str(tmp_path)
    cfg = parse_sim_config(data, base_dir=base.base_dir)
    rec = open_recorder(cfg)
    rng = np.random.default_rng(11)
    n = 50 * 40
    cmd = 2.0 + np.repeat(rng.choice([-1.5, 1.5], n // 10 + 1), 10)[:n]
    enabled = np.ones(n, dtype=bool)
    enabled[1000:1050] = False
    applied = np.where(enabled, cmd - 0.1, 0.0)
    w = scipy.signal.lfilter([0.0, 0.05], [1.0, -0.7, 0.1], applied)
    try:
        for k in range(n):
            t = 1.0 + k / 50.0
            ns = round(t * 1e9)
            control_tick = {
                "time_s": t,
                "tick": k,
                "state": "MANUAL",
                "trip_code": 0,
                "setpoint_t_h": 0.0,
                "measured_t_h": 0.0,
                "predicted_t_h": 0.0,
                "predicted_delayed_t_h": 0.0,
                "command_ma": float(cmd[k]),
                "enable": True,
                "angle_deg": 0.0,
                "speed_deg_s": 0.0,
                "lateness_ns": 0,
                "compute_ns": 0,
                "alarms": 0,
                "phase": "SLEW",
            }
            rec.record("/gateway/control", control_tick, ns)
            rec.record("/devices/encoder", EncoderReading(t, float(w[k]), float(w[k])), ns + 1000)
            rec.record(
                "/devices/loadcell",
                LoadCellReading(t, 100.0, 10.0, False, False, False, math.nan, False),
                ns + 2000,
            )
            rec.record(
                "/devices/valve",
                ValveStatus(t, True, bool(enabled[k]), False, float(applied[k])),
                ns + 3000,
            )
    finally:
        rec.close()
    (path,) = sorted(tmp_path.glob("*.mcap"))
    r = inputs.read_mcap(path)
    assert r.applied_current_ma is not None and r.valve_enabled is not None
    assert len(r.applied_current_ma) == n
    assert r.applied_current_ma.value == pytest.approx(applied)
    assert r.valve_enabled.value.sum() == int(enabled.sum())
    grid = inputs.uniform(r, RATE)
    assert grid.input_source == "applied" and grid.valve_disabled_samples > 0
    off = (grid.time_s > 20.0 + 0.1) & (grid.time_s < 21.0 - 0.1)
    assert off.any() and not grid.usable[off].any()
