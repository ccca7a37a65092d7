"""Foreign inputs of the analysis: CAN frame logs and ``log export --csv`` sets.

Plants already log their CAN bus. This module turns such logs into a
:class:`~gateway.analysis.inputs.Recording` by decoding the frames with the DBC through the
project's own pure codecs (:func:`drivers.codecs.build_codecs`: the DBC, the node ids and the
encoder resolution of the config given with ``--config``; a frame log carries none):

- the valve command (``VALVE_RPDO1``: ``CurrentSetpoint`` in mA, ``Enable``) is the input
  ``current_ma``, and its ``Enable`` bit the commanding mask (a frame log has no gateway
  state);
- the valve status (``VALVE_TPDO1``: ``ActualCurrent`` in mA, ``Enabled``) gives
  ``applied_current_ma`` and ``valve_enabled`` where the log holds it;
- the encoder (``ENCODER_TPDO1``) the angle (deg) and speed (deg/s), the load cell
  (``LOADCELL_TPDO1``) the rate (t/h) and belt load (kg/m).

Readers (none written here): python-can's for ``.blf``, ``.asc``, ``.trc``, ``.log``
(candump ``-L``) and python-can's ``.csv``; the project's MCAP reader for the ``/can/frames``
of an ``.mcap`` (what python-can's logger writes through the project's plugin); python-can's
MF4 reader, on asammdf, for ``.mf4`` bus logging (``CAN_DataFrame``).

``log export --csv`` writes ``<stem>__<topic>.csv`` per topic (see
:mod:`gateway.recording.export`); any one of them names the set. The decoded topics
(``/gateway/control``, ``/devices/encoder``, ``/devices/loadcell``, ``/devices/valve``,
``/gateway/experiment``) are read as :func:`~gateway.analysis.inputs.read_mcap` reads them
(log times in ns, the state as the commanding mask); without them, ``__can_frames.csv`` is
decoded like any frame log.

Bad input gives one :class:`~gateway.errors.AnalysisError` line, or, for damage after some
good data (a truncated BLF, a garbage line that stops a reader) and for frames that cannot be
used (unknown ids, malformed frames, error frames, frames a reader skipped), a warning in
:attr:`Recording.warnings` that counts them: never a traceback, never a silent loss.
"""

from __future__ import annotations

import contextlib
import csv
import gc
import logging
import math
import os
import sys
import traceback
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import can
import numpy as np

from drivers.common import Invalid
from drivers.contracts import Device
from drivers.encoder import EncoderReading
from drivers.loadcell import LoadCellReading
from drivers.valve import ValveCommand, ValveStatus
from gateway.analysis.inputs import (
    CONTROL_TOPIC,
    ENCODER_TOPIC,
    EXPERIMENT_TOPIC,
    LOADCELL_TOPIC,
    Channel,
    Recording,
    Segment,
)
from gateway.errors import AnalysisError, DriverError, RecordingError

if TYPE_CHECKING:
    from drivers.codecs import Codecs
    from gateway.config import GatewayConfig

FloatArray = np.ndarray[Any, np.dtype[np.float64]]

FRAME_LOG_SUFFIXES: Final = (".blf", ".asc", ".trc", ".log", ".mf4")
"""CAN frame logs read with python-can's readers (``.mf4`` through asammdf)."""

VALVE_TOPIC: Final = "/devices/valve"
FRAMES_TOPIC: Final = "/can/frames"

EXPORT_TIME_COLUMN: Final = "log_time_ns"
"""First column of every ``log export --csv`` file."""

PYTHON_CAN_CSV_HEADER: Final = ("timestamp", "arbitration_id", "extended", "remote", "error")
"""First columns of python-can's own CSV log format (``can.CSVWriter``)."""

