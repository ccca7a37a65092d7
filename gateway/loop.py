"""The deterministic control loop: read -> update -> write once per tick, on absolute deadlines.

The loop follows the ros2_control pattern: every tick it calls ``read`` (take one snapshot of
the inputs), ``update`` (run the controller and the safety layer) and ``write`` (send the
commands), in that order, at a fixed period in nanoseconds.

Timing rules (all times in ns on the injected :class:`Clock`, a monotonic clock in real use):

* Deadlines are absolute: tick ``k`` is due at ``start_ns + k * period_ns``, computed by integer
  multiplication, so the schedule never drifts whatever the wake-up error.
* ``lateness_ns = wake_ns - deadline_ns`` and ``compute_ns = end_ns - wake_ns`` (end of ``write``).
* A tick *overruns* when its work ends after the next deadline (``end_ns > deadline_ns +
  period_ns``): the next tick cannot start on time. Overruns are counted, with the current
  streak of consecutive overruns.
* A late next tick runs at once if it is late by at most one period. When it would be late by
  more than a period, the loop skips ahead to the next deadline still in the future and counts
  the deadlines it skipped; it never bursts through the missed ticks.
* A stop flag is checked before every tick and again after every wake-up.
* Exceptions from the callbacks propagate, after the ``on_exit`` hook has run (the daemon puts
  the valve in its safe state there). ``on_exit`` also runs on a normal stop.

Statistics are kept in bounded log-linear histograms (:class:`LatencyHistogram`): constant
memory whatever the run length, percentiles within 1/128 (0.8 %) relative error, exact count,
min, max and mean.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

NS_PER_S = 1_000_000_000


# ------------------------------------------------------------------------------------------
# Clocks
# ------------------------------------------------------------------------------------------


class Clock(Protocol):
    """A monotonic clock the loop sleeps on. All times are integer nanoseconds."""

    def now_ns(self) -> int:
        """Return the current time in ns (monotonic, arbitrary origin)."""
        ...

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Block until ``now_ns() >= deadline_ns`` (absolute, ns); return at once if past."""
        ...


