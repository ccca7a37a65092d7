"""Crash-tolerant sequential reading of MCAP recordings.

:class:`McapScanner` walks a file's data section record by record and never trusts the
summary, so it reads finished files, files cut off by a crash, and files with a corrupt tail
alike: every complete, CRC-valid chunk is yielded, and where the data section ends early the
scanner records a one-line ``problem`` (offset, what was cut). :class:`RecordingReader` adds
topic filtering, decoding and time ordering on top; with ``strict=True`` (the default) it
raises :class:`~gateway.errors.RecordingError` carrying that message *after* yielding every
complete chunk, so callers get all recoverable data and a clear error.

Times are ns since the UNIX epoch unless named ``_s``; sizes and offsets are bytes.
"""

from __future__ import annotations

import heapq
import io
import logging
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final

import can
import zstandard

from gateway.errors import RecordingError
from gateway.recording.canframe import (
    CAN_FRAME_BATCH_SCHEMA_NAME,
    CAN_FRAME_SCHEMA_NAME,
    FRAMES_TOPIC,
    DecodedFrame,
    decode_frame,
    decode_frame_batch,
    frame_to_message,
)
from gateway.recording.mcapfile import MAGIC, Op
from gateway.recording.schema import MessageSchema, schema_from_msgdef

__all__ = [
    "AttachmentInfo",
    "ChannelInfo",
    "ChunkRecord",
    "McapScanner",
    "RawMessage",
    "RecordingReader",
    "SchemaInfo",
    "is_finished",
]

_log = logging.getLogger(__name__)

_REC: Final = struct.Struct("<BQ")
_CHUNK_HEAD: Final = struct.Struct("<QQQI")
_MSG: Final = struct.Struct("<HIQQ")
_FOOTER_LEN: Final = 9 + 20


@dataclass(frozen=True)
class SchemaInfo:
    """A Schema record."""

    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelInfo:
    """A Channel record."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass(frozen=True)
class AttachmentInfo:
    """An Attachment record (times in ns since the UNIX epoch)."""

    name: str
    media_type: str
    data: bytes
    log_time: int
    create_time: int


@dataclass(frozen=True)
class RawMessage:
    """A Message record (times in ns since the UNIX epoch)."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


@dataclass
class ChunkRecord:
    """A complete, decompressed chunk: where it was, its header fields and its records."""

    offset: int
    length: int
    message_start_time: int
    message_end_time: int
    uncompressed_crc: int
    compression: str
    compressed: bytes = field(repr=False)
    records: bytes = field(repr=False)


class _Buf:
    """Little-endian field reader over a bytes body."""

    __slots__ = ("data", "pos")

    def __init__(self, data: bytes, pos: int = 0) -> None:
        self.data = data
        self.pos = pos

    def u16(self) -> int:
        (v,) = struct.unpack_from("<H", self.data, self.pos)
        self.pos += 2
        return int(v)

    def u32(self) -> int:
        (v,) = struct.unpack_from("<I", self.data, self.pos)
        self.pos += 4
        return int(v)

    def u64(self) -> int:
        (v,) = struct.unpack_from("<Q", self.data, self.pos)
        self.pos += 8
        return int(v)

    def raw(self, n: int) -> bytes:
        if self.pos + n > len(self.data):
            raise struct.error("field extends past its record")
        v = self.data[self.pos : self.pos + n]
        self.pos += n
        return v

    def string(self) -> str:
        return self.raw(self.u32()).decode()

    def str_map(self) -> dict[str, str]:
        n = self.u32()
        end = self.pos + n
        out: dict[str, str] = {}
        while self.pos < end:
            k = self.string()
            out[k] = self.string()
        return out


def parse_schema(body: bytes) -> SchemaInfo:
    """Schema record body -> :class:`SchemaInfo`."""
    b = _Buf(body)
    sid = b.u16()
    name = b.string()
    enc = b.string()
    data = b.raw(b.u32())
    return SchemaInfo(sid, name, enc, data)


def parse_channel(body: bytes) -> ChannelInfo:
    """Channel record body -> :class:`ChannelInfo`."""
    b = _Buf(body)
    cid = b.u16()
    sid = b.u16()
    topic = b.string()
    enc = b.string()
    meta = b.str_map()
    return ChannelInfo(cid, sid, topic, enc, meta)


def is_finished(path: Path) -> bool:
    """True when the file ends with a Footer record and the closing magic (was finished)."""
    try:
        with path.open("rb") as f:
            size = f.seek(0, io.SEEK_END)
            if size < len(MAGIC) * 2 + _FOOTER_LEN:
                return False
            f.seek(size - len(MAGIC) - _FOOTER_LEN)
            tail = f.read()
    except OSError:
        return False
    return tail[-8:] == MAGIC and tail[0] == Op.FOOTER and tail[1:9] == struct.pack("<Q", 20)


