"""A fast, chunked MCAP writer (spec: https://mcap.dev/spec) with zstd chunks.

Why not ``mcap.writer.Writer``: it costs ~3.4 us per message here (a BytesIO record builder
per message); this writer appends prebuilt Message records to a bytearray and keeps the message
index as an ``array('Q')`` of (log_time, offset) pairs, so the per-message cost is a few
hundred ns on top of encoding. The output is a standard MCAP file: header, then in the data
section Schema/Channel/Metadata/Attachment records (outside chunks, before first use) and
zstd Chunks each followed by their Message Index records, then Data End, the summary
(schemas, channels, statistics, chunk/attachment/metadata indexes, summary offsets), the
footer and the closing magic.

Times are ns since the UNIX epoch; sizes are bytes. Every stream write is one ``write`` call
of a whole record group, so an I/O error (ENOSPC...) surfaces as :class:`OSError` from the
method that wrote, and whatever reached the file before it is a prefix of valid records.
"""

from __future__ import annotations

import struct
import sys
import zlib
from array import array
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import BinaryIO, Final

import numpy as np
import numpy.typing as npt
import zstandard

__all__ = [
    "MAGIC",
    "ChunkInfo",
    "McapFileWriter",
    "Op",
    "encode_map",
    "encode_str",
    "index_pairs",
]

MAGIC: Final = b"\x89MCAP0\r\n"


class Op:
    """MCAP record opcodes."""

    HEADER: Final = 0x01
    FOOTER: Final = 0x02
    SCHEMA: Final = 0x03
    CHANNEL: Final = 0x04
    MESSAGE: Final = 0x05
    CHUNK: Final = 0x06
    MESSAGE_INDEX: Final = 0x07
    CHUNK_INDEX: Final = 0x08
    ATTACHMENT: Final = 0x09
    ATTACHMENT_INDEX: Final = 0x0A
    STATISTICS: Final = 0x0B
    METADATA: Final = 0x0C
    METADATA_INDEX: Final = 0x0D
    SUMMARY_OFFSET: Final = 0x0E
    DATA_END: Final = 0x0F


_REC: Final = struct.Struct("<BQ")
_MSG_HEAD: Final = struct.Struct("<BQHIQQ")
_LITTLE: Final = sys.byteorder == "little"


def encode_str(s: str) -> bytes:
    """MCAP string: u32 byte length + UTF-8."""
    raw = s.encode()
    return struct.pack("<I", len(raw)) + raw


def encode_map(m: Mapping[str, str]) -> bytes:
    """MCAP ``Map<string, string>``: u32 byte length + (key, value) strings."""
    body = b"".join(encode_str(k) + encode_str(v) for k, v in m.items())
    return struct.pack("<I", len(body)) + body


def _u16_u64_map(m: Mapping[int, int]) -> bytes:
    body = b"".join(struct.pack("<HQ", k, v) for k, v in sorted(m.items()))
    return struct.pack("<I", len(body)) + body


def record(op: int, body: bytes) -> bytes:
    """A whole MCAP record: opcode u8, length u64, body."""
    return _REC.pack(op, len(body)) + body


def index_pairs(pairs: array[int]) -> npt.NDArray[np.uint64]:
    """An ``array('Q')`` of (log_time, offset) pairs -> (n, 2) little-endian uint64, sorted
    by log time (stable, so equal times keep file order). Copies: ``pairs`` stays free."""
    v = np.frombuffer(pairs.tobytes(), dtype=np.uint64).reshape(-1, 2)
    if not _LITTLE:  # pragma: no cover - big-endian hosts
        v = v.byteswap()
    t = v[:, 0]
    if len(t) > 1 and bool(np.any(t[1:] < t[:-1])):
        v = v[np.argsort(t, kind="stable")]
    return v.astype("<u8", copy=False)


@dataclass
class ChunkInfo:
    """Summary of one written chunk (for the chunk index and statistics)."""

    start_offset: int
    length: int
    message_start_time: int
    message_end_time: int
    message_index_offsets: dict[int, int]
    message_index_length: int
    compressed_size: int
    uncompressed_size: int
    compression: str


@dataclass
class _Stats:
    message_count: int = 0
    message_start_time: int = 0
    message_end_time: int = 0
    channel_message_counts: dict[int, int] = field(default_factory=dict)


