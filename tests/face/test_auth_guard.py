"""The face's login defences on their own: password checks off the event loop, the per-client
throttle, and the rate-limited refusal log."""

from __future__ import annotations

import asyncio
import itertools
import logging
import time
from typing import Any

import pytest

from gateway.face.auth import LoginThrottle, PasswordChecker, RefusalLog, UserTable
from tests.face.conftest import PASSWORD


class FakeClock:
    """A settable monotonic clock, s."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


async def _loop_lag_while(work: asyncio.Future[Any], step_s: float = 0.01) -> float:
    """The longest the event loop was late for a ``step_s`` sleep while ``work`` ran, s."""
    worst = 0.0
    last = time.perf_counter()
    while not work.done():
        await asyncio.sleep(step_s)
        now = time.perf_counter()
        worst = max(worst, now - last - step_s)
        last = now
    return worst


def test_password_checks_run_off_the_event_loop(password_hash: str) -> None:
    """Several scrypt checks (each tens to hundreds of ms) leave the loop responsive; checked
    inline they would stall it for at least one whole check."""
    users = UserTable({"scada": password_hash})
    t0 = time.perf_counter()
    assert not users.check("scada", "wrong")
    one_check_s = time.perf_counter() - t0
    checker = PasswordChecker(users, LoginThrottle(0.001, 0.001))

    async def scenario() -> tuple[list[bool], float]:
        clients = [f"10.0.0.{i}" for i in range(4)]  # distinct clients: no throttle between
        work = asyncio.gather(
            *(checker.check(c, "scada", PASSWORD if i == 0 else "x") for i, c in enumerate(clients))
        )
        lag = await _loop_lag_while(work)
        return list(await work), lag

    try:
        results, lag = asyncio.run(scenario())
    finally:
        checker.close()
    assert results == [True, False, False, False]
    assert checker.checks == 4
    # The loop never waited for a check (4 inline checks would block it for 4 * one_check_s).
    assert lag < max(0.1, one_check_s / 2), (lag, one_check_s)


def test_throttle_doubles_caps_and_forgets() -> None:
    clock = FakeClock()
    t = LoginThrottle(0.5, 4.0, clock=clock)
    assert t.wait_s("a") == 0.0
    delays = [t.failed("a") for _ in range(6)]
    assert delays == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    assert t.failures("a") == 6
    assert t.wait_s("a") == pytest.approx(4.0)
    clock.t += 1.5
    assert t.wait_s("a") == pytest.approx(2.5)
    assert t.wait_s("b") == 0.0  # another client is not delayed
    clock.t += 2.5
    assert t.wait_s("a") == 0.0
    # A success starts the client afresh.
    t.failed("a")
    t.succeeded("a")
    assert t.failures("a") == 0 and t.wait_s("a") == 0.0
    # A quiet spell (after the delay ran out) forgets the failures: by default the longer
    # of twice the cap and a minute.
    for _ in range(3):
        t.failed("b")
    clock.t += 2.0 + 60.0
    assert t.failures("b") == 3
    clock.t += 0.01
    assert t.failures("b") == 0 and t.delay_s(t.failures("b")) == 0.0
    short = LoginThrottle(0.5, 4.0, clock=clock, forget_s=1.0)
    short.failed("c")
    clock.t += 1.6
    assert short.failures("c") == 0
    with pytest.raises(ValueError):
        LoginThrottle(2.0, 1.0)


def test_throttle_remembers_a_bounded_number_of_clients() -> None:
    t = LoginThrottle(1.0, 2.0, clock=FakeClock(), max_clients=3)
    for c in ("a", "b", "c", "d"):
        t.failed(c)
    assert t.failures("a") == 0  # the longest-quiet client was forgotten
    assert [t.failures(c) for c in ("b", "c", "d")] == [1, 1, 1]


def test_failed_logins_from_one_client_wait_growing_delays_others_do_not(
    password_hash: str,
) -> None:
    """Three wrong passwords in a row from one client, the next one waiting 0.2 s then 0.4 s;
    meanwhile another client's login is checked at once."""
    checker = PasswordChecker(UserTable({"scada": password_hash}), LoginThrottle(0.2, 0.4))

    async def scenario() -> tuple[list[float], float, bool]:
        stamps: list[float] = []
        t0 = time.monotonic()
        for _ in range(3):
            assert not await checker.check("10.0.0.1", "scada", "wrong")
            stamps.append(time.monotonic() - t0)
        t1 = time.monotonic()
        ok = await checker.check("10.0.0.2", "scada", PASSWORD)
        return stamps, time.monotonic() - t1, ok

    try:
        stamps, other_s, ok = asyncio.run(scenario())
    finally:
        checker.close()
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    assert gaps[0] >= 0.2 and gaps[1] >= 0.4, gaps
    assert ok
    assert checker.throttled == 2
    # The other client paid one check, no throttle wait (0.4 s would be pending for the first).
    assert checker.throttle.failures("10.0.0.2") == 0
    assert other_s < stamps[0] + 0.35, (other_s, stamps)