_EXPORT_FIELDS: Final = {
    CONTROL_TOPIC: ("command_ma", "state"),
    ENCODER_TOPIC: ("angle_deg", "speed_deg_s"),
    LOADCELL_TOPIC: ("mass_flow_t_h", "belt_load_kg_m"),
    VALVE_TOPIC: ("current_ma", "enabled"),
    EXPERIMENT_TOPIC: ("segment", "active"),
}
_EXPORT_REQUIRED: Final = (CONTROL_TOPIC, ENCODER_TOPIC, LOADCELL_TOPIC)
_COMMANDING_STATES: Final = frozenset({"AUTO", "MANUAL"})
_KINDS: Final = {
    ".blf": "BLF",
    ".asc": "ASC",
    ".trc": "TRC",
    ".log": "candump -L",
    ".mf4": "MF4",
    ".csv": "python-can CSV",
    ".mcap": "MCAP",
}
_USED: Final = frozenset({Device.ENCODER, Device.LOADCELL, Device.VALVE_COMMAND, Device.VALVE})
_MAX_IDS_LISTED: Final = 5


def export_topic_file(topic: str) -> str:
    """The ``<topic>`` part of a ``log export --csv`` file name (as the exporter builds it)."""
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "_", topic.strip("/")) or "topic"


# ----------------------------------------------------------------------------- codecs


def codecs_for(config: GatewayConfig | None, path: Path) -> Codecs:
    """The codecs of ``config`` (DBC, node ids, encoder counts per turn) for decoding ``path``.

    Raises:
        AnalysisError: no config (a frame log carries none: pass ``--config``), or its DBC
            cannot be loaded.
    """
    from drivers.codecs import build_codecs

    if config is None:
        raise AnalysisError(
            f"{path}: a CAN frame log carries no config: pass --config with the plant's "
            "DBC, node ids and encoder counts per turn"
        )
    try:
        return build_codecs(config)
    except DriverError as e:
        raise AnalysisError(f"{path}: cannot decode its frames: {e}") from e


# ----------------------------------------------------------------------------- decoding


@dataclass
class _Columns:
    """Decoded samples, appended frame by frame (times in s as the log gives them)."""

    cmd_t: list[float] = field(default_factory=list)
    cmd_ma: list[float] = field(default_factory=list)
    cmd_en: list[float] = field(default_factory=list)
    st_t: list[float] = field(default_factory=list)
    st_ma: list[float] = field(default_factory=list)
    st_en: list[float] = field(default_factory=list)
    enc_t: list[float] = field(default_factory=list)
    enc_angle: list[float] = field(default_factory=list)
    enc_speed: list[float] = field(default_factory=list)
    lc_t: list[float] = field(default_factory=list)
    lc_rate: list[float] = field(default_factory=list)
    lc_load: list[float] = field(default_factory=list)


@dataclass
class _Tally:
    """What could not be used, counted for the warnings."""

    frames: int = 0
    unknown: Counter[int] = field(default_factory=Counter)
    invalid: Counter[str] = field(default_factory=Counter)
    first_invalid: dict[str, str] = field(default_factory=dict)
    error_frames: int = 0
    channels: dict[Device, Counter[str]] = field(default_factory=dict)

    def warnings(self, source: str) -> list[str]:
        out: list[str] = []
        if self.unknown:
            n = sum(self.unknown.values())
            ids = _ids(self.unknown)
            more = len(self.unknown) - _MAX_IDS_LISTED
            out.append(
                f"{source}: {n} frame(s) of {len(self.unknown)} id(s) the config does not know "
                f"skipped: {ids}" + (f" and {more} more" if more > 0 else "")
            )
        for name, n in self.invalid.items():
            out.append(
                f"{source}: {n} malformed {name} frame(s) skipped "
                f"(first: {self.first_invalid[name]})"
            )
        if self.error_frames:
            out.append(f"{source}: {self.error_frames} CAN error frame(s) skipped")
        return out


_EXTENDED: Final = 0x8000_0000


def _ids(counts: Counter[int]) -> str:
    """``0x1A0 (12), 0x1ABCDE ext (3)``: the most frequent ids (extended ones flagged)."""
    return ", ".join(
        f"0x{i & ~_EXTENDED:X}{' ext' if i & _EXTENDED else ''} ({c})"
        for i, c in counts.most_common(_MAX_IDS_LISTED)
    )


