"""The demo in simulated time: a reversal, the density change, tracking and a summary table."""

from __future__ import annotations

import io

from gateway.demo import demo_config, print_summary, run_fast, summary_rows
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
