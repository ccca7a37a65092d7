"""The writer: reads the producer lanes, feeds the sink, reports status.

:func:`serve` is the loop, shared by both writer modes: in a separate process (the default,
``python -m gateway.recording.writer_main``, spec as JSON on stdin, lane pipe read ends and
the status pipe inherited via ``pass_fds``) or in a thread of the gateway (tests, and the
bench's GIL comparison). The loop ends when every lane reaches EOF (the recorder stopped, or
the gateway died: its pipe ends close with it), then the file is finished.

In the process: it runs SCHED_BATCH at nice ``writer_nice`` (it must never delay the control
loop's wake-up); SIGINT is ignored (a terminal's Ctrl-C goes to the gateway, which stops the
recorder); SIGTERM (systemd stopping the unit) drains the lanes for at most ``term_drain_s``
(3 s), then finishes the file.

Status goes to the parent as JSON lines on a non-blocking pipe, at most every
``status_interval_s`` and on changes that matter; if the parent does not read, lines are
dropped (the writer never blocks on status). Times: ns monotonic; CPU in s.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import signal
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any, Final

from gateway.errors import RecordingError
from gateway.recording.settings import RecordingSettings
from gateway.recording.sink import RecordingSink

__all__ = ["StatusWriter", "main", "serve"]

_NS: Final = 1_000_000_000


class StatusWriter:
    """Non-blocking JSON-lines status sender.

    A line the pipe only partly took is always completed first (framing is never broken);
    when the reader falls behind, unsent whole lines are dropped and only the newest kept.
    """

    def __init__(self, fd: int | None) -> None:
        self.fd = fd
        self._partial = b""  # rest of a line the pipe took only part of
        self._lines: list[bytes] = []  # whole lines not started yet
        self.dropped = 0
        if fd is not None:
            os.set_blocking(fd, False)

    @property
    def pending(self) -> bool:
        """True while something is not written yet."""
        return bool(self._partial or self._lines)

    def send(self, status: dict[str, Any]) -> None:
        """Queue ``status`` and write what the pipe accepts."""
        if self.fd is None:
            return
        if len(self._lines) >= 64:
            self.dropped += len(self._lines)
            self._lines.clear()
        self._lines.append((json.dumps(status, separators=(",", ":")) + "\n").encode())
        self.pump()

    def pump(self) -> None:
        """Write pending bytes without blocking."""
        while self.fd is not None and self.pending:
            if not self._partial:
                self._partial = b"".join(self._lines)
                self._lines.clear()
            try:
                n = os.write(self.fd, self._partial)
            except BlockingIOError:
                return
            except OSError:
                self.fd = None  # parent gone: nobody to tell
                self._partial = b""
                self._lines.clear()
                return
            self._partial = self._partial[n:]
            if self._partial:
                return

    def close(self) -> None:
        """Best-effort final write (blocking up to 1 s), then close."""
        if self.fd is None:
            return
        deadline = time.monotonic() + 1.0
        while self.pending and time.monotonic() < deadline:
            self.pump()
            if self.pending and self.fd is not None:
                sel = selectors.DefaultSelector()
                sel.register(self.fd, selectors.EVENT_WRITE)
                sel.select(0.05)
                sel.close()
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.close(self.fd)
        self.fd = None


def status_of(sink: RecordingSink, cpu_s: float, **extra: Any) -> dict[str, Any]:
    """The status line: sink counters (compact) + writer CPU time (s)."""
    s = sink.stats
    d: dict[str, Any] = {
        "frames_received": s.frames_received,
        "messages_received": s.messages_received,
        "messages_written": s.messages_written,
        "queue_dropped": s.queue_dropped,
        "lost_write_error": s.lost_write_error,
        "rejected": s.rejected,
        "write_errors": s.write_errors,
        "last_error": s.last_error,
        "degraded": s.degraded,
        "chunks_written": s.chunks_written,
        "bytes_written": s.bytes_written,
        "files_opened": len(s.files),
        "current_file": s.current_file,
        "last_files": s.files[-3:],
        "deleted": len(s.deleted),
        "open_chunk_messages": s.open_chunk_messages,
        "cpu_s": cpu_s,
    }
    d.update(extra)
    return d


def serve(
    sink: RecordingSink,
    lane_fds: list[int],
    status: StatusWriter,
    *,
    cpu_time: Callable[[], float] = time.process_time,
    mono_ns: Callable[[], int] = time.monotonic_ns,
    term_requested: Callable[[], bool] = lambda: False,
) -> None:
    """Run until every lane is at EOF (or SIGTERM + 3 s), then finish the file."""
    settings = sink.settings
    read_size = max(settings.pipe_bytes, 65536)
    sel = selectors.DefaultSelector()
    for lane, fd in enumerate(lane_fds):
        sel.register(fd, selectors.EVENT_READ, lane)
    leftovers: dict[int, bytes] = {}
    open_lanes = len(lane_fds)
    status_ns = int(settings.status_interval_s * _NS)
    next_status = 0
    last_key: tuple[Any, ...] = ()
    term_deadline: int | None = None
    lane_errors: list[str] = []
    sink.open()
    status.send(status_of(sink, cpu_time(), ready=True, pid=os.getpid()))
    while open_lanes:
        now = mono_ns()
        if term_deadline is None and term_requested():
            term_deadline = now + int(settings.term_drain_s * _NS)
        if term_deadline is not None and now >= term_deadline:
            break
        deadline = sink.next_deadline_ns()
        wake = min(x for x in (deadline, next_status, term_deadline) if x is not None)
        timeout = min(max((wake - now) / _NS, 0.0), 0.1)
        for key, _ in sel.select(timeout):
            lane = int(key.data)
            fd = int(key.fd)
            try:
                data = os.read(fd, read_size)
            except OSError as e:
                data = b""
                lane_errors.append(f"lane {lane}: read: {e}")
            if not data:
                sel.unregister(fd)
                os.close(fd)
                open_lanes -= 1
                continue
            prev = leftovers.pop(lane, None)
            buf = prev + data if prev else data
            try:
                used = sink.feed(lane, buf)
            except RecordingError as e:  # protocol error: this lane's stream is unusable
                lane_errors.append(str(e))
                sel.unregister(fd)
                os.close(fd)
                open_lanes -= 1
                continue
            if used < len(buf):
                leftovers[lane] = buf[used:]
        sink.poll()
        now = mono_ns()
        s = sink.stats
        key_now = (s.write_errors, s.degraded, s.queue_dropped, len(s.files), len(lane_errors))
        if now >= next_status or key_now != last_key:
            status.send(status_of(sink, cpu_time(), lane_errors=lane_errors[-3:]))
            next_status = now + status_ns
            last_key = key_now
        status.pump()
    sel.close()
    sink.close()
    status.send(status_of(sink, cpu_time(), final=True, lane_errors=lane_errors[-3:]))


def lower_priority(nice: int) -> None:
    """SCHED_BATCH (no wake-up preemption of others) and ``nice``, where the OS allows."""
    if nice <= 0:
        return
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(nice)


def main() -> int:
    """Process entry: spec JSON on stdin -> serve -> exit 0 (1 on an unexpected error)."""
    spec = json.loads(sys.stdin.read())
    sys.stdin.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    term = {"flag": False}

    def on_term(signum: int, frame: object) -> None:
        term["flag"] = True

    signal.signal(signal.SIGTERM, on_term)
    settings = RecordingSettings.from_mapping(spec["settings"])
    lower_priority(settings.writer_nice)
    status = StatusWriter(int(spec["status_fd"]))
    sink = RecordingSink(settings, spec.get("config"))
    try:
        serve(
            sink, [int(fd) for fd in spec["lane_fds"]], status, term_requested=lambda: term["flag"]
        )
    except Exception as e:  # report, then try to leave a finished file
        status.send({"fatal": f"{type(e).__name__}: {e}", "trace": traceback.format_exc()})
        try:
            sink.close()
        finally:
            status.close()
        return 1
    status.close()
    return 0