def _route(codecs: Codecs, msg: can.Message) -> tuple[Device, Any] | None:
    if msg.is_extended_id:
        return None
    return codecs.routes.get(msg.arbitration_id)


def _decode_into(
    frames: Iterable[can.Message], codecs: Codecs, cols: _Columns, tally: _Tally
) -> None:
    """Decode every frame of ``frames`` the analysis uses into ``cols`` (counts in ``tally``)."""
    for msg in frames:
        tally.frames += 1
        if msg.is_error_frame:
            tally.error_frames += 1
            continue
        route = _route(codecs, msg)
        if route is None:
            key = msg.arbitration_id | (_EXTENDED if msg.is_extended_id else 0)
            tally.unknown[key] += 1
            continue
        device, codec = route
        if device not in _USED:
            continue  # heartbeats, PLC, the gateway's status: known, not needed here
        reading = codec.decode(msg)
        if isinstance(reading, Invalid):
            name = device.value
            tally.invalid[name] += 1
            tally.first_invalid.setdefault(name, reading.reason)
            continue
        per = tally.channels.get(device)
        if per is None:
            per = tally.channels[device] = Counter()
        per[str(msg.channel)] += 1
        t = float(msg.timestamp)
        if isinstance(reading, EncoderReading):
            cols.enc_t.append(t)
            cols.enc_angle.append(reading.angle_deg)
            cols.enc_speed.append(reading.speed_deg_s)
        elif isinstance(reading, LoadCellReading):
            cols.lc_t.append(t)
            cols.lc_rate.append(reading.mass_flow_t_h)
            cols.lc_load.append(reading.belt_load_kg_m)
        elif isinstance(reading, ValveCommand):
            cols.cmd_t.append(t)
            cols.cmd_ma.append(reading.current_ma)
            cols.cmd_en.append(1.0 if reading.enable else 0.0)
        elif isinstance(reading, ValveStatus):
            cols.st_t.append(t)
            cols.st_ma.append(reading.current_ma)
            cols.st_en.append(1.0 if reading.enabled else 0.0)


def _channel(t: Iterable[float], v: Iterable[float], t0: float) -> Channel:
    """Time-ordered samples from ``t0`` (s); equal stamps keep the last, NaNs are dropped."""
    ts = np.asarray(list(t), dtype=float) - t0
    vs = np.asarray(list(v), dtype=float)
    order = np.argsort(ts, kind="stable")
    ts, vs = ts[order], vs[order]
    keep = np.isfinite(vs) & np.isfinite(ts)
    if ts.size:
        keep &= np.append(ts[1:] != ts[:-1], True)
    return Channel(ts[keep], vs[keep])


def _missing(codecs: Codecs, cols: _Columns, tally: _Tally, source: str) -> str | None:
    need = [
        (cols.cmd_t, "valve command", codecs.valve_command.frame_id, "VALVE_RPDO1"),
        (cols.enc_t, "encoder", codecs.encoder.frame_id, "ENCODER_TPDO1"),
        (cols.lc_t, "load cell", codecs.loadcell.frame_id, "LOADCELL_TPDO1"),
    ]
    lacking = [f"{what} ({msg} id 0x{fid:X})" for t, what, fid, msg in need if len(t) < 2]
    if not lacking:
        return None
    seen = _ids(tally.unknown)
    hint = f"; ids it holds that the config does not know: {seen}" if seen else ""
    if tally.invalid:
        hint += "; malformed: " + ", ".join(f"{n} {name}" for name, n in tally.invalid.items())
    return (
        f"{source}: fewer than two valid {' / '.join(lacking)} frames among "
        f"{tally.frames} frame(s){hint} (are --config's DBC and node ids this plant's?)"
    )


