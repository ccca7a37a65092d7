"""Column-wise reading of flat CDR topics from an MCAP file, vectorised with numpy.

A one-hour recording holds about two million records; decoding them one by one in Python
costs tens of seconds. This module walks each chunk's records once (skipping unwanted
channels, e.g. ``/can/frames``, without decoding them), gathers the wanted payloads into one
buffer and decodes each field for *all* messages at once, following CDR alignment per message
(strings shift later fields by their length). Only the flat message definitions the gateway
writes (primitives and strings, no sequences) take this path; anything else raises
:class:`NotFlatError` so the caller can fall back to the per-message reader.

Damage handling is the scanner's (:class:`gateway.recording.reader.McapScanner`): every
complete chunk is used and ``scanner.problem`` says where the data ended early.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from gateway.recording.mcapfile import Op
from gateway.recording.reader import McapScanner, RawMessage, parse_channel, parse_schema
from gateway.recording.schema import schema_from_msgdef

_REC = struct.Struct("<BQ")
_UNKNOWN: Any = object()
_MSG = struct.Struct("<HIQQ")

_NUMPY: dict[str, tuple[str, int]] = {
    "bool": ("?", 1),
    "byte": ("u1", 1),
    "char": ("u1", 1),
    "int8": ("i1", 1),
    "uint8": ("u1", 1),
    "int16": ("<i2", 2),
    "uint16": ("<u2", 2),
    "int32": ("<i4", 4),
    "uint32": ("<u4", 4),
    "int64": ("<i8", 8),
    "uint64": ("<u8", 8),
    "float32": ("<f4", 4),
    "float64": ("<f8", 8),
}


class NotFlatError(Exception):
    """The topic's schema is not a flat primitive/string message."""


@dataclass
class TopicData:
    """Log times (ns, int64) and the raw payloads of one topic, in file order."""

    log_time_ns: list[int]
    payloads: list[bytes]


def scan(scanner: McapScanner, topics: Iterable[str]) -> dict[str, TopicData]:
    """Payloads of ``topics`` from every complete chunk (and loose message) of the file."""
    wanted = set(topics)
    out: dict[str, TopicData] = {t: TopicData([], []) for t in wanted}
    by_id: dict[int, TopicData] = {}
    route: dict[int, TopicData | None] = {}

    def channel_seen(cid: int) -> TopicData | None:
        ch = scanner.channels.get(cid)
        if ch is None:
            return None
        td = out.get(ch.topic)
        if td is not None:
            by_id[cid] = td
        return td

    unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
    op_msg, op_schema, op_channel = int(Op.MESSAGE), int(Op.SCHEMA), int(Op.CHANNEL)
    for item in scanner.chunks_and_messages():
        if isinstance(item, RawMessage):
            td = by_id.get(item.channel_id) or channel_seen(item.channel_id)
            if td is not None:
                td.log_time_ns.append(item.log_time)
                td.payloads.append(item.data)
            continue
        data = item.records
        pos, end = 0, len(data)
        while pos + 9 <= end:
            op, length = unpack_rec(data, pos)
            body = pos + 9
            stop = body + length
            if op == op_msg:
                cid = data[body] | (data[body + 1] << 8)
                td = route.get(cid, _UNKNOWN)
                if td is _UNKNOWN:
                    td = channel_seen(cid)
                    if cid in scanner.channels:
                        route[cid] = td
                if td is not None and td is not _UNKNOWN:
                    td.log_time_ns.append(unpack_msg(data, body)[2])
                    td.payloads.append(data[body + _MSG.size : stop])
            elif op == op_schema:
                s = parse_schema(data[body:stop])
                scanner.schemas[s.id] = s
            elif op == op_channel:
                c = parse_channel(data[body:stop])
                scanner.channels[c.id] = c
            pos = stop
    return out


def decode_columns(
    scanner: McapScanner, topic: str, td: TopicData, names: Iterable[str]
) -> dict[str, npt.NDArray[Any]]:
    """Fields ``names`` of every message of ``topic`` as arrays (strings as ``str`` objects).

    Raises:
        NotFlatError: the schema has a sequence field or is not our ros2msg/cdr.
    """
    wanted = set(names)
    ch = next((c for c in scanner.channels.values() if c.topic == topic), None)
    if ch is None:
        raise NotFlatError(f"no channel {topic}")
    sch = scanner.schemas.get(ch.schema_id)
    if sch is None or ch.message_encoding != "cdr" or sch.encoding != "ros2msg":
        raise NotFlatError(f"{topic} is not ros2msg/cdr")
    flat = schema_from_msgdef(sch.name, sch.data.decode())
    if flat is None:
        raise NotFlatError(f"{topic}: not a flat message")
    n = len(td.payloads)
    lengths = np.fromiter((len(p) for p in td.payloads), dtype=np.int64, count=n)
    buf = np.frombuffer(b"".join(td.payloads), dtype=np.uint8)
    starts = np.zeros(n, dtype=np.int64)
    if n:
        starts[1:] = np.cumsum(lengths)[:-1]
    if n and (np.any(lengths < 4) or np.any(buf[starts + 1] != 1)):
        raise NotFlatError(f"{topic}: payloads are not little-endian CDR")
    base = starts + 4
    off = np.zeros(n, dtype=np.int64)
    limit = starts + lengths
    out: dict[str, npt.NDArray[Any]] = {}
    for f in flat.fields:
        if f.type.endswith("[]"):
            raise NotFlatError(f"{topic}: sequence field {f.name}")
        if f.type == "string":
            off = off + (-off) % 4
            pos = base + off
            if np.any(pos + 4 > limit):
                raise NotFlatError(f"{topic}: truncated payload")
            ln = _gather(buf, pos, 4).view("<u4").reshape(-1).astype(np.int64)
            if f.name in wanted:
                vals = np.empty(n, dtype=object)
                raw = buf.tobytes() if n else b""
                for i in range(n):
                    s0 = int(pos[i]) + 4
                    vals[i] = raw[s0 : s0 + max(int(ln[i]) - 1, 0)].decode("utf-8", "replace")
                out[f.name] = vals
            off = off + 4 + ln
        else:
            dt, size = _NUMPY[f.type]
            off = off + (-off) % size
            pos = base + off
            if np.any(pos + size > limit):
                raise NotFlatError(f"{topic}: truncated payload")
            if f.name in wanted:
                out[f.name] = _gather(buf, pos, size).view(dt).reshape(-1).copy()
            off = off + size
        if wanted <= set(out):
            break
    missing = wanted - set(out)
    if missing:
        raise NotFlatError(f"{topic}: no field(s) {', '.join(sorted(missing))}")
    return out


def _gather(buf: npt.NDArray[np.uint8], pos: npt.NDArray[np.int64], size: int) -> Any:
    idx = pos[:, None] + np.arange(size, dtype=np.int64)[None, :]
    return np.ascontiguousarray(buf[idx])


__all__ = ["NotFlatError", "TopicData", "decode_columns", "scan"]
