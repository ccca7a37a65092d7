"""Recovery of recordings the writer did not finish (crash, SIGKILL, power loss, disk full).

An unfinished file is a valid MCAP prefix: magic, header, schemas/channels/metadata and a run
of complete chunks, then possibly a partial record. :func:`recover` keeps every complete,
CRC-valid chunk as is (no recompression), regenerates each chunk's message indexes from its
contents, and writes Data End, a full summary (schemas, channels, statistics, chunk/attachment/
metadata indexes) and the footer, so any MCAP reader (Foxglove, ``mcap`` CLI) opens it
indexed. It adds a ``reclaimer_gateway.recovery`` metadata record saying what was dropped.
At most the chunk being written at the crash is lost.

The rewrite goes to ``<file>.recovering`` and replaces the original atomically.
:func:`recover_directory` does this for every unfinished recording in a directory, skipping
files another live writer holds locked. Sizes are bytes; times ns since the UNIX epoch.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import struct
import time
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from gateway.errors import RecordingError
from gateway.recording.files import list_recordings
from gateway.recording.mcapfile import McapFileWriter, Op, index_pairs
from gateway.recording.reader import (
    ChunkRecord,
    McapScanner,
    RawMessage,
    is_finished,
    parse_channel,
    parse_schema,
)

__all__ = ["RecoveryReport", "recover", "recover_directory"]

_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQ")


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover` did.

    ``was_finished``: nothing to do; ``chunks_kept`` / ``messages_kept``: what the recovered
    file holds; ``bytes_dropped``: the unusable tail (B); ``problem``: why the data ended.
    """

    path: Path
    output: Path
    was_finished: bool
    chunks_kept: int
    messages_kept: int
    bytes_in: int
    bytes_dropped: int
    problem: str | None

    def summary(self) -> str:
        """One line for humans."""
        if self.was_finished:
            return f"{self.path}: already finished, nothing to recover"
        return (
            f"{self.path}: recovered {self.messages_kept} messages in {self.chunks_kept} chunks"
            f" -> {self.output}; dropped {self.bytes_dropped} trailing bytes"
            + (f" ({self.problem})" if self.problem else "")
        )


def _index_chunk(
    chunk: ChunkRecord, scanner: McapScanner
) -> tuple[list[tuple[int, npt.NDArray[np.uint64]]], int, int, int]:
    """(channel, sorted pairs) per channel, time range (ns) and message count of a chunk.

    Schema and Channel records inside the chunk are added to the scanner's tables.
    """
    data = chunk.records
    pairs: dict[int, array[int]] = {}
    pos = 0
    end = len(data)
    n = 0
    while pos + 9 <= end:
        op, length = _REC.unpack_from(data, pos)
        if pos + 9 + length > end:
            raise RecordingError(f"chunk at byte {chunk.offset} has a record overrunning it")
        if op == Op.MESSAGE:
            cid, _seq, lt = _MSG.unpack_from(data, pos + 9)
            a = pairs.get(cid)
            if a is None:
                a = pairs[cid] = array("Q")
            a.append(lt)
            a.append(pos)
            n += 1
        elif op == Op.SCHEMA:
            sc = parse_schema(data[pos + 9 : pos + 9 + length])
            scanner.schemas[sc.id] = sc
        elif op == Op.CHANNEL:
            ch = parse_channel(data[pos + 9 : pos + 9 + length])
            scanner.channels[ch.id] = ch
        pos += 9 + length
    out = [(cid, index_pairs(a)) for cid, a in sorted(pairs.items())]
    if n:
        start = min(int(v[0, 0]) for _, v in out)
        stop = max(int(v[-1, 0]) for _, v in out)
    else:
        start, stop = chunk.message_start_time, chunk.message_end_time
    return out, start, stop, n