def recording_from_frames(
    frames: Iterable[can.Message],
    codecs: Codecs,
    source: str,
    warnings: Iterable[str] = (),
    *,
    config: GatewayConfig | None = None,
    config_yaml: str | None = None,
) -> Recording:
    """Decode CAN frames (timestamps in s) into a Recording (times from its first sample, s).

    ``warnings`` (the reader's) come first in the result's; unusable frames are counted
    after them. ``config``/``config_yaml``: the config the file itself carries, if any.

    Raises:
        AnalysisError: fewer than two valid valve-command, encoder or load-cell frames.
    """
    cols, tally = _Columns(), _Tally()
    _decode_into(frames, codecs, cols, tally)
    return _assemble(cols, tally, codecs, source, warnings, config, config_yaml)


def _assemble(
    cols: _Columns,
    tally: _Tally,
    codecs: Codecs,
    source: str,
    warnings: Iterable[str],
    config: GatewayConfig | None = None,
    config_yaml: str | None = None,
) -> Recording:
    out = list(warnings)
    problem = _missing(codecs, cols, tally, source)
    if problem is not None:
        raise AnalysisError(problem)
    out.extend(tally.warnings(source))
    for device, per in tally.channels.items():
        if len(per) > 1:
            out.append(
                f"{source}: {device.value} frames on {len(per)} channels "
                f"({', '.join(f'{c}: {n}' for c, n in per.most_common())}), decoded together"
            )
    t0 = min(min(cols.cmd_t), min(cols.enc_t), min(cols.lc_t))
    status = len(cols.st_t) > 0
    return Recording(
        source=source,
        current_ma=_channel(cols.cmd_t, cols.cmd_ma, t0),
        speed_deg_s=_channel(cols.enc_t, cols.enc_speed, t0),
        angle_deg=_channel(cols.enc_t, cols.enc_angle, t0),
        rate_t_h=_channel(cols.lc_t, cols.lc_rate, t0),
        commanding=_channel(cols.cmd_t, cols.cmd_en, t0),
        belt_load_kg_m=_channel(cols.lc_t, cols.lc_load, t0),
        applied_current_ma=_channel(cols.st_t, cols.st_ma, t0) if status else None,
        valve_enabled=_channel(cols.st_t, cols.st_en, t0) if status else None,
        config=config,
        config_yaml=config_yaml,
        warnings=tuple(out),
    )


# ----------------------------------------------------------------------------- readers


class _LogCapture(logging.Handler):
    """Collects what python-can's readers skip: their warnings (a TRC line that does not
    parse, an unknown BLF object) and TRC's frame lines of a type it does not read (logged at
    INFO only)."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if record.levelno >= logging.WARNING or "Unsupported type" in text:
            self.messages.append(text)


@contextlib.contextmanager
def _captured_can_warnings() -> Iterator[_LogCapture]:
    logger = logging.getLogger("can")
    handler = _LogCapture()
    saved = logger.propagate, logger.level
    logger.addHandler(handler)
    logger.propagate = False  # counted in the recording's warnings, not printed
    logger.setLevel(logging.INFO)
    try:
        yield handler
    finally:
        logger.propagate, _ = saved
        logger.setLevel(saved[1])
        logger.removeHandler(handler)


@contextlib.contextmanager
def _no_unraisable() -> Iterator[None]:
    """Silence destructor noise of half-built third-party readers (asammdf's ``MDF4.__del__``
    on a damaged file prints a traceback otherwise); the failure itself is still raised."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _u: None
    try:
        yield
    finally:
        gc.collect()
        sys.unraisablehook = hook


def _fail(path: Path, kind: str, e: BaseException) -> AnalysisError:
    if e.__traceback__ is not None:
        traceback.clear_frames(e.__traceback__)  # drop the half-built reader now
    if isinstance(e, OSError) and e.strerror:
        return AnalysisError(f"{path}: cannot read ({e.strerror})")
    detail = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return AnalysisError(f"{path}: not a readable {kind} file ({detail})")


def _open_reader(path: Path, suffix: str) -> Any:
    if suffix == ".mf4":
        try:
            import asammdf  # noqa: F401  (python-can's MF4 reader needs it)
        except ImportError as e:
            raise AnalysisError(
                f"{path}: reading MF4 needs asammdf (pip install asammdf, or install "
                "reclaimer-gateway with the 'mf4' extra)"
            ) from e
        return can.MF4Reader(str(path))
    if suffix == ".csv":
        return can.CSVReader(str(path))
    return can.LogReader(str(path))


