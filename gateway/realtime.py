"""Realtime options for the loop thread, applied only when configured, never fatal.

Each option that is requested is tried once; a failure is one ``logging.warning`` naming the
option, the value and the errno, and the gateway goes on without it. :func:`apply_realtime`
returns a :class:`RealtimeReport` of what was applied and can undo it (:meth:`restore`).

Options (all off by default):

* ``sched_fifo_priority`` (1..99): ``SCHED_FIFO`` for the *calling thread* (Linux applies
  ``sched_setscheduler(0, ...)`` per thread). Threads created afterwards inherit it, so start
  the CAN receive thread first, or give it its own policy. Needs CAP_SYS_NICE or
  ``LimitRTPRIO``.
* ``cpu_affinity`` (CPU numbers): ``sched_setaffinity`` of the calling thread.
* ``lock_memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through ctypes (no page faults to
  disk in the loop). Needs CAP_IPC_LOCK or a large enough ``LimitMEMLOCK``; with
  ``MCL_FUTURE`` every later mapping is locked too (thread stacks included), so a tight limit
  can make later allocations fail.
* ``freeze_gc``: ``gc.collect()`` then ``gc.freeze()`` and ``gc.disable()`` for the loop;
  :meth:`RealtimeReport.restore` re-enables and unfreezes. The loop must then avoid making
  reference cycles (they are only reclaimed after the loop).
* ``switch_interval_s`` (s): ``sys.setswitchinterval`` for the loop. CPython's default 5 ms
  is how long a thread that wants the GIL waits before forcing the holder to drop it: when the
  loop thread wakes while a busy thread (CAN receive, recorder) holds the GIL, its lateness
  grows by up to that interval. 0.5 ms or less bounds it (``bench/loop.py`` measures it).
* ``timer_slack_ns`` (ns): ``prctl(PR_SET_TIMERSLACK)`` of the calling thread. Linux lets a
  ``SCHED_OTHER`` thread's timers fire up to 50 us late by default; 1 ns removes that
  (``SCHED_FIFO`` threads have no slack anyway).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import logging
import os
import platform
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Protocol

_log = logging.getLogger(__name__)

_PR_SET_TIMERSLACK = 29  # <linux/prctl.h>
_PR_GET_TIMERSLACK = 30


def _mcl_flags() -> tuple[int, int]:
    """Return (MCL_CURRENT, MCL_FUTURE) for this CPU architecture (<sys/mman.h>)."""
    machine = platform.machine().lower()
    if machine.startswith(("ppc", "powerpc", "sparc", "alpha")):
        return 0x2000, 0x4000
    return 1, 2


MCL_CURRENT, MCL_FUTURE = _mcl_flags()


@dataclass(frozen=True, slots=True)
class RealtimeOptions:
    """Which realtime options to apply; None / False means "leave as is".

    Units: ``sched_fifo_priority`` 1..99 (SCHED_FIFO priority), ``cpu_affinity`` CPU numbers,
    ``switch_interval_s`` seconds, ``timer_slack_ns`` nanoseconds.
    """

    sched_fifo_priority: int | None = None
    cpu_affinity: tuple[int, ...] | None = None
    lock_memory: bool = False
    freeze_gc: bool = False
    switch_interval_s: float | None = None
    timer_slack_ns: int | None = None


class RealtimeConfigLike(Protocol):
    """The ``loop.realtime`` config fields that :func:`options_from_config` reads."""

    @property
    def sched_fifo_priority(self) -> int | None: ...

    @property
    def cpu_affinity(self) -> Sequence[int] | None: ...

    @property
    def lock_memory(self) -> bool: ...

    @property
    def freeze_gc(self) -> bool: ...


def options_from_config(
    cfg: RealtimeConfigLike, switch_interval_s: float | None = None
) -> RealtimeOptions:
    """Map a ``loop.realtime`` config section to :class:`RealtimeOptions`.

    ``switch_interval_s`` (s) is ``loop.switch_interval_s``; the section's own optional
    fields ``switch_interval_s`` (s) and ``timer_slack_ns`` (ns) are read when it has them.
    """
    switch = getattr(cfg, "switch_interval_s", switch_interval_s)
    slack = getattr(cfg, "timer_slack_ns", None)
    affinity = cfg.cpu_affinity
    return RealtimeOptions(
        sched_fifo_priority=cfg.sched_fifo_priority,
        cpu_affinity=None if affinity is None else tuple(affinity),
        lock_memory=cfg.lock_memory,
        freeze_gc=cfg.freeze_gc,
        switch_interval_s=None if switch is None else float(switch),
        timer_slack_ns=None if slack is None else int(slack),
    )


@dataclass(frozen=True, slots=True)
class OptionResult:
    """Outcome of one requested option: ``errno`` is set when the OS refused it."""

    name: str
    requested: str
    applied: bool
    message: str
    errno: int | None = None


@dataclass(frozen=True)
class RealtimeReport:
    """What :func:`apply_realtime` did; :meth:`restore` undoes the applied options."""

    results: tuple[OptionResult, ...]
    _undo: tuple[Callable[[], None], ...] = field(default=(), repr=False, compare=False)

    @property
    def applied(self) -> tuple[str, ...]:
        """Names of the options that were applied."""
        return tuple(r.name for r in self.results if r.applied)

    @property
    def failed(self) -> tuple[str, ...]:
        """Names of the options that were requested but not applied."""
        return tuple(r.name for r in self.results if not r.applied)

    def as_dict(self) -> dict[str, dict[str, object]]:
        """Return a JSON-ready ``{name: {requested, applied, message, errno}}``."""
        return {
            r.name: {
                "requested": r.requested,
                "applied": r.applied,
                "message": r.message,
                "errno": r.errno,
            }
            for r in self.results
        }

    def restore(self) -> None:
        """Undo what was applied, newest first (gc re-enabled, switch interval restored...).

        A failure to restore is logged as a warning, never raised.
        """
        for undo in reversed(self._undo):
            try:
                undo()
            except OSError as e:
                _log.warning("realtime: restoring a setting failed: %s", e)


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    except OSError:
        return None


def _call_mlockall(flags: int) -> int:
    """Call libc ``mlockall(flags)``; return 0 or the errno (ENOSYS when unavailable)."""
    libc = _libc()
    fn = getattr(libc, "mlockall", None)
    if fn is None:
        return errno.ENOSYS
    fn.argtypes = (ctypes.c_int,)
    fn.restype = ctypes.c_int
    return 0 if fn(flags) == 0 else ctypes.get_errno()


def _call_munlockall() -> int:
    """Call libc ``munlockall()``; return 0 or the errno."""
    libc = _libc()
    fn = getattr(libc, "munlockall", None)
    if fn is None:
        return errno.ENOSYS
    fn.restype = ctypes.c_int
    return 0 if fn() == 0 else ctypes.get_errno()


def _call_set_timer_slack(slack_ns: int) -> int:
    """Call ``prctl(PR_SET_TIMERSLACK, slack_ns)``; return 0 or the errno."""
    libc = _libc()
    fn = getattr(libc, "prctl", None)
    if fn is None or not sys.platform.startswith("linux"):
        return errno.ENOSYS
    fn.restype = ctypes.c_int
    ulong = ctypes.c_ulong
    rc = fn(ctypes.c_int(_PR_SET_TIMERSLACK), ulong(slack_ns), ulong(0), ulong(0), ulong(0))
    return 0 if rc == 0 else ctypes.get_errno()


def _read_timer_slack_ns() -> int | None:
    """Return the calling thread's timer slack (ns) from ``prctl(PR_GET_TIMERSLACK)``."""
    libc = _libc()
    fn = getattr(libc, "prctl", None)
    if fn is None or not sys.platform.startswith("linux"):
        return None
    fn.restype = ctypes.c_long
    ulong = ctypes.c_ulong
    rc = int(fn(ctypes.c_int(_PR_GET_TIMERSLACK), ulong(0), ulong(0), ulong(0), ulong(0)))
    return rc if rc >= 0 else None