def test_concurrent_logins_from_one_client_are_checked_one_after_another(
    password_hash: str,
) -> None:
    """Opening many connections at once does not dodge the throttle: five concurrent wrong
    passwords from one client take at least the sum of their delays."""
    checker = PasswordChecker(UserTable({"scada": password_hash}), LoginThrottle(0.1, 0.2))

    async def scenario() -> float:
        t0 = time.monotonic()
        results = await asyncio.gather(
            *(checker.check("10.0.0.9", "scada", "wrong") for _ in range(5))
        )
        assert results == [False] * 5
        return time.monotonic() - t0

    try:
        elapsed = asyncio.run(scenario())
    finally:
        checker.close()
    assert elapsed >= 0.1 + 0.2 + 0.2 + 0.2
    assert checker.throttle.failures("10.0.0.9") == 5
    assert not checker._locks  # nothing left behind per client


def test_a_login_given_up_mid_check_still_counts(password_hash: str) -> None:
    """A client that drops its connection while its password is checked still gets the failure
    counted (and its next login waits for the check)."""
    checker = PasswordChecker(UserTable({"scada": password_hash}), LoginThrottle(5.0, 10.0))

    async def scenario() -> None:
        task = asyncio.create_task(checker.check("10.0.0.3", "scada", "wrong"))
        await asyncio.sleep(0.005)  # the check is under way on the worker thread
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        while checker._locks:  # the worker finishes the check and releases the client
            await asyncio.sleep(0.01)

    try:
        asyncio.run(scenario())
    finally:
        checker.close()
    assert checker.throttle.failures("10.0.0.3") == 1
    assert checker.throttle.wait_s("10.0.0.3") > 4.0


def test_refusal_log_is_one_warning_a_refusal_and_rate_limited(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = FakeClock()
    logger = logging.getLogger("tests.refusals")
    rl = RefusalLog(logger, burst=3, window_s=10.0, clock=clock)
    with caplog.at_level(logging.DEBUG, logger="tests.refusals"):
        for i in range(8):
            rl.refuse("login", "refused login %r", f"u{i}")
        rl.refuse("session", "refused session")
        clock.t += 10.0
        rl.refuse("login", "refused login %r", "late")
    lines = [r.getMessage() for r in caplog.records]
    assert all(r.levelno == logging.WARNING for r in caplog.records)
    assert lines == [
        "refused login 'u0'",
        "refused login 'u1'",
        "refused login 'u2'",
        "login refusals: at most 3 lines per 10 s; the rest are counted",
        "refused session",
        "5 more login refusal(s) not logged in the last 10 s",
        "refused login 'late'",
    ]
    assert rl.total == {"login": 9, "session": 1}


def test_config_bounds_the_session_limit_and_login_delays() -> None:
    from gateway.errors import ConfigError
    from gateway.sim.composed import load_sim_config, parse_sim_config

    def parse(**opcua: object) -> object:
        data = load_sim_config().model_dump(mode="json")
        data["face"]["opcua"].update(opcua)
        return parse_sim_config(data)

    cfg: Any = parse()
    o = cfg.face.opcua
    assert (o.max_sessions, o.login_delay_initial_s, o.login_delay_max_s) == (20, 0.5, 30.0)
    for bad in (
        {"max_sessions": 0},
        {"max_sessions": 1001},
        {"login_delay_initial_s": 0.0},
        {"login_delay_max_s": 3601.0},
        {"login_delay_initial_s": 2.0, "login_delay_max_s": 1.0},
    ):
        with pytest.raises(ConfigError) as e:
            parse(**bad)
        assert any("face.opcua" in p for p in e.value.problems), (bad, e.value.problems)