def _blf_truncation(path: Path, reader: Any, frames: int) -> str | None:
    """A warning when a BLF file is shorter than its header says (a cut-off copy)."""
    declared = int(getattr(reader, "file_size", 0) or 0)
    actual = os.path.getsize(path)
    if declared and actual < declared:
        return (
            f"{path}: truncated BLF ({actual} of the {declared} bytes its header declares; "
            f"{frames} frame(s) read, {getattr(reader, 'object_count', '?')} declared), "
            "analysed up to the damage"
        )
    return None


@dataclass
class _Stream:
    """How far a reader got: frames yielded and the exception that stopped it, if any."""

    frames: int = 0
    error: Exception | None = None


def _guarded(frames: Iterable[can.Message], stream: _Stream) -> Iterator[can.Message]:
    """``frames``, stopping (not raising) at a reader's exception, kept in ``stream``."""
    try:
        for msg in frames:
            stream.frames += 1
            yield msg
    except Exception as e:  # the readers raise many types (struct, zlib, ValueError, ...)
        stream.error = e


def _stream_warning(path: Path, kind: str, stream: _Stream) -> str | None:
    """The warning for a reader stopped by damage after some frames (raises if before any)."""
    e = stream.error
    if e is None:
        return None
    if not stream.frames:
        raise _fail(path, kind, e) from e
    detail = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return (
        f"{path}: unreadable after frame {stream.frames} ({detail}); "
        f"analysed the {stream.frames} frame(s) before it"
    )


def _decode_log(path: Path, codecs: Codecs) -> Recording:
    """Stream a python-can-readable log through the codecs (see :func:`read_frame_log`)."""
    suffix = path.suffix.lower()
    kind = _KINDS.get(suffix, suffix)
    cols, tally, stream = _Columns(), _Tally(), _Stream()
    warnings: list[str] = []
    with _captured_can_warnings() as cap, _no_unraisable():
        try:
            reader = _open_reader(path, suffix)
        except AnalysisError:
            raise
        except Exception as e:  # the readers raise many types (struct, zlib, ValueError, ...)
            raise _fail(path, kind, e) from e
        try:
            _decode_into(_guarded(reader, stream), codecs, cols, tally)
            w = _stream_warning(path, kind, stream)
            if w is not None:
                warnings.append(w)
            if suffix == ".blf":
                w = _blf_truncation(path, reader, stream.frames)
                if w is not None:
                    warnings.append(w)
        finally:
            with contextlib.suppress(Exception):
                reader.stop()
    if cap.messages:
        warnings.append(
            f"{path}: the {kind} reader skipped {len(cap.messages)} line(s) or object(s) it "
            f"could not parse (first: {cap.messages[0]})"
        )
    if not stream.frames:
        what = (
            "no CAN bus logging (no CAN_DataFrame channel group)"
            if suffix == ".mf4"
            else "no CAN frames"
        )
        raise AnalysisError(f"{path}: {kind} file holds {what}")
    return _assemble(cols, tally, codecs, str(path), warnings)


def read_frame_log(path: str | Path, config: GatewayConfig | None) -> Recording:
    """Read a CAN frame log (BLF, ASC, TRC, candump ``-L``, MF4, python-can CSV) and decode it
    with ``config``'s DBC, node ids and encoder resolution (see the module doc).

    Raises:
        AnalysisError: no config, an unreadable file, or too few frames of the needed ids.
    """
    p = Path(path)
    return _decode_log(p, codecs_for(config, p))


