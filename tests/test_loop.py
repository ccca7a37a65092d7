"""gateway.loop in simulated time: absolute deadlines, overruns, skip-ahead, stats, hooks."""

from __future__ import annotations

import math
import random
import sys
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.loop import (
    LatencyHistogram,
    Loop,
    LoopStatistics,
    MonotonicClock,
    SimClock,
    Tick,
    TickCallbacks,
    TickStats,
    period_ns_from_rate,
)

PERIOD = 20_000_000  # 50 Hz, ns
MS = 1_000_000


class Recorder:
    """A TickHandler that logs its calls and advances the SimClock by a per-tick compute time."""

    def __init__(self, clock: SimClock, compute_ns: dict[int, int] | None = None) -> None:
        self.clock = clock
        self.compute_ns = compute_ns or {}
        self.calls: list[tuple[str, int]] = []
        self.ticks: list[Tick] = []

    def read(self, tick: Tick) -> None:
        self.calls.append(("read", tick.index))
        self.ticks.append(tick)

    def update(self, tick: Tick) -> None:
        self.calls.append(("update", tick.index))
        self.clock.advance(self.compute_ns.get(len(self.ticks) - 1, 0))

    def write(self, tick: Tick) -> None:
        self.calls.append(("write", tick.index))


def run_loop(
    clock: SimClock, handler: Recorder, n: int, start_ns: int = PERIOD
) -> tuple[Loop, list[TickStats]]:
    published: list[TickStats] = []
    loop = Loop(PERIOD, handler, clock=clock, on_tick=published.append)
    loop.run(max_ticks=n, start_ns=start_ns)
    return loop, published


def test_period_from_rate() -> None:
    assert period_ns_from_rate(50.0) == PERIOD
    assert period_ns_from_rate(15.0) == 66_666_667
    with pytest.raises(ValueError):
        period_ns_from_rate(0.0)


def test_deadlines_are_absolute_no_drift_over_10000_ticks() -> None:
    rng = random.Random(7)
    clock = SimClock(start_ns=123, wake_latency_ns=lambda d: rng.randrange(0, 800_000))
    compute = {i: rng.randrange(0, 12 * MS) for i in range(10_000)}
    handler = Recorder(clock, compute)
    start = 5 * PERIOD
    loop, stats = run_loop(clock, handler, 10_000, start_ns=start)
    assert len(stats) == 10_000
    assert [s.index for s in stats] == list(range(10_000))
    assert all(s.deadline_ns == start + s.index * PERIOD for s in stats)
    assert stats[-1].deadline_ns == start + 9_999 * PERIOD
    # Lateness never accumulates: each tick is late only by its own wake error.
    assert max(s.lateness_ns for s in stats) < 800_000
    assert all(s.wake_ns >= s.deadline_ns for s in stats)
    assert loop.stats.overruns == 0 and loop.stats.skipped == 0


def test_lateness_and_compute_are_measured_exactly() -> None:
    latencies = [0, 150_000, 3 * MS, 42, 999_999]
    it = iter(latencies)
    clock = SimClock(wake_latency_ns=lambda d: next(it))
    compute = {0: 1 * MS, 1: 2 * MS, 2: 0, 3: 7 * MS, 4: 5}
    _, stats = run_loop(clock, Recorder(clock, compute), 5)
    assert [s.lateness_ns for s in stats] == latencies
    assert [s.compute_ns for s in stats] == [compute[i] for i in range(5)]
    assert all(s.wake_ns == s.deadline_ns + s.lateness_ns for s in stats)


def test_default_start_is_one_period_from_now_and_phases_run_in_order() -> None:
    clock = SimClock(start_ns=1_000)
    handler = Recorder(clock)
    _, stats = run_loop_default_start(clock, handler, 3)
    assert stats[0].deadline_ns == 1_000 + PERIOD
    assert handler.calls == [(phase, i) for i in range(3) for phase in ("read", "update", "write")]
    assert [t.dt_ns for t in handler.ticks] == [PERIOD] * 3


