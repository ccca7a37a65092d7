"""GATEWAY_DIAG: every page (timing, histogram, counters, lateness sum) round-trips, counters
wrap, windowed values saturate, bad frames decode to Invalid."""

from __future__ import annotations

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs import Codecs
from drivers.common import Invalid
from drivers.diag import (
    HISTOGRAM_MODULUS,
    LATENESS_SUM_MODULUS,
    DiagCounters,
    DiagHistogram,
    DiagLatenessSum,
    DiagTiming,
)


@settings(max_examples=100, deadline=None)
@given(
    p50=st.floats(0, 700, allow_nan=False),
    p99=st.floats(0, 700, allow_nan=False),
    overruns=st.integers(0, 10_000),
    ticks=st.integers(0, 100_000),
)
def test_timing_round_trip_saturates(
    codecs: Codecs, p50: float, p99: float, overruns: int, ticks: int
) -> None:
    msg = codecs.gateway_diag.encode(DiagTiming(2.0, p50, p99, overruns, ticks))
    assert msg.arbitration_id == 0x381 and msg.dlc == 8
    r = codecs.gateway_diag.decode(msg)
    assert isinstance(r, DiagTiming)
    assert abs(r.lateness_p50_ms - min(p50, 655.35)) <= 0.005 + 1e-9
    assert abs(r.lateness_p99_ms - min(p99, 655.35)) <= 0.005 + 1e-9
    assert r.window_overruns == min(overruns, 255)
    assert r.window_ticks == min(ticks, 4095)


@settings(max_examples=100, deadline=None)
@given(
    buckets=st.lists(st.integers(0, 10**9), min_size=4, max_size=4),
    count=st.integers(0, 10**9),
)
def test_histogram_counts_wrap(codecs: Codecs, buckets: list[int], count: int) -> None:
    r = codecs.gateway_diag.decode(
        codecs.gateway_diag.encode(DiagHistogram(1.0, tuple(buckets), count))
    )
    assert isinstance(r, DiagHistogram)
    assert r.buckets == tuple(b % HISTOGRAM_MODULUS for b in buckets)
    assert r.count == count % HISTOGRAM_MODULUS


@settings(deadline=None)
@given(
    rx=st.integers(0, 10**6),
    rec=st.integers(0, 10**6),
    trips=st.integers(0, 10**4),
    alarms=st.integers(0, 10**4),
    degraded=st.booleans(),
    failed=st.booleans(),
)
def test_counters_round_trip(
    codecs: Codecs, rx: int, rec: int, trips: int, alarms: int, degraded: bool, failed: bool
) -> None:
    d = DiagCounters(3.0, rx, rec, trips, alarms, degraded, failed)
    r = codecs.gateway_diag.decode(codecs.gateway_diag.encode(d))
    assert r == DiagCounters(
        3.0, rx % 65536, rec % 65536, trips % 256, alarms % 256, degraded, failed
    )


@settings(max_examples=100, deadline=None)
@given(sum_us=st.integers(0, 10**13))
def test_lateness_sum_wraps(codecs: Codecs, sum_us: int) -> None:
    msg = codecs.gateway_diag.encode(DiagLatenessSum(3.0, sum_us))
    assert msg.arbitration_id == 0x381 and msg.dlc == 8 and msg.data[0] & 0x0F == 3
    r = codecs.gateway_diag.decode(msg)
    assert isinstance(r, DiagLatenessSum)
    assert r.sum_us == sum_us % LATENESS_SUM_MODULUS and r.timestamp_s == 3.0


def test_bad_frames_are_invalid(codecs: Codecs) -> None:
    good = codecs.gateway_diag.encode(DiagTiming(1.0, 0.1, 0.2, 0, 50))
    short = can.Message(
        arbitration_id=good.arbitration_id, data=good.data[:7], is_extended_id=False
    )
    unknown_page = can.Message(
        arbitration_id=good.arbitration_id, data=bytes([0x0F]) + good.data[1:], is_extended_id=False
    )
    remote = can.Message(arbitration_id=good.arbitration_id, is_remote_frame=True, dlc=8)
    for msg in (short, unknown_page, remote):
        assert isinstance(codecs.gateway_diag.decode(msg), Invalid)
    name, r = codecs.decode(good)
    assert name == "gateway_diag" and isinstance(r, DiagTiming)