def _errno_text(code: int | None) -> str:
    if code is None:
        return "errno unknown"
    name = errno.errorcode.get(code, "?")
    return f"errno {code} {name}: {os.strerror(code)}"


class _Applier:
    def __init__(self) -> None:
        self.results: list[OptionResult] = []
        self.undo: list[Callable[[], None]] = []

    def ok(self, name: str, requested: str, message: str, undo: Callable[[], None]) -> None:
        self.results.append(OptionResult(name, requested, True, message))
        self.undo.append(undo)
        _log.info("realtime: %s=%s applied (%s)", name, requested, message)

    def fail(self, name: str, requested: str, reason: str, code: int | None) -> None:
        text = f"{reason} ({_errno_text(code)})"
        self.results.append(OptionResult(name, requested, False, text, code))
        _log.warning("realtime: %s=%s not applied: %s", name, requested, text)


def _apply_affinity(a: _Applier, cpus: tuple[int, ...]) -> None:
    name, requested = "cpu_affinity", ",".join(str(c) for c in cpus)
    try:
        previous = os.sched_getaffinity(0)
        os.sched_setaffinity(0, cpus)
    except AttributeError:
        a.fail(name, requested, "sched_setaffinity is not available here", errno.ENOSYS)
        return
    except (OSError, ValueError) as e:
        code = e.errno if isinstance(e, OSError) else errno.EINVAL
        a.fail(name, requested, f"sched_setaffinity failed: {e}", code)
        return

    def undo() -> None:
        os.sched_setaffinity(0, previous)

    a.ok(name, requested, f"thread pinned to CPUs {requested}", undo)