def run_loop_default_start(
    clock: SimClock, handler: Recorder, n: int
) -> tuple[Loop, list[TickStats]]:
    published: list[TickStats] = []
    loop = Loop(PERIOD, handler, clock=clock, on_tick=published.append)
    loop.run(max_ticks=n)
    return loop, published


def test_overruns_are_counted_and_late_tick_runs_at_once() -> None:
    clock = SimClock()
    # Tick 2 takes 1.25 periods, tick 3 takes 1.1 periods, the rest nothing.
    handler = Recorder(clock, {2: 25 * MS, 3: 22 * MS})
    loop, stats = run_loop(clock, handler, 8)
    assert [s.overrun for s in stats] == [False, False, True, True, False, False, False, False]
    assert [s.overrun_streak for s in stats] == [0, 0, 1, 2, 0, 0, 0, 0]
    assert [s.overruns for s in stats] == [0, 0, 1, 2, 2, 2, 2, 2]
    # No deadline is skipped: tick 3 ran 5 ms late, tick 4 7 ms late, then back on time.
    assert [s.index for s in stats] == list(range(8))
    assert [s.lateness_ns for s in stats] == [0, 0, 0, 5 * MS, 7 * MS, 0, 0, 0]
    assert loop.stats.overruns == 2 and loop.stats.max_overrun_streak == 2
    assert loop.stats.skipped == 0


def test_late_by_exactly_one_period_runs_immediately() -> None:
    clock = SimClock()
    # Tick 1 ends exactly at deadline 3: next deadline (2) is one period late, not more.
    _, stats = run_loop(clock, Recorder(clock, {1: 40 * MS}), 4)
    assert [s.index for s in stats] == [0, 1, 2, 3]
    assert stats[2].lateness_ns == PERIOD
    assert stats[2].skipped == 0


def test_skip_ahead_to_next_future_deadline_without_burst() -> None:
    clock = SimClock()
    handler = Recorder(clock, {3: 75 * MS})  # 3.75 periods
    loop, stats = run_loop(clock, handler, 6, start_ns=0)
    # Tick 3 (due 60 ms) ends at 135 ms: deadlines 4 (80), 5 (100), 6 (120) are skipped,
    # the loop sleeps to deadline 7 (140 ms) instead of bursting through them.
    assert [s.index for s in stats] == [0, 1, 2, 3, 7, 8]
    assert stats[3].overrun
    assert stats[4].deadline_ns == 7 * PERIOD
    assert stats[4].lateness_ns == 0
    assert stats[4].skipped == 3 and loop.stats.skipped == 3
    assert handler.ticks[4].dt_ns == 4 * PERIOD
    assert handler.ticks[5].dt_ns == PERIOD
    assert stats[4].overrun_streak == 0
    # Executed + skipped deadlines account for every deadline.
    assert stats[-1].index + 1 == len(stats) + loop.stats.skipped


def test_skip_also_covers_time_spent_in_on_tick() -> None:
    clock = SimClock()

    seen: list[int] = []

    def slow_publish(stats: TickStats) -> None:
        seen.append(stats.index)
        if stats.index == 0:
            clock.advance(50 * MS)  # a stalled publisher, outside compute_ns

    loop = Loop(PERIOD, TickCallbacks(), clock=clock, on_tick=slow_publish)
    loop.run(max_ticks=2, start_ns=0)
    # Tick 0 published until 50 ms: deadlines 1 and 2 were more than a period late.
    assert seen == [0, 3]
    assert loop.stats.skipped == 2
    assert loop.stats.compute.max_ns == 0


