"""The loop diagnostics: percentiles and histogram against a brute-force reference, and the
daemon sending all four GATEWAY_DIAG pages once a second with what it counted."""

from __future__ import annotations

import math
import random

import can

from drivers.diag import (
    LATENESS_BUCKETS_MS,
    DiagCounters,
    DiagHistogram,
    DiagLatenessSum,
    DiagTiming,
)
from drivers.plc import PlcMode
from gateway.cosim import cosim
from gateway.diagnostics import DiagAccumulator, nearest_rank
from gateway.safety import SafetyEvent
from tests.test_reliability import make_cfg


def test_percentiles_and_buckets_match_a_reference() -> None:
    rng = random.Random(7)
    acc = DiagAccumulator()
    everything: list[int] = []
    for _window in range(5):
        lateness = [int(rng.expovariate(1 / 300_000)) for _ in range(rng.randint(1, 120))]
        overruns = [rng.random() < 0.1 for _ in lateness]
        for late, over in zip(lateness, overruns, strict=True):
            acc.tick(late, over)
        everything += lateness
        t = acc.timing(1.0)
        ordered = sorted(lateness)
        for p, got in ((50, t.lateness_p50_ms), (99, t.lateness_p99_ms)):
            want = ordered[math.ceil(p / 100 * len(ordered)) - 1] / 1e6
            assert got == want
        assert t.window_ticks == len(lateness) and t.window_overruns == sum(overruns)
    h = acc.histogram(2.0)
    assert h.count == len(everything)
    assert acc.lateness_sum(2.0).sum_us == sum(everything) // 1000 > 0
    assert h.buckets == tuple(
        sum(1 for v in everything if v <= bound * 1e6) for bound in LATENESS_BUCKETS_MS
    )
    empty = acc.timing(3.0)
    assert (empty.window_ticks, empty.lateness_p99_ms) == (0, 0.0)
    acc.tick(-5_000, False)  # woken early: counted, never subtracted from the sum
    assert acc.lateness_sum(4.0).sum_us == sum(everything) // 1000
    assert acc.histogram(4.0).count == len(everything) + 1
    assert nearest_rank([5], 99.0) == 5 and nearest_rank([1, 2, 3, 4], 50.0) == 2


def test_daemon_sends_every_page_once_a_second() -> None:
    cfg = make_cfg()
    events: list[SafetyEvent] = []
    with cosim(cfg, on_event=events.append) as cs:
        sniffer = can.Bus(
            interface="virtual", channel=cs.channel, ignore_config=True, preserve_timestamps=True
        )
        try:
            cs.clock.at(1.0, lambda: cs.panel.set_mode(PlcMode.STOP))
            cs.clock.at(2.0, lambda: cs.panel.set_mode(PlcMode.AUTO))
            cs.clock.at(6.0, lambda: cs.panel.set_emergency_stop(True))
            cs.run_for(10.0)
            pages: dict[type, list[object]] = {
                DiagTiming: [],
                DiagHistogram: [],
                DiagCounters: [],
                DiagLatenessSum: [],
            }
            while (msg := sniffer.recv(timeout=0.0)) is not None:
                name, r = cs.gateway.codecs.decode(msg)
                if name == "gateway_diag":
                    pages[type(r)].append(r)
        finally:
            sniffer.shutdown()
    for kind, got in pages.items():
        assert len(got) == 10, kind  # once a second for 10 s
    timing = pages[DiagTiming]
    assert all(isinstance(t, DiagTiming) and t.window_ticks == cfg.loop.rate_hz for t in timing[1:])
    last = pages[DiagHistogram][-1]
    assert isinstance(last, DiagHistogram) and last.count == len(range(9 * 50 + 1)) % 4096
    sums = [p.sum_us for p in pages[DiagLatenessSum] if isinstance(p, DiagLatenessSum)]
    assert sums == sorted(sums)  # a total since start
    counters = pages[DiagCounters]
    assert isinstance(counters[0], DiagCounters) and counters[0].trips == 0
    final = counters[-1]
    assert isinstance(final, DiagCounters)
    trips = [e for e in events if e.kind == "trip" and e.time_s <= final.timestamp_s]
    assert final.trips == len(trips) % 256 and final.trips > 0