def recover(
    path: Path | str, output: Path | str | None = None, *, force: bool = False
) -> RecoveryReport:
    """Rewrite an unfinished recording with a summary and index (in place by default).

    A finished file is left alone (nothing written, to ``output`` either) unless ``force``
    (e.g. ``log info`` reported a corrupt chunk in it: the rewrite keeps the chunks before the
    damage). Raises RecordingError if ``path`` is not an MCAP file or cannot be read/written.
    """
    src = Path(path)
    dst = Path(output) if output is not None else src
    size = src.stat().st_size if src.exists() else 0
    if not src.exists():
        raise RecordingError(f"{src}: no such file")
    if is_finished(src) and not force:  # nothing to recover: nothing is written anywhere
        return RecoveryReport(src, src, True, 0, 0, size, 0, None)
    tmp = dst.with_name(dst.name + ".recovering")
    scanner = McapScanner(src)
    messages = 0
    chunks = 0
    try:
        with tmp.open("wb") as out:
            items = scanner.chunks_and_messages()
            first = next(items, None)  # reads the header, schemas, channels before chunk 1
            profile, library = scanner.header or ("ros2", "unknown")
            w = McapFileWriter(out, library=library, profile=profile)
            w.start()
            done_schemas: set[int] = set()
            done_channels: set[int] = set()
            done_meta = 0
            done_att = 0

            def sync_definitions() -> None:
                nonlocal done_meta, done_att
                for sid, s in scanner.schemas.items():
                    if sid not in done_schemas:
                        w.add_schema(sid, s.name, s.encoding, s.data)
                        done_schemas.add(sid)
                for cid, c in scanner.channels.items():
                    if cid not in done_channels:
                        w.add_channel(cid, c.topic, c.message_encoding, c.schema_id, c.metadata)
                        done_channels.add(cid)
                for name, data in scanner.metadata[done_meta:]:
                    w.add_metadata(name, data)
                done_meta = len(scanner.metadata)
                for a in scanner.attachments[done_att:]:
                    w.add_attachment(a.name, a.media_type, a.data, a.log_time, a.create_time)
                done_att = len(scanner.attachments)

            item: ChunkRecord | RawMessage | None = first
            while item is not None:
                if isinstance(item, ChunkRecord):
                    # schemas/channels inside the chunk are collected while indexing it
                    pair_sets, start, stop, n = _index_chunk(item, scanner)
                    sync_definitions()
                    w.write_chunk(
                        item.records, start, stop, pair_sets,
                        compressed=item.compressed, compression=item.compression,
                        crc=item.uncompressed_crc,
                    )  # fmt: skip
                    chunks += 1
                    messages += n
                else:
                    sync_definitions()
                    w.add_message(
                        item.channel_id, item.log_time, item.data, item.sequence, item.publish_time
                    )
                    messages += 1
                item = next(items, None)
            sync_definitions()
            dropped = size - scanner.good_end
            w.add_metadata(
                "reclaimer_gateway.recovery",
                {
                    "recovered_at_unix_ns": str(time.time_ns()),
                    "source_bytes": str(size),
                    "bytes_dropped": str(dropped),
                    "chunks_kept": str(chunks),
                    "problem": scanner.problem or "",
                },
            )
            w.finish()
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, dst)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise RecordingError(f"{src}: recovery failed: {e}") from e
    except RecordingError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    finally:
        scanner.close()
    return RecoveryReport(src, dst, False, chunks, messages, size, dropped, scanner.problem)


def _locked(path: Path) -> bool:
    """True if another process holds the writer's lock on ``path``."""
    try:
        with path.open("rb") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
    except OSError:
        return True
    return False


def recover_directory(directory: Path) -> list[RecoveryReport]:
    """Recover every unfinished, unlocked recording in ``directory`` (errors are reported).

    A file that is not MCAP at all (e.g. empty: the crash came before the header) is left
    alone and reported with its problem.
    """
    reports: list[RecoveryReport] = []
    for f in list_recordings(directory):
        if is_finished(f.path) or _locked(f.path):
            continue
        try:
            reports.append(recover(f.path))
        except RecordingError as e:
            reports.append(
                RecoveryReport(f.path, f.path, False, 0, 0, f.size_bytes, f.size_bytes, str(e))
            )
    return reports
