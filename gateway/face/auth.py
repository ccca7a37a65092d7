"""Face users: scrypt password hashes (PHC style) and their verification, in constant time.

A hash looks like ``$scrypt$ln=15,r=8,p=1$<salt b64>$<hash b64>``: ``2**ln`` is scrypt's CPU/
memory cost N. Passwords are never stored, logged or echoed; only hashes live in the config.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import hmac
import logging
import os
import re
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from gateway.config import PASSWORD_HASH_PATTERN, USER_NAME_PATTERN
from gateway.errors import ConfigError

DEFAULT_LN = 15
"""log2 of scrypt's N for new hashes (32768: about 50 ms and 32 MiB a check)."""

_HASH_RE = re.compile(PASSWORD_HASH_PATTERN)
_NAME_RE = re.compile(USER_NAME_PATTERN)
_PARAMS_RE = re.compile(r"^\$scrypt\$ln=(\d+),r=(\d+),p=(\d+)\$([^$]+)\$([^$]+)$")
_DK_LEN = 32


def hash_password(password: str, *, ln: int = DEFAULT_LN, r: int = 8, p: int = 1) -> str:
    """A new salted scrypt hash of ``password`` (PHC style string)."""
    if not password:
        raise ValueError("empty password")
    if not 10 <= ln <= 20:
        raise ValueError("ln must be 10..20")
    salt = os.urandom(16)
    dk = hashlib.scrypt(
        password.encode("utf-8"),
        salt=salt,
        n=1 << ln,
        r=r,
        p=p,
        maxmem=256 * (1 << ln) * r + (1 << 20),
        dklen=_DK_LEN,
    )
    b64 = base64.b64encode
    return f"$scrypt$ln={ln},r={r},p={p}${b64(salt).decode()}${b64(dk).decode()}"


def verify_password(password: str, encoded: str) -> bool:
    """True if ``password`` matches the hash; a malformed hash never matches (never raises)."""
    m = _PARAMS_RE.match(encoded)
    if m is None or _HASH_RE.match(encoded) is None:
        return False
    ln, r, p = (int(m.group(i)) for i in (1, 2, 3))
    if not (10 <= ln <= 20 and 1 <= r <= 32 and 1 <= p <= 16):
        return False
    try:
        salt = base64.b64decode(m.group(4), validate=True)
        want = base64.b64decode(m.group(5), validate=True)
        if len(want) != _DK_LEN or len(salt) < 16:
            return False  # a truncated hash must not match on its prefix
        got = hashlib.scrypt(
            password.encode("utf-8"),
            salt=salt,
            n=1 << ln,
            r=r,
            p=p,
            maxmem=256 * (1 << ln) * r + (1 << 20),
            dklen=len(want),
        )
    except (ValueError, MemoryError):
        return False
    return hmac.compare_digest(got, want)


@dataclass(frozen=True)
class UserTable:
    """User name -> password hash. Checking an unknown user costs as much as a known one."""

    hashes: dict[str, str]

    def check(self, name: str | None, password: str | None) -> bool:
        """True if ``name`` exists and ``password`` is its password."""
        if name is None or password is None:
            return False
        encoded = self.hashes.get(name)
        if encoded is None:
            verify_password(password, _DUMMY_HASH)  # same cost: no user enumeration by timing
            return False
        return verify_password(password, encoded)


_DUMMY_HASH = (
    "$scrypt$ln=15,r=8,p=1$AAAAAAAAAAAAAAAAAAAAAA==$AAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA="
)


def parse_users_file(text: str, source: str) -> dict[str, str]:
    """``name:hash`` lines (``#`` comments, blank lines allowed) -> {name: hash}.

    Raises:
        ConfigError: naming the file and line of every bad entry (never echoing a hash).
    """
    users: dict[str, str] = {}
    problems: list[str] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, encoded = line.partition(":")
        if not sep:
            problems.append(f"{source}:{number}: expected 'name:password_hash'")
        elif _NAME_RE.match(name) is None:
            problems.append(f"{source}:{number}: bad user name")
        elif _HASH_RE.match(encoded) is None:
            problems.append(
                f"{source}:{number}: user {name!r}: not a password hash "
                "(make one with `reclaimer-gateway face --hash-password`)"
            )
        elif name in users:
            problems.append(f"{source}:{number}: user {name!r} listed twice")
        else:
            users[name] = encoded
    if problems:
        raise ConfigError(problems)
    return users


