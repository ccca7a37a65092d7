"""What the gateway's diagnostic frame carries, accumulated at a cost the loop does not notice.

Per tick :meth:`DiagAccumulator.tick` appends one integer to a list, adds it to the lateness
sum and bumps at most ``len(LATENESS_BUCKETS_MS) + 1`` counters (well under a microsecond). Once
a window (about a second) :meth:`DiagAccumulator.timing` sorts that window's latenesses (50
integers at 50 Hz) for p50/p99 and starts a new window. The daemon spreads the four pages of
GATEWAY_DIAG over four consecutive ticks so no tick pays for more than one encode.
"""

from __future__ import annotations

from drivers.diag import LATENESS_BUCKETS_MS, DiagHistogram, DiagLatenessSum, DiagTiming

_NS_PER_MS = 1_000_000


def nearest_rank(sorted_values: list[int], p: float) -> int:
    """The nearest-rank ``p``-th percentile (0 < p <= 100) of non-empty sorted values."""
    n = len(sorted_values)
    rank = max(1, -(-round(p * n * 1000) // 100_000))  # ceil(p/100 * n), exact in integers
    return sorted_values[min(rank, n) - 1]


class DiagAccumulator:
    """Loop lateness and overruns over a window, and a cumulative lateness histogram.

    Times are ns on the loop clock; the frames carry ms.
    """

    def __init__(self) -> None:
        self._bounds_ns = tuple(round(b * _NS_PER_MS) for b in LATENESS_BUCKETS_MS)
        self._window: list[int] = []
        self._window_overruns = 0
        self._le = [0] * len(self._bounds_ns)
        self._count = 0
        self._sum_ns = 0

    def tick(self, lateness_ns: int, overrun: bool) -> None:
        """Fold in one tick: its wake-up lateness (ns) and whether it overran."""
        self._window.append(lateness_ns)
        if overrun:
            self._window_overruns += 1
        self._count += 1
        if lateness_ns > 0:  # a tick woken early is not late
            self._sum_ns += lateness_ns
        le = self._le
        for i, bound in enumerate(self._bounds_ns):
            if lateness_ns <= bound:
                # Cumulative ("le") buckets: this tick counts in every bucket from here up.
                for j in range(i, len(le)):
                    le[j] += 1
                break

    def timing(self, timestamp_s: float) -> DiagTiming:
        """Page 0 for the window since the last call (s), and start a new window."""
        window, self._window = self._window, []
        overruns, self._window_overruns = self._window_overruns, 0
        if window:
            window.sort()
            p50 = nearest_rank(window, 50.0) / _NS_PER_MS
            p99 = nearest_rank(window, 99.0) / _NS_PER_MS
        else:
            p50 = p99 = 0.0
        return DiagTiming(timestamp_s, max(p50, 0.0), max(p99, 0.0), overruns, len(window))

    def histogram(self, timestamp_s: float) -> DiagHistogram:
        """Page 1: the cumulative histogram since start (the codec wraps the counts)."""
        return DiagHistogram(timestamp_s, tuple(self._le), self._count)

    def lateness_sum(self, timestamp_s: float) -> DiagLatenessSum:
        """Page 3: the histogram's sum since start, in us (the codec wraps it)."""
        return DiagLatenessSum(timestamp_s, self._sum_ns // 1000)