class _Timespec(ctypes.Structure):
    _fields_ = (("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long))


_CLOCK_MONOTONIC = 1  # Linux <time.h>
_TIMER_ABSTIME = 1


def _load_clock_nanosleep() -> Callable[[int], int] | None:
    """Return ``f(deadline_ns) -> errno`` wrapping libc ``clock_nanosleep`` or None.

    The ctypes call releases the GIL while it sleeps (``CDLL``, not ``PyDLL``).
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.clock_nanosleep
    except (OSError, AttributeError):
        return None
    fn.argtypes = (
        ctypes.c_int,
        ctypes.c_int,
        ctypes.POINTER(_Timespec),
        ctypes.POINTER(_Timespec),
    )
    fn.restype = ctypes.c_int

    def sleep_abs(deadline_ns: int) -> int:
        ts = _Timespec(deadline_ns // NS_PER_S, deadline_ns % NS_PER_S)
        return int(fn(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ctypes.byref(ts), None))

    return sleep_abs


SleepMethod = Literal["sleep", "clock_nanosleep"]


class MonotonicClock:
    """The real clock: ``time.monotonic_ns`` (CLOCK_MONOTONIC), times in ns.

    ``method`` picks how :meth:`sleep_until_ns` waits:

    * ``"sleep"`` (default): ``time.sleep(deadline - now)``. On Linux, CPython >= 3.11 turns
      that into ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` on a deadline it computes
      at once, so the relative conversion costs well under a microsecond.
    * ``"clock_nanosleep"``: libc ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` on our
      own absolute deadline, through ctypes. Raises OSError(ENOSYS) where libc lacks it.

    Measured here (``bench/loop.py``, and alternating the two tick by tick on one loop),
    ``"sleep"`` wakes about 7 us earlier at the median (the ctypes call costs that much on
    the way out), hence the default. Both release the GIL while asleep. A signal
    interrupting ``clock_nanosleep`` (EINTR) lets Python run its handlers, then the sleep
    resumes towards the same absolute deadline.
    """

    def __init__(self, method: SleepMethod = "sleep") -> None:
        self._abs_sleep: Callable[[int], int] | None = None
        if method == "clock_nanosleep":
            self._abs_sleep = _load_clock_nanosleep()
            if self._abs_sleep is None:
                raise OSError(errno.ENOSYS, "clock_nanosleep is not available in libc")
        elif method != "sleep":
            raise ValueError(f"unknown sleep method {method!r}")
        self.method: SleepMethod = method

    def now_ns(self) -> int:
        """Return ``time.monotonic_ns()`` (ns)."""
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Sleep until the absolute monotonic time ``deadline_ns`` (ns)."""
        abs_sleep = self._abs_sleep
        if abs_sleep is not None:
            while True:
                rc = abs_sleep(deadline_ns)
                if rc == 0:
                    return
                if rc != errno.EINTR:
                    raise OSError(rc, f"clock_nanosleep failed (errno {rc})")
                # EINTR: returning to the bytecode loop here runs Python signal handlers.
        remaining = deadline_ns - time.monotonic_ns()
        if remaining > 0:
            time.sleep(remaining / NS_PER_S)


class SimClock:
    """Simulated time for tests and benchmarks: sleeping advances time instantly (ns).

    ``wake_latency_ns(deadline_ns) -> ns`` (optional) adds a simulated wake-up error to every
    sleep that actually waits; a sleep to a past deadline returns at once, without latency,
    as a real clock does. Callbacks simulate their compute time with :meth:`advance`.
    """

    def __init__(
        self, start_ns: int = 0, wake_latency_ns: Callable[[int], int] | None = None
    ) -> None:
        self._now_ns = start_ns
        self._wake_latency_ns = wake_latency_ns
        self.sleeps = 0

    def now_ns(self) -> int:
        """Return the simulated time (ns)."""
        return self._now_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Jump to ``deadline_ns`` (+ simulated wake latency, ns) if it is in the future."""
        if deadline_ns > self._now_ns:
            latency = 0 if self._wake_latency_ns is None else self._wake_latency_ns(deadline_ns)
            if latency < 0:
                raise ValueError("simulated wake latency must be >= 0 ns")
            self._now_ns = deadline_ns + latency
            self.sleeps += 1

    def advance(self, duration_ns: int) -> None:
        """Advance simulated time by ``duration_ns`` (ns, >= 0), e.g. a tick's compute time."""
        if duration_ns < 0:
            raise ValueError("time cannot go backwards")
        self._now_ns += duration_ns


def period_ns_from_rate(rate_hz: float) -> int:
    """Return the tick period in ns for a rate in Hz (> 0), rounded to the nearest ns."""
    if not rate_hz > 0:
        raise ValueError("rate_hz must be > 0")
    return round(NS_PER_S / rate_hz)


# ------------------------------------------------------------------------------------------
# Bounded statistics
# ------------------------------------------------------------------------------------------


class LatencyHistogram:
    """Bounded log-linear histogram of non-negative durations in ns (HDR-histogram style).

    Values below ``2 * sub_buckets`` ns are counted exactly; above, each power of two is split
    in ``sub_buckets`` equal buckets, so a percentile is within ``1 / sub_buckets`` relative
    error. Values above ``2**max_exponent`` ns go in the top bucket. Count, sum, min and max are
    exact. Memory is fixed (``(max_exponent - bits) * sub_buckets`` ints, ~4,400 by default).
    Negative values (a clock waking early) are counted in ``negative`` and binned as 0.
    """

    def __init__(self, sub_bucket_bits: int = 7, max_exponent: int = 40) -> None:
        if not 1 <= sub_bucket_bits < max_exponent:
            raise ValueError("need 1 <= sub_bucket_bits < max_exponent")
        self._bits = sub_bucket_bits
        self._sub = 1 << sub_bucket_bits
        self._max_exponent = max_exponent
        n_buckets = 2 * self._sub + (max_exponent - sub_bucket_bits - 1) * self._sub
        self._counts = [0] * n_buckets
        self.count = 0
        self.total_ns = 0
        self.min_ns: int | None = None
        self.max_ns: int | None = None
        self.negative = 0

    def _index(self, value_ns: int) -> int:
        if value_ns < 2 * self._sub:
            return value_ns
        shift = value_ns.bit_length() - self._bits - 1
        if shift + self._bits + 1 > self._max_exponent:
            return len(self._counts) - 1
        return 2 * self._sub + (shift - 1) * self._sub + ((value_ns >> shift) - self._sub)

    def _bounds(self, index: int) -> tuple[int, int]:
        """Return [low, high) of bucket ``index`` (ns)."""
        if index < 2 * self._sub:
            return index, index + 1
        shift = (index - 2 * self._sub) // self._sub + 1
        mantissa = (index - 2 * self._sub) % self._sub + self._sub
        return mantissa << shift, (mantissa + 1) << shift

    def record(self, value_ns: int) -> None:
        """Add one duration (ns)."""
        self.count += 1
        self.total_ns += value_ns
        if self.min_ns is None or value_ns < self.min_ns:
            self.min_ns = value_ns
        if self.max_ns is None or value_ns > self.max_ns:
            self.max_ns = value_ns
        if value_ns < 0:
            self.negative += 1
            value_ns = 0
        self._counts[self._index(value_ns)] += 1

    def merge(self, other: LatencyHistogram) -> None:
        """Add every sample of ``other`` (same geometry) to this histogram."""
        if len(other._counts) != len(self._counts) or other._bits != self._bits:
            raise ValueError("cannot merge histograms of different geometry")
        for i, c in enumerate(other._counts):
            if c:
                self._counts[i] += c
        self.count += other.count
        self.total_ns += other.total_ns
        self.negative += other.negative
        if other.min_ns is not None and (self.min_ns is None or other.min_ns < self.min_ns):
            self.min_ns = other.min_ns
        if other.max_ns is not None and (self.max_ns is None or other.max_ns > self.max_ns):
            self.max_ns = other.max_ns

    def count_above(self, threshold_ns: int) -> int:
        """Number of samples above ``threshold_ns`` (ns), at bucket resolution (exact below
        ``2 * sub_buckets`` ns; a sample sharing the threshold's bucket is not counted)."""
        first = self._index(max(threshold_ns, 0)) + 1
        return sum(self._counts[first:])

    @property
    def mean_ns(self) -> float:
        """Exact mean (ns); NaN when empty."""
        return self.total_ns / self.count if self.count else math.nan

    def percentile(self, p: float) -> int:
        """Return the nearest-rank ``p``-th percentile (ns, 0 <= p <= 100).

        The value is the midpoint of the bucket holding that rank, clamped to [min, max], so
        p=100 is the exact max and p=0 the exact min. Raises ValueError when empty.
        """
        if not 0.0 <= p <= 100.0:
            raise ValueError("percentile must be within [0, 100]")
        if self.count == 0 or self.min_ns is None or self.max_ns is None:
            raise ValueError("empty histogram")
        if p == 0.0:
            return self.min_ns
        if p == 100.0:
            return self.max_ns
        rank = max(1, math.ceil(p / 100.0 * self.count))
        seen = 0
        for i, c in enumerate(self._counts):
            seen += c
            if seen >= rank:
                low, high = self._bounds(i)
                mid = (low + high - 1) // 2
                return min(max(mid, self.min_ns), self.max_ns)
        return self.max_ns  # pragma: no cover - unreachable: the counts sum to count

    def summary(self) -> dict[str, float | int | None]:
        """Return count, min/p50/p90/p95/p99/max and mean, all in ns (None when empty)."""
        if self.count == 0:
            keys = ("min_ns", "p50_ns", "p90_ns", "p95_ns", "p99_ns", "max_ns", "mean_ns")
            empty: dict[str, float | int | None] = dict.fromkeys(keys)
            empty["count"] = 0
            return empty
        return {
            "count": self.count,
            "min_ns": self.min_ns,
            "p50_ns": self.percentile(50),
            "p90_ns": self.percentile(90),
            "p95_ns": self.percentile(95),
            "p99_ns": self.percentile(99),
            "max_ns": self.max_ns,
            "mean_ns": self.mean_ns,
        }


# ------------------------------------------------------------------------------------------
# Per-tick records
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Tick:
    """What the callbacks are told about the current tick (times in ns on the loop clock).

    ``index`` is the deadline number (``deadline_ns = start_ns + index * period_ns``; skipped
    deadlines leave gaps). ``dt_ns`` is the time since the previous tick's deadline: one
    period, or more after skipped deadlines (``period_ns`` for the first tick).
    """

    index: int
    deadline_ns: int
    wake_ns: int
    dt_ns: int


@dataclass(frozen=True, slots=True)
class TickStats:
    """Timing of one executed tick, published after its ``write`` (ns on the loop clock).

    * ``index``: deadline number (as :class:`Tick`); ``deadline_ns``: when it was due.
    * ``lateness_ns = wake_ns - deadline_ns``; ``compute_ns = end of write - wake_ns``.
    * ``overrun``: this tick ended after the next deadline.
    * ``overruns`` / ``skipped``: running totals (ticks / deadlines) since the loop was built,
      this tick included for ``overruns``; ``overrun_streak``: consecutive overrunning ticks up
      to and including this one (0 when this one was on time).
    """

    index: int
    deadline_ns: int
    wake_ns: int
    lateness_ns: int
    compute_ns: int
    overrun: bool
    overruns: int
    overrun_streak: int
    skipped: int


class LoopStatistics:
    """Running statistics of a loop: lateness and compute histograms (ns) and counters."""

    def __init__(self) -> None:
        self.lateness = LatencyHistogram()
        self.compute = LatencyHistogram()
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
        self.max_overrun_streak = 0

    def record(self, stats: TickStats) -> None:
        """Fold one tick's timing in."""
        self.ticks += 1
        self.lateness.record(stats.lateness_ns)
        self.compute.record(stats.compute_ns)
        self.overruns = stats.overruns
        self.skipped = stats.skipped
        self.max_overrun_streak = max(self.max_overrun_streak, stats.overrun_streak)

    def merge(self, other: LoopStatistics) -> None:
        """Add another run's statistics (counters are summed)."""
        self.lateness.merge(other.lateness)
        self.compute.merge(other.compute)
        self.ticks += other.ticks
        self.overruns += other.overruns
        self.skipped += other.skipped
        self.max_overrun_streak = max(self.max_overrun_streak, other.max_overrun_streak)

    def summary(self) -> dict[str, object]:
        """Return a JSON-ready dict: counters, and lateness/compute summaries in ns."""
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped": self.skipped,
            "max_overrun_streak": self.max_overrun_streak,
            "lateness": self.lateness.summary(),
            "compute": self.compute.summary(),
        }


# ------------------------------------------------------------------------------------------
# The loop
# ------------------------------------------------------------------------------------------


class TickHandler(Protocol):
    """The three phases of a tick, ros2_control style; each gets the current :class:`Tick`."""

    def read(self, tick: Tick) -> None:
        """Take one consistent snapshot of the inputs."""
        ...

    def update(self, tick: Tick) -> None:
        """Compute the outputs from the snapshot."""
        ...

    def write(self, tick: Tick) -> None:
        """Send the outputs."""
        ...


TickFn = Callable[[Tick], None]


def _noop(tick: Tick) -> None:
    del tick


@dataclass(frozen=True, slots=True)
class TickCallbacks:
    """A :class:`TickHandler` made of three plain callables (any may be left as a no-op)."""

    read: TickFn = _noop
    update: TickFn = _noop
    write: TickFn = _noop


class Loop:
    """Run ``handler.read/update/write`` every ``period_ns`` on absolute deadlines.

    Args:
        period_ns: tick period in ns (> 0), e.g. 20_000_000 for 50 Hz.
        handler: the tick phases (a :class:`TickHandler`, e.g. :class:`TickCallbacks`).
        clock: where time comes from; :class:`MonotonicClock` by default, :class:`SimClock`
            in tests.
        on_tick: called with each tick's :class:`TickStats` after its ``write`` (its own time
            is not part of ``compute_ns`` but does count towards the next tick's lateness).
        on_exit: the ``finally`` hook: called exactly once per :meth:`run`, with the exception
            that ends the run or None on a normal stop, before that exception propagates. If
            the hook itself raises, its exception propagates (chained to the original one).
        stop_event: the stop flag; a fresh ``threading.Event`` when omitted. Set it (or call
            :meth:`request_stop`) from any thread or signal handler.
    """

    def __init__(
        self,
        period_ns: int,
        handler: TickHandler,
        *,
        clock: Clock | None = None,
        on_tick: Callable[[TickStats], None] | None = None,
        on_exit: Callable[[BaseException | None], None] | None = None,
        stop_event: threading.Event | None = None,
    ) -> None:
        if period_ns <= 0:
            raise ValueError("period_ns must be > 0")
        self.period_ns = period_ns
        self.handler = handler
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.on_tick = on_tick
        self.on_exit = on_exit
        self.stop_event = stop_event if stop_event is not None else threading.Event()
        self.stats = LoopStatistics()
        self.last: TickStats | None = None
        self._overruns = 0
        self._skipped = 0
        self._streak = 0

    def request_stop(self) -> None:
        """Ask the loop to stop before its next tick (thread- and signal-safe)."""
        self.stop_event.set()

    def run(self, max_ticks: int | None = None, start_ns: int | None = None) -> LoopStatistics:
        """Run until stopped, or until ``max_ticks`` ticks have executed; return the stats.

        ``start_ns`` is the deadline of tick 0 (ns on the loop clock); by default one period
        from now. The ``on_exit`` hook runs on every way out, exceptions included.
        """
        clock = self.clock
        period = self.period_ns
        handler = self.handler
        stop = self.stop_event
        error: BaseException | None = None
        try:
            start = clock.now_ns() + period if start_ns is None else start_ns
            k = 0
            previous_deadline = start - period
            executed = 0
            while not stop.is_set() and (max_ticks is None or executed < max_ticks):
                deadline = start + k * period
                clock.sleep_until_ns(deadline)
                if stop.is_set():
                    break
                wake = clock.now_ns()
                tick = Tick(k, deadline, wake, deadline - previous_deadline)
                handler.read(tick)
                handler.update(tick)
                handler.write(tick)
                end = clock.now_ns()
                executed += 1

                next_deadline = deadline + period
                overrun = end > next_deadline
                if overrun:
                    self._overruns += 1
                    self._streak += 1
                else:
                    self._streak = 0
                stats = TickStats(
                    index=k,
                    deadline_ns=deadline,
                    wake_ns=wake,
                    lateness_ns=wake - deadline,
                    compute_ns=end - wake,
                    overrun=overrun,
                    overruns=self._overruns,
                    overrun_streak=self._streak,
                    skipped=self._skipped,
                )
                self.last = stats
                self.stats.record(stats)
                if self.on_tick is not None:
                    self.on_tick(stats)

                previous_deadline = deadline
                k += 1
                now = clock.now_ns()
                if now - next_deadline > period:
                    # Late by more than a period: jump to the first deadline after now.
                    first_future = (now - start) // period + 1
                    self._skipped += first_future - k
                    k = first_future
        except BaseException as e:
            error = e
            raise
        finally:
            if self.on_exit is not None:
                self.on_exit(error)
        return self.stats
