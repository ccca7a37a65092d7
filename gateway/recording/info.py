"""``log info``: what a recording holds, whether it is whole, where data is missing.

Per topic: message count, time range, gaps (intervals between consecutive messages longer
than ``gap_s``), and for ``/can/frames`` the same over frames (batches expanded: ``count``
is frames, ``messages`` the batch messages) plus the writer's sequence holes (messages lost
inside the writer, e.g. a chunk lost to a crash). For the file: finished or not (and why), chunks,
sizes, compression, metadata/attachments, and the recorder's own drop / write-error counters
from the last ``/recording/status`` message. Times ns since the UNIX epoch, sizes bytes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gateway.recording.canframe import FRAMES_TOPIC
from gateway.recording.reader import RecordingReader
from gateway.recording.schemas import RECEIVE_TOPIC
from gateway.recording.sink import RECORDER_STATUS_SCHEMA, STATUS_TOPIC

__all__ = ["RecordingInfo", "TopicInfo", "format_info", "inspect_recording"]

_NS = 1_000_000_000


@dataclass
class TopicInfo:
    """One topic's statistics (times ns since the epoch, gap lengths ns)."""

    topic: str
    schema: str
    count: int
    first_ns: int
    last_ns: int
    gap_count: int
    largest_gaps: list[tuple[int, int]]  # (start ns, length ns), largest first
    sequence_missing: int
    messages: int = 0  #: MCAP messages (for /can/frames the batches holding ``count`` frames)

    @property
    def rate_hz(self) -> float:
        """Mean message rate over the topic's time range (Hz)."""
        span = (self.last_ns - self.first_ns) / _NS
        return (self.count - 1) / span if span > 0 and self.count > 1 else 0.0


@dataclass
class RecordingInfo:
    """A recording's summary (see module doc)."""

    path: Path
    size_bytes: int
    finished: bool
    problem: str | None
    library: str
    chunks: int
    messages: int
    uncompressed_bytes: int
    compressed_bytes: int
    start_ns: int
    end_ns: int
    topics: list[TopicInfo]
    metadata: dict[str, dict[str, str]]
    attachments: list[str]
    recorder_status: dict[str, Any] | None
    drop_events: int
    gap_s: float
    extra: dict[str, Any] = field(default_factory=dict)
    receive: dict[str, Any] | None = None
    """The last /gateway/receive message: the gateway's kernel drop (SO_RXQ_OVFL), start-up
    backlog, late and reordered-frame counters, and its granted receive buffer."""


