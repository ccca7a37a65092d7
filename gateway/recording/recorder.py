"""The gateway's recorder: never blocks the control loop, never drops silently.

Producer side (this module), called from the gateway's threads:

- each producer thread gets its own *lane* on first use: a bytearray batch plus the write end
  of a non-blocking pipe to the writer. No locks on the hot path, no sharing between threads;
- :meth:`Recorder.record_frame` packs a :class:`can.Message` into ~31 bytes with one
  ``struct.pack`` and appends it; :meth:`Recorder.record` CDR-encodes a registered topic's
  value (mapping or dataclass-like) and appends it;
- a batch is written to the pipe when it reaches ``batch_bytes`` or ``batch_age_s``, with a
  non-blocking ``os.write``: a full pipe leaves the batch buffered; a batch at its bound
  (``queue_depth``) makes new records *dropped and counted*. The count goes in-band to the
  writer (so the file says where data is missing), to :meth:`Recorder.poll` as a
  ``queue_overflow`` event, and into the alarm flag.

Writer side (:mod:`gateway.recording.writer_process`, :mod:`gateway.recording.sink`): a
separate process by default, so encoding, compression and disk I/O take neither the gateway's
GIL nor its time; disk errors come back as status and set the alarm and, with
``on_write_error: trip``, :attr:`Recorder.trip_requested`.

Threading contract: ``register*``, ``start`` and ``stop`` from one control thread; ``record*``
and ``flush`` from any thread (at most ``lanes`` distinct live threads); call ``stop`` after
the producer threads have stopped recording. A producer thread that goes idle should call
:meth:`Recorder.flush` (e.g. on a ``recv`` timeout) so its last batch is not held back.

Times: ``log_time_ns`` is ns since the UNIX epoch (default: now); frame timestamps are
python-can's (s since the epoch; 0 means "now"). A time before 2001 (< 1e9 s) cannot be a
UNIX time of a live gateway: it is taken as CLOCK_MONOTONIC (the loop's clock, or a SimClock
started at 0) and shifted to UNIX time by the offset measured at :meth:`Recorder.start`, so
frames, ticks and events share one time base in the file.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import fcntl
import json
import os
import selectors
import struct
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import can

from gateway.errors import RecordingError
from gateway.recording import wire
from gateway.recording.canframe import Direction, check_channel_name
from gateway.recording.recover import RecoveryReport, recover_directory
from gateway.recording.schema import MessageSchema, schema_from_dataclass
from gateway.recording.settings import RecordingSettings
from gateway.recording.sink import Opener, RecordingSink
from gateway.recording.writer_process import StatusWriter, serve

if TYPE_CHECKING:
    from gateway.config import GatewayConfig

__all__ = ["Recorder", "RecorderEvent", "RecorderStats", "open_recorder", "settings_from_config"]

_F_SETPIPE_SZ: Final = 1031
_NS: Final = 1_000_000_000
_EPOCH_MIN_S: Final = 1e9  # 2001-09-09: earlier "UNIX" times are monotonic clock readings
_EPOCH_MIN_NS: Final = 10**18
_pack_frame = wire.FRAME_STRUCT.pack
_pack_message = wire.MESSAGE_STRUCT.pack
_mono = time.monotonic_ns
_now = time.time
_now_ns = time.time_ns


@dataclass(frozen=True)
class RecorderEvent:
    """Something the daemon must surface (status alarm + a ``/gateway/events`` entry).

    ``kind``: ``queue_overflow`` | ``write_error`` | ``writer_died`` | ``rejected``;
    ``count``: records (overflow, rejected) or errors; ``wall_ns``: UNIX time in ns.
    """

    kind: str
    message: str
    count: int
    wall_ns: int


@dataclass(frozen=True)
class RecorderStats:
    """A snapshot of the recorder's counters.

    Producer side: ``frames`` and ``messages`` accepted, ``dropped`` (queue full / writer
    gone), ``rejected`` (unknown topic, unencodable value). Writer side (as last reported):
    ``frames_received``, ``messages_written``, ``chunks_written``, ``bytes_written`` (B),
    ``write_errors``, ``lost_write_error`` (records), ``last_error``, ``degraded``,
    ``current_file``, ``files_opened``, ``writer_cpu_s`` (s). Flags: ``writer_alive``,
    ``alarm`` (latched: any drop, reject or write error), ``trip_requested``.
    """

    frames: int
    messages: int
    dropped: int
    rejected: int
    frames_received: int
    messages_written: int
    chunks_written: int
    bytes_written: int
    write_errors: int
    lost_write_error: int
    last_error: str
    degraded: bool
    current_file: str
    files_opened: int
    writer_cpu_s: float
    writer_alive: bool
    alarm: bool
    trip_requested: bool


class _Lane:
    """One producer thread's batch and pipe (only its owner thread touches it)."""

    __slots__ = (
        "age_ns",
        "batch",
        "broken",
        "buf",
        "chan",
        "deadline",
        "dropped",
        "error",
        "fd",
        "frames",
        "index",
        "limit",
        "messages",
        "owner",
        "rejected",
        "reported_drops",
        "topics",
    )

    def __init__(self, index: int, fd: int, settings: RecordingSettings) -> None:
        self.index = index
        self.fd = fd
        self.buf = bytearray()
        self.limit = settings.queue_bytes
        self.batch = settings.batch_bytes
        self.age_ns = int(settings.batch_age_s * _NS)
        self.deadline = 0
        self.frames = 0
        self.messages = 0
        self.dropped = 0
        self.rejected = 0
        self.reported_drops = 0
        self.chan: dict[object, int] = {}
        self.topics: set[int] = set()
        self.broken = False
        self.error = ""
        self.owner: threading.Thread | None = None

    def flush(self) -> None:
        """Write what the pipe takes now (never blocks)."""
        buf = self.buf
        if self.dropped != self.reported_drops and len(buf) < self.limit:
            buf += wire.DROPS_STRUCT.pack(wire.DROPS, self.dropped, _now_ns())
            self.reported_drops = self.dropped
        if not buf or self.broken:
            return
        try:
            n = os.write(self.fd, buf)
        except BlockingIOError:
            return
        except OSError as e:  # EPIPE: the writer is gone
            self.broken = True
            self.error = f"lane {self.index}: {e}"
            return
        del buf[:n]

    def drop(self) -> None:
        """Count a dropped record; retry the pipe every 64 drops or batch age, not each time."""
        self.dropped += 1
        if self.broken:
            return
        now = _mono()
        if now >= self.deadline or not self.dropped & 63:
            self.deadline = now + self.age_ns
            self.flush()

    def define_channel(self, channel: object) -> int:
        """Send a channel name definition in-lane; its lane-local index (-1 if full)."""
        if len(self.chan) >= 256:
            return -1
        name = check_channel_name(channel).encode()
        ci = len(self.chan)
        self.chan[channel] = ci
        self.buf += wire.CHANNEL_STRUCT.pack(wire.CHANNEL, ci, len(name)) + name
        return ci


