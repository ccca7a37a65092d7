"""The writer side of the recorder: wire records in, rotated MCAP files out.

:class:`RecordingSink` is deterministic and synchronous (clocks and the file opener are
injected), so tests drive it directly in simulated time; the writer process / thread only
feeds it bytes from the lanes and calls :meth:`RecordingSink.poll`.

What it does:

- decodes lane records (:mod:`gateway.recording.wire`) into CDR / MCAP messages: ``/can/frames``
  (hot path, inlined: each frame becomes an entry of its bus's open ``CanFrameBatch``, which
  becomes one message when full, when it spans ``frame_message_span_s`` or when the chunk is
  written), registered topics, and ``/recording/status`` (its own counters);
- writes one file at a time, ``<host>-<UTC start>.mcap``, starting each with the effective
  config (Metadata ``reclaimer_gateway.config`` flattened, plus an attachment
  ``config.yaml``) and the recorder metadata, then every known schema and channel;
- closes a chunk when it reaches ``chunk_size_bytes`` or its age reaches the flush limit
  (``flush_interval_s`` minus the producer batch age), flushes it to the OS, optionally
  fsyncs: a crash loses at most that chunk;
- rotates by size and age, enforces retention after each rotation and every 10 s;
- on a write error (ENOSPC, EIO...) counts it, keeps the error text, closes the file (left
  unfinished: recovery repairs it), drops data while degraded (counted), and retries a new
  file every ``retry_interval_s``. It never raises out of :meth:`feed` / :meth:`poll`.

Clocks: ``mono_ns`` (monotonic, ns) for ages and deadlines, ``wall_ns`` (UNIX, ns) for names
and metadata. Sizes are bytes.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Final

import yaml

from gateway import __version__
from gateway.errors import RecordingError
from gateway.recording import wire
from gateway.recording.canframe import (
    CAN_FRAME_BATCH_MSGDEF,
    CAN_FRAME_BATCH_SCHEMA_NAME,
    FRAMES_TOPIC,
    MAX_STAMP_NS,
    FrameBatch,
    FrameBatcher,
)
from gateway.recording.files import enforce_retention, new_recording_path, sanitize_host
from gateway.recording.mcapfile import McapFileWriter
from gateway.recording.schema import Field, MessageSchema
from gateway.recording.settings import RecordingSettings

if TYPE_CHECKING:
    from gateway.config import GatewayConfig
    from gateway.recording.recorder import Recorder

__all__ = [
    "RECORDER_STATUS_SCHEMA",
    "STATUS_TOPIC",
    "Opener",
    "RecordingSink",
    "SinkStats",
    "flatten_config",
    "open_recorder",
]

STATUS_TOPIC: Final = "/recording/status"
RECORDER_STATUS_SCHEMA: Final = MessageSchema(
    "reclaimer_msgs/msg/RecorderStatus",
    [
        Field("frames_received", "uint64", "CAN frames the writer received, cumulative"),
        Field("messages_received", "uint64", "other messages the writer received, cumulative"),
        Field("queue_dropped", "uint64", "records dropped at producers (queue full), cumulative"),
        Field("lost_write_error", "uint64", "records lost to write errors, cumulative"),
        Field("write_errors", "uint64", "write errors, cumulative"),
        Field("degraded", "bool", "true while the writer cannot write"),
        Field("last_error", "string", "last write error text, empty if none"),
        Field("file_index", "uint32", "0-based index of this file in the recorder's run"),
        Field("reason", "string", "why this status was written: chunk, drops, open, resumed"),
    ],
    doc="Counters of the recorder itself (drops, write errors), written on each chunk.",
)

_FRAMES_CH: Final = 1
_STATUS_CH: Final = 2
_NS: Final = 1_000_000_000
_MB: Final = 1_000_000
_RETENTION_PERIOD_NS: Final = 10 * _NS
_FRAME_SIZE: Final = wire.FRAME_STRUCT.size
_MSG_SIZE: Final = wire.MESSAGE_STRUCT.size

Opener = Callable[[Path], BinaryIO]


def open_recorder(cfg: GatewayConfig, **overrides: Any) -> Recorder:
    """Compatibility alias of :func:`gateway.recording.recorder.open_recorder`."""
    from gateway.recording.recorder import open_recorder as _open

    return _open(cfg, **overrides)


def _default_opener(path: Path) -> BinaryIO:
    return path.open("xb")


def flatten_config(config: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested config -> ``{"plant.delay_s": "7.8", ...}`` (scalars as YAML-ish strings)."""
    out: dict[str, str] = {}
    for k, v in config.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten_config(v, key + "."))
        elif isinstance(v, (list, tuple)):
            out[key] = json.dumps(list(v), default=str)
        elif v is None:
            out[key] = "null"
        elif isinstance(v, bool):
            out[key] = "true" if v else "false"
        else:
            out[key] = str(v)
    return out