class McapScanner:
    """Reads an MCAP data section sequentially, stopping cleanly at the first damage.

    Iterate :meth:`chunks_and_messages` once. Schemas, channels, metadata and attachments are
    collected as they are met (a message's channel always precedes it). When iteration ends,
    ``finished`` tells whether the file has its Data End, footer and magic, ``problem`` is
    None or a one-line description of where and why the data section ended early, and
    ``good_end`` is the offset just past the last complete record.
    """

    def __init__(self, source: Path | str | IO[bytes], *, validate_crcs: bool = True) -> None:
        self._own = isinstance(source, (str, Path))
        self.name = str(source) if self._own else getattr(source, "name", "<stream>")
        try:
            self._f: IO[bytes] = open(source, "rb") if isinstance(source, (str, Path)) else source  # noqa: SIM115
            self.size = os.fstat(self._f.fileno()).st_size if self._own else self._stream_size()
        except OSError as e:
            raise RecordingError(f"{self.name}: cannot open: {e.strerror or e}") from e
        self.validate_crcs = validate_crcs
        self.header: tuple[str, str] | None = None
        self.schemas: dict[int, SchemaInfo] = {}
        self.channels: dict[int, ChannelInfo] = {}
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self.attachments: list[AttachmentInfo] = []
        self.problem: str | None = None
        self.finished = False
        self.data_end = False
        self.good_end = 0
        self.chunks = 0
        self._dctx = zstandard.ZstdDecompressor()

    def _stream_size(self) -> int:
        pos = self._f.tell()
        size = self._f.seek(0, io.SEEK_END)
        self._f.seek(pos)
        return size

    def close(self) -> None:
        """Close the file if the scanner opened it."""
        if self._own:
            self._f.close()

    def __enter__(self) -> McapScanner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ scanning
    def _fail(self, offset: int, why: str) -> None:
        self.problem = (
            f"{self.name}: data ends early at byte {offset} of {self.size}: {why}; "
            f"{self.chunks} complete chunk(s) read (run `reclaimer-gateway log recover`)"
        )

    def decompress(self, chunk: ChunkRecord, uncompressed_size: int) -> bytes:
        """The chunk's records, decompressed (raises RecordingError if undecodable)."""
        if chunk.compression == "":
            return chunk.compressed
        if chunk.compression != "zstd":
            raise RecordingError(f"unsupported chunk compression {chunk.compression!r}")
        try:
            return self._dctx.decompress(chunk.compressed, max_output_size=uncompressed_size)
        except zstandard.ZstdError as e:
            raise RecordingError(f"zstd: {e}") from e

    def chunks_and_messages(self) -> Iterator[ChunkRecord | RawMessage]:
        """Yield each complete chunk (decompressed, CRC-checked) and each loose message."""
        f = self._f
        f.seek(0)
        magic = f.read(len(MAGIC))
        if magic != MAGIC:
            raise RecordingError(f"{self.name}: not an MCAP file (bad magic {magic[:8]!r})")
        offset = len(MAGIC)
        self.good_end = offset
        while True:
            head = f.read(9)
            if len(head) == 0:
                self._fail(offset, "file ends without Data End (writer did not finish)")
                return
            if len(head) < 9:
                self._fail(offset, f"partial record header ({len(head)} of 9 bytes)")
                return
            op, length = _REC.unpack(head)
            if op == 0:
                self._fail(offset, f"invalid opcode 0x{op:02x} (garbage or zero-filled tail)")
                return
            if length > self.size - offset - 9:
                self._fail(
                    offset,
                    f"record opcode 0x{op:02x} needs {length} bytes, "
                    f"{self.size - offset - 9} left (cut mid-record)",
                )
                return
            body = f.read(length)
            if len(body) < length:
                self._fail(offset, f"record opcode 0x{op:02x} cut mid-record")
                return
            rec_start = offset
            offset += 9 + length
            try:
                if op == Op.CHUNK:
                    chunk = self._chunk(rec_start, 9 + length, body)
                    self.good_end = offset
                    self.chunks += 1
                    yield chunk
                    continue
                if op == Op.DATA_END:
                    self.good_end = offset
                    self.data_end = True
                    self.finished = is_finished(Path(self.name)) if self._own else True
                    if not self.finished:
                        self.problem = (
                            f"{self.name}: data section complete but the summary/footer "
                            "is missing or cut (run `reclaimer-gateway log recover`)"
                        )
                    return
                item = self._record(op, body)
            except (struct.error, UnicodeError, RecordingError) as e:
                self._fail(rec_start, f"corrupt record opcode 0x{op:02x}: {e}")
                return
            self.good_end = offset
            if item is not None:
                yield item

    def _chunk(self, offset: int, length: int, body: bytes) -> ChunkRecord:
        start, end, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
        b = _Buf(body, _CHUNK_HEAD.size)
        compression = b.string()
        clen = b.u64()
        compressed = b.raw(clen)
        chunk = ChunkRecord(offset, length, start, end, crc, compression, compressed, b"")
        records = self.decompress(chunk, usize)
        if len(records) != usize:
            raise RecordingError(f"chunk decompresses to {len(records)} bytes, header says {usize}")
        if self.validate_crcs and crc != 0 and zlib.crc32(records) != crc:
            raise RecordingError("chunk CRC mismatch")
        chunk.records = records
        return chunk

    def _record(self, op: int, body: bytes) -> RawMessage | None:
        if op == Op.HEADER:
            b = _Buf(body)
            self.header = (b.string(), b.string())
        elif op == Op.SCHEMA:
            s = parse_schema(body)
            self.schemas[s.id] = s
        elif op == Op.CHANNEL:
            c = parse_channel(body)
            self.channels[c.id] = c
        elif op == Op.MESSAGE:
            cid, seq, lt, pt = _MSG.unpack_from(body, 0)
            return RawMessage(cid, seq, lt, pt, body[_MSG.size :])
        elif op == Op.METADATA:
            b = _Buf(body)
            name = b.string()
            self.metadata.append((name, b.str_map()))
        elif op == Op.ATTACHMENT:
            b = _Buf(body)
            lt, ct = b.u64(), b.u64()
            name, media = b.string(), b.string()
            data = b.raw(b.u64())
            (crc,) = struct.unpack_from("<I", body, b.pos)
            if self.validate_crcs and crc != 0 and zlib.crc32(body[: b.pos]) != crc:
                raise RecordingError(f"attachment {name!r} CRC mismatch")
            self.attachments.append(AttachmentInfo(name, media, data, lt, ct))
        # message indexes, unknown and summary-only records: nothing to collect
        return None

    def chunk_messages(self, chunk: ChunkRecord) -> Iterator[tuple[int, RawMessage]]:
        """(offset in chunk, message) for each Message in a chunk; collects schemas/channels."""
        data = chunk.records
        pos = 0
        end = len(data)
        unpack_rec = _REC.unpack_from
        unpack_msg = _MSG.unpack_from
        while pos + 9 <= end:
            op, length = unpack_rec(data, pos)
            body_start = pos + 9
            stop = body_start + length
            if stop > end:
                raise RecordingError(f"record inside chunk at {chunk.offset} overruns the chunk")
            if op == Op.MESSAGE:
                cid, seq, lt, pt = unpack_msg(data, body_start)
                yield pos, RawMessage(cid, seq, lt, pt, data[body_start + _MSG.size : stop])
            elif op == Op.SCHEMA:
                s = parse_schema(data[body_start:stop])
                self.schemas[s.id] = s
            elif op == Op.CHANNEL:
                c = parse_channel(data[body_start:stop])
                self.channels[c.id] = c
            pos = stop

    def messages(self) -> Iterator[RawMessage]:
        """Every message in file order (chunks expanded)."""
        for item in self.chunks_and_messages():
            if isinstance(item, RawMessage):
                yield item
            else:
                for _, m in self.chunk_messages(item):
                    yield m