def test_stats_percentiles_match_numpy() -> None:
    rng = np.random.default_rng(3)
    values = rng.lognormal(mean=11.0, sigma=1.2, size=5_000).astype(np.int64)
    latencies = iter(values.tolist())
    clock = SimClock(wake_latency_ns=lambda d: next(latencies))
    loop, _ = run_loop(clock, Recorder(clock), len(values))
    lat = loop.stats.lateness
    assert lat.count == len(values) == loop.stats.ticks
    assert lat.max_ns == int(values.max()) and lat.min_ns == int(values.min())
    assert lat.mean_ns == pytest.approx(float(values.mean()), rel=1e-12)
    for p in (50.0, 90.0, 99.0):
        exact = float(np.percentile(values, p, method="inverted_cdf"))
        assert abs(lat.percentile(p) - exact) <= exact / 128 + 1
    summary = loop.stats.summary()
    assert summary["ticks"] == len(values)
    assert isinstance(summary["lateness"], dict) and summary["lateness"]["max_ns"] == lat.max_ns


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(min_value=0, max_value=2**42), min_size=1, max_size=300),
    st.floats(min_value=0.0, max_value=100.0),
)
def test_histogram_percentile_error_is_bounded(values: list[int], p: float) -> None:
    h = LatencyHistogram()
    for v in values:
        h.record(v)
    ordered = sorted(values)
    rank = max(1, math.ceil(p / 100.0 * len(values)))
    exact = ordered[rank - 1] if p > 0 else ordered[0]
    got = h.percentile(p)
    assert ordered[0] <= got <= ordered[-1]
    if exact <= 2**40:
        assert abs(got - exact) <= exact / 128 + 1
    assert h.percentile(100.0) == ordered[-1]


def test_histogram_is_bounded_and_merges() -> None:
    a, b = LatencyHistogram(), LatencyHistogram()
    size = len(a._counts)
    for v in range(0, 10_000_000, 997):
        a.record(v)
    for v in (5, 10**12, 3 * 10**15):
        b.record(v)
    assert len(a._counts) == size  # memory does not grow with samples
    count = a.count
    a.merge(b)
    assert a.count == count + 3
    assert a.max_ns == 3 * 10**15 and a.min_ns == 0
    assert a.percentile(100) == 3 * 10**15
    with pytest.raises(ValueError):
        LatencyHistogram().percentile(50)
    with pytest.raises(ValueError):
        a.merge(LatencyHistogram(sub_bucket_bits=5))
    empty = LatencyHistogram().summary()
    assert empty["count"] == 0 and empty["p99_ns"] is None


def test_histogram_counts_negative_values() -> None:
    h = LatencyHistogram()
    h.record(-50)
    h.record(100)
    assert h.negative == 1 and h.min_ns == -50 and h.percentile(0) == -50


def test_loop_statistics_merge() -> None:
    clock = SimClock()
    loop1, _ = run_loop(clock, Recorder(clock, {1: 75 * MS}), 5, start_ns=clock.now_ns())
    clock2 = SimClock()
    loop2, _ = run_loop(clock2, Recorder(clock2, {0: 25 * MS}), 3)
    total = LoopStatistics()
    total.merge(loop1.stats)
    total.merge(loop2.stats)
    assert total.ticks == 8
    assert total.overruns == loop1.stats.overruns + loop2.stats.overruns == 2
    assert total.skipped == loop1.stats.skipped == 3
    assert total.compute.max_ns == 75 * MS


def test_finally_hook_runs_on_exception_and_exception_propagates() -> None:
    clock = SimClock()
    exits: list[BaseException | None] = []
    writes: list[int] = []

    def update(tick: Tick) -> None:
        if tick.index == 4:
            raise RuntimeError("controller blew up")

    def on_exit(error: BaseException | None) -> None:
        # The safe-state hook sees the tick that failed never wrote its command.
        assert writes == [0, 1, 2, 3]
        exits.append(error)

    loop = Loop(
        PERIOD,
        TickCallbacks(update=update, write=lambda t: writes.append(t.index)),
        clock=clock,
        on_exit=on_exit,
    )
    with pytest.raises(RuntimeError, match="blew up"):
        loop.run()
    assert len(exits) == 1 and isinstance(exits[0], RuntimeError)
    assert loop.stats.ticks == 4


