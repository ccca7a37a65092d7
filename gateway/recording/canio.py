"""python-can plugin: read and write ``.mcap`` CAN logs (``can.Logger`` / ``can.LogReader``).

Registered through the entry points ``can.io.message_writer`` and ``can.io.message_reader``
with key ``.mcap`` (see pyproject.toml), so ``python -m can.logger -f x.mcap`` and
``python -m can.player x.mcap`` work, and files are the same ``/can/frames`` recordings the
gateway writes (``reclaimer_msgs/msg/CanFrameBatch``, CDR: one message per bus holding up
to ``frames_per_message`` frames; Foxglove reads them natively).

:class:`McapWriter` writes synchronously in the calling thread (as python-can's BLFWriter
does); the gateway itself uses :class:`gateway.recording.Recorder`, which keeps the work off
the control loop. Timestamps: s since the UNIX epoch (python-can's).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from io import BufferedIOBase
from typing import Any, BinaryIO, cast

import can
from can.io.generic import BinaryIOMessageReader, BinaryIOMessageWriter
from can.typechecking import StringPathLike

from gateway import __version__
from gateway.recording.canframe import (
    CAN_FRAME_BATCH_MSGDEF,
    CAN_FRAME_BATCH_SCHEMA_NAME,
    FRAMES_TOPIC,
    Direction,
    FrameBatch,
    FrameBatcher,
    check_channel_name,
    split_timestamp,
)
from gateway.recording.mcapfile import McapFileWriter
from gateway.recording.reader import RecordingReader

__all__ = ["McapReader", "McapWriter"]

_CH = 1


class McapWriter(BinaryIOMessageWriter):
    """Writes :class:`can.Message` objects to an MCAP file's ``/can/frames`` topic.

    :param file: path or binary file object to write to
    :param channel: channel name stored when ``msg.channel`` is None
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
        channel: str = "can0",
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
        self._channel = check_channel_name(channel)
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
        self._pending = 0  # entry bytes in open batches
        self._seq = 0
        self._chunk_t0 = 0
        self._stopped = False

    def on_message_received(self, msg: can.Message) -> None:
        """Append one frame (``is_rx`` gives the direction)."""
        ch = msg.channel
        batch = self._names.get(ch)
        if batch is None:
            name = check_channel_name(ch) if ch is not None else self._channel
            batch = self._names[ch] = self._batcher.batch(name)
        log_ns = split_timestamp(msg.timestamp or time.time())[0]
        w = self._w
        if not w.chunk and not self._pending:
            self._chunk_t0 = time.monotonic_ns()
        done = self._batcher.add(
            batch, log_ns, msg.arbitration_id, msg.is_remote_frame, msg.is_extended_id,
            msg.is_error_frame, msg.dlc, msg.is_fd, msg.bitrate_switch,
            msg.error_state_indicator, Direction.RX if msg.is_rx else Direction.TX,
            bytes(msg.data),
        )  # fmt: skip
        if done is not None:
            self._emit(done)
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

    def _flush(self) -> None:
        for b in self._batcher.drain():
            self._emit(b)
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
        for b in self._batcher.drain():
            self._emit(b)
        self._w.finish()
        super().stop()


class McapReader(BinaryIOMessageReader):
    """Iterates the ``/can/frames`` of an MCAP recording as :class:`can.Message`, time-ordered.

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
        reader = RecordingReader(cast(BinaryIO, self.file), strict=self._strict)
        yield from reader.frames(self._dirs)