def read_mcap_frames(
    path: str | Path, config: GatewayConfig | None, reason: str | None = None
) -> Recording:
    """Decode the ``/can/frames`` of an MCAP file (e.g. written by ``can.Logger("x.mcap")``).

    The file's own ``config.yaml`` attachment is used when it has one, else ``config``.
    ``reason``: why the gateway topics could not be used (goes into the warning).

    Raises:
        AnalysisError: not an MCAP, no ``/can/frames``, no config, or too few needed frames.
    """
    from gateway.analysis.inputs import recorded_config
    from gateway.recording.reader import McapScanner, RecordingReader

    p = Path(path)
    warnings: list[str] = []
    # The config first (attachments are met while scanning): a frame-only file has none.
    try:
        with McapScanner(p) as scan:
            for _ in scan.chunks_and_messages():
                pass
    except RecordingError as e:
        raise AnalysisError(reason or str(e)) from e
    own, own_yaml = recorded_config(scan.attachments, p, warnings)
    if own is None:
        own_yaml = None
    if not any(ch.topic == FRAMES_TOPIC for ch in scan.channels.values()):
        raise AnalysisError(
            reason or f"{p}: no {FRAMES_TOPIC} and no gateway topics: nothing to analyse"
        )
    codecs = codecs_for(own if own is not None else config, p)
    reader = RecordingReader(p, strict=False)
    cols, tally, stream = _Columns(), _Tally(), _Stream()
    _decode_into(_guarded(reader.frames(), stream), codecs, cols, tally)
    w = _stream_warning(p, "MCAP", stream)
    if w is not None:
        warnings.append(w)
    if reader.scanner is not None and reader.scanner.problem is not None:
        if not stream.frames:
            raise AnalysisError(reader.scanner.problem)
        warnings.append(
            f"{p}: damaged or truncated recording, analysed up to the damage: "
            f"{reader.scanner.problem}"
        )
    if not stream.frames:
        raise AnalysisError(f"{p}: no {FRAMES_TOPIC} frames to decode")
    why = f" ({reason})" if reason else ""
    warnings.insert(0, f"{p}: no gateway topics{why}: decoded its {stream.frames} CAN frames")
    return _assemble(cols, tally, codecs, str(p), warnings, own, own_yaml)


# ----------------------------------------------------------------------------- log export


def sniff_csv(path: Path) -> str:
    """What a ``.csv`` is, by its header: ``"export"`` (``log export --csv``), ``"python-can"``
    (python-can's CSV log) or ``"table"`` (the analysis's own columns, or unknown)."""
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            first = fh.readline(4096)
    except (OSError, UnicodeDecodeError):
        return "table"  # read_csv reports it
    names = [c.strip() for c in first.strip().split(",")]
    if names and names[0] == EXPORT_TIME_COLUMN:
        return "export"
    if tuple(names[: len(PYTHON_CAN_CSV_HEADER)]) == PYTHON_CAN_CSV_HEADER:
        return "python-can"
    return "table"


def export_prefix(path: Path) -> str | None:
    """``<stem>`` of a ``<stem>__<topic>.csv`` name of ``log export --csv``, else None."""
    name = path.name
    if not name.lower().endswith(".csv") or "__" not in name:
        return None
    body = name[: -len(".csv")]
    for topic in (*_EXPORT_FIELDS, FRAMES_TOPIC):
        tail = "__" + export_topic_file(topic)
        if body.endswith(tail):
            return body[: -len(tail)]
    return body.rsplit("__", 1)[0]


def _export_set(path: Path) -> tuple[str, dict[str, Path]]:
    prefix = export_prefix(path)
    if prefix is None:
        raise AnalysisError(
            f"{path}: a log export file is named <recording>__<topic>.csv (this one is not)"
        )
    files: dict[str, Path] = {}
    for topic in (*_EXPORT_FIELDS, FRAMES_TOPIC):
        f = path.with_name(f"{prefix}__{export_topic_file(topic)}.csv")
        if f.is_file():
            files[topic] = f
    return prefix, files