def test_finally_hook_runs_on_keyboard_interrupt() -> None:
    clock = SimClock()
    exits: list[BaseException | None] = []

    def read(tick: Tick) -> None:
        raise KeyboardInterrupt

    loop = Loop(PERIOD, TickCallbacks(read=read), clock=clock, on_exit=exits.append)
    with pytest.raises(KeyboardInterrupt):
        loop.run()
    assert len(exits) == 1 and isinstance(exits[0], KeyboardInterrupt)


def test_stop_flag_is_checked_every_tick_and_hook_runs() -> None:
    clock = SimClock()
    exits: list[BaseException | None] = []
    stop = threading.Event()
    loop = Loop(
        PERIOD,
        TickCallbacks(write=lambda t: stop.set() if t.index == 3 else None),
        clock=clock,
        on_exit=exits.append,
        stop_event=stop,
    )
    stats = loop.run()
    assert stats.ticks == 4
    assert exits == [None]


def test_stop_during_sleep_prevents_the_next_tick() -> None:
    class StoppingClock(SimClock):
        def __init__(self, loop_stop: threading.Event) -> None:
            super().__init__()
            self.loop_stop = loop_stop

        def sleep_until_ns(self, deadline_ns: int) -> None:
            super().sleep_until_ns(deadline_ns)
            if deadline_ns >= 2 * PERIOD:
                self.loop_stop.set()  # e.g. SIGTERM arriving while the loop sleeps

    stop = threading.Event()
    clock = StoppingClock(stop)
    exits: list[BaseException | None] = []
    loop = Loop(PERIOD, TickCallbacks(), clock=clock, on_exit=exits.append, stop_event=stop)
    loop.run(start_ns=0)
    assert loop.stats.ticks == 2
    assert exits == [None]


def test_request_stop_before_run_runs_no_tick() -> None:
    clock = SimClock()
    exits: list[BaseException | None] = []
    loop = Loop(PERIOD, TickCallbacks(), clock=clock, on_exit=exits.append)
    loop.request_stop()
    loop.run()
    assert loop.stats.ticks == 0 and loop.last is None and exits == [None]


def test_invalid_arguments() -> None:
    with pytest.raises(ValueError):
        Loop(0, TickCallbacks(), clock=SimClock())
    with pytest.raises(ValueError):
        SimClock().advance(-1)
    clock = SimClock(wake_latency_ns=lambda d: -5)
    with pytest.raises(ValueError):
        clock.sleep_until_ns(10)


def test_simclock_past_deadline_returns_without_latency() -> None:
    clock = SimClock(start_ns=100, wake_latency_ns=lambda d: 7)
    clock.sleep_until_ns(50)
    assert clock.now_ns() == 100 and clock.sleeps == 0
    clock.sleep_until_ns(200)
    assert clock.now_ns() == 207 and clock.sleeps == 1


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="clock_nanosleep is Linux")
def test_monotonic_clock_methods_return_at_once_for_past_deadlines() -> None:
    plain = MonotonicClock()
    assert plain.method == "sleep"
    absolute = MonotonicClock("clock_nanosleep")
    assert absolute.method == "clock_nanosleep"
    for clock in (plain, absolute):
        before = clock.now_ns()
        clock.sleep_until_ns(before - 1_000_000)  # in the past: no wait
        assert clock.now_ns() >= before
    with pytest.raises(ValueError):
        MonotonicClock("spin")  # type: ignore[arg-type]


def test_histogram_count_above() -> None:
    h = LatencyHistogram()
    for v in (10, 100, 200, 5_000_000, 50_000_000):
        h.record(v)
    assert h.count_above(100) == 3  # exact below 256 ns
    assert h.count_above(1_000_000) == 2
    assert h.count_above(60_000_000) == 0
    assert h.count_above(-1) == 5
