"""python-can plugin: read and write ``.mcap`` CAN logs (``can.Logger`` / ``can.LogReader``).

Registered through the entry points ``can.io.message_writer`` and ``can.io.message_reader``
with key ``.mcap`` (see pyproject.toml), so ``python -m can.logger -f x.mcap`` and
``python -m can.player x.mcap`` work, and files are the same ``/can/frames`` recordings the
gateway writes (``reclaimer_msgs/msg/CanFrameBatch``, CDR: one message per bus holding up
to ``frames_per_message`` frames; Foxglove reads them natively).

:class:`McapWriter` writes synchronously in the calling thread (as python-can's BLFWriter
does); the gateway itself uses :class:`gateway.recording.Recorder`, which keeps the work off
the control loop. Timestamps: s since the UNIX epoch (python-can's), kept exactly (to the
ns; 0.0 stays 0.0). Channels come back as written: None stays None (stored as an empty
``frame_id``), ints stay ints (their decimal string is stored, and a ``python_can.channels``
Metadata record marks it as an int), strings stay strings (an int and a str of the same
decimal name in one file both come back as the int).

:class:`McapReader` yields the frames in time order across buses, whatever order the batches
are in the file: a finished file is read through its chunk index in log-time order (mcap's
``iter_messages(log_time_order=True)``, chunk by chunk, not all in memory); a file without
summary (crashed, truncated) is read sequentially with the recorder's bounded-disorder
window. The writer closes a bus's batch once frames of other buses are more than
``message_span_s`` past it, so its files are in time order batch by batch.
"""

from __future__ import annotations

import heapq
import io
import logging
import struct
import time
from collections.abc import Iterable, Iterator
from io import BufferedIOBase
from typing import Any, BinaryIO, Final, cast

import can
import zstandard
from can.io.generic import BinaryIOMessageReader, BinaryIOMessageWriter
from can.typechecking import StringPathLike
from mcap.exceptions import McapError
from mcap.reader import SeekingReader

from gateway import __version__
from gateway.errors import RecordingError
from gateway.recording.canframe import (
    CAN_FRAME_BATCH_MSGDEF,
    CAN_FRAME_BATCH_SCHEMA_NAME,
    CAN_FRAME_SCHEMA_NAME,
    FRAMES_TOPIC,
    MAX_OFFSET_NS,
    DecodedFrame,
    Direction,
    FrameBatch,
    FrameBatcher,
    check_channel_name,
    decode_frame,
    decode_frame_batch,
    split_timestamp,
)
from gateway.recording.mcapfile import MAGIC, McapFileWriter
from gateway.recording.reader import RecordingReader

__all__ = ["CHANNELS_METADATA", "McapReader", "McapWriter"]

_log = logging.getLogger(__name__)

_CH = 1
_NS: Final = 1_000_000_000

CHANNELS_METADATA: Final = "python_can.channels"
"""Metadata record name: ``{frame_id: "int"}`` for buses whose python-can channel was an int."""

_FOOTER: Final = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset, crc


_NO_BATCH: Final = 1 << 63


def _stamp(b: FrameBatch) -> int:
    return b.stamp_ns


def _first(batch: tuple[int, bytes, int]) -> int:
    return batch[0]