def inspect_recording(path: Path, gap_s: float = 1.0) -> RecordingInfo:
    """Scan ``path`` once and summarise it (damaged files too: ``problem`` says what)."""
    reader = RecordingReader(path, strict=False)
    times: dict[int, list[int]] = {}
    seqs: dict[int, list[int]] = {}
    status: dict[str, Any] | None = None
    drop_events = 0
    receive: dict[str, Any] | None = None
    frames_cid: int | None = None
    n_messages: dict[int, int] = {}
    for ch, m in reader.messages():
        t = times.get(ch.id)
        if t is None:
            t = times[ch.id] = []
            seqs[ch.id] = []
            n_messages[ch.id] = 0
            if ch.topic == FRAMES_TOPIC:
                frames_cid = ch.id
        n_messages[ch.id] += 1
        if ch.id == frames_cid:
            seqs[ch.id].append(m.sequence)
            value = reader.decoder(ch)(m.data)
            for fr in value if isinstance(value, list) else [value]:
                t.append(fr.sec * _NS + fr.nanosec)
        else:
            t.append(m.log_time)
        if ch.topic == RECEIVE_TOPIC:  # by the file's own schema: older ones have fewer fields
            receive = reader.decoder(ch)(m.data)
        if ch.topic == STATUS_TOPIC:
            st = RECORDER_STATUS_SCHEMA.decode(m.data)
            if st["reason"] == "drops":
                drop_events += 1
            if status is None or st["frames_received"] >= status["frames_received"]:
                status = st
    scanner = reader.scanner
    assert scanner is not None
    gap_ns = int(gap_s * _NS)
    topics: list[TopicInfo] = []
    for cid, tl in sorted(times.items()):
        if not tl:
            continue
        ch = scanner.channels[cid]
        schema = scanner.schemas.get(ch.schema_id)
        arr = np.sort(np.asarray(tl, dtype=np.int64))
        d = np.diff(arr)
        big = np.nonzero(d > gap_ns)[0]
        order = big[np.argsort(d[big])[::-1]][:5]
        largest = [(int(arr[i]), int(d[i])) for i in order]
        missing = 0
        if cid == frames_cid and seqs[cid]:
            s = np.unique(np.asarray(seqs[cid], dtype=np.int64))
            # sequence is u32 and wraps; count holes in each monotone run
            steps = np.diff(s)
            missing = int(np.sum(steps[(steps > 1) & (steps < 2**31)] - 1))
        topics.append(
            TopicInfo(
                ch.topic,
                schema.name if schema else "",
                len(tl),
                int(arr[0]),
                int(arr[-1]),
                len(big),
                largest,
                missing,
                n_messages[cid],
            )
        )
    meta = dict(scanner.metadata)
    start = min((t.first_ns for t in topics), default=0)
    end = max((t.last_ns for t in topics), default=0)
    sizes = _chunk_sizes(path)
    return RecordingInfo(
        path=path,
        size_bytes=path.stat().st_size,
        finished=scanner.finished,
        problem=scanner.problem,
        library=scanner.header[1] if scanner.header else "",
        chunks=scanner.chunks,
        messages=sum(t.messages for t in topics),
        uncompressed_bytes=sizes[0],
        compressed_bytes=sizes[1],
        start_ns=start,
        end_ns=end,
        topics=topics,
        metadata=meta,
        attachments=[a.name for a in scanner.attachments],
        recorder_status=status,
        drop_events=drop_events,
        gap_s=gap_s,
        receive=receive,
    )


def _chunk_sizes(path: Path) -> tuple[int, int]:
    from gateway.recording.reader import ChunkRecord, McapScanner

    u = c = 0
    with McapScanner(path, validate_crcs=False) as sc:
        for item in sc.chunks_and_messages():
            if isinstance(item, ChunkRecord):
                u += len(item.records)
                c += len(item.compressed)
    return u, c


