"""Inputs of the analysis: our MCAP recordings and historian/SCADA CSV exports.

Units: time in s (from the first sample of the file), current in mA (signed, as sent to the
valve), slew speed in deg/s (signed), angle in deg, reclaiming rate in t/h, belt load in kg/m.

MCAP (read through :mod:`gateway.recording.reader`, never trusting the summary):

- ``/gateway/control``: ``command_ma`` (the current sent; the model input where the
  applied current is not recorded) and ``state``;
- ``/devices/encoder``: ``angle_deg``, ``speed_deg_s``;
- ``/devices/loadcell``: ``mass_flow_t_h``, ``belt_load_kg_m``;
- ``/devices/valve`` (where recorded): the amplifier's ``current_ma`` (the current it applied,
  the model input when present) and ``enabled`` (samples with the output stage disabled are
  not used);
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
VALVE_TOPIC: Final = "/devices/valve"
"""The amplifier's status (``drivers.valve.ValveStatus``): ``current_ma`` applied, ``enabled``."""
EXPERIMENT_TOPIC: Final = "/gateway/experiment"
"""Segment marks of ``reclaimer-gateway experiment`` (see :mod:`gateway.analysis.excitation`)."""

COMMANDING_STATES: Final = frozenset({"AUTO", "MANUAL"})
"""States in which the gateway commands the valve (the others send the safe command)."""