@dataclass
class _TopicEntry:
    tid: int
    topic: str
    schema: MessageSchema
    definition: bytes


class _Listener(can.Listener):
    """A python-can Listener recording every message it gets."""

    def __init__(self, recorder: Recorder, direction: Direction | None, channel: str | None):
        self._rec = recorder
        self._dir = direction
        self._channel = channel

    def on_message_received(self, msg: can.Message) -> None:
        d = self._dir if self._dir is not None else (Direction.RX if msg.is_rx else Direction.TX)
        self._rec.record_frame(msg, d, self._channel)

    def stop(self) -> None:
        self._rec.flush()


class Recorder:
    """Records CAN frames and gateway topics to MCAP off the control loop (see module doc).

    ``settings``: :class:`RecordingSettings`; ``config``: the effective gateway config as a
    JSON-able mapping (written into every file). ``mono_ns`` / ``wall_ns`` / ``opener`` are
    used by a ``writer="thread"`` recorder's sink (tests); a process writer uses real ones.
    ``wall_ns`` (UNIX ns) is also the clock the monotonic-to-UNIX offset is measured against
    at :meth:`start`, so a thread writer's names, metadata and record times share one base
    (e.g. a simulated recording dated on another day).
    """

    def __init__(
        self,
        settings: RecordingSettings,
        config: Mapping[str, Any] | None = None,
        *,
        mono_ns: Callable[[], int] = time.monotonic_ns,
        wall_ns: Callable[[], int] = time.time_ns,
        opener: Opener | None = None,
    ) -> None:
        self.settings = settings
        self.config = json.loads(json.dumps(dict(config), default=str)) if config else None
        self._mono = mono_ns
        self._wall = wall_ns
        self._opener = opener
        if opener is not None and settings.writer != "thread":
            raise RecordingError("an injected opener needs writer='thread'")
        self._topics: dict[str, _TopicEntry] = {}
        self._tls = threading.local()
        self._lanes: list[_Lane] = []
        self._claim_lock = threading.Lock()
        self._running = False
        self._started = False
        self._proc: subprocess.Popen[bytes] | None = None
        self._thread: threading.Thread | None = None
        self._sink: RecordingSink | None = None
        self._status_fd: int | None = None
        self._status_buf = b""
        self.status: dict[str, Any] = {}
        self.status_glitches = 0
        self._not_running = 0
        self._no_lane = 0
        self._seen_drops = 0
        self._seen_rejects = 0
        self._seen_write_errors = 0
        self._writer_dead = False
        self._alarm = False
        self._write_failed = False
        self.recovered: list[RecoveryReport] = []
        self.last_reject = ""
        self._log_clock: Callable[[], int] = time.monotonic_ns
        self._mono_offset_ns = self._wall() - self._log_clock()
        self._mono_offset_s = self._mono_offset_ns / 1e9

    def set_log_clock(self, now_ns: Callable[[], int]) -> None:
        """The clock (ns) of the log times given below the UNIX epoch range: they are
        mapped to UNIX time by ``wall_ns() - now_ns()`` (default the real monotonic clock;
        the gateway sets its own, so that a run in simulated time is dated from its start,
        not shifted by the host's uptime)."""
        self._log_clock = now_ns
        self._mono_offset_ns = self._wall() - now_ns()
        self._mono_offset_s = self._mono_offset_ns / 1e9

    # ------------------------------------------------------------------ topics
    def register(self, topic: str, schema: MessageSchema) -> None:
        """Declare a topic and its message schema (before or after start)."""
        if not topic.startswith("/"):
            raise RecordingError(f"topic {topic!r} must start with '/'")
        if topic in ("/can/frames", "/recording/status"):
            raise RecordingError(f"topic {topic!r} is reserved by the recorder")
        old = self._topics.get(topic)
        if old is not None:
            if old.schema.msgdef() == schema.msgdef() and old.schema.name == schema.name:
                return
            raise RecordingError(f"topic {topic!r} already registered with another schema")
        tid = len(self._topics)
        if tid >= 0xFFFF - 3:
            raise RecordingError("too many topics")
        d = json.dumps({"topic": topic, "schema": schema.name, "msgdef": schema.msgdef()})
        raw = d.encode()
        definition = wire.TOPIC_STRUCT.pack(wire.TOPIC, tid, len(raw)) + raw
        self._topics[topic] = _TopicEntry(tid, topic, schema, definition)

    def register_dataclass(
        self,
        topic: str,
        cls: type,
        name: str | None = None,
        comments: Mapping[str, str] | None = None,
    ) -> MessageSchema:
        """Register ``topic`` with a schema derived from dataclass ``cls``; returns it."""
        schema = schema_from_dataclass(cls, name=name, comments=comments)
        self.register(topic, schema)
        return schema

    @property
    def topics(self) -> dict[str, MessageSchema]:
        """Registered topics and their schemas."""
        return {k: v.schema for k, v in self._topics.items()}

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout_s: float = 30.0) -> None:
        """Recover unfinished files, start the writer, wait until it has opened a file.

        Raises RecordingError if the writer cannot be started at all. A writer that starts
        but cannot write (e.g. read-only directory) is not an error here: it reports the
        write error, recording is degraded and :meth:`poll` / :attr:`alarm` say so.
        """
        if not self.settings.enabled or self._started:
            return
        self._mono_offset_ns = self._wall() - self._log_clock()
        self._mono_offset_s = self._mono_offset_ns / 1e9
        s = self.settings
        if s.recover_on_start:
            self.recovered = recover_directory(s.directory)
        reads: list[int] = []
        try:
            for i in range(s.lanes):
                r, w = os.pipe()
                os.set_blocking(w, False)
                with contextlib.suppress(OSError):
                    fcntl.fcntl(w, _F_SETPIPE_SZ, s.pipe_bytes)
                reads.append(r)
                self._lanes.append(_Lane(i, w, s))
            status_r, status_w = os.pipe()
        except OSError as e:
            raise RecordingError(f"cannot create recorder pipes: {e}") from e
        os.set_blocking(status_r, False)
        self._status_fd = status_r
        if s.writer == "process":
            spec = {
                "settings": s.to_json(),
                "config": self.config,
                "lane_fds": reads,
                "status_fd": status_w,
            }
            try:
                self._proc = subprocess.Popen(
                    [sys.executable, "-m", "gateway.recording.writer_main"],
                    stdin=subprocess.PIPE,
                    pass_fds=[*reads, status_w],
                    close_fds=True,
                )
                assert self._proc.stdin is not None
                self._proc.stdin.write(json.dumps(spec).encode())
                self._proc.stdin.close()
            except OSError as e:
                raise RecordingError(f"cannot start the recorder writer process: {e}") from e
            finally:
                for fd in [*reads, status_w]:
                    os.close(fd)
        else:
            sink = RecordingSink(
                s, self.config, mono_ns=self._mono, wall_ns=self._wall, opener=self._opener
            )
            self._sink = sink
            status = StatusWriter(status_w)

            def run() -> None:
                try:
                    serve(sink, reads, status, cpu_time=time.thread_time, mono_ns=self._mono)
                finally:
                    status.close()

            self._thread = threading.Thread(target=run, name="recorder-writer", daemon=True)
            self._thread.start()
        self._running = True
        self._started = True
        _live.add(self)
        ready = self.wait_status(lambda st: bool(st.get("ready") or st.get("fatal")), timeout_s)
        if ready is None or "fatal" in ready:
            why = ready.get("fatal") if ready else "no answer"
            self._kill_writer()
            raise RecordingError(f"recorder writer did not start: {why}")

    def stop(self, timeout_s: float = 15.0) -> RecorderStats:
        """Flush every lane, let the writer finish its file, wait for it. Idempotent."""
        if not self._started:
            return self.stats()
        self._running = False
        deadline = time.monotonic() + timeout_s
        for lane in self._lanes:
            self._drain_lane(lane, deadline)
        for lane in self._lanes:
            lane.broken = True
            with contextlib.suppress(OSError):
                os.close(lane.fd)
        self.wait_status(lambda st: bool(st.get("final")), max(deadline - time.monotonic(), 0.1))
        if self._proc is not None:
            try:
                self._proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                self._kill_writer()
        if self._thread is not None:
            self._thread.join(timeout=max(deadline - time.monotonic(), 0.1))
        if self._status_fd is not None:
            self._read_status()
            os.close(self._status_fd)
            self._status_fd = None
        self._started = False
        _live.discard(self)
        return self.stats()

    def _drain_lane(self, lane: _Lane, deadline: float) -> None:
        sel = selectors.DefaultSelector()
        try:
            sel.register(lane.fd, selectors.EVENT_WRITE)
            while time.monotonic() < deadline:
                lane.flush()  # also appends the drop count once there is room for it
                if lane.broken or (not lane.buf and lane.dropped == lane.reported_drops):
                    return
                sel.select(0.05)
        finally:
            sel.close()

    def _kill_writer(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ hot path
    def _claim(self) -> _Lane | None:
        if not self._running:
            self._not_running += 1
            return None
        me = threading.current_thread()
        with self._claim_lock:
            for lane in self._lanes:
                if lane.owner is None:
                    lane.owner = me
                    self._tls.lane = lane
                    return lane
            for lane in self._lanes:  # reuse the lane of a thread that has exited
                owner = lane.owner
                if owner is not None and not owner.is_alive():
                    lane.flush()
                    lane.owner = me
                    self._tls.lane = lane
                    return lane
        self._no_lane += 1
        return None

    def record_frame(
        self,
        msg: can.Message,
        direction: Direction = Direction.RX,
        channel: str | None = None,
    ) -> None:
        """Enqueue one CAN frame (a drop is counted). Never blocks, never raises.

        ``direction``: a :class:`Direction` member and nothing else (a string or a plain int
        is rejected and counted, never guessed at); ``channel`` defaults to
        ``msg.channel``. A zero ``msg.timestamp`` (a locally built tx message) is stamped now.
        """
        try:
            lane: _Lane = self._tls.lane
        except AttributeError:
            claimed = self._claim()
            if claimed is None:
                return
            lane = claimed
        buf = lane.buf
        if lane.broken or len(buf) >= lane.limit:
            lane.drop()
            return
        if type(direction) is not Direction:
            lane.rejected += 1
            self.last_reject = f"direction {direction!r} is not a Direction"
            return
        ch = msg.channel if channel is None else channel
        ci = lane.chan.get(ch)
        if ci is None:
            try:
                ci = lane.define_channel(ch)
            except RecordingError as e:
                ci = -1
                self.last_reject = str(e)
            if ci < 0:
                lane.rejected += 1
                return
        now = _mono()
        if not buf:
            lane.deadline = now + lane.age_ns
        data = msg.data
        ts = msg.timestamp or _now()
        if ts < _EPOCH_MIN_S:
            ts += self._mono_offset_s
        try:
            buf += _pack_frame(
                wire.FRAME, ci, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
                msg.is_fd, msg.bitrate_switch, msg.error_state_indicator, direction is Direction.TX,
                msg.dlc, len(data), ts, msg.arbitration_id,
            )  # fmt: skip
        except (struct.error, TypeError, ValueError, OverflowError) as e:
            lane.rejected += 1
            self.last_reject = f"frame {msg!r}: {e}"
            return
        buf += data
        lane.frames += 1
        if len(buf) >= lane.batch or now >= lane.deadline:
            lane.flush()

    def record(self, topic: str, value: Any, log_time_ns: int | None = None) -> None:
        """Enqueue one message on a registered topic (drops and rejects are counted).

        ``value``: a mapping or any object with the schema's field names as attributes;
        ``log_time_ns``: ns since the UNIX epoch (default now; a monotonic reading is
        converted, see the module doc). Never blocks, never raises.
        """
        try:
            lane: _Lane = self._tls.lane
        except AttributeError:
            claimed = self._claim()
            if claimed is None:
                return
            lane = claimed
        t = self._topics.get(topic)
        if t is None:
            lane.rejected += 1
            self.last_reject = f"unknown topic {topic!r}"
            return
        buf = lane.buf
        if lane.broken or len(buf) >= lane.limit:
            lane.drop()
            return
        try:
            payload = t.schema.encode(value)
        except (RecordingError, AttributeError, KeyError, TypeError, ValueError) as e:
            lane.rejected += 1
            self.last_reject = f"{topic}: {e}"
            return
        if t.tid not in lane.topics:
            buf += t.definition
            lane.topics.add(t.tid)
        now = _mono()
        if not buf:
            lane.deadline = now + lane.age_ns
        t_ns = log_time_ns or _now_ns()
        if t_ns < _EPOCH_MIN_NS:
            t_ns += self._mono_offset_ns
        buf += _pack_message(wire.MESSAGE, t.tid, t_ns, len(payload))
        buf += payload
        lane.messages += 1
        if len(buf) >= lane.batch or now >= lane.deadline:
            lane.flush()

    def flush(self) -> None:
        """Hand the calling thread's batch to the writer now (non-blocking)."""
        lane: _Lane | None = getattr(self._tls, "lane", None)
        if lane is not None:
            lane.flush()

    def listener(
        self, direction: Direction | None = None, channel: str | None = None
    ) -> can.Listener:
        """A :class:`can.Listener` recording frames (direction None: from ``msg.is_rx``)."""
        return _Listener(self, direction, channel)

    # ------------------------------------------------------------------ status
    def _read_status(self) -> list[dict[str, Any]]:
        """Drain the status pipe; the new status lines (latest kept in ``self.status``)."""
        fd = self._status_fd
        if fd is None:
            return []
        while True:
            try:
                chunk = os.read(fd, 65536)
            except OSError:  # BlockingIOError: nothing more now
                break
            if not chunk:
                break
            self._status_buf += chunk
        new: list[dict[str, Any]] = []
        if b"\n" in self._status_buf:
            *lines, self._status_buf = self._status_buf.split(b"\n")
            for line in lines:
                if line:
                    try:
                        st = json.loads(line)
                    except ValueError:  # never expected; a status glitch is not an error
                        self.status_glitches += 1
                        continue
                    new.append(st)
                    self.status = {**self.status, **st} if "fatal" in st else st
        return new

    def wait_status(
        self, predicate: Callable[[dict[str, Any]], bool], timeout_s: float
    ) -> dict[str, Any] | None:
        """Block until a status line satisfies ``predicate`` (or timeout, s); for tools/tests.

        Returns the first matching line, or None on timeout / writer exit.
        """
        fd = self._status_fd
        if fd is None:
            return self.status if self.status and predicate(self.status) else None
        deadline = time.monotonic() + timeout_s
        sel = selectors.DefaultSelector()
        sel.register(fd, selectors.EVENT_READ)
        try:
            while True:
                for st in self._read_status():
                    if predicate(st):
                        return st
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                if self._proc is not None and self._proc.poll() is not None:
                    for st in self._read_status():
                        if predicate(st):
                            return st
                    return None
                sel.select(min(left, 0.1))
        finally:
            sel.close()

    @property
    def writer_alive(self) -> bool:
        """True while the writer runs (process alive / thread alive)."""
        if self._proc is not None:
            return self._proc.poll() is None and not self._writer_dead
        if self._thread is not None:
            return self._thread.is_alive() and not self._writer_dead
        return False

    def poll(self) -> list[RecorderEvent]:
        """Cheap per-tick check: new drops, rejects, write errors, writer death -> events.

        Call it from the control loop; surface each event (status alarm + ``/gateway/events``)
        and read :attr:`trip_requested` after it.
        """
        events: list[RecorderEvent] = []
        now = self._wall()
        drops = sum(lane.dropped for lane in self._lanes)
        if drops > self._seen_drops:
            n = drops - self._seen_drops
            msg = f"recorder queue full: {n} record(s) dropped ({drops} total)"
            events.append(RecorderEvent("queue_overflow", msg, n, now))
            self._seen_drops = drops
            self._alarm = True
        rejects = sum(lane.rejected for lane in self._lanes) + self._no_lane
        if rejects > self._seen_rejects:
            n = rejects - self._seen_rejects
            msg = f"recorder rejected {n} record(s): {self.last_reject or 'no free lane'}"
            events.append(RecorderEvent("rejected", msg, n, now))
            self._seen_rejects = rejects
            self._alarm = True
        if self._started:
            self._read_status()
        errors = int(self.status.get("write_errors", 0))
        if errors > self._seen_write_errors:
            msg = f"recording write error: {self.status.get('last_error', '')}"
            events.append(RecorderEvent("write_error", msg, errors - self._seen_write_errors, now))
            self._seen_write_errors = errors
            self._alarm = True
            self._write_failed = True
        if self._running and not self._writer_dead:
            broken = [lane.error for lane in self._lanes if lane.broken]
            dead = not self.writer_alive or bool(broken) or "fatal" in self.status
            if dead:
                self._writer_dead = True
                why = self.status.get("fatal") or (broken[0] if broken else "writer exited")
                events.append(RecorderEvent("writer_died", f"recorder writer died: {why}", 1, now))
                self._alarm = True
                self._write_failed = True
        return events

    @property
    def failed(self) -> bool:
        """Recording has failed (write error, writer died), as of the last :meth:`poll`.

        Reading it changes nothing: the events come from :meth:`poll` alone, which the daemon
        calls once per tick before it reads this (``FrameSink.failed``: with
        ``on_write_error: trip`` it trips on it).
        """
        return self._write_failed

    @property
    def dropped(self) -> int:
        """Records dropped because a queue was full or the writer was gone (cumulative)."""
        return sum(lane.dropped for lane in self._lanes)

    def close(self) -> None:
        """Same as :meth:`stop` (the daemon's name for it)."""
        self.stop()

    @property
    def alarm(self) -> bool:
        """Latched: a drop, reject, write error or writer death happened (see poll)."""
        return self._alarm

    @property
    def trip_requested(self) -> bool:
        """``on_write_error == "trip"`` and recording failed (write error / writer died)."""
        return self.settings.on_write_error == "trip" and self._write_failed

    def clear_alarm(self) -> bool:
        """Operator reset: clear the latched alarm if recording is healthy now; True if so."""
        healthy = self.writer_alive and not self.status.get("degraded", False)
        if healthy:
            self._alarm = False
            self._write_failed = False
        return healthy

    def stats(self) -> RecorderStats:
        """Counters now (writer side as last reported; call :meth:`poll` to refresh)."""
        st = self.status
        lanes = self._lanes
        return RecorderStats(
            frames=sum(lane.frames for lane in lanes),
            messages=sum(lane.messages for lane in lanes),
            dropped=sum(lane.dropped for lane in lanes),
            rejected=sum(lane.rejected for lane in lanes) + self._no_lane,
            frames_received=int(st.get("frames_received", 0)),
            messages_written=int(st.get("messages_written", 0)),
            chunks_written=int(st.get("chunks_written", 0)),
            bytes_written=int(st.get("bytes_written", 0)),
            write_errors=int(st.get("write_errors", 0)),
            lost_write_error=int(st.get("lost_write_error", 0)),
            last_error=str(st.get("last_error", "")),
            degraded=bool(st.get("degraded", False)),
            current_file=str(st.get("current_file", "")),
            files_opened=int(st.get("files_opened", 0)),
            writer_cpu_s=float(st.get("cpu_s", 0.0)),
            writer_alive=self.writer_alive,
            alarm=self._alarm,
            trip_requested=self.trip_requested,
        )

    @property
    def writer_pid(self) -> int | None:
        """The writer process id (process mode), for tools and tests."""
        return self._proc.pid if self._proc is not None else None

    @property
    def path(self) -> Path | None:
        """The file being written, else the last one written (None before any)."""
        current = self.status.get("current_file") or ""
        if current:
            return Path(current)
        last = self.status.get("last_files") or []
        return Path(last[-1]) if last else None

    @property
    def directory(self) -> Path:
        """Where the files go."""
        return self.settings.directory

    def replace_settings(self, **changes: Any) -> None:
        """Change settings before :meth:`start` (e.g. the directory from the CLI)."""
        if self._started:
            raise RecordingError("cannot change settings of a started recorder")
        self.settings = dataclasses.replace(self.settings, **changes)


def settings_from_config(cfg: GatewayConfig, **overrides: Any) -> RecordingSettings:
    """The recorder settings of a gateway config (directory resolved), plus overrides."""
    r = cfg.recording
    values: dict[str, Any] = {
        "enabled": r.enabled,
        "directory": cfg.recording_dir,
        "rotate_size_mb": r.rotate_size_mb,
        "rotate_duration_s": r.rotate_duration_s,
        "retention_total_mb": r.retention_total_mb,
        "flush_interval_s": r.flush_interval_s,
        "queue_depth": r.queue_depth,
        "on_write_error": str(getattr(r.on_write_error, "value", r.on_write_error)),
    }
    values.update(overrides)
    return RecordingSettings(**values)


def open_recorder(
    cfg: GatewayConfig,
    *,
    start: bool = True,
    wall_ns: Callable[[], int] | None = None,
    **overrides: Any,
) -> Recorder:
    """A started recorder for the daemon: settings and effective config from ``cfg``, the
    standard topics (``/gateway/control``, ``/gateway/events``, ``/devices/<name>``)
    registered. ``overrides`` replace :class:`RecordingSettings` fields; ``wall_ns`` (UNIX
    ns, default the real clock) as in :class:`Recorder`."""
    from drivers.encoder import EncoderReading
    from drivers.heartbeat import Heartbeat
    from drivers.loadcell import LoadCellReading
    from drivers.plc import PlcCommand
    from drivers.valve import ValveStatus
    from gateway.recording.schemas import register_standard_topics

    rec = Recorder(
        settings_from_config(cfg, **overrides),
        cfg.model_dump(mode="json"),
        wall_ns=wall_ns or time.time_ns,
    )
    register_standard_topics(
        rec,
        {
            "encoder": EncoderReading,
            "loadcell": LoadCellReading,
            "valve": ValveStatus,
            "plc": PlcCommand,
            "heartbeat": Heartbeat,
        },
    )
    if start:
        rec.start(timeout_s=cfg.recording.writer_start_timeout_s)
    return rec


_live: weakref.WeakSet[Recorder] = weakref.WeakSet()


@atexit.register
def _stop_all() -> None:  # a clean interpreter exit finishes every file
    for rec in list(_live):
        with contextlib.suppress(Exception):
            rec.stop(timeout_s=5.0)
