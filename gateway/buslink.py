"""The CAN link: faults that make the bus unusable, and reopening it with bounded backoff.

A *link fault* is a send or receive that fails because the interface cannot carry frames:

- ``ENETDOWN``: the interface is down (``ip link set can0 down``); a raw socket reports it
  once on receive, and every send fails with it while the link is down;
- ``ENOBUFS``: the interface's TX queue is full (the controller cannot get its frames out:
  no ACK, bus-off, a saturated bus; python-can #2004);
- ``ENODEV`` / ``ENXIO``: the interface is gone (a USB adapter unplugged).

Every fault trips the gateway (:mod:`gateway.safety`, the valve goes to its safe state) and
marks the link down; the loop then reopens the bus after ``bus.reopen_backoff_initial_s``,
doubling the wait after each failed attempt up to ``bus.reopen_backoff_max_s`` (the series
restarts once the link has stayed up that long). An attempt succeeds when the interface is
administratively up (``/sys/class/net/<channel>/flags``) and the bus opens. Reopening never
re-enables the valve: the trip stays latched until the PLC's reset sequence.

:class:`BusLink` is shared by the loop thread (sends, :meth:`BusLink.poll`) and the receive
thread; the receive thread shuts down the buses it stopped reading (:meth:`take_retired`).
"""

from __future__ import annotations

import errno
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can

log = logging.getLogger(__name__)

LINK_ERRNOS: dict[int, str] = {
    errno.ENETDOWN: "ENETDOWN",
    errno.ENOBUFS: "ENOBUFS",
    errno.ENODEV: "ENODEV",
    errno.ENXIO: "ENXIO",
}
"""errno values that mean the link (not one frame) failed."""

IFF_UP = 0x1


def link_errno(error: BaseException) -> int | None:
    """The link errno behind ``error`` (python-can's ``error_code``, an OSError's ``errno``,
    or those of its cause), None if it is not a link fault."""
    seen: BaseException | None = error
    for _ in range(3):
        if seen is None:
            break
        for attr in ("error_code", "errno"):
            code = getattr(seen, attr, None)
            if isinstance(code, int) and code in LINK_ERRNOS:
                return code
        seen = seen.__cause__ or seen.__context__
    return None


def sysfs_link_up(channel: str, root: Path = Path("/sys/class/net")) -> Callable[[], bool]:
    """A check that ``channel`` exists and is administratively up (IFF_UP)."""

    def up() -> bool:
        try:
            flags = int((root / channel / "flags").read_text().strip(), 16)
        except (OSError, ValueError):
            return False
        return bool(flags & IFF_UP)

    return up


@dataclass(frozen=True, slots=True)
class Backoff:
    """Bounded exponential backoff: ``initial_s * factor**attempt``, at most ``max_s``."""

    initial_s: float = 0.1
    max_s: float = 5.0
    factor: float = 2.0

    def delay_s(self, attempt: int) -> float:
        """The wait before attempt number ``attempt`` (0-based), s."""
        return float(min(self.max_s, self.initial_s * self.factor ** min(attempt, 64)))


class BusLink:
    """The current bus, whether the link is up, and its reopening.

    Args:
        bus: the open bus (the caller keeps owning it).
        backoff: the reopen waits.
        clock: a monotonic clock, s.
        opener: opens a new bus (None: resume on the same bus once the link is up again).
        link_up: whether the interface can carry frames (None: assumed up).
        on_change: called with (down reason or None, faults, reopens) on every change.
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        backoff: Backoff,
        clock: Callable[[], float],
        opener: Callable[[], can.BusABC] | None = None,
        link_up: Callable[[], bool] | None = None,
        on_change: Callable[[str | None, int, int], None] | None = None,
    ) -> None:
        self._lock = threading.Lock()
        self._bus = bus
        self._original = bus
        self.backoff = backoff
        self._clock = clock
        self._opener = opener
        self._link_up = link_up
        self._on_change = on_change
        self.generation = 0
        """Increments at every reopen: a reader holding an older bus must switch."""
        self.down: str | None = None
        """Why the link is down (``send: ENETDOWN (...)``), None while it is up."""
        self.faults = 0
        self.reopens = 0
        self.attempts = 0
        """Reopen attempts that failed since the link last came up."""
        self.next_try_s: float | None = None
        self._attempt = 0
        self._up_since_s = clock()
        self._retired: list[can.BusABC] = []

    @property
    def bus(self) -> can.BusABC:
        """The bus to use now."""
        return self._bus

    def fault(self, error: BaseException, where: str) -> bool:
        """A send or receive failed with a link errno: the link is down. False if it already
        was (the fault is then not counted again)."""
        code = link_errno(error)
        name = LINK_ERRNOS.get(code, type(error).__name__) if code is not None else "error"
        with self._lock:
            if self.down is not None:
                return False
            now = self._clock()
            if now - self._up_since_s >= self.backoff.max_s:
                self._attempt = 0  # it had been up a while: start the series again
            delay = self.backoff.delay_s(self._attempt)
            self._attempt += 1
            self.down = f"{where}: {name} ({error})"
            self.faults += 1
            self.next_try_s = now + delay
            down, faults, reopens = self.down, self.faults, self.reopens
        log.error("CAN link fault, %s; reopening in %.2f s", down, delay)
        self._changed(down, faults, reopens)
        return True

    def poll(self) -> bool:
        """Reopen the bus if the link is down and its wait is over (loop thread, per tick).
        True if the bus was reopened now."""
        with self._lock:
            if self.down is None or self.next_try_s is None:
                return False
            now = self._clock()
            if now < self.next_try_s:
                return False
            problem: str | None = None
            new = self._bus
            if self._link_up is not None and not self._link_up():
                problem = "the interface is not up"
            elif self._opener is not None:
                try:
                    new = self._opener()
                except Exception as e:  # any failure to open is one failed attempt
                    problem = f"{type(e).__name__}: {e}"
            if problem is not None:
                delay = self.backoff.delay_s(self._attempt)
                self._attempt += 1
                self.attempts += 1
                self.next_try_s = now + delay
                if self.attempts in (1, 10, 100) or self.attempts % 1000 == 0:
                    log.warning(
                        "CAN link still down (%s), attempt %d; next in %.2f s",
                        problem,
                        self.attempts,
                        delay,
                    )
                return False
            old, self._bus = self._bus, new
            if old is not new:
                self._retired.append(old)
            self.generation += 1
            was = self.down
            self.down = None
            self.next_try_s = None
            self.attempts = 0
            self.reopens += 1
            self._up_since_s = now
            faults, reopens = self.faults, self.reopens
        log.warning("CAN link reopened after %s (the trip stays latched until a reset)", was)
        self._changed(None, faults, reopens)
        return True

    def take_retired(self) -> list[can.BusABC]:
        """Buses replaced by a reopen, for the thread that stopped reading them to shut
        down (the caller's own bus among them: its later ``shutdown()`` is a no-op)."""
        with self._lock:
            out = list(self._retired)
            self._retired.clear()
            return out

    def close(self) -> None:
        """Shut down every replaced bus and the one in use if this link opened it (not the
        one it was given: the caller shuts that down)."""
        buses = self.take_retired()
        with self._lock:
            if self._bus is not self._original:
                buses.append(self._bus)
        for b in buses:
            try:
                b.shutdown()
            except Exception:  # closing is best effort
                log.exception("shutting down a reopened bus failed")

    def _changed(self, down: str | None, faults: int, reopens: int) -> None:
        if self._on_change is not None:
            self._on_change(down, faults, reopens)