def _apply_mlockall(a: _Applier) -> None:
    name, requested = "lock_memory", "MCL_CURRENT|MCL_FUTURE"
    code = _call_mlockall(MCL_CURRENT | MCL_FUTURE)
    if code != 0:
        hint = (
            " (raise LimitMEMLOCK or grant CAP_IPC_LOCK)"
            if code in (errno.ENOMEM, errno.EPERM)
            else ""
        )
        a.fail(name, requested, f"mlockall failed{hint}", code)
        return

    def undo() -> None:
        rc = _call_munlockall()
        if rc != 0:
            raise OSError(rc, "munlockall failed")

    a.ok(name, requested, "all current and future pages locked", undo)


def _apply_fifo(a: _Applier, priority: int) -> None:
    name, requested = "sched_fifo_priority", str(priority)
    try:
        previous_policy = os.sched_getscheduler(0)
        previous_param = os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except AttributeError:
        a.fail(name, requested, "sched_setscheduler is not available here", errno.ENOSYS)
        return
    except OSError as e:
        hint = " (needs CAP_SYS_NICE or LimitRTPRIO)" if e.errno == errno.EPERM else ""
        a.fail(name, requested, f"sched_setscheduler(SCHED_FIFO) failed{hint}", e.errno)
        return

    def undo() -> None:
        os.sched_setscheduler(0, previous_policy, previous_param)

    a.ok(name, requested, f"thread runs SCHED_FIFO priority {priority}", undo)


def _apply_timer_slack(a: _Applier, slack_ns: int) -> None:
    name, requested = "timer_slack_ns", str(slack_ns)
    previous = _read_timer_slack_ns()
    code = _call_set_timer_slack(slack_ns)
    if code != 0:
        a.fail(name, requested, "prctl(PR_SET_TIMERSLACK) failed", code)
        return

    def undo() -> None:
        if previous is not None:
            rc = _call_set_timer_slack(previous)
            if rc != 0:
                raise OSError(rc, "prctl(PR_SET_TIMERSLACK) restore failed")

    a.ok(name, requested, f"thread timer slack {slack_ns} ns (was {previous} ns)", undo)


def _apply_gc(a: _Applier) -> None:
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    frozen = gc.get_freeze_count()

    def undo() -> None:
        gc.unfreeze()
        if was_enabled:
            gc.enable()

    a.ok("freeze_gc", "true", f"{frozen} objects frozen, automatic gc disabled", undo)


def _apply_switch_interval(a: _Applier, interval_s: float) -> None:
    name, requested = "switch_interval_s", repr(interval_s)
    previous = sys.getswitchinterval()
    try:
        sys.setswitchinterval(interval_s)
    except ValueError as e:
        a.fail(name, requested, f"sys.setswitchinterval refused it: {e}", errno.EINVAL)
        return
    actual_ms, previous_ms = sys.getswitchinterval() * 1e3, previous * 1e3

    def undo() -> None:
        sys.setswitchinterval(previous)

    a.ok(
        name, requested, f"GIL switch interval {actual_ms:.3f} ms (was {previous_ms:.3f} ms)", undo
    )


def apply_realtime(options: RealtimeOptions) -> RealtimeReport:
    """Apply each requested option in the calling thread; never raises for an OS refusal.

    Order: CPU affinity, mlockall (faults every page in, slow), timer slack, SCHED_FIFO, then
    the interpreter-wide gc freeze and switch interval. Call it from the thread that will run
    the loop. Options left at None/False are not touched and not reported.
    """
    a = _Applier()
    if options.cpu_affinity is not None:
        _apply_affinity(a, options.cpu_affinity)
    if options.lock_memory:
        _apply_mlockall(a)
    if options.timer_slack_ns is not None:
        _apply_timer_slack(a, options.timer_slack_ns)
    if options.sched_fifo_priority is not None:
        _apply_fifo(a, options.sched_fifo_priority)
    if options.freeze_gc:
        _apply_gc(a)
    if options.switch_interval_s is not None:
        _apply_switch_interval(a, options.switch_interval_s)
    return RealtimeReport(tuple(a.results), tuple(a.undo))


@contextmanager
def realtime(options: RealtimeOptions) -> Iterator[RealtimeReport]:
    """Apply ``options`` for the duration of a ``with`` block, restoring them on exit."""
    report = apply_realtime(options)
    try:
        yield report
    finally:
        report.restore()