@dataclass
class _Topic:
    """One exported topic: ``log_time_ns``, the named columns as text, each row's line."""

    path: Path | None
    times: list[int] = field(default_factory=list)
    text: dict[str, list[str]] = field(default_factory=dict)
    lines: list[int] = field(default_factory=list)

    def floats(self, name: str) -> list[float]:
        """Column ``name`` as numbers (empty = NaN). Raises AnalysisError naming the line."""
        out: list[float] = []
        for s, line in zip(self.text[name], self.lines, strict=True):
            try:
                out.append(float(s) if s else math.nan)
            except ValueError:
                raise AnalysisError(
                    f"{self.path}: line {line}: {name} is not a number ({s!r})"
                ) from None
        return out

    def bools(self, name: str) -> list[float]:
        """Column ``name`` (``True``/``False`` as the exporter writes them) as 1.0/0.0."""
        return [1.0 if s.strip().lower() in ("true", "1") else 0.0 for s in self.text[name]]

    def channel(self, values: list[float], t0_ns: int) -> Channel:
        """``values`` at this topic's log times, s from ``t0_ns`` (ns)."""
        t = (np.asarray(self.times, dtype=np.int64) - t0_ns).astype(float) * 1e-9
        return _channel(t.tolist(), values, 0.0)


def _read_export_topic(path: Path, names: tuple[str, ...]) -> _Topic:
    """``log_time_ns`` and the named columns (as text) of one exported topic."""
    try:
        fh = path.open(newline="", encoding="utf-8-sig")
    except OSError as e:
        raise AnalysisError(f"{path}: cannot read ({e.strerror})") from e
    topic = _Topic(path, text={n: [] for n in names})
    with fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader, [])]
            missing = [c for c in (EXPORT_TIME_COLUMN, *names) if c not in header]
            if missing:
                raise AnalysisError(
                    f"{path}: line 1: missing column(s) {', '.join(missing)} "
                    "(not a log export of a reclaimer-gateway recording?)"
                )
            it = header.index(EXPORT_TIME_COLUMN)
            idx = [(n, header.index(n)) for n in names]
            width = max(it, *(i for _, i in idx)) + 1
            for row in reader:
                if not row:
                    continue
                line = reader.line_num
                if len(row) < width:
                    raise AnalysisError(f"{path}: line {line}: {len(row)} values, need {width}")
                try:
                    topic.times.append(int(row[it]))
                except ValueError:
                    raise AnalysisError(
                        f"{path}: line {line}: {EXPORT_TIME_COLUMN} is not an integer ({row[it]!r})"
                    ) from None
                topic.lines.append(line)
                for n, i in idx:
                    topic.text[n].append(row[i])
        except (csv.Error, UnicodeDecodeError) as e:
            raise AnalysisError(f"{path}: line {reader.line_num}: not CSV text ({e})") from e
    return topic


def _segments(
    t_ns: list[int], seg: list[str], active: list[float], t0: int, end_s: float
) -> list[Segment]:
    out: list[Segment] = []
    open_at: dict[str, float] = {}
    for tn, s, a in zip(t_ns, seg, active, strict=True):
        ts = (tn - t0) * 1e-9
        if a:
            open_at.setdefault(s, ts)
        elif s in open_at:
            out.append(Segment(open_at.pop(s), ts, s))
    out.extend(Segment(s, end_s, label) for label, s in open_at.items())
    return sorted(out, key=lambda g: g.start_s)


def _export_frames(path: Path, bad: list[str]) -> Iterator[can.Message]:
    """The frames of a ``__can_frames.csv`` export; a malformed row is skipped, its line
    noted in ``bad``."""
    wanted = ("timestamp_s", "channel", "direction", "id", "is_extended", "is_rtr", "is_error",
              "is_fd", "bitrate_switch", "error_state_indicator", "dlc", "data")  # fmt: skip
    cols = _read_export_topic(path, wanted).text
    for k in range(len(cols["id"])):
        try:
            msg = can.Message(
                timestamp=float(cols["timestamp_s"][k]),
                arbitration_id=int(cols["id"][k], 16),
                is_extended_id=cols["is_extended"][k] == "1",
                is_remote_frame=cols["is_rtr"][k] == "1",
                is_error_frame=cols["is_error"][k] == "1",
                is_fd=cols["is_fd"][k] == "1",
                bitrate_switch=cols["bitrate_switch"][k] == "1",
                error_state_indicator=cols["error_state_indicator"][k] == "1",
                dlc=int(cols["dlc"][k]),
                data=bytes.fromhex(cols["data"][k]),
                channel=cols["channel"][k] or None,
                is_rx=cols["direction"][k] != "tx",
                check=True,
            )
        except ValueError as e:
            bad.append(f"line {k + 2}: {e}")
            continue
        yield msg