class McapWriter(BinaryIOMessageWriter):
    """Writes :class:`can.Message` objects to an MCAP file's ``/can/frames`` topic.

    :param file: path or binary file object to write to
    :param channel: channel stored when ``msg.channel`` is None (default None: stored as an
        empty ``frame_id`` and read back as None)
    :param chunk_size: uncompressed chunk size limit (bytes)
    :param flush_interval_s: write the open chunk once it is this old (s), bounding loss
    :param compression_level: zstd level (0 = uncompressed)
    :param frames_per_message: frames per ``/can/frames`` batch message (at most)
    :param message_span_s: a batch spans at most this long (s)
    """

    def __init__(
        self,
        file: StringPathLike | BinaryIO | BufferedIOBase,
        append: bool = False,
        channel: str | int | None = None,
        chunk_size: int = 4 * 1024 * 1024,
        flush_interval_s: float = 1.0,
        compression_level: int = 3,
        frames_per_message: int = 256,
        message_span_s: float = 0.25,
        **kwargs: Any,
    ) -> None:
        if append:
            raise ValueError("appending to an MCAP file is not supported; write a new file")
        super().__init__(file, mode="wb")
        check_channel_name(channel)
        self._channel = channel
        self._chunk_size = int(chunk_size)
        self._flush_ns = int(float(flush_interval_s) * 1e9)
        self._w = McapFileWriter(
            cast(BinaryIO, self.file),
            compression_level=int(compression_level),
            library=f"reclaimer-gateway/{__version__} python-can/{can.__version__}",
        )
        self._w.start()
        self._w.add_metadata(
            "reclaimer_gateway.recording",
            {"writer": "python-can plugin", "start_unix_ns": str(time.time_ns())},
        )
        self._w.add_schema(
            1, CAN_FRAME_BATCH_SCHEMA_NAME, "ros2msg", CAN_FRAME_BATCH_MSGDEF.encode()
        )
        self._w.add_channel(_CH, FRAMES_TOPIC, "cdr", 1)
        self._batcher = FrameBatcher(int(frames_per_message), int(float(message_span_s) * 1e9))
        self._names: dict[object, FrameBatch] = {}
        self._int_names: set[str] = set()
        self._oldest_ns = _NO_BATCH  # <= the stamp of every open batch
        self._pending = 0  # entry bytes in open batches
        self._seq = 0
        self._chunk_t0 = 0
        self._stopped = False

    def _batch_for(self, channel: object) -> FrameBatch:
        key = channel if channel is not None else self._channel
        name = check_channel_name(key)
        if type(key) is int and name not in self._int_names:
            # before the chunk that will hold the frame: sequential readers see it first
            self._int_names.add(name)
            self._w.add_metadata(CHANNELS_METADATA, {name: "int"})
        batch = self._names[channel] = self._batcher.batch(name)
        return batch

    def _close_stale(self, log_ns: int) -> None:
        """Emit, oldest first, the batches that started more than the span before ``log_ns``.

        A quiet bus's batch would otherwise stay open until the next flush, landing in the
        file far (in log time) behind the frames of the busy buses.
        """
        limit = log_ns - self._batcher.max_span_ns
        if self._oldest_ns >= limit:
            return
        batches = self._batcher.batches.values()
        stale = sorted((b for b in batches if b.count and b.stamp_ns < limit), key=_stamp)
        for b in stale:
            self._emit((b.stamp_ns, b.payload(), b.count))
            b.reset()
        self._oldest_ns = min((b.stamp_ns for b in batches if b.count), default=_NO_BATCH)

    def on_message_received(self, msg: can.Message) -> None:
        """Append one frame (``is_rx`` gives the direction; ``timestamp`` s since the epoch)."""
        ch = msg.channel
        batch = self._names.get(ch)
        if batch is None:
            batch = self._batch_for(ch)
        log_ns = split_timestamp(msg.timestamp)[0]
        w = self._w
        if not w.chunk and not self._pending:
            self._chunk_t0 = time.monotonic_ns()
        self._close_stale(log_ns)
        done = self._batcher.add(
            batch, log_ns, msg.arbitration_id, msg.is_remote_frame, msg.is_extended_id,
            msg.is_error_frame, msg.dlc, msg.is_fd, msg.bitrate_switch,
            msg.error_state_indicator, Direction.RX if msg.is_rx else Direction.TX,
            bytes(msg.data),
        )  # fmt: skip
        if done is not None:
            self._emit(done)
        if batch.count == 1:
            self._oldest_ns = min(self._oldest_ns, batch.stamp_ns)
        self._pending = sum(len(b.entries) for b in self._batcher.batches.values())
        if (
            len(w.chunk) + self._pending >= self._chunk_size
            or time.monotonic_ns() - self._chunk_t0 >= self._flush_ns
        ):
            self._flush()

    def _emit(self, batch: tuple[int, bytes, int]) -> None:
        log_ns, payload, _frames = batch
        self._w.add_message(_CH, log_ns, payload, self._seq)
        self._seq += 1

    def _drain(self) -> None:
        for b in sorted(self._batcher.drain(), key=_first):
            self._emit(b)
        self._oldest_ns = _NO_BATCH

    def _flush(self) -> None:
        self._drain()
        self._pending = 0
        self._w.finalize_chunk()
        self.file.flush()

    def file_size(self) -> int:
        """Bytes written so far plus the open chunk's uncompressed size (an upper bound)."""
        return self._w.offset + len(self._w.chunk) + self._pending

    def stop(self) -> None:
        """Finish the file (summary, index, footer) and close it."""
        if self._stopped:
            return
        self._stopped = True
        self._drain()
        self._w.finish()
        super().stop()


