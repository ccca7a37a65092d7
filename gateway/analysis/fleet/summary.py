"""One recording's identity and data quality, read fast (no analysis).

:func:`summarize_recording` is the cheap first half of a fleet task: which machine and day a
file belongs to and how whole it is. For our MCAP:

- ``machine``: the recorder's ``host`` metadata (``reclaimer_gateway.recording``), else the
  file's folder name; ``config_hash``: a short hash of the effective config in the file
  (``reclaimer_gateway.config``), so a config change on a machine is visible, and
  ``design_delay_mismatch_s``, the delay error its controller was designed for (s; NaN when
  the file has no config);
- ``start_ns`` / ``end_ns``: first and last ``/gateway/control`` tick (the loop's time base,
  what the identification uses; ns since the UNIX epoch), or of any record when the file has
  no ticks; ``day``: the UTC date of ``start_ns`` (``YYYY-MM-DD``);
- ``frames`` (CAN frames, batches counted by their length), ``messages`` (MCAP messages);
- ``gaps``: intervals longer than ``gap_s`` between consecutive ``/gateway/control`` ticks
  (the loop's heartbeat: frames may legitimately pause, ticks may not), ``largest_gap_s``;
- ``drops``: records the recorder dropped or lost to write errors (its last
  ``/recording/status``), ``sequence_missing``: ``/can/frames`` messages missing by sequence;
- ``finished``, ``recovered`` (``log recover`` rewrote it), ``problem`` (truncation text).

A CSV (``time_s,current_ma,...``) has no metadata: its machine is its folder's name, its day
the UTC date of its first ``time_s`` when that is a UNIX time (>= 1e9 s), else of the file's
modification time. Raises :class:`~gateway.errors.RecordingError` if the file is not a
recording at all.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import struct
import time
from pathlib import Path
from typing import Any, Final

from gateway.errors import RecordingError
from gateway.recording.canframe import FRAMES_TOPIC
from gateway.recording.reader import McapScanner, RawMessage
from gateway.recording.schemas import CONTROL_TOPIC
from gateway.recording.sink import RECORDER_STATUS_SCHEMA, STATUS_TOPIC

__all__ = ["summarize_recording", "utc_day"]

_NS: Final = 1_000_000_000
_COUNT_AT: Final = struct.Struct("<I")


def utc_day(t_ns: int) -> str:
    """``YYYY-MM-DD`` of a UNIX time in ns (UTC)."""
    return time.strftime("%Y-%m-%d", time.gmtime(t_ns // _NS))


def _batch_len(payload: bytes) -> int:
    """Frames in a CanFrameBatch payload (its sequence length, after header and frame_id)."""
    (L,) = _COUNT_AT.unpack_from(payload, 12)
    p = 16 + L
    p += (-(p - 4)) % 4
    return int(_COUNT_AT.unpack_from(payload, p)[0])


def summarize_recording(path: Path, gap_s: float = 1.0) -> dict[str, Any]:
    """The identity and quality of one recording (see the module doc)."""
    if path.suffix.lower() == ".csv":
        return _summarize_csv(path)
    row: dict[str, Any] = {"format": "mcap"}
    gap_ns = int(gap_s * _NS)
    frames = messages = gaps = drops = 0
    largest_gap = 0
    start = end = None
    last_tick: int | None = None
    first_tick: int | None = None
    seqs: list[int] = []
    status: dict[str, Any] | None = None
    with McapScanner(path) as sc:
        batched: bool | None = None
        for item in sc.chunks_and_messages():
            msgs = (
                [item] if isinstance(item, RawMessage) else [m for _, m in sc.chunk_messages(item)]
            )
            for m in msgs:
                messages += 1
                ch = sc.channels.get(m.channel_id)
                if ch is None:
                    raise RecordingError(f"{path}: message on unknown channel {m.channel_id}")
                t = m.log_time
                start = t if start is None else min(start, t)
                end = t if end is None else max(end, t)
                if ch.topic == FRAMES_TOPIC:
                    if batched is None:
                        schema = sc.schemas.get(ch.schema_id)
                        batched = schema is not None and schema.name.endswith("CanFrameBatch")
                    frames += _batch_len(m.data) if batched else 1
                    seqs.append(m.sequence)
                elif ch.topic == CONTROL_TOPIC:
                    first_tick = t if first_tick is None else min(first_tick, t)
                    if last_tick is not None and t - last_tick > gap_ns:
                        gaps += 1
                        largest_gap = max(largest_gap, t - last_tick)
                    last_tick = t if last_tick is None else max(last_tick, t)
                elif ch.topic == STATUS_TOPIC:
                    st = RECORDER_STATUS_SCHEMA.decode(m.data)
                    if status is None or st["frames_received"] >= status["frames_received"]:
                        status = st
        meta = dict(sc.metadata)
        finished, problem = sc.finished, sc.problem
    if start is None or end is None:
        raise RecordingError(f"{path}: an MCAP file without messages")
    if first_tick is not None and last_tick is not None:
        start, end = first_tick, last_tick
    rec_meta = meta.get("reclaimer_gateway.recording", {})
    cfg = meta.get("reclaimer_gateway.config")
    missing = 0
    if seqs:
        ordered = sorted(set(seqs))
        missing = sum(b - a - 1 for a, b in itertools.pairwise(ordered) if b > a + 1)
    if status is not None:
        drops = int(status["queue_dropped"]) + int(status["lost_write_error"])
    row.update(
        machine=rec_meta.get("host") or path.parent.name,
        config_hash=_hash(cfg) if cfg else "",
        design_delay_mismatch_s=_float(cfg.get("controller.design_delay_mismatch_s"))
        if cfg
        else math.nan,
        start_ns=int(start),
        end_ns=int(end),
        span_s=(end - start) / _NS,
        day=utc_day(int(start)),
        frames=frames,
        messages=messages,
        gaps=gaps,
        largest_gap_s=largest_gap / _NS,
        drops=drops,
        sequence_missing=missing,
        finished=bool(finished),
        recovered="reclaimer_gateway.recovery" in meta,
        problem=problem or "",
    )
    return row


def _float(v: str | None) -> float:
    try:
        return float(v) if v is not None else math.nan
    except ValueError:
        return math.nan


def _hash(cfg: dict[str, str]) -> str:
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:12]


def _summarize_csv(path: Path) -> dict[str, Any]:
    try:
        with path.open(newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if not header or "time_s" not in [h.strip() for h in header]:
                raise RecordingError(f"{path}: not a recording CSV (no time_s column)")
            col = [h.strip() for h in header].index("time_s")
            first = last = None
            n = 0
            for line in reader:
                if not line:
                    continue
                try:
                    t = float(line[col])
                except (ValueError, IndexError) as e:
                    raise RecordingError(f"{path}: line {n + 2}: bad time_s: {e}") from e
                first = t if first is None else first
                last = t
                n += 1
    except (OSError, UnicodeError) as e:
        raise RecordingError(f"{path}: cannot read: {e}") from e
    if first is None or last is None:
        raise RecordingError(f"{path}: a CSV without rows")
    base = first if first >= 1e9 else path.stat().st_mtime - (last - first)
    start_ns = round(base * _NS)
    return {
        "format": "csv",
        "machine": path.parent.name,
        "config_hash": "",
        "design_delay_mismatch_s": math.nan,
        "start_ns": start_ns,
        "end_ns": start_ns + round((last - first) * _NS),
        "span_s": last - first,
        "day": utc_day(start_ns),
        "frames": 0,
        "messages": n,
        "gaps": 0,
        "largest_gap_s": 0.0,
        "drops": 0,
        "sequence_missing": 0,
        "finished": True,
        "recovered": False,
        "problem": "",
    }