#: Length of the MCAP magic; a shorter file cannot be an MCAP at all.
_MCAP_MAGIC_LEN = 8


@dataclass
class SinkStats:
    """Counters of the writer side (cumulative over the recorder's run)."""

    frames_received: int = 0
    messages_received: int = 0
    messages_written: int = 0
    queue_dropped: int = 0
    lost_write_error: int = 0
    rejected: int = 0
    write_errors: int = 0
    last_error: str = ""
    degraded: bool = False
    chunks_written: int = 0
    bytes_written: int = 0
    files: list[str] = field(default_factory=list)
    deleted: list[str] = field(default_factory=list)
    open_chunk_messages: int = 0  # records (frames, not batches) in the open chunk
    current_file: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON-able view."""
        return dict(self.__dict__)


@dataclass
class _Topic:
    topic: str
    schema_name: str
    msgdef: str


class RecordingSink:
    """Turns lane byte streams into rotated MCAP files (see module doc)."""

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
        self.config = dict(config) if config is not None else None
        self._mono = mono_ns
        self._wall = wall_ns
        self._opener = opener or _default_opener
        self._host = sanitize_host(settings.host or None)
        self.stats = SinkStats()
        self._topics: dict[int, _Topic] = {}
        self._lane_names: dict[int, list[str]] = {}
        self._lane_cache: dict[int, dict[int, FrameBatch]] = {}
        self._lane_drops: dict[int, int] = {}
        self._frame_seq = 0
        self._batcher = FrameBatcher(
            settings.frames_per_message, int(settings.frame_message_span_s * _NS)
        )
        self._chunk_frames = 0  # frames in the batches already in the open chunk
        self._chunk_batches = 0  # those batches (messages)
        self._topic_seq: dict[int, int] = {}
        # per file
        self._w: McapFileWriter | None = None
        self._stream: BinaryIO | None = None
        self._path: Path | None = None
        self._file_t0 = 0
        self._file_index = -1
        self._schema_ids: dict[tuple[str, str], int] = {}
        self._topic_channels: dict[int, int] = {}
        self._chunk_t0: int | None = None
        self._retry_at: int | None = None
        self._retention_at = 0
        self._counted_bytes = 0
        fi = int(settings.flush_interval_s * _NS)
        self._chunk_age_ns = max(fi // 10, fi - int(settings.batch_age_s * _NS) - 50_000_000)
        self._rotate_bytes = int(settings.rotate_size_mb * _MB)
        self._rotate_ns = int(settings.rotate_duration_s * _NS)
        self._retention_bytes = int(settings.retention_total_mb * _MB)
        self.closed = False

    # ------------------------------------------------------------------ files
    @property
    def path(self) -> Path | None:
        """The file being written, if any."""
        return self._path

    def open(self) -> bool:
        """Open a new file (no-op when one is open). False (and degraded) on an I/O error."""
        if self._w is not None:
            return True
        try:
            self.settings.directory.mkdir(parents=True, exist_ok=True)
            path = new_recording_path(self.settings.directory, self._host, self._wall())
            stream = self._opener(path)
        except OSError as e:
            self._failed(e, "open")
            return False
        self._stream = stream
        self._path = path
        self._counted_bytes = 0
        # an injected stream without a file descriptor has nothing to lock
        with contextlib.suppress(OSError, AttributeError, ValueError):
            fcntl.flock(stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._file_index += 1
        self._file_t0 = self._mono()
        self._chunk_t0 = None
        self._chunk_frames = self._chunk_batches = 0
        self._schema_ids = {}
        self._topic_channels = {}
        w = McapFileWriter(
            stream,
            compression_level=self.settings.compression_level,
            library=f"reclaimer-gateway/{__version__}",
        )
        self._w = w
        try:
            w.start()
            self._write_file_metadata(w)
            sid = self._schema_id(CAN_FRAME_BATCH_SCHEMA_NAME, CAN_FRAME_BATCH_MSGDEF)
            w.add_channel(_FRAMES_CH, FRAMES_TOPIC, "cdr", sid)
            sid = self._schema_id(RECORDER_STATUS_SCHEMA.name, RECORDER_STATUS_SCHEMA.msgdef())
            w.add_channel(_STATUS_CH, STATUS_TOPIC, "cdr", sid)
            for tid, t in self._topics.items():
                self._register_topic_channel(tid, t)
            stream.flush()
        except OSError as e:
            self._failed(e, "start")
            return False
        self.stats.files.append(str(path))
        self.stats.current_file = str(path)
        reason = "resumed" if self.stats.degraded else "open"
        self.stats.degraded = False
        self._retry_at = None
        self._write_status(reason)
        self._retention(force=True)
        return True

    def _write_file_metadata(self, w: McapFileWriter) -> None:
        now = self._wall()
        info = {
            "host": self._host,
            "start_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(now // _NS)),
            "start_unix_ns": str(now),
            "file_index": str(self._file_index),
            "previous_file": self.stats.files[-1] if self.stats.files else "",
            "gateway_version": __version__,
            "settings": json.dumps(self.settings.to_json(), sort_keys=True),
        }
        w.add_metadata("reclaimer_gateway.recording", info)
        if self.config is not None:
            w.add_metadata("reclaimer_gateway.config", flatten_config(self.config))
            text = yaml.safe_dump(self.config, sort_keys=False, default_flow_style=False)
            w.add_attachment("config.yaml", "application/yaml", text.encode(), now, now)

    def _schema_id(self, name: str, msgdef: str) -> int:
        assert self._w is not None
        key = (name, msgdef)
        sid = self._schema_ids.get(key)
        if sid is None:
            sid = len(self._schema_ids) + 1
            self._w.add_schema(sid, name, "ros2msg", msgdef.encode())
            self._schema_ids[key] = sid
        return sid

    def _register_topic_channel(self, tid: int, t: _Topic) -> None:
        assert self._w is not None
        sid = self._schema_id(t.schema_name, t.msgdef)
        cid = 3 + tid
        self._w.add_channel(cid, t.topic, "cdr", sid)
        self._topic_channels[tid] = cid

    def _failed(self, e: OSError, where: str) -> None:
        name = errno.errorcode.get(e.errno or 0, str(e.errno))
        target = self._path or self.settings.directory
        self.stats.write_errors += 1
        self.stats.last_error = f"{target}: {where}: [{name}] {e.strerror or e}"
        self.stats.degraded = True
        if self._w is not None:  # producer records in the open chunk (not our own status)
            own = len(self._w.index.get(_STATUS_CH, ())) // 2
            others = self._w.open_chunk_messages - own - self._chunk_batches
            self.stats.lost_write_error += others + self._chunk_frames
        self.stats.lost_write_error += self._batcher.discard()  # frames not yet in a chunk
        self._chunk_frames = self._chunk_batches = 0
        self._close_stream()
        self._retry_at = self._mono() + int(self.settings.retry_interval_s * _NS)

    def _close_stream(self) -> None:
        stream = self._stream
        path = self._path
        self._w = None
        self._stream = None
        self._path = None
        self.stats.current_file = ""
        if stream is not None:
            with contextlib.suppress(OSError):
                stream.close()
        # A file the full disk left without even the MCAP magic holds nothing to recover:
        # remove it, so that retries never leave 0-byte .mcap files behind.
        if path is not None:
            with contextlib.suppress(OSError):
                if path.stat().st_size < _MCAP_MAGIC_LEN:
                    path.unlink()
                    if str(path) in self.stats.files:
                        self.stats.files.remove(str(path))

    def _sync(self, stream: BinaryIO) -> None:
        """Flush to the OS and, if configured, fsync (streams without a descriptor: flush)."""
        stream.flush()
        if not self.settings.fsync:
            return
        try:
            fd = stream.fileno()
        except (AttributeError, ValueError, OSError):
            return
        try:
            os.fsync(fd)
        except OSError as e:
            if e.errno not in (errno.EINVAL, errno.EROFS):
                raise

    def _count_bytes(self) -> None:
        if self._w is not None:
            self.stats.bytes_written += self._w.offset - self._counted_bytes
            self._counted_bytes = self._w.offset

    def _finish_file(self) -> None:
        w = self._w
        if w is None:
            return
        assert self._stream is not None
        try:
            self._flush_batches()
            self._write_status("close")
            n = w.open_chunk_messages
            had_chunk = bool(w.chunk)
            w.finish()
            self._sync(self._stream)
        except OSError as e:
            self._failed(e, "finish")
            return
        if had_chunk:
            self.stats.chunks_written += 1
        self.stats.messages_written += n
        self._count_bytes()
        self._close_stream()

    # ------------------------------------------------------------------ chunks
    def _emit_batch(self, b: FrameBatch) -> None:
        """Append batch ``b`` to the open chunk as one ``/can/frames`` message; empty it."""
        w = self._w
        assert w is not None
        w.add_message(_FRAMES_CH, b.stamp_ns, b.payload(), self._frame_seq & 0xFFFFFFFF)
        self._frame_seq += 1
        self._chunk_frames += b.count
        self._chunk_batches += 1
        b.reset()

    def _flush_batches(self) -> None:
        """Every open frame batch into the open chunk (before the chunk is written)."""
        for b in self._batcher.batches.values():
            if b.count:
                self._emit_batch(b)

    def _pending_bytes(self) -> int:
        """Bytes of frame entries in open batches (they belong to the open chunk)."""
        return sum(len(b.entries) for b in self._batcher.batches.values())

    def _finalize_chunk(self) -> None:
        w = self._w
        if w is None:
            return
        self._flush_batches()
        if not w.chunk:
            return
        stream = self._stream
        assert stream is not None
        self._write_status("chunk")
        n = w.open_chunk_messages
        try:
            w.finalize_chunk()
            self._sync(stream)
        except OSError as e:
            self._failed(e, "write")
            return
        self._chunk_t0 = None
        self._chunk_frames = self._chunk_batches = 0
        self.stats.chunks_written += 1
        self.stats.messages_written += n
        self._count_bytes()
        if w.offset >= self._rotate_bytes or self._mono() - self._file_t0 >= self._rotate_ns:
            self.rotate()

    def rotate(self) -> None:
        """Finish the current file and open the next."""
        self._finish_file()
        if not self.stats.degraded:
            self.open()

    def _write_status(self, reason: str) -> None:
        w = self._w
        if w is None:
            return
        s = self.stats
        payload = RECORDER_STATUS_SCHEMA.encode_values(
            [
                s.frames_received,
                s.messages_received,
                s.queue_dropped,
                s.lost_write_error,
                s.write_errors,
                s.degraded,
                s.last_error,
                max(self._file_index, 0),
                reason,
            ]
        )
        seq = self._topic_seq.get(-1, 0)
        self._topic_seq[-1] = seq + 1
        w.add_message(_STATUS_CH, self._wall(), payload, seq)

    def _retention(self, force: bool = False) -> None:
        now = self._mono()
        if not force and now < self._retention_at:
            return
        self._retention_at = now + _RETENTION_PERIOD_NS
        try:
            deleted = enforce_retention(
                self.settings.directory, self._retention_bytes, active=self._path
            )
        except OSError as e:
            self.stats.last_error = f"retention: {e}"
            return
        self.stats.deleted.extend(str(p) for p in deleted)

    # ------------------------------------------------------------------ input
    def feed(self, lane: int, buf: bytes) -> int:
        """Consume complete wire records from ``buf``; returns how many bytes were used.

        Works through ``buf`` in segments sized to the room left in the open chunk, so
        chunks stay near ``chunk_size_bytes`` however much one pipe read delivered.
        """
        if self._w is None and not self.stats.degraded and not self.closed:
            self.open()
        limit = self.settings.chunk_size_bytes
        pos = 0
        end = len(buf)
        while pos < end:
            w = self._w
            size = len(w.chunk) + self._pending_bytes() if w is not None else 0
            room = limit - size
            seg_end = min(end, pos + max(room // 3, 1024))
            pos = self._feed_segment(lane, buf, pos, seg_end, end)
            w = self._w
            if w is not None:
                size = len(w.chunk) + self._pending_bytes()
                if size and self._chunk_t0 is None:
                    self._chunk_t0 = self._mono()
                if size >= limit:
                    self._finalize_chunk()
            if pos < seg_end:  # an incomplete record: wait for more bytes
                break
        return pos

    def _feed_segment(self, lane: int, buf: bytes, pos: int, seg_end: int, end: int) -> int:
        """Decode the records starting before ``seg_end`` (complete within ``end``)."""
        w = self._w
        names = self._lane_names.setdefault(lane, [])
        cache = self._lane_cache.setdefault(lane, {})
        frames = 0
        messages = 0
        lost = 0
        unpack_frame = wire.FRAME_STRUCT.unpack_from
        batcher = self._batcher
        packs = batcher._structs
        max_frames = batcher.max_frames
        span = batcher.max_span_ns
        while pos < seg_end:
            kind = buf[pos]
            if kind == wire.FRAME:
                if pos + _FRAME_SIZE > end:
                    break
                (_, ci, ext, rtr, err, fd, brs, esi, tx, dlc, n, ts, aid) = unpack_frame(buf, pos)
                stop = pos + _FRAME_SIZE + n
                if stop > end:
                    break
                frames += 1
                if w is None:
                    lost += 1
                    pos = stop
                    continue
                b = cache.get(ci)
                if b is None:
                    b = self._lane_batch(lane, ci)
                sec = int(ts)
                nsec = round((ts - sec) * 1e9)
                log_ns = sec * _NS + nsec
                if not 0 <= log_ns <= MAX_STAMP_NS:  # ROS Time.sec is int32: 1970..2038
                    self.stats.rejected += 1
                    pos = stop
                    continue
                if b.count:
                    off = log_ns - b.stamp_ns
                    if b.count >= max_frames or not -span <= off <= span:
                        self._emit_batch(b)
                        b.stamp_ns = log_ns
                        off = 0
                else:
                    b.stamp_ns = log_ns
                    off = 0
                p = packs.get(n) or batcher.packer(n)
                b.entries += p(
                    off, aid, rtr, ext, err, dlc, fd, brs, esi, tx, n,
                    buf[pos + _FRAME_SIZE : stop],
                )  # fmt: skip
                b.count += 1
                pos = stop
            elif kind == wire.MESSAGE:
                if pos + _MSG_SIZE > end:
                    break
                _, tid, log_ns, n = wire.MESSAGE_STRUCT.unpack_from(buf, pos)
                stop = pos + _MSG_SIZE + n
                if stop > end:
                    break
                messages += 1
                if w is None:
                    lost += 1
                else:
                    cid = self._topic_channels.get(tid)
                    if cid is not None:
                        tseq = self._topic_seq.get(tid, 0)
                        self._topic_seq[tid] = tseq + 1
                        w.add_message(cid, log_ns, buf[pos + _MSG_SIZE : stop], tseq)
                pos = stop
            elif kind == wire.CHANNEL:
                if pos + wire.CHANNEL_STRUCT.size > end:
                    break
                _, ci, n = wire.CHANNEL_STRUCT.unpack_from(buf, pos)
                stop = pos + wire.CHANNEL_STRUCT.size + n
                if stop > end:
                    break
                name = bytes(buf[pos + wire.CHANNEL_STRUCT.size : stop]).decode()
                while len(names) <= ci:
                    names.append("")
                names[ci] = name
                cache.pop(ci, None)
                pos = stop
            elif kind == wire.TOPIC:
                if pos + wire.TOPIC_STRUCT.size > end:
                    break
                _, tid, n = wire.TOPIC_STRUCT.unpack_from(buf, pos)
                stop = pos + wire.TOPIC_STRUCT.size + n
                if stop > end:
                    break
                d = json.loads(bytes(buf[pos + wire.TOPIC_STRUCT.size : stop]))
                self._define_topic(tid, _Topic(d["topic"], d["schema"], d["msgdef"]))
                pos = stop
                w = self._w
            elif kind == wire.DROPS:
                if pos + wire.DROPS_STRUCT.size > end:
                    break
                _, total, _t = wire.DROPS_STRUCT.unpack_from(buf, pos)
                pos += wire.DROPS_STRUCT.size
                prev = self._lane_drops.get(lane, 0)
                if total > prev:
                    self._lane_drops[lane] = total
                    self.stats.queue_dropped += total - prev
                    self._write_status("drops")
            else:
                raise RecordingError(f"lane {lane}: unknown wire record kind {kind} at {pos}")
        s = self.stats
        s.frames_received += frames
        s.messages_received += messages
        s.lost_write_error += lost
        return pos

    def _lane_batch(self, lane: int, ci: int) -> FrameBatch:
        names = self._lane_names[lane]
        name = names[ci] if ci < len(names) else ""
        b = self._batcher.batch(name)
        self._lane_cache[lane][ci] = b
        return b

    def _define_topic(self, tid: int, t: _Topic) -> None:
        old = self._topics.get(tid)
        if old is not None and old == t:
            return
        self._topics[tid] = t
        if self._w is not None:
            try:
                self._register_topic_channel(tid, t)
            except OSError as e:
                self._failed(e, "write")

    # ------------------------------------------------------------------ time
    @property
    def chunk_opened_ns(self) -> int | None:
        """Monotonic ns when the open chunk got its first message (None: no open chunk)."""
        return self._chunk_t0

    def next_deadline_ns(self) -> int | None:
        """Monotonic ns of the next thing :meth:`poll` must do, or None."""
        deadlines = []
        if self._chunk_t0 is not None:
            deadlines.append(self._chunk_t0 + self._chunk_age_ns)
        if self._w is not None:
            deadlines.append(self._file_t0 + self._rotate_ns)
        if self._retry_at is not None:
            deadlines.append(self._retry_at)
        return min(deadlines) if deadlines else None

    def poll(self) -> None:
        """Do what is due: close an old chunk, rotate an old file, retry after an error."""
        now = self._mono()
        if self._chunk_t0 is not None and now - self._chunk_t0 >= self._chunk_age_ns:
            self._finalize_chunk()
        if self._w is not None and now - self._file_t0 >= self._rotate_ns:
            self._finalize_chunk()
            if self._w is not None and now - self._file_t0 >= self._rotate_ns:
                self.rotate()
        if self._retry_at is not None and now >= self._retry_at and not self.closed:
            self.open()
        if self._w is not None:
            self._retention()
        self.stats.open_chunk_messages = (
            self._w.open_chunk_messages
            - self._chunk_batches
            + self._chunk_frames
            + self._batcher.pending_frames
            if self._w
            else 0
        )

    def close(self) -> None:
        """Finish the open file (summary, index, footer). Idempotent."""
        if self.closed:
            return
        self._finish_file()
        self.closed = True
        self.stats.open_chunk_messages = 0
