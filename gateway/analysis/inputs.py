"""Inputs of the analysis: our MCAP recordings and historian/SCADA CSV exports.

Units: time in s (from the first sample of the file), current in mA (signed, as sent to the
valve), slew speed in deg/s (signed), angle in deg, reclaiming rate in t/h, belt load in kg/m.

MCAP (read through :mod:`gateway.recording.reader`, never trusting the summary):

- ``/gateway/control``: ``command_ma`` (the current sent, the model input) and ``state``;
- ``/devices/encoder``: ``angle_deg``, ``speed_deg_s``;
- ``/devices/loadcell``: ``mass_flow_t_h``, ``belt_load_kg_m``;
- ``/gateway/experiment`` (written by ``reclaimer-gateway experiment``): segment marks;
- the ``config.yaml`` attachment: the config that was in force.

Every channel keeps its own time stamps (the MCAP log time). A truncated or damaged file gives
everything up to the damage plus a warning in :attr:`Recording.warnings`.

CSV: a header with at least ``time_s,current_ma,speed_deg_s,angle_deg,rate_tph`` (extra
columns are ignored), one row per sample; a missing column or an unparsable row raises
:class:`~gateway.errors.AnalysisError` with its line number.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from gateway.errors import AnalysisError, ConfigError, RecordingError

if TYPE_CHECKING:
    from gateway.config import GatewayConfig

FloatArray = npt.NDArray[np.float64]

CSV_COLUMNS: Final = ("time_s", "current_ma", "speed_deg_s", "angle_deg", "rate_tph")
"""Columns a CSV export must have (others are ignored)."""

CONTROL_TOPIC: Final = "/gateway/control"
ENCODER_TOPIC: Final = "/devices/encoder"
LOADCELL_TOPIC: Final = "/devices/loadcell"
EXPERIMENT_TOPIC: Final = "/gateway/experiment"
"""Segment marks of ``reclaimer-gateway experiment`` (see :mod:`gateway.analysis.excitation`)."""

COMMANDING_STATES: Final = frozenset({"AUTO", "MANUAL"})
"""States in which the gateway commands the valve (the others send the safe command)."""

SUFFIXES_MCAP: Final = (".mcap",)
SUFFIXES_CSV: Final = (".csv",)


@dataclass(frozen=True, eq=False)
class Channel:
    """One sampled signal: ``time_s`` (s, increasing) and ``value`` (the channel's unit)."""

    time_s: FloatArray
    value: FloatArray

    def __len__(self) -> int:
        return int(self.time_s.size)


@dataclass(frozen=True)
class Segment:
    """A marked interval ``[start_s, end_s]`` (s) with a label (e.g. ``multisine``)."""

    start_s: float
    end_s: float
    label: str


@dataclass(frozen=True, eq=False)
class Recording:
    """The signals of one file, each on its own time stamps (s from the file's first sample).

    ``commanding`` is 1.0 while the gateway was in AUTO or MANUAL, else 0.0 (None for a CSV,
    which has no state: every row counts). ``applied_current_ma`` is the current the valve
    amplifier reports it applied (mA, from its status frames; None where not recorded) and
    ``valve_enabled`` 1.0 while the amplifier reports its output stage enabled, else 0.0. ``config`` is the config in force (None if the file
    does not carry one). ``warnings`` are problems that did not stop the analysis.
    """

    source: str
    current_ma: Channel
    speed_deg_s: Channel
    angle_deg: Channel
    rate_t_h: Channel
    commanding: Channel | None = None
    belt_load_kg_m: Channel | None = None
    applied_current_ma: Channel | None = None
    valve_enabled: Channel | None = None
    segments: tuple[Segment, ...] = ()
    config: GatewayConfig | None = None
    config_yaml: str | None = None
    warnings: tuple[str, ...] = field(default=())

    @property
    def start_s(self) -> float:
        """Latest first sample over the four main channels, s."""
        return max(float(c.time_s[0]) for c in self._main())

    @property
    def end_s(self) -> float:
        """Earliest last sample over the four main channels, s."""
        return min(float(c.time_s[-1]) for c in self._main())

    @property
    def duration_s(self) -> float:
        """Length of the span all four main channels cover, s."""
        return self.end_s - self.start_s

    def _main(self) -> tuple[Channel, ...]:
        return (self.current_ma, self.speed_deg_s, self.angle_deg, self.rate_t_h)


@dataclass(frozen=True, eq=False)
class Uniform:
    """All signals on one uniform grid of ``rate_hz`` (Hz), starting at ``time_s[0]`` (s).

    The current is sampled with a zero-order hold (the last command sent), the measurements
    are interpolated linearly. ``usable`` is True where the gateway was commanding and every
    channel has a sample within ``max_gap_s`` of the grid point.
    """

    rate_hz: float
    time_s: FloatArray
    current_ma: FloatArray
    speed_deg_s: FloatArray
    angle_deg: FloatArray
    rate_t_h: FloatArray
    usable: npt.NDArray[np.bool_]

    @property
    def period_s(self) -> float:
        """Grid period, s."""
        return 1.0 / self.rate_hz

    def __len__(self) -> int:
        return int(self.time_s.size)


# ----------------------------------------------------------------------------- resampling


def _hold(ch: Channel, t: FloatArray) -> FloatArray:
    idx = np.searchsorted(ch.time_s, t, side="right") - 1
    return np.asarray(ch.value[np.clip(idx, 0, len(ch) - 1)], dtype=float)


def _interp(ch: Channel, t: FloatArray) -> FloatArray:
    return np.asarray(np.interp(t, ch.time_s, ch.value), dtype=float)


def _gap_ok(ch: Channel, t: FloatArray, max_gap_s: float) -> npt.NDArray[np.bool_]:
    """True where the nearest sample of ``ch`` is within ``max_gap_s`` of ``t``."""
    idx = np.searchsorted(ch.time_s, t)
    lo = np.clip(idx - 1, 0, len(ch) - 1)
    hi = np.clip(idx, 0, len(ch) - 1)
    d = np.minimum(np.abs(t - ch.time_s[lo]), np.abs(ch.time_s[hi] - t))
    return np.asarray(d <= max_gap_s)


def uniform(
    rec: Recording,
    rate_hz: float,
    *,
    start_s: float | None = None,
    end_s: float | None = None,
    max_gap_s: float = 0.5,
) -> Uniform:
    """Resample ``rec`` to a uniform grid of ``rate_hz`` (Hz) over ``[start_s, end_s]`` (s).

    Raises:
        NotIdentifiableError: the span holds fewer than 10 grid points.
    """
    from gateway.errors import NotIdentifiableError

    t0 = rec.start_s if start_s is None else max(start_s, rec.start_s)
    t1 = rec.end_s if end_s is None else min(end_s, rec.end_s)
    n = math.floor((t1 - t0) * rate_hz + 1e-9) + 1
    if not n >= 10:
        raise NotIdentifiableError(
            f"{rec.source}: only {max(n, 0)} samples at {rate_hz:g} Hz (need at least 10)"
        )
    t = t0 + np.arange(n, dtype=float) / rate_hz
    usable = np.ones(n, dtype=bool)
    for ch in rec._main():
        usable &= _gap_ok(ch, t, max_gap_s)
    if rec.commanding is not None:
        usable &= _hold(rec.commanding, t) > 0.5
    return Uniform(
        rate_hz=rate_hz,
        time_s=t,
        current_ma=_hold(rec.current_ma, t),
        speed_deg_s=_interp(rec.speed_deg_s, t),
        angle_deg=_interp(rec.angle_deg, t),
        rate_t_h=_interp(rec.rate_t_h, t),
        usable=usable,
    )


# ----------------------------------------------------------------------------- CSV


def read_csv(path: str | Path) -> Recording:
    """Read a CSV export (see the module doc).

    Raises:
        AnalysisError: unreadable file, missing column, unparsable row (with its line number),
            non-increasing time, or fewer than two rows.
    """
    p = Path(path)
    try:
        fh = p.open(newline="", encoding="utf-8-sig")
    except OSError as e:
        raise AnalysisError(f"{p}: cannot read ({e.strerror})") from e
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise AnalysisError(
                f"{p}: empty file (need a header {','.join(CSV_COLUMNS)})"
            ) from None
        except (csv.Error, UnicodeDecodeError) as e:
            raise AnalysisError(f"{p}: line 1: not CSV text ({e})") from e
        names = [h.strip() for h in header]
        missing = [c for c in CSV_COLUMNS if c not in names]
        if missing:
            raise AnalysisError(
                f"{p}: line 1: missing column(s) {', '.join(missing)} "
                f"(need {','.join(CSV_COLUMNS)}; found {','.join(names)})"
            )
        cols = [names.index(c) for c in CSV_COLUMNS]
        rows: list[list[float]] = []
        try:
            for row in reader:
                line = reader.line_num
                if not row or all(not c.strip() for c in row):
                    continue
                vals: list[float] = []
                for name, i in zip(CSV_COLUMNS, cols, strict=True):
                    if i >= len(row):
                        raise AnalysisError(f"{p}: line {line}: no value for {name}")
                    text = row[i].strip()
                    try:
                        v = float(text)
                    except ValueError:
                        raise AnalysisError(
                            f"{p}: line {line}: {name} is not a number ({text!r})"
                        ) from None
                    if not math.isfinite(v):
                        raise AnalysisError(f"{p}: line {line}: {name} is not finite ({text!r})")
                    vals.append(v)
                if rows and not vals[0] > rows[-1][0]:
                    raise AnalysisError(
                        f"{p}: line {line}: time_s {vals[0]:g} does not increase "
                        f"(previous {rows[-1][0]:g})"
                    )
                rows.append(vals)
        except (csv.Error, UnicodeDecodeError) as e:
            raise AnalysisError(f"{p}: line {reader.line_num}: not CSV text ({e})") from e
    if len(rows) < 2:
        raise AnalysisError(f"{p}: fewer than two data rows")
    a = np.asarray(rows, dtype=float)
    t = a[:, 0] - a[0, 0]
    return Recording(
        source=str(p),
        current_ma=Channel(t, a[:, 1]),
        speed_deg_s=Channel(t, a[:, 2]),
        angle_deg=Channel(t, a[:, 3]),
        rate_t_h=Channel(t, a[:, 4]),
    )


# ----------------------------------------------------------------------------- MCAP


def _channel(t_ns: list[int], values: Any, t0_ns: int) -> Channel:
    t = (np.asarray(t_ns, dtype=np.int64) - t0_ns).astype(float) * 1e-9
    v = np.asarray(values, dtype=float)
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.isfinite(v)
    # Equal stamps (a frame and its retransmission): keep the last.
    if t.size:
        last = np.append(t[1:] != t[:-1], True)
        keep &= last
    return Channel(t[keep], v[keep])


def read_mcap(path: str | Path) -> Recording:
    """Read one of our MCAP recordings (finished, crashed, truncated or recovered).

    Raises:
        AnalysisError: not an MCAP file, or a topic the analysis needs is absent or empty.
    """
    from gateway.analysis import mcapcols
    from gateway.recording.reader import McapScanner

    p = Path(path)
    warnings: list[str] = []
    fields = {
        CONTROL_TOPIC: ("command_ma", "state"),
        ENCODER_TOPIC: ("angle_deg", "speed_deg_s"),
        LOADCELL_TOPIC: ("mass_flow_t_h", "belt_load_kg_m"),
        EXPERIMENT_TOPIC: ("segment", "active"),
    }
    try:
        scanner = McapScanner(p)
    except RecordingError as e:
        raise AnalysisError(str(e)) from e
    try:
        try:
            raw = mcapcols.scan(scanner, fields)
        except RecordingError as e:
            raise AnalysisError(f"{p}: {e}") from e
        except OSError as e:
            raise AnalysisError(f"{p}: cannot read ({e.strerror})") from e
    finally:
        scanner.close()
    if scanner.problem is not None:
        if not any(raw[t].payloads for t in (CONTROL_TOPIC, ENCODER_TOPIC, LOADCELL_TOPIC)):
            raise AnalysisError(scanner.problem)
        warnings.append(
            f"{p}: damaged or truncated recording, analysed up to the damage: {scanner.problem}"
        )
    cols: dict[str, dict[str, Any]] = {}
    times: dict[str, list[int]] = {}
    for topic, names in fields.items():
        td = raw[topic]
        times[topic] = td.log_time_ns
        if not td.payloads:
            cols[topic] = {k: [] for k in names}
            continue
        try:
            cols[topic] = mcapcols.decode_columns(scanner, topic, td, names)
        except mcapcols.NotFlatError as e:
            raise AnalysisError(
                f"{p}: topic {topic} cannot be read ({e}; not a reclaimer-gateway recording?)"
            ) from e
    ctl_t, enc_t, lc_t = times[CONTROL_TOPIC], times[ENCODER_TOPIC], times[LOADCELL_TOPIC]
    config, config_yaml = None, None
    if any(name == "reclaimer_gateway.recovery" for name, _ in scanner.metadata):
        warnings.append(f"{p}: recovered recording (its tail was lost in a crash)")
    for att in scanner.attachments:
        if att.name == "config.yaml":
            config_yaml = att.data.decode("utf-8", errors="replace")
            try:
                config = _parse_config_text(config_yaml, p.parent)
            except ConfigError as e:
                warnings.append(
                    f"{p}: the recorded config does not validate, ignored: "
                    + "; ".join(e.problems[:3])
                )
                config = None
    for topic in (CONTROL_TOPIC, ENCODER_TOPIC, LOADCELL_TOPIC):
        if len(times[topic]) < 2:
            raise AnalysisError(f"{p}: no {topic} data (found {len(times[topic])} messages)")
    t0 = min(ctl_t[0], enc_t[0], lc_t[0])
    ctl, enc, lc = cols[CONTROL_TOPIC], cols[ENCODER_TOPIC], cols[LOADCELL_TOPIC]
    state = [1.0 if str(s) in COMMANDING_STATES else 0.0 for s in ctl["state"]]
    segments: list[Segment] = []
    exp = cols[EXPERIMENT_TOPIC]
    if times[EXPERIMENT_TOPIC]:
        open_at: dict[str, float] = {}
        for t_ns, seg, active in zip(
            times[EXPERIMENT_TOPIC], exp["segment"], exp["active"], strict=True
        ):
            ts = (t_ns - t0) * 1e-9
            if active:
                open_at.setdefault(str(seg), ts)
            elif str(seg) in open_at:
                segments.append(Segment(open_at.pop(str(seg)), ts, str(seg)))
        end = (max(ctl_t[-1], enc_t[-1], lc_t[-1]) - t0) * 1e-9
        segments.extend(Segment(s, end, label) for label, s in open_at.items())
    return Recording(
        source=str(p),
        current_ma=_channel(ctl_t, ctl["command_ma"], t0),
        speed_deg_s=_channel(enc_t, enc["speed_deg_s"], t0),
        angle_deg=_channel(enc_t, enc["angle_deg"], t0),
        rate_t_h=_channel(lc_t, lc["mass_flow_t_h"], t0),
        commanding=_channel(ctl_t, state, t0),
        belt_load_kg_m=_channel(lc_t, lc["belt_load_kg_m"], t0),
        segments=tuple(sorted(segments, key=lambda s: s.start_s)),
        config=config,
        config_yaml=config_yaml,
        warnings=tuple(warnings),
    )


def _parse_config_text(text: str, base_dir: Path) -> GatewayConfig:
    import yaml

    from gateway.config import parse_config

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        data = yaml.load(text, Loader=loader)  # a safe loader (C if built)
    except yaml.YAMLError as e:
        raise ConfigError([f"config.yaml attachment: not YAML ({e})"]) from e
    if isinstance(data, dict):
        # A simulated run records its ``sim:`` section too: the plant's truth is not what the
        # analysis may know, and the production schema rejects it.
        data.pop("sim", None)
    return parse_config(data, base_dir=base_dir)


# ----------------------------------------------------------------------------- files


def expand_inputs(paths: Iterable[str | Path]) -> list[Path]:
    """Files named, plus every ``*.mcap`` and ``*.csv`` inside folders named (sorted).

    Raises:
        AnalysisError: a path does not exist, has an unknown suffix, or a folder holds none.
    """
    out: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found = sorted(
                f
                for f in p.iterdir()
                if f.is_file() and f.suffix.lower() in SUFFIXES_MCAP + SUFFIXES_CSV
            )
            if not found:
                raise AnalysisError(f"{p}: folder holds no .mcap or .csv file")
            out.extend(found)
        elif p.is_file():
            if p.suffix.lower() not in SUFFIXES_MCAP + SUFFIXES_CSV:
                raise AnalysisError(f"{p}: unknown file type (need .mcap or .csv)")
            out.append(p)
        else:
            raise AnalysisError(f"{p}: no such file or folder")
    return out


def read_any(path: str | Path) -> Recording:
    """:func:`read_mcap` or :func:`read_csv` by suffix."""
    p = Path(path)
    if p.suffix.lower() in SUFFIXES_CSV:
        return read_csv(p)
    if p.suffix.lower() in SUFFIXES_MCAP:
        return read_mcap(p)
    raise AnalysisError(f"{p}: unknown file type (need .mcap or .csv)")


__all__ = [
    "COMMANDING_STATES",
    "CSV_COLUMNS",
    "EXPERIMENT_TOPIC",
    "Channel",
    "Recording",
    "Segment",
    "Uniform",
    "expand_inputs",
    "read_any",
    "read_csv",
    "read_mcap",
    "uniform",
]