class McapFileWriter:
    """Writes one MCAP file to a binary stream (which it does not close).

    ``compression_level`` is the zstd level (1..22; 0 = no compression). Messages go into the
    open chunk; the caller decides when to close it with :meth:`finalize_chunk` (size, age).
    """

    def __init__(
        self,
        stream: BinaryIO,
        *,
        compression_level: int = 3,
        profile: str = "ros2",
        library: str = "reclaimer-gateway",
    ) -> None:
        self._stream = stream
        self._profile = profile
        self._library = library
        self._compressor = (
            zstandard.ZstdCompressor(level=compression_level) if compression_level > 0 else None
        )
        self.offset = 0  #: bytes written to the stream so far
        self.chunk = bytearray()  #: uncompressed records of the open chunk
        self.index: dict[int, array[int]] = {}  #: channel id -> (log_time, offset) pairs
        self._schemas: dict[int, bytes] = {}
        self._channels: dict[int, bytes] = {}
        self._chunks: list[ChunkInfo] = []
        self._attachment_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._stats = _Stats()
        self._attachment_count = 0
        self._metadata_count = 0
        self.finished = False

    # ------------------------------------------------------------------ low level
    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self.offset += len(data)

    @property
    def chunk_count(self) -> int:
        """Chunks written so far."""
        return len(self._chunks)

    @property
    def message_count(self) -> int:
        """Messages in written chunks so far (the open chunk excluded)."""
        return self._stats.message_count

    @property
    def open_chunk_messages(self) -> int:
        """Messages in the open (not yet written) chunk."""
        return sum(len(a) for a in self.index.values()) // 2

    def start(self) -> None:
        """Write the magic and the Header record."""
        self._write(
            MAGIC + record(Op.HEADER, encode_str(self._profile) + encode_str(self._library))
        )

    def add_schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None:
        """Write a Schema record (id >= 1) now, outside any chunk."""
        body = (
            struct.pack("<H", schema_id)
            + encode_str(name)
            + encode_str(encoding)
            + struct.pack("<I", len(data))
            + data
        )
        rec = record(Op.SCHEMA, body)
        self._write(rec)
        self._schemas[schema_id] = rec

    def add_channel(
        self,
        channel_id: int,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: Mapping[str, str] | None = None,
    ) -> None:
        """Write a Channel record now, outside any chunk."""
        body = (
            struct.pack("<HH", channel_id, schema_id)
            + encode_str(topic)
            + encode_str(message_encoding)
            + encode_map(metadata or {})
        )
        rec = record(Op.CHANNEL, body)
        self._write(rec)
        self._channels[channel_id] = rec
        self.index.setdefault(channel_id, array("Q"))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a Metadata record (indexed in the summary)."""
        rec = record(Op.METADATA, encode_str(name) + encode_map(data))
        start = self.offset
        self._write(rec)
        self._metadata_count += 1
        self._metadata_indexes.append(
            record(Op.METADATA_INDEX, struct.pack("<QQ", start, len(rec)) + encode_str(name))
        )

    def add_attachment(
        self, name: str, media_type: str, data: bytes, log_time: int, create_time: int
    ) -> None:
        """Write an Attachment record (times in ns since the UNIX epoch)."""
        body = (
            struct.pack("<QQ", log_time, create_time)
            + encode_str(name)
            + encode_str(media_type)
            + struct.pack("<Q", len(data))
            + data
        )
        body += struct.pack("<I", zlib.crc32(body))
        rec = record(Op.ATTACHMENT, body)
        start = self.offset
        self._write(rec)
        self._attachment_count += 1
        self._attachment_indexes.append(
            record(
                Op.ATTACHMENT_INDEX,
                struct.pack("<QQQQQ", start, len(rec), log_time, create_time, len(data))
                + encode_str(name)
                + encode_str(media_type),
            )
        )

    # ------------------------------------------------------------------ messages
    def add_message(
        self,
        channel_id: int,
        log_time: int,
        data: bytes,
        sequence: int = 0,
        publish_time: int | None = None,
    ) -> None:
        """Append one message to the open chunk (times in ns)."""
        idx = self.index[channel_id]
        off = len(self.chunk)
        self.chunk += _MSG_HEAD.pack(
            Op.MESSAGE,
            22 + len(data),
            channel_id,
            sequence & 0xFFFFFFFF,
            log_time,
            log_time if publish_time is None else publish_time,
        )
        self.chunk += data
        idx.append(log_time)
        idx.append(off)

    def finalize_chunk(self) -> bool:
        """Compress and write the open chunk and its message indexes. False if it was empty."""
        if not self.chunk:
            return False
        data = bytes(self.chunk)
        pair_sets: list[tuple[int, npt.NDArray[np.uint64]]] = []
        start = 2**64 - 1
        end = 0
        for cid, pairs in self.index.items():
            if not pairs:
                continue
            v = index_pairs(pairs)
            start = min(start, int(v[0, 0]))
            end = max(end, int(v[-1, 0]))
            pair_sets.append((cid, v))
        self.write_chunk(data, start, end, pair_sets)
        self.chunk.clear()
        for a in self.index.values():
            del a[:]
        return True

    def write_chunk(
        self,
        data: bytes,
        start: int,
        end: int,
        pair_sets: Iterable[tuple[int, npt.NDArray[np.uint64]]],
        compressed: bytes | None = None,
        compression: str | None = None,
        crc: int | None = None,
    ) -> None:
        """Write a chunk of uncompressed records ``data`` with its message indexes.

        ``pair_sets`` are (channel id, (n, 2) uint64 (log_time, offset) sorted by time, see
        :func:`index_pairs`); ``start``/``end`` the
        message time range in ns. Recovery passes the already-compressed bytes to copy as-is.
        """
        if compressed is None:
            if self._compressor is not None:
                compressed = self._compressor.compress(data)
                compression = "zstd"
            else:
                compressed = data
                compression = ""
        assert compression is not None
        body = (
            struct.pack("<QQQI", start, end, len(data), zlib.crc32(data) if crc is None else crc)
            + encode_str(compression)
            + struct.pack("<Q", len(compressed))
        )
        chunk_start = self.offset
        head = _REC.pack(Op.CHUNK, len(body) + len(compressed)) + body
        chunk_len = len(head) + len(compressed)
        index_offsets: dict[int, int] = {}
        index_recs: list[bytes] = []
        counts: list[tuple[int, int]] = []
        pos = chunk_start + chunk_len
        for cid, pairs in pair_sets:
            raw = pairs.astype("<u8", copy=False).tobytes()
            rec = record(Op.MESSAGE_INDEX, struct.pack("<HI", cid, len(raw)) + raw)
            index_offsets[cid] = pos
            pos += len(rec)
            index_recs.append(rec)
            counts.append((cid, len(pairs)))
        # One write per chunk: after a crash the chunk is wholly in the file or the tail is
        # a partial record that readers and recovery detect and drop.
        self._write(b"".join([head, compressed, *index_recs]))
        stats = self._stats
        if stats.message_count == 0:
            stats.message_start_time = start
        stats.message_start_time = min(stats.message_start_time, start)
        stats.message_end_time = max(stats.message_end_time, end)
        for cid, n in counts:
            stats.channel_message_counts[cid] = stats.channel_message_counts.get(cid, 0) + n
            stats.message_count += n
        self._chunks.append(
            ChunkInfo(
                start_offset=chunk_start,
                length=chunk_len,
                message_start_time=start,
                message_end_time=end,
                message_index_offsets=index_offsets,
                message_index_length=pos - chunk_start - chunk_len,
                compressed_size=len(compressed),
                uncompressed_size=len(data),
                compression=compression,
            )
        )

    # ------------------------------------------------------------------ finish
    def finish(self) -> None:
        """Write the open chunk, Data End, the summary section, the footer and the magic."""
        if self.finished:
            return
        self.finalize_chunk()
        out: list[bytes] = [record(Op.DATA_END, struct.pack("<I", 0))]
        summary_start = self.offset + len(out[0])
        groups: list[tuple[int, list[bytes]]] = [
            (Op.SCHEMA, list(self._schemas.values())),
            (Op.CHANNEL, list(self._channels.values())),
        ]
        st = self._stats
        stats_body = struct.pack(
            "<QHIIIIQQ",
            st.message_count,
            len(self._schemas),
            len(self._channels),
            self._attachment_count,
            self._metadata_count,
            len(self._chunks),
            st.message_start_time,
            st.message_end_time,
        ) + _u16_u64_map(st.channel_message_counts)
        groups.append((Op.STATISTICS, [record(Op.STATISTICS, stats_body)]))
        chunk_indexes = [
            record(
                Op.CHUNK_INDEX,
                struct.pack(
                    "<QQQQ", c.message_start_time, c.message_end_time, c.start_offset, c.length
                )
                + _u16_u64_map(c.message_index_offsets)
                + struct.pack("<Q", c.message_index_length)
                + encode_str(c.compression)
                + struct.pack("<QQ", c.compressed_size, c.uncompressed_size),
            )
            for c in self._chunks
        ]
        groups.append((Op.CHUNK_INDEX, chunk_indexes))
        groups.append((Op.ATTACHMENT_INDEX, self._attachment_indexes))
        groups.append((Op.METADATA_INDEX, self._metadata_indexes))
        summary: list[bytes] = []
        offsets: list[bytes] = []
        pos = summary_start
        for op, recs in groups:
            if not recs:
                continue
            blob = b"".join(recs)
            offsets.append(record(Op.SUMMARY_OFFSET, struct.pack("<BQQ", op, pos, len(blob))))
            summary.append(blob)
            pos += len(blob)
        summary_offset_start = pos
        summary_bytes = b"".join(summary) + b"".join(offsets)
        footer_head = struct.pack(
            "<BQQQ", Op.FOOTER, 20, summary_start, summary_offset_start if offsets else 0
        )
        crc = zlib.crc32(footer_head, zlib.crc32(summary_bytes))
        out.append(summary_bytes)
        out.append(footer_head + struct.pack("<I", crc))
        out.append(MAGIC)
        self._write(b"".join(out))
        self.finished = True