SUFFIXES_MCAP: Final = (".mcap",)
SUFFIXES_CSV: Final = (".csv",)
SUFFIXES_FRAMES: Final = (".blf", ".asc", ".trc", ".log", ".mf4")
"""CAN frame logs (BLF, ASC, TRC, candump ``-L``, MF4), decoded with the config's DBC
(:mod:`gateway.analysis.foreign`)."""
SUFFIXES_ANY: Final = SUFFIXES_MCAP + SUFFIXES_CSV + SUFFIXES_FRAMES
"""Every suffix :func:`read_any` reads."""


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
    ``valve_enabled`` 1.0 while the amplifier reports its output stage enabled, else 0.0.
    ``config`` is the config in force (None if the file does not carry one). ``warnings``
    are problems that did not stop the analysis.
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

    Sample ``k`` of a measurement (speed, angle, rate) is its value at ``time_s[k]`` (linear
    interpolation between its samples). Sample ``k`` of the current is the mean over the
    interval ``[time_s[k], time_s[k] + 1/rate_hz)`` of the current the valve held then (the
    zero-order-hold-consistent input of a discrete model: ``omega(k+1)`` depends on the
    current over that interval); it moves continuously with the grid, so no rounding of a
    time stamp decides which sample is taken. ``input_source`` says which current that is:
    ``applied``
    (the amplifier's reported coil current), ``commanded`` (the gateway's command) or
    ``rows`` (a file already on this grid, used row for row: then the current is the row's).
    ``commanded_ma`` is always the command (interval means). ``speed_mean_deg_s[k]`` is the
    mean speed over ``[time_s[k] - 1/rate_hz, time_s[k])`` (deg/s; a box anti-aliasing filter
    over every encoder sample, NaN where the encoder does not cover it; the row's speed for a
    file used row for row), ``input_channel`` the current channel the input came from (held
    between its samples when ``input_held``, else linear), for
    :func:`gateway.analysis.intersample.effective_input`. ``usable`` is True where the
    gateway was commanding, the valve was enabled over the whole interval (when recorded) and
    every channel has a sample within ``max_gap_s`` of the grid point.
    """

    rate_hz: float
    time_s: FloatArray
    current_ma: FloatArray
    speed_deg_s: FloatArray
    angle_deg: FloatArray
    rate_t_h: FloatArray
    usable: npt.NDArray[np.bool_]
    commanded_ma: FloatArray | None = None
    input_source: str = "commanded"
    valve_disabled_samples: int = 0
    speed_mean_deg_s: FloatArray | None = None
    input_channel: Channel | None = None
    input_held: bool = True

    @property
    def period_s(self) -> float:
        """Grid period, s."""
        return 1.0 / self.rate_hz

    @property
    def on_rows(self) -> bool:
        """The file was already on this grid and is used row for row."""
        return self.input_source == "rows"

    def __len__(self) -> int:
        return int(self.time_s.size)


# ----------------------------------------------------------------------------- resampling

INPUT_CHOICES: Final = ("auto", "applied", "commanded")
"""Which current :func:`uniform` takes as the model input (``auto``: applied where recorded)."""

ON_GRID_TOLERANCE: Final = 0.1
"""A file is on the grid when every row is within this fraction of a period of ``t0 + k h``
(1 ms rounding of a 15 Hz export is 0.015)."""


def _hold(ch: Channel, t: FloatArray) -> FloatArray:
    idx = np.searchsorted(ch.time_s, t, side="right") - 1
    return np.asarray(ch.value[np.clip(idx, 0, len(ch) - 1)], dtype=float)


def _interp(ch: Channel, t: FloatArray) -> FloatArray:
    return np.asarray(np.interp(t, ch.time_s, ch.value), dtype=float)


def _integral(ch: Channel, q: FloatArray, *, held: bool) -> FloatArray:
    """``int v dt`` from the channel's first sample to each ``q`` (s), exactly, for ``v`` held
    from each sample to the next (``held``) or linear between samples; constant beyond the
    first and last samples."""
    t = ch.time_s - ch.time_s[0]
    v = ch.value
    x_q = np.clip(q - ch.time_s[0], 0.0, None)
    if t.size == 1:
        return np.asarray(v[0] * x_q, dtype=float)
    dt = np.diff(t)
    slope = np.zeros(dt.size) if held else np.diff(v) / dt
    c = np.concatenate([[0.0], np.cumsum(v[:-1] * dt + slope * dt**2 / 2.0)])
    i = np.clip(np.searchsorted(t, x_q, side="right") - 1, 0, dt.size - 1)
    x = np.minimum(x_q - t[i], dt[i])
    out = c[i] + v[:-1][i] * x + slope[i] * x**2 / 2.0
    return np.asarray(out + v[-1] * np.maximum(x_q - t[-1], 0.0), dtype=float)


def interval_means(ch: Channel, t: FloatArray, period_s: float, *, held: bool = True) -> FloatArray:
    """Mean (channel unit) of ``ch`` over each ``[t_k, t_k + period_s)`` (s), held or linear
    between its samples (exact integrals: the mean moves continuously with ``t``)."""
    lo = _integral(ch, t, held=held)
    hi = _integral(ch, t + period_s, held=held)
    return np.asarray((hi - lo) / period_s, dtype=float)


def smooth_means(ch: Channel, t: FloatArray, period_s: float) -> FloatArray:
    """Mean of a measured channel over each ``[t_k, t_k + period_s)`` (s), integrating a
    modified-Akima cubic through its samples (fourth-order accurate where the signal is
    smooth, without the overshoot of a spline at a kink or across a gap); clipped to the
    channel's span."""
    import scipy.interpolate

    tt = ch.time_s
    if tt.size < 3:
        return interval_means(ch, t, period_s, held=False)
    f = scipy.interpolate.Akima1DInterpolator(tt, ch.value, method="makima").antiderivative()
    lo = np.clip(t, tt[0], tt[-1])
    hi = np.clip(t + period_s, tt[0], tt[-1])
    return np.asarray((f(hi) - f(lo)) / period_s, dtype=float)


def _gap_ok(ch: Channel, t: FloatArray, max_gap_s: float) -> npt.NDArray[np.bool_]:
    """True where the nearest sample of ``ch`` is within ``max_gap_s`` of ``t``."""
    idx = np.searchsorted(ch.time_s, t)
    lo = np.clip(idx - 1, 0, len(ch) - 1)
    hi = np.clip(idx, 0, len(ch) - 1)
    d = np.minimum(np.abs(t - ch.time_s[lo]), np.abs(ch.time_s[hi] - t))
    return np.asarray(d <= max_gap_s)


def on_grid_rows(rec: Recording, rate_hz: float) -> bool:
    """True when the four main channels share their time stamps and those are a uniform grid of
    ``rate_hz`` (Hz) up to rounding (each within :data:`ON_GRID_TOLERANCE` of a period)."""
    t = rec.current_ma.time_s
    if t.size < 3 or any(
        c.time_s.size != t.size or not np.array_equal(c.time_s, t) for c in rec._main()
    ):
        return False
    h = 1.0 / rate_hz
    k = np.arange(t.size, dtype=float)
    # The grid that fits the stamps best (its start and period by least squares).
    slope, start = np.polyfit(k, t, 1)
    if abs(slope - h) > 1e-3 * h:
        return False
    return bool(np.max(np.abs(t - (start + k * slope))) <= ON_GRID_TOLERANCE * h)


def uniform(
    rec: Recording,
    rate_hz: float,
    *,
    start_s: float | None = None,
    end_s: float | None = None,
    max_gap_s: float = 0.5,
    offset_s: float = 0.0,
    input_current: str = "auto",
) -> Uniform:
    """Resample ``rec`` to a uniform grid of ``rate_hz`` (Hz) over ``[start_s, end_s]`` (s).

    The grid starts ``offset_s`` (s, in ``[0, 1/rate_hz)``) after the span's start; a file whose
    rows already form this grid (:func:`on_grid_rows`, ``offset_s == 0``) is used row for row.
    ``input_current`` picks the input (:data:`INPUT_CHOICES`): ``auto`` takes the applied
    current where the recording has it, else the command. Samples where the valve reported its
    output stage disabled are not usable, whatever the command said.

    Raises:
        NotIdentifiableError: the span holds fewer than 10 grid points.
        AnalysisError: ``input_current`` unknown, or ``applied`` asked of a file without it.
    """
    from gateway.errors import NotIdentifiableError

    if input_current not in INPUT_CHOICES:
        raise AnalysisError(
            f"input current {input_current!r} unknown (need one of {', '.join(INPUT_CHOICES)})"
        )
    if input_current == "applied" and rec.applied_current_ma is None:
        raise AnalysisError(f"{rec.source}: no applied current recorded (/devices/valve)")
    h = 1.0 / rate_hz
    t0 = rec.start_s if start_s is None else max(start_s, rec.start_s)
    t1 = rec.end_s if end_s is None else min(end_s, rec.end_s)
    if offset_s == 0.0 and on_grid_rows(rec, rate_hz):
        return _rows(rec, rate_hz, t0, t1)
    t0 += float(offset_s) % h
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
    # The current is the mean over [t_k, t_k + h): the last grid point has no whole interval.
    usable[-1] &= t[-1] + h <= t1 + 1e-9
    disabled = 0
    if rec.valve_enabled is not None and len(rec.valve_enabled):
        on = interval_means(rec.valve_enabled, t, h, held=True)
        # Before the first status frame nothing is known: count it as enabled.
        before = t + h <= rec.valve_enabled.time_s[0]
        ok = (on >= 1.0 - 1e-9) | before
        disabled = int(np.sum(usable & ~ok))
        usable &= ok
    command = interval_means(rec.current_ma, t, h, held=True)
    applied = rec.applied_current_ma
    if input_current != "commanded" and applied is not None and len(applied) >= 2:
        # The amplifier measures a continuous coil current: linear between its reports.
        current = interval_means(applied, t, h, held=False)
        usable &= _gap_ok(applied, t, max_gap_s) & _gap_ok(applied, t + h, max_gap_s)
        source, in_ch, held = "applied", applied, False
    else:
        current = command
        source, in_ch, held = "commanded", rec.current_ma, True
    speed_mean = smooth_means(rec.speed_deg_s, t - h, h)
    covered = t - h >= rec.speed_deg_s.time_s[0] - 1e-12
    speed_mean[~covered] = np.nan
    usable &= covered
    return Uniform(
        rate_hz=rate_hz,
        time_s=t,
        current_ma=current,
        speed_deg_s=_interp(rec.speed_deg_s, t),
        angle_deg=_interp(rec.angle_deg, t),
        rate_t_h=_interp(rec.rate_t_h, t),
        usable=usable,
        commanded_ma=command,
        input_source=source,
        valve_disabled_samples=disabled,
        speed_mean_deg_s=speed_mean,
        input_channel=in_ch,
        input_held=held,
    )


def _rows(rec: Recording, rate_hz: float, t0: float, t1: float) -> Uniform:
    """The rows of an on-grid file inside ``[t0, t1]`` (s), as they are."""
    from gateway.errors import NotIdentifiableError

    t = rec.current_ma.time_s
    sel = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
    n = int(sel.sum())
    if not n >= 10:
        raise NotIdentifiableError(
            f"{rec.source}: only {n} samples at {rate_hz:g} Hz (need at least 10)"
        )
    usable = np.ones(n, dtype=bool)
    if rec.commanding is not None:
        usable &= _hold(rec.commanding, t[sel]) > 0.5
    cur = np.asarray(rec.current_ma.value[sel], dtype=float)
    return Uniform(
        rate_hz=rate_hz,
        time_s=np.asarray(t[sel], dtype=float),
        current_ma=cur,
        speed_deg_s=np.asarray(rec.speed_deg_s.value[sel], dtype=float),
        angle_deg=np.asarray(rec.angle_deg.value[sel], dtype=float),
        rate_t_h=np.asarray(rec.rate_t_h.value[sel], dtype=float),
        usable=usable,
        commanded_ma=cur,
        input_source="rows",
        speed_mean_deg_s=np.asarray(rec.speed_deg_s.value[sel], dtype=float),
        input_channel=None,
    )


# ----------------------------------------------------------------------------- CSV


def read_csv(path: str | Path, config: GatewayConfig | None = None) -> Recording:
    """Read a CSV export (see the module doc), told apart by its header from one file of a
    ``log export --csv`` set (``log_time_ns,...``: the whole set is read, see
    :func:`gateway.analysis.foreign.read_export`) and from python-can's CSV frame log
    (``timestamp,arbitration_id,...``: decoded with ``config``'s DBC).

    Raises:
        AnalysisError: unreadable file, missing column, unparsable row (with its line number),
            non-increasing time, or fewer than two rows; for a frame log, no ``config``.
    """
    from gateway.analysis import foreign

    p = Path(path)
    kind = foreign.sniff_csv(p)
    if kind == "export":
        return foreign.read_export(p, config)
    if kind == "python-can":
        return foreign.read_python_can_csv(p, config)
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
        VALVE_TOPIC: ("current_ma", "enabled"),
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
            if topic == VALVE_TOPIC:  # optional: analysed on the command without it
                warnings.append(f"{p}: topic {topic} cannot be read ({e}); the command is used")
                cols[topic], times[topic] = {k: [] for k in names}, []
                continue
            raise AnalysisError(
                f"{p}: topic {topic} cannot be read ({e}; not a reclaimer-gateway recording?)"
            ) from e
    ctl_t, enc_t, lc_t = times[CONTROL_TOPIC], times[ENCODER_TOPIC], times[LOADCELL_TOPIC]
    config, config_yaml = None, None
    if any(name == "reclaimer_gateway.recovery" for name, _ in scanner.metadata):
        warnings.append(f"{p}: recovered recording (its tail was lost in a crash)")
    config, config_yaml = recorded_config(scanner.attachments, p, warnings)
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
    applied, enabled = None, None
    if len(times[VALVE_TOPIC]) >= 2:
        valve = cols[VALVE_TOPIC]
        applied = _channel(times[VALVE_TOPIC], valve["current_ma"], t0)
        enabled = _channel(
            times[VALVE_TOPIC], [1.0 if bool(v) else 0.0 for v in valve["enabled"]], t0
        )
    return Recording(
        source=str(p),
        current_ma=_channel(ctl_t, ctl["command_ma"], t0),
        speed_deg_s=_channel(enc_t, enc["speed_deg_s"], t0),
        angle_deg=_channel(enc_t, enc["angle_deg"], t0),
        rate_t_h=_channel(lc_t, lc["mass_flow_t_h"], t0),
        commanding=_channel(ctl_t, state, t0),
        belt_load_kg_m=_channel(lc_t, lc["belt_load_kg_m"], t0),
        applied_current_ma=applied,
        valve_enabled=enabled,
        segments=tuple(sorted(segments, key=lambda s: s.start_s)),
        config=config,
        config_yaml=config_yaml,
        warnings=tuple(warnings),
    )


def recorded_config(
    attachments: Iterable[Any], path: Path, warnings: list[str]
) -> tuple[GatewayConfig | None, str | None]:
    """The config a recording carries (its ``config.yaml`` attachment) and that text; a text
    that does not validate is ignored with a warning appended to ``warnings`` (both None)."""
    config, text = None, None
    for att in attachments:
        if att.name == "config.yaml":
            text = att.data.decode("utf-8", errors="replace")
            try:
                config = _parse_config_text(text, path.parent)
            except ConfigError as e:
                warnings.append(
                    f"{path}: the recorded config does not validate, ignored: "
                    + "; ".join(e.problems[:3])
                )
                config = None
    return config, text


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


_SUFFIXES_TEXT: Final = "need .mcap, .csv, " + ", ".join(SUFFIXES_FRAMES)


def _export_key(p: Path) -> tuple[Path, str] | None:
    """(folder, recording stem) of one file of a ``log export --csv`` set, else None."""
    from gateway.analysis import foreign

    prefix = foreign.export_prefix(p)
    if prefix is None or foreign.sniff_csv(p) != "export":
        return None
    return p.parent.resolve(), prefix


def expand_inputs(paths: Iterable[str | Path]) -> list[Path]:
    """Files named, plus every ``*.mcap``, ``*.csv`` and CAN frame log (``*.blf``, ``*.asc``,
    ``*.trc``, ``*.log``, ``*.mf4``) inside folders named (sorted). The files of one
    ``log export --csv`` (``<stem>__<topic>.csv``) are one input, named by its first file.

    Raises:
        AnalysisError: a path does not exist, has an unknown suffix, or a folder holds none.
    """
    out: list[Path] = []
    exports: set[tuple[Path, str]] = set()

    def add(f: Path) -> None:
        key = _export_key(f) if f.suffix.lower() in SUFFIXES_CSV else None
        if key is not None:
            if key in exports:
                return
            exports.add(key)
        out.append(f)

    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found = sorted(
                f for f in p.iterdir() if f.is_file() and f.suffix.lower() in SUFFIXES_ANY
            )
            if not found:
                raise AnalysisError(
                    f"{p}: folder holds no .mcap or .csv file nor CAN log "
                    f"({', '.join(SUFFIXES_FRAMES)})"
                )
            for f in found:
                add(f)
        elif p.is_file():
            if p.suffix.lower() not in SUFFIXES_ANY:
                raise AnalysisError(f"{p}: unknown file type ({_SUFFIXES_TEXT})")
            add(p)
        else:
            raise AnalysisError(f"{p}: no such file or folder")
    return out


def read_any(path: str | Path, config: GatewayConfig | None = None) -> Recording:
    """Read one input by its suffix (and a ``.csv`` by its header).

    - ``.mcap``: :func:`read_mcap`; a file without the gateway's topics (e.g. written by
      python-can's ``can.Logger("x.mcap")``) has its ``/can/frames`` decoded instead;
    - ``.csv``: :func:`read_csv` (the analysis's columns, a ``log export --csv`` set, or
      python-can's CSV frame log);
    - ``.blf``, ``.asc``, ``.trc``, ``.log`` (candump ``-L``), ``.mf4``: CAN frame logs.

    Frames are decoded with ``config``'s DBC, node ids and encoder resolution (a frame log
    carries none): see :mod:`gateway.analysis.foreign`.

    Raises:
        AnalysisError: unknown suffix, unreadable file, or a frame log and no ``config``
            (the message names ``--config``).
    """
    from gateway.analysis import foreign

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in SUFFIXES_CSV:
        return read_csv(p, config)
    if suffix in SUFFIXES_MCAP:
        try:
            return read_mcap(p)
        except AnalysisError as e:
            try:
                return foreign.read_mcap_frames(p, config, reason=str(e))
            except AnalysisError as e2:
                if str(e2) == str(e):
                    raise
                raise AnalysisError(f"{e}; its CAN frames cannot be used either: {e2}") from e2
    if suffix in SUFFIXES_FRAMES:
        return foreign.read_frame_log(p, config)
    raise AnalysisError(f"{p}: unknown file type ({_SUFFIXES_TEXT})")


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
    "recorded_config",
    "uniform",
]