def load_users(inline: Iterable[tuple[str, str]], users_file: Path | None) -> UserTable:
    """The user table from the config's users and the optional users file.

    Raises:
        ConfigError: the file is unreadable or malformed, or a user is defined twice.
    """
    users = dict(inline)
    if users_file is not None:
        try:
            text = users_file.read_text(encoding="utf-8")
        except OSError as e:
            raise ConfigError([f"face.opcua.users_file: {users_file}: {e.strerror}"]) from e
        except UnicodeDecodeError as e:
            raise ConfigError([f"face.opcua.users_file: {users_file}: not UTF-8 text"]) from e
        for name, encoded in parse_users_file(text, str(users_file)).items():
            if name in users:
                raise ConfigError(
                    [f"face.opcua.users_file: {users_file}: user {name!r} is also in the config"]
                )
            users[name] = encoded
    return UserTable(users)


class LoginThrottle:
    """Growing delays for a client (peer address) whose logins fail: after ``n`` failures in a
    row its next login is not checked before ``min(initial_s * 2**(n-1), max_s)`` s from the
    last failure. A success clears the client; so does a quiet spell (no login failing) of
    ``forget_s`` s once its delay has run out.

    Args:
        initial_s: delay after the first failure, s.
        max_s: the cap on the delay, s.
        clock: monotonic clock, s (injectable).
        max_clients: clients remembered at most (the longest-quiet are forgotten first).
        forget_s: the quiet spell after which a client's failures are forgotten, s
            (default: ``max(2 * max_s, 60)``).
    """

    def __init__(
        self,
        initial_s: float,
        max_s: float,
        *,
        clock: Callable[[], float] = time.monotonic,
        max_clients: int = 10_000,
        forget_s: float | None = None,
    ) -> None:
        if not 0.0 < initial_s <= max_s:
            raise ValueError("need 0 < initial_s <= max_s")
        self.initial_s = initial_s
        self.max_s = max_s
        self.forget_s = max(2.0 * max_s, 60.0) if forget_s is None else forget_s
        self.clock = clock
        self.max_clients = max_clients
        self._failures: dict[str, tuple[int, float]] = {}  # client -> (count, last failure s)

    def _current(self, client: str) -> tuple[int, float] | None:
        entry = self._failures.get(client)
        if entry is not None and self.clock() - entry[1] > self.delay_s(entry[0]) + self.forget_s:
            del self._failures[client]
            return None
        return entry

    def failures(self, client: str) -> int:
        """Failed logins in a row from ``client`` (0 once forgotten)."""
        entry = self._current(client)
        return 0 if entry is None else entry[0]

    def delay_s(self, failures: int) -> float:
        """The delay after ``failures`` failures in a row, s."""
        if failures <= 0:
            return 0.0
        return min(self.initial_s * 2.0 ** min(failures - 1, 60), self.max_s)

    def wait_s(self, client: str) -> float:
        """How long ``client``'s next login must still wait, s (0: check it now)."""
        entry = self._current(client)
        if entry is None:
            return 0.0
        count, last = entry
        return max(0.0, last + self.delay_s(count) - self.clock())

    def failed(self, client: str) -> float:
        """Count a failed login; return the delay now imposed on ``client``, s."""
        count = self.failures(client) + 1
        self._failures.pop(client, None)
        self._failures[client] = (count, self.clock())  # re-inserted: dict order = recency
        while len(self._failures) > self.max_clients:
            del self._failures[next(iter(self._failures))]
        return self.delay_s(count)

    def succeeded(self, client: str) -> None:
        """A good login: ``client`` starts afresh."""
        self._failures.pop(client, None)


@dataclass
class _Kind:
    window_start_s: float
    logged: int = 0
    suppressed: int = 0