_MCAP_ERRORS: Final = (McapError, ValueError, struct.error, EOFError, zstandard.ZstdError)


def _has_summary(f: BinaryIO) -> bool:
    """True when a seekable stream ends with a Footer pointing at a summary section."""
    try:
        if not f.seekable():
            return False
        size = f.seek(0, io.SEEK_END)
        if size < 2 * len(MAGIC) + _FOOTER.size:
            return False
        f.seek(size - len(MAGIC) - _FOOTER.size)
        tail = f.read(_FOOTER.size + len(MAGIC))
    except OSError:
        return False
    if len(tail) != _FOOTER.size + len(MAGIC) or tail[_FOOTER.size :] != MAGIC:
        return False
    op, length, summary_start, _, _ = _FOOTER.unpack_from(tail)
    return bool(op == 0x02 and length == 20 and 0 < summary_start < size)


def _frames_of(schema_name: str, payload: bytes) -> list[DecodedFrame]:
    if schema_name == CAN_FRAME_BATCH_SCHEMA_NAME:
        return decode_frame_batch(payload)
    if schema_name == CAN_FRAME_SCHEMA_NAME:  # format 1: one frame per message
        return [decode_frame(payload)]
    raise RecordingError(f"{FRAMES_TOPIC} has schema {schema_name!r}, not a CAN frame schema")


def _int_channels(metadata: Iterable[tuple[str, dict[str, str]]]) -> set[str]:
    return {
        k
        for name, data in metadata
        if name == CHANNELS_METADATA
        for k, v in data.items()
        if v == "int"
    }