def _read_export_frames(path: Path, source: Path, codecs: Codecs) -> Recording:
    cols, tally, bad = _Columns(), _Tally(), list[str]()
    _decode_into(_export_frames(path, bad), codecs, cols, tally)
    if not tally.frames:
        raise AnalysisError(f"{path}: no CAN frames")
    warnings = []
    if bad:
        warnings.append(f"{path}: {len(bad)} malformed frame row(s) skipped (first: {bad[0]})")
    return _assemble(cols, tally, codecs, str(source), warnings)


def read_export(path: str | Path, config: GatewayConfig | None) -> Recording:
    """Read the set of ``log export --csv`` files that ``path`` belongs to (see the module doc).

    Raises:
        AnalysisError: a needed topic file is missing (and no frames to decode), a column is
            missing, a value unparsable, or the frames cannot be decoded.
    """
    p = Path(path)
    prefix, files = _export_set(p)
    if not all(t in files for t in _EXPORT_REQUIRED):
        if FRAMES_TOPIC in files:
            return _read_export_frames(files[FRAMES_TOPIC], p, codecs_for(config, p))
        lacking = [
            f"{prefix}__{export_topic_file(t)}.csv" for t in _EXPORT_REQUIRED if t not in files
        ]
        raise AnalysisError(
            f"{p}: the log export lacks {', '.join(lacking)} and "
            f"{prefix}__{export_topic_file(FRAMES_TOPIC)}.csv (export every topic)"
        )
    top = {
        t: _read_export_topic(files[t], names)
        if t in files
        else _Topic(None, text={n: [] for n in names})
        for t, names in _EXPORT_FIELDS.items()
    }
    for t in _EXPORT_REQUIRED:
        if len(top[t].times) < 2:
            raise AnalysisError(f"{files[t]}: no {t} data (found {len(top[t].times)} rows)")
    ctl, enc, lc, valve, exp = (top[t] for t in _EXPORT_FIELDS)
    t0 = min(min(top[t].times) for t in _EXPORT_REQUIRED)
    end_s = (max(max(top[t].times) for t in _EXPORT_REQUIRED) - t0) * 1e-9
    state = [1.0 if s.strip() in _COMMANDING_STATES else 0.0 for s in ctl.text["state"]]
    segments = _segments(exp.times, exp.text["segment"], exp.bools("active"), t0, end_s)
    has_valve = len(valve.times) > 0
    return Recording(
        source=str(p),
        current_ma=ctl.channel(ctl.floats("command_ma"), t0),
        speed_deg_s=enc.channel(enc.floats("speed_deg_s"), t0),
        angle_deg=enc.channel(enc.floats("angle_deg"), t0),
        rate_t_h=lc.channel(lc.floats("mass_flow_t_h"), t0),
        commanding=ctl.channel(state, t0),
        belt_load_kg_m=lc.channel(lc.floats("belt_load_kg_m"), t0),
        applied_current_ma=valve.channel(valve.floats("current_ma"), t0) if has_valve else None,
        valve_enabled=valve.channel(valve.bools("enabled"), t0) if has_valve else None,
        segments=tuple(segments),
    )


def read_python_can_csv(path: str | Path, config: GatewayConfig | None) -> Recording:
    """python-can's CSV log (``can.CSVWriter``), decoded like any frame log."""
    p = Path(path)
    return _decode_log(p, codecs_for(config, p))


__all__ = [
    "FRAME_LOG_SUFFIXES",
    "codecs_for",
    "export_prefix",
    "read_export",
    "read_frame_log",
    "read_mcap_frames",
    "read_python_can_csv",
    "recording_from_frames",
    "sniff_csv",
]
