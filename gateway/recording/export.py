"""``log export``: a recording as CSV (one file per topic, for spreadsheets), as the
analysis's CSV form, or its ``/can/frames`` as a CAN frame log (BLF, ASC, TRC, candump, MF4).

Frame logs are written by python-can's own writers (:data:`FRAME_FORMATS`; MF4 needs asammdf,
the ``mf4`` extra): every recorded frame, rx and tx, in time order, with its timestamp (s
since the UNIX epoch), id, flags and data; the direction as the writer records it. TRC
(python-can's writer) holds classic data frames only: FD, remote and error frames are
counted and left out.

The analysis's form (``analyze-csv``, :func:`export_analyze_csv`): one row per control tick,
``time_s,current_ma,speed_deg_s,angle_deg,rate_tph`` (what ``analyze`` reads from a CSV),
read from the recording as ``analyze`` reads it, the encoder and load cell values held from
their latest frame, plus ``commanding`` (1 in AUTO or MANUAL).

CSV set (``csv``):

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

__all__ = [
    "FORMATS",
    "FRAME_FORMATS",
    "ExportResult",
    "FramesExport",
    "MissingExtraError",
    "export_analyze_csv",
    "export_csv",
    "export_frames",
]

#: Frame-log formats: name -> (file suffix, python-can writer class name).
FRAME_FORMATS: dict[str, tuple[str, str]] = {
    "blf": (".blf", "BLFWriter"),
    "asc": (".asc", "ASCWriter"),
    "trc": (".trc", "TRCWriter"),
    "candump": (".log", "CanutilsLogWriter"),
    "mf4": (".mf4", "MF4Writer"),
}
#: Every ``log export --format``.
FORMATS: tuple[str, ...] = ("csv", "analyze-csv", *FRAME_FORMATS)


class MissingExtraError(Exception):
    """A format needs an optional dependency that is not installed (the message says which
    extra to install)."""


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


@dataclass(frozen=True)
class FramesExport:
    """One written file (``path``), its row or frame count and the recording's problem, if
    damaged (everything before the damage is exported)."""

    path: Path
    count: int
    problem: str | None
    skipped: int = 0
    """Frames the format cannot hold, not written (TRC: FD, remote and error frames)."""


def output_path(path: Path, fmt: str, out_dir: Path | None) -> Path:
    """Where ``export_frames`` / ``export_analyze_csv`` write: ``<stem><suffix>`` in
    ``out_dir`` (default: beside the recording)."""
    suffix = ".csv" if fmt == "analyze-csv" else FRAME_FORMATS[fmt][0]
    return (out_dir or path.parent) / f"{path.stem}{suffix}"


def check_format_available(fmt: str) -> None:
    """Raises MissingExtraError when ``fmt`` needs a library that is not installed (MF4:
    asammdf)."""
    import importlib.util

    if fmt == "mf4" and importlib.util.find_spec("asammdf") is None:
        raise MissingExtraError(
            "MF4 needs asammdf: pip install 'reclaimer-gateway[mf4]' (the mf4 extra)"
        )


def export_frames(path: Path, fmt: str, out_dir: Path | None = None) -> FramesExport:
    """Write the recording's ``/can/frames`` with python-can's writer for ``fmt`` (a key of
    :data:`FRAME_FORMATS`) to :func:`output_path`.

    Raises:
        MissingExtraError: MF4 without asammdf (nothing is written).
        RecordingError: not a readable MCAP recording.
    """
    import can

    check_format_available(fmt)
    target = output_path(path, fmt, out_dir)
    target.parent.mkdir(parents=True, exist_ok=True)
    reader = RecordingReader(path, strict=False)
    writer_class = getattr(can, FRAME_FORMATS[fmt][1])
    count = skipped = 0
    writer = writer_class(target)
    try:
        for msg in reader.frames(ordered=True):
            # python-can's TRC writer logs and drops these; they are counted here instead
            if fmt == "trc" and (msg.is_fd or msg.is_remote_frame or msg.is_error_frame):
                skipped += 1
                continue
            writer.on_message_received(msg)
            count += 1
    finally:
        writer.stop()
    problem = reader.scanner.problem if reader.scanner is not None else None
    return FramesExport(target, count, problem, skipped)


def export_analyze_csv(path: Path, out_dir: Path | None = None) -> FramesExport:
    """Write the analysis's CSV form of the recording (see the module doc) to
    :func:`output_path`; ``time_s`` in s from the recording's first sample.

    Raises:
        AnalysisError: the recording lacks a topic the analysis needs, or is not MCAP.
    """
    import numpy as np

    from gateway.analysis.inputs import CSV_COLUMNS, Channel, read_mcap

    rec = read_mcap(path)
    t = rec.current_ma.time_s
    t = t[t >= rec.start_s]

    def held(ch: Channel) -> list[float]:
        idx = np.clip(np.searchsorted(ch.time_s, t, side="right") - 1, 0, len(ch) - 1)
        return [float(v) for v in ch.value[idx]]

    cols = [
        [float(v) for v in t],
        held(rec.current_ma),
        held(rec.speed_deg_s),
        held(rec.angle_deg),
        held(rec.rate_t_h),
        held(rec.commanding) if rec.commanding is not None else [1.0] * len(t),
    ]
    target = output_path(path, "analyze-csv", out_dir)
    target.parent.mkdir(parents=True, exist_ok=True)
    with target.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([*CSV_COLUMNS, "commanding"])
        for row in zip(*cols, strict=True):
            w.writerow([repr(row[0]), *(repr(v) for v in row[1:5]), str(int(row[5]))])
    problem = "; ".join(rec.warnings) or None
    return FramesExport(target, len(t), problem)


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