def _utc(ns: int) -> str:
    return (
        time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(ns // _NS))
        + f".{ns % _NS // 1_000_000:03d}Z"
    )


def format_info(info: RecordingInfo) -> str:
    """Human-readable report."""
    lines = [f"file:      {info.path}", f"size:      {info.size_bytes} bytes"]
    if info.finished:
        lines.append("status:    finished (summary and index present)")
    else:
        lines.append("status:    UNFINISHED")
    if info.problem:
        lines.append(f"problem:   {info.problem}")
    lines.append(f"writer:    {info.library}")
    if info.messages:
        span = (info.end_ns - info.start_ns) / _NS
        lines.append(f"time:      {_utc(info.start_ns)} .. {_utc(info.end_ns)} ({span:.3f} s)")
    ratio = info.uncompressed_bytes / info.compressed_bytes if info.compressed_bytes else 0.0
    lines.append(
        f"chunks:    {info.chunks}, {info.messages} messages, "
        f"{info.uncompressed_bytes} B uncompressed, {info.compressed_bytes} B compressed "
        f"(x{ratio:.1f})"
    )
    if info.recorder_status is not None:
        st = info.recorder_status
        lines.append(
            f"recorder:  queue_dropped={st['queue_dropped']} lost_write_error="
            f"{st['lost_write_error']} write_errors={st['write_errors']} "
            f"drop_events={info.drop_events}"
            + (f" last_error={st['last_error']!r}" if st["last_error"] else "")
        )
    if info.receive is not None:
        r = info.receive
        size = r["receive_buffer_bytes"]
        lines.append(
            f"receive:   kernel_dropped={r['rx_overflows']} (SO_RXQ_OVFL) "
            f"startup_backlog={r['backlog']} late={r['late']} frames={r['frames']} "
            f"unknown={r['unknown']} foreign_commands={r['foreign_commands']} "
            f"error_frames={r['error_frames']} rcvbuf={'?' if size < 0 else size} B"
            # a recording from before this counter existed has no such field
            + (f" reordered={r['reordered']}" if "reordered" in r else "")
        )
        if "can_state" in r:  # recordings from before the CAN error counters have none
            tec = "" if r["can_tec"] < 0 else f" tec={r['can_tec']} rec={r['can_rec']}"
            lines.append(
                f"can:       state={r['can_state']}{tec} bus_off={r['can_bus_off']} "
                f"restarted={r['can_restarted']} error_passive="
                f"{r['can_rx_passive'] + r['can_tx_passive']} warning="
                f"{r['can_rx_warning'] + r['can_tx_warning']} protocol={r['can_protocol']} "
                f"no_ack={r['can_no_ack']} transceiver={r['can_transceiver']} "
                f"tx_timeout={r['can_tx_timeout']} lost_arbitration={r['can_lost_arbitration']} "
                f"ctrl_overflow={r['can_rx_overflow'] + r['can_tx_overflow']} "
                f"bus_errors={r['can_bus_errors']}"
                + (f" last={r['can_last']!r}" if r["can_last"] else "")
            )
            lines.append(
                f"link:      faults={r['link_faults']} reopens={r['reopens']} "
                + (f"DOWN: {r['link_down']}" if r["link_down"] else "up")
            )
            ids = ", ".join(
                f"0x{i & 0x1FFFFFFF:x}{'x' if i & 0x80000000 else ''}={b:.0f}"
                for i, b in zip(r["load_ids"], r["load_id_bits_s"], strict=False)
            )
            lines.append(
                f"bus load:  {r['load_bits_s']:.0f} bit/s ({100 * r['load']:.1f} %), worst-case "
                f"stuffing {r['load_worst_bits_s']:.0f} bit/s ({100 * r['load_worst']:.1f} %) "
                f"over the last {r['load_window_s']:.1f} s; per id (bit/s): {ids or '-'}"
            )
        if "plc_takeovers" in r:  # recordings from before these counters have none
            lines.append(
                f"plc:       e2e_errors={r['plc_e2e_errors']} takeovers={r['plc_takeovers']} "
                f"confirm_restarts={r['plc_confirm_restarts']} auth_ok={r['plc_auth_ok']} "
                f"auth_failures={r['plc_auth_failures']}"
                + (f" last={r['plc_last_auth_failure']!r}" if r["plc_last_auth_failure"] else "")
            )
    rec = info.metadata.get("reclaimer_gateway.recovery")
    if rec:
        lines.append(
            f"recovered: {rec.get('bytes_dropped')} bytes dropped "
            f"({rec.get('problem') or 'no problem recorded'})"
        )
    lines.append(f"metadata:  {', '.join(info.metadata) or '-'}")
    lines.append(f"attached:  {', '.join(info.attachments) or '-'}")
    lines.append("topics:")
    w = max((len(t.topic) for t in info.topics), default=5)
    for t in info.topics:
        lines.append(
            f"  {t.topic:<{w}}  {t.count:>9} "
            + (f"frames in {t.messages} msgs" if t.topic == FRAMES_TOPIC else "msgs")
            + f"  {t.rate_hz:>9.1f} Hz  "
            f"{t.gap_count:>4} gaps > {info.gap_s:g} s  {t.schema}"
            + (f"  sequence_missing={t.sequence_missing}" if t.sequence_missing else "")
        )
        for start, length in t.largest_gaps[:3]:
            lines.append(f"  {'':<{w}}    gap {length / _NS:.3f} s at {_utc(start)}")
    return "\n".join(lines)