class McapReader(BinaryIOMessageReader):
    """Iterates the ``/can/frames`` of an MCAP recording as :class:`can.Message`, time-ordered.

    Frames come in time order across buses (ties: file order). Timestamps in s since the
    UNIX epoch, exact to the stored ns.

    :param file: path or binary file object
    :param direction: ``"rx"``, ``"tx"`` or None (both; ``is_rx`` tells them apart)
    :param strict: raise :class:`gateway.errors.RecordingError` at the end of a truncated
        file (after yielding every complete chunk); default: log a warning and stop
    """

    def __init__(
        self,
        file: StringPathLike | BinaryIO | BufferedIOBase,
        direction: str | None = None,
        strict: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(file, mode="rb")
        if direction not in (None, "rx", "tx"):
            raise ValueError(f"direction must be 'rx', 'tx' or None, not {direction!r}")
        self._dirs = (
            None if direction is None else {Direction.RX if direction == "rx" else Direction.TX}
        )
        self._strict = bool(strict)

    def __iter__(self) -> Iterator[can.Message]:
        f = cast(BinaryIO, self.file)
        indexed = self._indexed(f) if _has_summary(f) else None
        frames, ints = indexed if indexed is not None else self._sequential(f)
        dirs = self._dirs
        for fr in frames:
            if dirs is None or fr.direction in dirs:
                yield _to_message(fr, ints)

    def _indexed(self, f: BinaryIO) -> tuple[Iterator[DecodedFrame], set[str]] | None:
        """A finished file: batches in log-time order through the chunk index (mcap); None
        when the summary cannot be read (the file is then scanned sequentially)."""
        try:
            f.seek(0)
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
            ints = _int_channels((m.name, m.metadata) for m in reader.iter_metadata())
        except _MCAP_ERRORS as e:
            _log.warning("%s: unreadable MCAP summary (%s): reading sequentially", self._name(), e)
            return None
        if summary is None or not summary.chunk_indexes:
            return None

        def batches() -> Iterator[tuple[int, list[DecodedFrame]]]:
            try:
                for schema, _ch, msg in reader.iter_messages(
                    topics=[FRAMES_TOPIC], log_time_order=True
                ):
                    yield msg.log_time, _frames_of(schema.name if schema else "", msg.data)
            except _MCAP_ERRORS as e:  # a damaged chunk: as the sequential scanner does
                problem = f"{self._name()}: damaged chunk: {e}"
                if self._strict:
                    raise RecordingError(problem) from e
                _log.warning("%s", problem)

        # a batch's frames lie within MAX_OFFSET_NS of its log time (its first frame's), so
        # with batches in log-time order no later batch has a frame before this bound
        return self._merge(batches(), MAX_OFFSET_NS), ints

    def _sequential(self, f: BinaryIO) -> tuple[Iterator[DecodedFrame], set[str]]:
        """No summary (crashed, truncated, not seekable): file order, bounded-disorder window."""
        reader = RecordingReader(f, strict=self._strict)
        ints: set[str] = set()

        def batches() -> Iterator[tuple[int, list[DecodedFrame]]]:
            seen = 0
            for ch, m in reader.messages([FRAMES_TOPIC]):
                scanner = reader.scanner
                assert scanner is not None
                if len(scanner.metadata) != seen:  # precede the chunks of their frames
                    ints.update(_int_channels(scanner.metadata[seen:]))
                    seen = len(scanner.metadata)
                schema = scanner.schemas.get(ch.schema_id)
                yield m.log_time, _frames_of(schema.name if schema else "", m.data)

        # the writers keep batches within a few hundred ms of log-time order (5 s window as
        # RecordingReader.decoded_frames)
        return self._merge(batches(), MAX_OFFSET_NS + 5 * _NS), ints

    def _merge(
        self, batches: Iterator[tuple[int, list[DecodedFrame]]], slack_ns: int
    ) -> Iterator[DecodedFrame]:
        """Frames in time order, given no batch after one logged at t has a frame < t - slack."""
        heap: list[tuple[int, int, DecodedFrame]] = []
        n = 0
        hi = -(1 << 63)
        try:
            for log_ns, frames in batches:
                hi = max(hi, log_ns)
                bound = hi - slack_ns
                while heap and heap[0][0] < bound:
                    yield heapq.heappop(heap)[2]
                for fr in frames:
                    heapq.heappush(heap, (fr.sec * _NS + fr.nanosec, n, fr))
                    n += 1
        except RecordingError:
            while heap:  # everything readable first, then the error
                yield heapq.heappop(heap)[2]
            raise
        while heap:
            yield heapq.heappop(heap)[2]

    def _name(self) -> str:
        return str(getattr(self.file, "name", "<stream>"))


def _to_message(fr: DecodedFrame, int_channels: set[str]) -> can.Message:
    """A decoded frame -> :class:`can.Message`, timestamp exact to the ns, channel typed."""
    name = fr.channel
    channel: str | int | None = None if not name else int(name) if name in int_channels else name
    return can.Message(
        timestamp=(fr.sec * _NS + fr.nanosec) / _NS,  # int / int: correctly rounded
        arbitration_id=fr.id,
        is_extended_id=fr.is_extended,
        is_remote_frame=fr.is_rtr,
        is_error_frame=fr.is_error,
        channel=channel,
        dlc=fr.dlc,
        data=fr.data,
        is_fd=fr.is_fd,
        is_rx=fr.direction == Direction.RX,
        bitrate_switch=fr.bitrate_switch,
        error_state_indicator=fr.error_state_indicator,
        check=False,
    )
