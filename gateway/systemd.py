"""systemd service integration: sd_notify over ``$NOTIFY_SOCKET`` and the watchdog policy.

No dependency on python-systemd. A notification is one unix datagram of newline-separated
``KEY=VALUE`` assignments sent to the socket named by ``$NOTIFY_SOCKET`` (a path, or an abstract
socket name when it starts with ``@``). Sending never blocks (``MSG_DONTWAIT``) and never
raises: it returns False and logs one warning, because the watchdog ping is sent from the loop.

The watchdog (``WatchdogSec=`` in the unit) expects ``WATCHDOG=1`` at least every
``$WATCHDOG_USEC`` microseconds; :class:`WatchdogPolicy` pings at half that interval, and only
while the loop is alive and on time, so a stalled or overrunning loop gets the service killed
and restarted (``Restart=on-failure``).
"""

from __future__ import annotations

import logging
import os
import socket
import string
from collections.abc import Mapping

from gateway.loop import TickStats

_log = logging.getLogger(__name__)

NS_PER_US = 1_000
_KEY_CHARS = frozenset(string.ascii_uppercase + string.digits + "_")


def notify_socket_address(environ: Mapping[str, str] | None = None) -> str | None:
    """Return the ``$NOTIFY_SOCKET`` address to send to, or None when not run by systemd.

    A leading ``@`` names an abstract-namespace socket and is turned into a NUL byte.
    Only ``AF_UNIX`` addresses (an absolute path or ``@name``) are supported.
    """
    env = os.environ if environ is None else environ
    address = env.get("NOTIFY_SOCKET", "")
    if not address:
        return None
    if address.startswith("@"):
        return "\0" + address[1:]
    if address.startswith("/"):
        return address
    _log.warning("sd_notify: unsupported NOTIFY_SOCKET address %r (need a path or @name)", address)
    return None


def format_message(fields: Mapping[str, str | int]) -> bytes:
    """Encode ``{"READY": 1, "STATUS": "..."}`` as ``b"READY=1\\nSTATUS=..."`` (UTF-8).

    Keys must be upper-case ``[A-Z0-9_]``; newlines in values are replaced by spaces, since a
    newline would start a new assignment.
    """
    if not fields:
        raise ValueError("an sd_notify message needs at least one field")
    lines = []
    for key, value in fields.items():
        if not key or not all(c in _KEY_CHARS for c in key):
            raise ValueError(f"invalid sd_notify key {key!r}")
        text = str(value).replace("\r", " ").replace("\n", " ")
        lines.append(f"{key}={text}")
    return "\n".join(lines).encode("utf-8")


class Notifier:
    """Sends sd_notify messages to ``$NOTIFY_SOCKET`` (read once, at construction).

    When the variable is unset (not started by systemd) every method is a no-op returning
    False. Each method returns True when the datagram was sent. Not thread-safe; use it from
    one thread (the loop's).
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        self.address = notify_socket_address(environ)
        self._sock: socket.socket | None = None
        self._warned = False
        self.sent = 0
        self.failed = 0

    @property
    def enabled(self) -> bool:
        """True when there is a notify socket to talk to."""
        return self.address is not None

    def send(self, fields: Mapping[str, str | int]) -> bool:
        """Send one message made of ``fields``; return True on success, never raise OSError."""
        if self.address is None:
            return False
        data = format_message(fields)
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(data, socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL, self.address)
        except OSError as e:
            self.failed += 1
            if not self._warned:
                self._warned = True
                why = "further failures not logged"
                _log.warning("sd_notify to %r failed: %s (%s)", self.address, e, why)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """Tell systemd start-up is complete (``READY=1``, optional ``STATUS=``)."""
        fields: dict[str, str | int] = {"READY": 1}
        if status is not None:
            fields["STATUS"] = status
        return self.send(fields)

    def watchdog(self) -> bool:
        """Ping the service watchdog (``WATCHDOG=1``)."""
        return self.send({"WATCHDOG": 1})

    def status(self, text: str) -> bool:
        """Set the free-form status shown by ``systemctl status`` (``STATUS=``)."""
        return self.send({"STATUS": text})

    def stopping(self, status: str | None = None) -> bool:
        """Tell systemd the service is shutting down (``STOPPING=1``)."""
        fields: dict[str, str | int] = {"STOPPING": 1}
        if status is not None:
            fields["STATUS"] = status
        return self.send(fields)

    def close(self) -> None:
        """Close the socket (a later send reopens it)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval_ns(environ: Mapping[str, str] | None = None) -> int | None:
    """Return the ping interval in ns (half of ``$WATCHDOG_USEC``), None when no watchdog.

    Like ``sd_watchdog_enabled``: None when ``WATCHDOG_USEC`` is unset or not a positive
    integer (us), or when ``WATCHDOG_PID`` is set and names another process.
    """
    env = os.environ if environ is None else environ
    usec_text = env.get("WATCHDOG_USEC", "")
    try:
        usec = int(usec_text)
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid_text = env.get("WATCHDOG_PID")
    if pid_text:
        try:
            if int(pid_text) != os.getpid():
                return None
        except ValueError:
            return None
    return usec * NS_PER_US // 2


class WatchdogPolicy:
    """Decides when to send ``WATCHDOG=1``: only while the loop is alive and on time.

    Healthy means: a tick has run, the last one was due within ``max_silence_periods`` loop
    periods of ``now_ns``, and its overrun streak is below ``max_overrun_streak``. A ping is
    due when healthy and ``interval_ns`` has passed since the previous ping (the first is due
    at once). All times are ns on the loop clock.

    Args:
        interval_ns: ping interval, ns (:func:`watchdog_interval_ns`).
        period_ns: loop period, ns.
        max_silence_periods: how many periods without a tick still count as alive.
        max_overrun_streak: this many consecutive overruns stop the pings.
    """

    def __init__(
        self,
        interval_ns: int,
        period_ns: int,
        max_silence_periods: int = 3,
        max_overrun_streak: int = 5,
    ) -> None:
        if interval_ns <= 0 or period_ns <= 0:
            raise ValueError("interval_ns and period_ns must be > 0")
        if max_silence_periods < 1 or max_overrun_streak < 1:
            raise ValueError("max_silence_periods and max_overrun_streak must be >= 1")
        self.interval_ns = interval_ns
        self.period_ns = period_ns
        self.max_silence_periods = max_silence_periods
        self.max_overrun_streak = max_overrun_streak
        self.last_ping_ns: int | None = None

    def healthy(self, now_ns: int, last: TickStats | None) -> bool:
        """True when the loop has ticked recently and is not in an overrun streak."""
        if last is None:
            return False
        if now_ns - last.deadline_ns > self.max_silence_periods * self.period_ns:
            return False
        return last.overrun_streak < self.max_overrun_streak

    def due(self, now_ns: int, last: TickStats | None) -> bool:
        """True when a ping should be sent now; marks it sent (call :meth:`Notifier.watchdog`)."""
        if not self.healthy(now_ns, last):
            return False
        if self.last_ping_ns is not None and now_ns - self.last_ping_ns < self.interval_ns:
            return False
        self.last_ping_ns = now_ns
        return True
