"""gateway.realtime: options applied only when asked, each failure a warning, never a crash."""

from __future__ import annotations

import errno
import gc
import logging
import os
import sys
from dataclasses import dataclass

import pytest

from gateway import realtime
from gateway.realtime import RealtimeOptions, apply_realtime, options_from_config

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux APIs")


def warnings_of(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def test_nothing_requested_touches_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    def forbidden(*args: object) -> None:
        raise AssertionError("must not be called")

    monkeypatch.setattr(os, "sched_setscheduler", forbidden)
    monkeypatch.setattr(os, "sched_setaffinity", forbidden)
    monkeypatch.setattr(realtime, "_call_mlockall", forbidden)
    monkeypatch.setattr(realtime, "_call_set_timer_slack", forbidden)
    interval = sys.getswitchinterval()
    report = apply_realtime(RealtimeOptions())
    assert report.results == () and report.applied == () and report.failed == ()
    assert gc.isenabled() and sys.getswitchinterval() == interval
    report.restore()


def test_sched_fifo_without_permission_is_a_warning(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(pid: int, policy: int, param: os.sched_param) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with caplog.at_level(logging.WARNING, logger="gateway.realtime"):
        report = apply_realtime(RealtimeOptions(sched_fifo_priority=50))
    assert report.failed == ("sched_fifo_priority",)
    result = report.results[0]
    assert result.errno == errno.EPERM and not result.applied
    (message,) = warnings_of(caplog)
    assert "sched_fifo_priority=50" in message
    assert "errno 1 EPERM" in message and "CAP_SYS_NICE" in message


def test_sched_fifo_applied_then_restored(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[int, int, int]] = []

    def record(pid: int, policy: int, param: os.sched_param) -> None:
        calls.append((pid, policy, param.sched_priority))

    monkeypatch.setattr(os, "sched_setscheduler", record)
    previous_policy = os.sched_getscheduler(0)
    with realtime.realtime(RealtimeOptions(sched_fifo_priority=42)) as report:
        assert report.applied == ("sched_fifo_priority",)
        assert calls == [(0, os.SCHED_FIFO, 42)]
    assert calls[1][:2] == (0, previous_policy)


@linux_only
def test_sched_fifo_priority_out_of_range_is_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    policy = os.sched_getscheduler(0)
    with caplog.at_level(logging.WARNING, logger="gateway.realtime"):
        report = apply_realtime(RealtimeOptions(sched_fifo_priority=1000))  # real call
    assert report.failed == ("sched_fifo_priority",)
    assert report.results[0].errno == errno.EINVAL
    assert "errno 22 EINVAL" in warnings_of(caplog)[0]
    assert os.sched_getscheduler(0) == policy


def test_sched_fifo_missing_on_platform(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.delattr(os, "sched_setscheduler", raising=False)
    monkeypatch.delattr(os, "sched_getscheduler", raising=False)
    with caplog.at_level(logging.WARNING, logger="gateway.realtime"):
        report = apply_realtime(RealtimeOptions(sched_fifo_priority=10))
    assert report.results[0].errno == errno.ENOSYS
    assert "ENOSYS" in warnings_of(caplog)[0]


@linux_only
def test_cpu_affinity_real_apply_restore_and_invalid_cpu(
    caplog: pytest.LogCaptureFixture,
) -> None:
    before = os.sched_getaffinity(0)
    first = min(before)
    with realtime.realtime(RealtimeOptions(cpu_affinity=(first,))) as report:
        assert report.applied == ("cpu_affinity",)
        assert os.sched_getaffinity(0) == {first}
    assert os.sched_getaffinity(0) == before

    with caplog.at_level(logging.WARNING, logger="gateway.realtime"):
        report = apply_realtime(RealtimeOptions(cpu_affinity=(4095,)))
    assert report.failed == ("cpu_affinity",)
    assert report.results[0].errno == errno.EINVAL
    message = warnings_of(caplog)[0]
    assert "cpu_affinity=4095" in message and "errno 22" in message
    assert os.sched_getaffinity(0) == before


def test_mlockall_failure_is_a_warning_with_hint(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    flags: list[int] = []

    def fail(f: int) -> int:
        flags.append(f)
        return errno.ENOMEM

    monkeypatch.setattr(realtime, "_call_mlockall", fail)
    with caplog.at_level(logging.WARNING, logger="gateway.realtime"):
        report = apply_realtime(RealtimeOptions(lock_memory=True))
    assert flags == [realtime.MCL_CURRENT | realtime.MCL_FUTURE]
    assert report.failed == ("lock_memory",)
    message = warnings_of(caplog)[0]
    assert "lock_memory" in message and "errno 12 ENOMEM" in message
    assert "LimitMEMLOCK" in message


def test_mlockall_success_is_undone_by_munlockall(monkeypatch: pytest.MonkeyPatch) -> None:
    unlocked: list[bool] = []

    def munlockall() -> int:
        unlocked.append(True)
        return 0

    monkeypatch.setattr(realtime, "_call_mlockall", lambda f: 0)
    monkeypatch.setattr(realtime, "_call_munlockall", munlockall)
    report = apply_realtime(RealtimeOptions(lock_memory=True))
    assert report.applied == ("lock_memory",)
    report.restore()
    assert unlocked == [True]


def test_mcl_flags_match_linux_x86_and_arm() -> None:
    if os.uname().machine in ("x86_64", "aarch64", "armv7l", "i686"):
        assert (realtime.MCL_CURRENT, realtime.MCL_FUTURE) == (1, 2)


def test_restore_failure_is_logged_not_raised(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(realtime, "_call_mlockall", lambda f: 0)
    monkeypatch.setattr(realtime, "_call_munlockall", lambda: errno.EPERM)
    report = apply_realtime(RealtimeOptions(lock_memory=True))
    with caplog.at_level(logging.WARNING, logger="gateway.realtime"):
        report.restore()
    assert "munlockall" in warnings_of(caplog)[0]


def test_gc_frozen_and_disabled_then_reenabled() -> None:
    assert gc.isenabled()
    with realtime.realtime(RealtimeOptions(freeze_gc=True)) as report:
        assert report.applied == ("freeze_gc",)
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_switch_interval_set_for_the_loop_and_restored(caplog: pytest.LogCaptureFixture) -> None:
    previous = sys.getswitchinterval()
    with realtime.realtime(RealtimeOptions(switch_interval_s=0.0005)) as report:
        assert report.applied == ("switch_interval_s",)
        assert sys.getswitchinterval() == pytest.approx(0.0005)
    assert sys.getswitchinterval() == previous
    with caplog.at_level(logging.WARNING, logger="gateway.realtime"):
        bad = apply_realtime(RealtimeOptions(switch_interval_s=-1.0))
    assert bad.failed == ("switch_interval_s",)
    assert "switch_interval_s=-1.0" in warnings_of(caplog)[0]
    assert sys.getswitchinterval() == previous


@linux_only
def test_timer_slack_real_apply_and_restore(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    before = realtime._read_timer_slack_ns()
    assert before is not None and before > 0
    with realtime.realtime(RealtimeOptions(timer_slack_ns=1)) as report:
        assert report.applied == ("timer_slack_ns",)
        assert realtime._read_timer_slack_ns() == 1
    assert realtime._read_timer_slack_ns() == before

    monkeypatch.setattr(realtime, "_call_set_timer_slack", lambda ns: errno.EINVAL)
    with caplog.at_level(logging.WARNING, logger="gateway.realtime"):
        report = apply_realtime(RealtimeOptions(timer_slack_ns=1))
    assert report.failed == ("timer_slack_ns",) and "PR_SET_TIMERSLACK" in warnings_of(caplog)[0]


def test_context_manager_restores_on_exception() -> None:
    previous = sys.getswitchinterval()
    with (
        pytest.raises(RuntimeError),
        realtime.realtime(RealtimeOptions(freeze_gc=True, switch_interval_s=0.001)),
    ):
        raise RuntimeError("loop failed")
    assert gc.isenabled() and sys.getswitchinterval() == previous


def test_all_failures_together_never_raise(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    monkeypatch.setattr(realtime, "_call_mlockall", lambda f: errno.EPERM)
    monkeypatch.setattr(realtime, "_call_set_timer_slack", lambda ns: errno.EPERM)
    options = RealtimeOptions(
        sched_fifo_priority=80, cpu_affinity=(0,), lock_memory=True, timer_slack_ns=1
    )
    report = apply_realtime(options)
    assert set(report.failed) == {
        "sched_fifo_priority",
        "cpu_affinity",
        "lock_memory",
        "timer_slack_ns",
    }
    assert all(r.errno == errno.EPERM for r in report.results)
    as_dict = report.as_dict()
    assert as_dict["lock_memory"]["applied"] is False
    report.restore()


@dataclass(frozen=True)
class FakeRealtimeConfig:
    sched_fifo_priority: int | None = 70
    cpu_affinity: list[int] | None = None
    lock_memory: bool = True
    freeze_gc: bool = False
    switch_interval_s: float | None = 0.0005


def test_options_from_config() -> None:
    opts = options_from_config(FakeRealtimeConfig(cpu_affinity=[1]))
    assert opts == RealtimeOptions(
        sched_fifo_priority=70,
        cpu_affinity=(1,),
        lock_memory=True,
        freeze_gc=False,
        switch_interval_s=0.0005,
        timer_slack_ns=None,
    )
