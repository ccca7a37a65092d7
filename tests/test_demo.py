"""The demo in simulated time: a reversal, the density change, tracking and a summary table."""

from __future__ import annotations

import io

import pytest

from gateway.daemon import TickReport
from gateway.demo import Tracker, demo_config, print_summary, run_fast, summary_rows
from gateway.safety import State
from gateway.sim.composed import load_sim_config


def test_fast_demo_reclaims_reverses_and_summarises() -> None:
    duration = 150.0
    cfg = demo_config(load_sim_config(), duration)
    out = io.StringIO()
    result = run_fast(cfg, duration, out)
    assert result.reversals >= 1
    assert result.gateway.counters.trips == 0
    rows = dict(summary_rows(result))
    assert rows["trips"] == "0"
    assert float(rows["time in AUTO"].split()[0]) > 0.9 * (duration - 5.0)
    # between reversals the sinter plant gets the set-point within a few percent on average;
    # the reversal gap (the boom stops for the travel advance) shows in the overall figure
    steady, overall = result.tracker.steady, result.tracker.all
    assert steady.n > 0 and overall.n > steady.n
    assert steady.abs_sum / steady.n < 0.08 * 2000.0  # incl. set-point steps and density
    assert overall.abs_sum / overall.n > steady.abs_sum / steady.n
    # each set-point change (the start-up ramp, the two steps) has its row; holding the
    # set-point leaves out the changes as well as the reversal
    assert [round(c.to_t_h) for c in result.tracker.changes] == [1800, 2300, 1900]
    assert sum(k.startswith("set-point ") for k in rows) == 3
    assert 0 < result.tracker.holding.n < steady.n
    status_lines = [line for line in out.getvalue().splitlines() if line.startswith("[")]
    assert len(status_lines) >= duration / 5.0 - 1
    table = io.StringIO()
    print_summary(result, table)
    assert (
        "simulated clock" in table.getvalue() and "tracking between reversals" in table.getvalue()
    )


def test_realtime_demo_runs_threads_and_reports_timing() -> None:
    """A few seconds in real time: plant thread, receive thread and the loop together."""
    from gateway.demo import run_realtime

    duration = 6.0
    cfg = demo_config(load_sim_config(), 240.0, realtime=True)
    out = io.StringIO()
    result = run_realtime(cfg, duration, out)
    assert result.gateway.counters.trips == 0
    assert result.tracker.states.get("AUTO", 0) > 0  # AUTO requested at 3 s
    assert result.frames_from_plant > 100 * duration  # encoder alone is 100 Hz
    rows = dict(summary_rows(result))
    assert "loop lateness p50 / p99 / max" in rows
    assert result.gateway.loop.stats.ticks >= 0.9 * duration * cfg.loop.rate_hz


def _tick(t: float, sp: float, q: float, phase: str = "SLEW") -> TickReport:
    return TickReport(
        time_s=t,
        tick=round(t * 50),
        state=State.AUTO,
        trip_code=0,
        setpoint_t_h=sp,
        measured_t_h=q,
        predicted_t_h=q,
        predicted_delayed_t_h=q,
        command_ma=1.0,
        enable=True,
        angle_deg=0.0,
        speed_deg_s=0.1,
        lateness_ns=0,
        compute_ns=0,
        alarms=0,
        phase=phase,
    )


def test_tracker_times_each_setpoint_change_and_the_hold() -> None:
    """A step 1800 -> 2300 t/h at 10 s that the rate reaches 4 s later and leaves the 2 %
    band once more just before 25 s: settled in 15 s. A second change whose window a reversal
    closes before it settles says so. The holding figure leaves out each change and reversal
    for one delay (5 s) and counts the excursion."""
    tr = Tracker(delay_s=5.0, settle_s=0.0, disturbances=((70.0, "density step"),))
    for k in range(int(100 / 0.02)):
        t = k * 0.02
        sp = 1800.0 if t < 10.0 else (2300.0 if t < 40.0 else 1900.0)
        q = sp if t >= 14.0 or t < 10.0 else 1800.0
        if 24.9 <= t < 25.0:
            q = 2300.0 * 1.03  # one excursion out of the band
        if 40.0 <= t < 50.0:
            q = 2300.0  # the rate has not followed the step down yet
        phase = "DECEL" if 44.0 <= t < 46.0 else "SLEW"
        tr.add(_tick(t, sp, q, phase))
    first, second = tr.changes[0], tr.changes[1]
    assert (first.from_t_h, first.to_t_h) == (1800.0, 2300.0)
    assert first.settling_s() == pytest.approx(25.0 - 0.02 - 10.0, abs=0.03)
    assert "settled to +-2 % in 15.0 s" in first.row()[1]
    assert second.settling_s() is None and second.closed_by == "a slew reversal"
    assert "not settled to +-2 % when a slew reversal reached the scale" in second.row()[1]
    assert len(tr.changes) == 2
    # Holding: 0-10 s, after 15 s to 40 s, after 51 s (the reversal ends at 46 s); in it,
    # the five ticks of the excursion, 69 t/h each.
    assert tr.holding.n == 500 + 1249 + 2450
    assert tr.holding.sq_sum == pytest.approx(5 * 69.0**2)
    assert tr.steady.n > tr.holding.n
