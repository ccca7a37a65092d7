"""``log export --csv``: one CSV file per topic, for spreadsheets.

Columns: ``log_time_ns`` (ns since the UNIX epoch), ``log_time_utc`` (ISO 8601), then the
message fields. ``/can/frames`` gets one row per frame (batches expanded, the log time being
the frame's own), with ``timestamp_s, channel, direction (rx|tx), id (hex),
is_extended, is_rtr, is_error, is_fd, bitrate_switch, error_state_indicator, dlc, data (hex)``;
other topics their decoded fields, nested ones joined with dots, sequences joined with ``;``,
byte arrays in hex. Damaged files export every complete chunk (the problem is returned).
"""

from __future__ import annotations

import csv
import re
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from gateway.recording.canframe import FRAMES_TOPIC, DecodedFrame
from gateway.recording.reader import RecordingReader

__all__ = ["ExportResult", "export_csv"]

_NS = 1_000_000_000
_FRAME_COLS = [
    "timestamp_s", "channel", "direction", "id", "is_extended", "is_rtr", "is_error", "is_fd",
    "bitrate_switch", "error_state_indicator", "dlc", "data",
]  # fmt: skip


@dataclass(frozen=True)
class ExportResult:
    """Files written (topic -> (path, rows)) and the file's problem, if damaged."""

    files: dict[str, tuple[Path, int]]
    problem: str | None


def _flat(value: Any, prefix: str, out: dict[str, str]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flat(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(value, (bytes, bytearray)):
        out[prefix] = bytes(value).hex()
    elif isinstance(value, list):
        out[prefix] = ";".join(str(v) for v in value)
    elif isinstance(value, float):
        out[prefix] = repr(value)
    else:
        out[prefix] = str(value)


def _frame_row(f: DecodedFrame) -> list[str]:
    return [
        f"{f.sec}.{f.nanosec:09d}", f.channel, "tx" if f.direction else "rx", f"0x{f.id:X}",
        str(int(f.is_extended)), str(int(f.is_rtr)), str(int(f.is_error)), str(int(f.is_fd)),
        str(int(f.bitrate_switch)), str(int(f.error_state_indicator)), str(f.dlc),
        f.data.hex(),
    ]  # fmt: skip


def _utc(ns: int) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ns // _NS)) + f".{ns % _NS:09d}Z"


def export_csv(
    path: Path, out_dir: Path | None = None, topics: Iterable[str] | None = None
) -> ExportResult:
    """Write ``<stem>__<topic>.csv`` files into ``out_dir`` (default: beside the file)."""
    out_dir = out_dir or path.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    reader = RecordingReader(path, strict=False)
    handles: dict[str, tuple[TextIO, Any, Path, list[str] | None]] = {}
    rows: dict[str, int] = {}
    try:
        for ch, m, value in reader.decoded(topics):
            h = handles.get(ch.topic)
            if h is None:
                name = re.sub(r"[^A-Za-z0-9_.-]+", "_", ch.topic.strip("/")) or "topic"
                p = out_dir / f"{path.stem}__{name}.csv"
                fh: TextIO = p.open("w", newline="")
                w = csv.writer(fh)
                cols: list[str] | None = None
                if ch.topic == FRAMES_TOPIC:
                    w.writerow(["log_time_ns", "log_time_utc", *_FRAME_COLS])
                h = handles[ch.topic] = (fh, w, p, cols)
                rows[ch.topic] = 0
            fh, w, p, cols = h
            if isinstance(value, DecodedFrame):
                w.writerow([m.log_time, _utc(m.log_time), *_frame_row(value)])
            elif ch.topic == FRAMES_TOPIC and isinstance(value, list):  # a CanFrameBatch
                for f in value:
                    t = f.sec * _NS + f.nanosec
                    w.writerow([t, _utc(t), *_frame_row(f)])
                rows[ch.topic] += len(value) - 1
            else:
                flat: dict[str, str] = {}
                _flat(value, "", flat)
                if cols is None:
                    cols = list(flat)
                    handles[ch.topic] = (fh, w, p, cols)
                    w.writerow(["log_time_ns", "log_time_utc", *cols])
                w.writerow([m.log_time, _utc(m.log_time), *(flat.get(c, "") for c in cols)])
            rows[ch.topic] += 1
    finally:
        for fh, _, _, _ in handles.values():
            fh.close()
    problem = reader.scanner.problem if reader.scanner is not None else None
    return ExportResult({t: (h[2], rows[t]) for t, h in handles.items()}, problem)