Decoder = Callable[[bytes], Any]


def _ros_to_plain(value: Any) -> Any:
    if hasattr(value, "__slots__") and not isinstance(value, (bytes, str)):
        return {k: _ros_to_plain(getattr(value, k)) for k in value.__slots__}
    if isinstance(value, list):
        return [_ros_to_plain(v) for v in value]
    return value


class RecordingReader:
    """High-level reading of one recording (finished, crashed or truncated).

    With ``strict`` the iterators raise :class:`RecordingError` (the scanner's ``problem``)
    after every complete chunk has been yielded; otherwise they log a warning and stop.
    """

    def __init__(
        self, source: Path | str | IO[bytes], *, strict: bool = True, validate_crcs: bool = True
    ) -> None:
        self.source: Path | IO[bytes] = Path(source) if isinstance(source, (str, Path)) else source
        self.path = (
            Path(source)
            if isinstance(source, (str, Path))
            else Path(str(getattr(source, "name", "<stream>")))
        )
        self.strict = strict
        self.validate_crcs = validate_crcs
        self.scanner: McapScanner | None = None
        self._decoders: dict[int, Decoder] = {}

    def _end(self, scanner: McapScanner) -> None:
        scanner.close()
        if scanner.problem is not None:
            if self.strict:
                raise RecordingError(scanner.problem)
            _log.warning("%s", scanner.problem)

    def messages(
        self, topics: Iterable[str] | None = None
    ) -> Iterator[tuple[ChannelInfo, RawMessage]]:
        """(channel, message) in file order, optionally only for ``topics``."""
        wanted = set(topics) if topics is not None else None
        scanner = McapScanner(self.source, validate_crcs=self.validate_crcs)
        self.scanner = scanner
        try:
            for m in scanner.messages():
                ch = scanner.channels.get(m.channel_id)
                if ch is None:
                    raise RecordingError(f"{self.path}: message on unknown channel {m.channel_id}")
                if wanted is None or ch.topic in wanted:
                    yield ch, m
        except BaseException:
            scanner.close()
            raise
        self._end(scanner)

    def ordered_messages(
        self, topics: Iterable[str] | None = None, window_ns: int = 5_000_000_000
    ) -> Iterator[tuple[ChannelInfo, RawMessage]]:
        """Like :meth:`messages` but in log-time order, given disorder <= ``window_ns``.

        Lanes from different threads reach the writer up to one producer batch apart
        (tens of ms), so the default 5 s window orders any file this recorder writes.
        """
        heap: list[tuple[int, int, ChannelInfo, RawMessage]] = []
        try:
            for n, (ch, m) in enumerate(self.messages(topics)):
                heapq.heappush(heap, (m.log_time, n, ch, m))
                while heap and heap[0][0] <= m.log_time - window_ns:
                    _, _, c2, m2 = heapq.heappop(heap)
                    yield c2, m2
        except RecordingError:
            while heap:  # a damaged file: everything read so far first, then the error
                _, _, c2, m2 = heapq.heappop(heap)
                yield c2, m2
            raise
        while heap:
            _, _, c2, m2 = heapq.heappop(heap)
            yield c2, m2

    def decoder(self, channel: ChannelInfo) -> Decoder:
        """The payload decoder for a channel: fast paths for our schemas, else mcap_ros2."""
        sid = channel.schema_id
        dec = self._decoders.get(sid)
        if dec is not None:
            return dec
        assert self.scanner is not None
        schema = self.scanner.schemas.get(sid)
        if schema is None or channel.message_encoding != "cdr" or schema.encoding != "ros2msg":
            raise RecordingError(f"{self.path}: topic {channel.topic!r} is not ros2msg/cdr")
        if schema.name == CAN_FRAME_SCHEMA_NAME:  # format 1: one frame per message
            dec = decode_frame
        elif schema.name == CAN_FRAME_BATCH_SCHEMA_NAME:
            dec = decode_frame_batch
        else:
            flat: MessageSchema | None = schema_from_msgdef(schema.name, schema.data.decode())
            if flat is not None:
                dec = flat.decode
            else:
                from mcap_ros2._dynamic import generate_dynamic

                types = generate_dynamic(schema.name, schema.data.decode())
                fn = types[schema.name]

                def dec(data: bytes, _fn: Callable[[bytes], Any] = fn) -> Any:
                    return _ros_to_plain(_fn(data))

        self._decoders[sid] = dec
        return dec

    def decoded(
        self, topics: Iterable[str] | None = None
    ) -> Iterator[tuple[ChannelInfo, RawMessage, Any]]:
        """(channel, message, decoded payload) in file order.

        ``/can/frames`` payloads decode to a list of :class:`DecodedFrame` (a
        ``CanFrameBatch``) or, in recordings written before batching, one DecodedFrame.
        """
        for ch, m in self.messages(topics):
            yield ch, m, self.decoder(ch)(m.data)

    def decoded_frames(
        self, *, ordered: bool = True, window_ns: int = 5_000_000_000
    ) -> Iterator[DecodedFrame]:
        """Every ``/can/frames`` frame, batches expanded; ``ordered``: by frame time, given
        disorder <= ``window_ns`` (ns) in the file (the recorder's is tens of ms)."""
        heap: list[tuple[int, int, DecodedFrame]] = []
        n = 0
        try:
            for ch, m in self.messages([FRAMES_TOPIC]):
                value = self.decoder(ch)(m.data)
                batch: list[DecodedFrame] = value if isinstance(value, list) else [value]
                if not ordered:
                    yield from batch
                    continue
                last = 0
                for fr in batch:
                    last = fr.sec * 1_000_000_000 + fr.nanosec
                    heapq.heappush(heap, (last, n, fr))
                    n += 1
                while heap and heap[0][0] <= last - window_ns:
                    yield heapq.heappop(heap)[2]
        except RecordingError:
            while heap:  # a damaged file: everything read so far first, then the error
                yield heapq.heappop(heap)[2]
            raise
        while heap:
            yield heapq.heappop(heap)[2]

    def frames(
        self, directions: Iterable[int] | None = None, *, ordered: bool = True
    ) -> Iterator[can.Message]:
        """``/can/frames`` as :class:`can.Message` (``directions``: Direction values)."""
        dirs = set(directions) if directions is not None else None
        for fr in self.decoded_frames(ordered=ordered):
            if dirs is None or fr.direction in dirs:
                yield frame_to_message(fr)