class RefusalLog:
    """One WARNING line per refusal, at most ``burst`` lines per ``window_s`` s for each kind of
    refusal; the rest are counted and summarised in one line when the next window opens.

    Args:
        logger: where the lines go.
        burst: lines per kind and window.
        window_s: the window, s.
        clock: monotonic clock, s (injectable).
    """

    def __init__(
        self,
        logger: logging.Logger,
        *,
        burst: int = 10,
        window_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.logger = logger
        self.burst = burst
        self.window_s = window_s
        self.clock = clock
        self._kinds: dict[str, _Kind] = {}
        self.total: dict[str, int] = {}
        """Refusals seen per kind (logged or not)."""

    def refuse(self, kind: str, message: str, *args: object) -> None:
        """Log one refusal of ``kind`` (a %-style ``message``), unless its kind floods."""
        now = self.clock()
        self.total[kind] = self.total.get(kind, 0) + 1
        k = self._kinds.get(kind)
        if k is None or now - k.window_start_s >= self.window_s:
            if k is not None and k.suppressed:
                self.logger.warning(
                    "%d more %s refusal(s) not logged in the last %.0f s",
                    k.suppressed,
                    kind,
                    self.window_s,
                )
            k = self._kinds[kind] = _Kind(now)
        if k.logged < self.burst:
            k.logged += 1
            self.logger.warning(message, *args, stacklevel=2)
            if k.logged == self.burst:
                self.logger.warning(
                    "%s refusals: at most %d lines per %.0f s; the rest are counted",
                    kind,
                    self.burst,
                    self.window_s,
                )
        else:
            k.suppressed += 1


@dataclass
class PasswordChecker:
    """Checks passwords on one worker thread (scrypt is slow on purpose and must never run on
    the event loop), one login at a time per client, each after its :class:`LoginThrottle` wait.

    A waiting or checking login holds nothing but its own coroutine: other clients' logins and
    everything else on the event loop go on.
    """

    users: UserTable
    throttle: LoginThrottle
    _executor: ThreadPoolExecutor = field(
        default_factory=lambda: ThreadPoolExecutor(1, thread_name_prefix="face-password")
    )
    _locks: dict[str, tuple[asyncio.Lock, int]] = field(default_factory=dict)
    checks: int = 0
    """Passwords checked (scrypt runs)."""
    throttled: int = 0
    """Logins that had to wait for their client's throttle."""

    async def check(self, client: str, name: str | None, password: str | None) -> bool:
        """True if ``name``/``password`` is a user; waits out ``client``'s throttle first and
        counts the outcome for it. Never blocks the event loop.

        A caller that gives up (cancelled: its connection dropped) while the check runs does
        not free its client: the outcome still counts, and the client's next login waits for it.
        """
        entry = self._locks.get(client)
        lock = asyncio.Lock() if entry is None else entry[0]
        self._locks[client] = (lock, 1 if entry is None else entry[1] + 1)
        try:
            await lock.acquire()
        except BaseException:
            self._leave(client)
            raise
        try:
            wait = self.throttle.wait_s(client)
            if wait > 0.0:
                self.throttled += 1
                await asyncio.sleep(wait)
            fut = asyncio.get_running_loop().run_in_executor(
                self._executor, self.users.check, name, password
            )
        except BaseException:
            lock.release()
            self._leave(client)
            raise
        self.checks += 1

        def done(f: asyncio.Future[bool]) -> None:
            ok = not f.cancelled() and f.exception() is None and f.result()
            if ok:
                self.throttle.succeeded(client)
            else:
                self.throttle.failed(client)
            lock.release()
            self._leave(client)

        fut.add_done_callback(done)
        return bool(await asyncio.shield(fut))

    def _leave(self, client: str) -> None:
        lock, waiting = self._locks[client]
        if waiting <= 1:
            del self._locks[client]
        else:
            self._locks[client] = (lock, waiting - 1)

    def close(self) -> None:
        """Stop the worker thread (a check under way finishes; queued ones are dropped)."""
        self._executor.shutdown(wait=False, cancel_futures=True)
