"""The gateway's diagnostic frame (GATEWAY_DIAG, TPDO3): loop timing and health, once a second.

One DBC message multiplexed by ``Page``:

* page 0, :class:`DiagTiming`: lateness p50/p99 (ms) and overruns/ticks over the last window;
* page 1, :class:`DiagHistogram`: cumulative lateness histogram (ticks per bucket, modulo 4096),
  bucket upper bounds :data:`LATENESS_BUCKETS_MS`;
* page 2, :class:`DiagCounters`: receive and recorder drops, trips and alarm events (modular
  counters since start) and the degraded flags;
* page 3, :class:`DiagLatenessSum`: the sum of every tick's lateness since start (us, modulo
  2^32): the histogram's sum, so a reader can serve a complete histogram (mean = sum / count).

Modular counters wrap (see the DBC comments); a reader unwraps them. Windowed values saturate.
Like every codec: pure, no I/O, no clocks; decoding never raises.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import can
import cantools.database

from drivers.common import FrameCodec, Invalid
from drivers.errors import DriverError

MESSAGE = "GATEWAY_DIAG"

LATENESS_BUCKETS_MS: tuple[float, ...] = (0.1, 0.5, 1.0, 5.0)
"""Upper bounds of the lateness histogram's finite buckets, in ms (page 1)."""

HISTOGRAM_MODULUS = 1 << 12
"""Page-1 counters count modulo this."""

LATENESS_SUM_MODULUS = 1 << 32
"""Page 3's lateness sum counts modulo this (in us)."""

RX_DROPS_MODULUS = 1 << 16
RECORDER_DROPS_MODULUS = 1 << 16
TRIPS_MODULUS = 1 << 8
ALARMS_MODULUS = 1 << 8

_P_MAX_MS = 655.35
_OVERRUNS_MAX = 255
_TICKS_MAX = 4095
_BUCKET_SIGNALS = ("LatenessLe0p1ms", "LatenessLe0p5ms", "LatenessLe1ms", "LatenessLe5ms")


class DiagPage(IntEnum):
    """The multiplexer values of GATEWAY_DIAG."""

    TIMING = 0
    HISTOGRAM = 1
    COUNTERS = 2
    LATENESS_SUM = 3


@dataclass(frozen=True, slots=True)
class DiagTiming:
    """Page 0: loop timing over the last window (about 1 s).

    Attributes:
        timestamp_s: frame timestamp, in s.
        lateness_p50_ms, lateness_p99_ms: wake-up lateness percentiles, in ms (saturate at
            655.35 ms).
        window_overruns: overrunning ticks in the window (saturates at 255).
        window_ticks: ticks in the window (saturates at 4095).
    """

    timestamp_s: float
    lateness_p50_ms: float
    lateness_p99_ms: float
    window_overruns: int
    window_ticks: int


@dataclass(frozen=True, slots=True)
class DiagHistogram:
    """Page 1: cumulative lateness histogram since the gateway started, modulo 4096.

    Attributes:
        timestamp_s: frame timestamp, in s.
        buckets: ticks with lateness <= each bound of :data:`LATENESS_BUCKETS_MS` (cumulative,
            "le" buckets as Prometheus uses them), modulo :data:`HISTOGRAM_MODULUS`.
        count: all ticks (the +Inf bucket), modulo :data:`HISTOGRAM_MODULUS`.
    """

    timestamp_s: float
    buckets: tuple[int, ...]
    count: int


@dataclass(frozen=True, slots=True)
class DiagCounters:
    """Page 2: health counters since start (modular) and flags.

    Attributes:
        timestamp_s: frame timestamp, in s.
        rx_drops: frames the kernel dropped on receive, modulo 65536.
        recorder_drops: records the recorder dropped, modulo 65536.
        trips: trips, modulo 256.
        alarm_events: alarm events, modulo 256.
        recorder_degraded: the recorder cannot write.
        receive_failed: the receive path has failed.
    """

    timestamp_s: float
    rx_drops: int
    recorder_drops: int
    trips: int
    alarm_events: int
    recorder_degraded: bool
    receive_failed: bool


@dataclass(frozen=True, slots=True)
class DiagLatenessSum:
    """Page 3: the lateness histogram's sum since the gateway started, modulo 2^32.

    Attributes:
        timestamp_s: frame timestamp, in s.
        sum_us: every tick's wake-up lateness added up (a tick woken early counts 0), in us,
            modulo :data:`LATENESS_SUM_MODULUS`.
    """

    timestamp_s: float
    sum_us: int


Diag = DiagTiming | DiagHistogram | DiagCounters | DiagLatenessSum


class GatewayDiagCodec:
    """Pure codec of GATEWAY_DIAG (all four pages)."""

    def __init__(self, db: cantools.database.can.Database, node_id: int) -> None:
        self._frame = FrameCodec(db, MESSAGE, node_id)
        self._frame.require_signals(
            "Page",
            "LatenessP50",
            "LatenessP99",
            "WindowOverruns",
            "WindowTicks",
            *_BUCKET_SIGNALS,
            "LatenessCount",
            "RxDrops",
            "RecorderDrops",
            "Trips",
            "AlarmEvents",
            "RecorderDegraded",
            "ReceiveFailed",
            "LatenessSum",
        )
        self.frame_id = self._frame.frame_id
        self._message = self._frame.message
        self._name = self._frame.name

    def decode(self, msg: can.Message) -> Diag | Invalid:
        """Decode any page; never raises."""
        ts = float(msg.timestamp)
        fid = msg.arbitration_id
        if fid != self.frame_id or msg.is_extended_id:
            return Invalid(ts, fid, f"{self._name}: id 0x{fid:X}, expected 0x{self.frame_id:X}")
        if msg.is_error_frame or msg.is_remote_frame:
            return Invalid(ts, fid, f"{self._name}: error or remote frame")
        if len(msg.data) != self._frame.length or msg.dlc != self._frame.length:
            return Invalid(ts, fid, f"{self._name}: DLC {msg.dlc}, expected {self._frame.length}")
        page = msg.data[0] & 0x0F
        if page not in DiagPage._value2member_map_:
            return Invalid(ts, fid, f"{self._name}: unknown page {page}")
        try:
            raw = self._message.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except Exception as e:  # cantools raises several types; a codec never raises
            return Invalid(ts, fid, f"{self._name}: undecodable ({e})")
        if not isinstance(raw, dict):
            return Invalid(ts, fid, f"{self._name}: not a plain message")
        try:
            v = {k: float(x) for k, x in raw.items()}  # type: ignore[arg-type]
            if page == DiagPage.TIMING:
                return DiagTiming(
                    ts,
                    float(v["LatenessP50"]),
                    float(v["LatenessP99"]),
                    int(v["WindowOverruns"]),
                    int(v["WindowTicks"]),
                )
            if page == DiagPage.HISTOGRAM:
                return DiagHistogram(
                    ts,
                    tuple(int(v[s]) for s in _BUCKET_SIGNALS),
                    int(v["LatenessCount"]),
                )
            if page == DiagPage.LATENESS_SUM:
                return DiagLatenessSum(ts, int(v["LatenessSum"]))
            return DiagCounters(
                ts,
                int(v["RxDrops"]),
                int(v["RecorderDrops"]),
                int(v["Trips"]),
                int(v["AlarmEvents"]),
                bool(v["RecorderDegraded"]),
                bool(v["ReceiveFailed"]),
            )
        except (KeyError, TypeError, ValueError) as e:
            return Invalid(ts, fid, f"{self._name}: page {page} lacks a signal ({e})")

    def encode(self, diag: Diag) -> can.Message:
        """Encode a page. Modular counters are wrapped and windowed values saturated here,
        as the DBC comments define; a negative or non-finite value raises DriverError."""
        values: dict[str, float | int | bool]
        if isinstance(diag, DiagTiming):
            values = {
                "Page": int(DiagPage.TIMING),
                "LatenessP50": min(max(diag.lateness_p50_ms, 0.0), _P_MAX_MS),
                "LatenessP99": min(max(diag.lateness_p99_ms, 0.0), _P_MAX_MS),
                "WindowOverruns": min(diag.window_overruns, _OVERRUNS_MAX),
                "WindowTicks": min(diag.window_ticks, _TICKS_MAX),
            }
        elif isinstance(diag, DiagHistogram):
            if len(diag.buckets) != len(_BUCKET_SIGNALS):
                raise DriverError(
                    f"{self._name}: {len(diag.buckets)} buckets, expected {len(_BUCKET_SIGNALS)}"
                )
            values = {"Page": int(DiagPage.HISTOGRAM)}
            for name, n in zip(_BUCKET_SIGNALS, diag.buckets, strict=True):
                values[name] = n % HISTOGRAM_MODULUS
            values["LatenessCount"] = diag.count % HISTOGRAM_MODULUS
        elif isinstance(diag, DiagLatenessSum):
            if diag.sum_us < 0:
                raise DriverError(f"{self._name}: negative lateness sum {diag.sum_us}")
            values = {
                "Page": int(DiagPage.LATENESS_SUM),
                "LatenessSum": diag.sum_us % LATENESS_SUM_MODULUS,
            }
        else:
            values = {
                "Page": int(DiagPage.COUNTERS),
                "RxDrops": diag.rx_drops % RX_DROPS_MODULUS,
                "RecorderDrops": diag.recorder_drops % RECORDER_DROPS_MODULUS,
                "Trips": diag.trips % TRIPS_MODULUS,
                "AlarmEvents": diag.alarm_events % ALARMS_MODULUS,
                "RecorderDegraded": diag.recorder_degraded,
                "ReceiveFailed": diag.receive_failed,
            }
        try:
            data = self._message.encode(
                {k: (int(x) if isinstance(x, bool) else x) for k, x in values.items()},
                scaling=True,
                strict=True,
            )
        except Exception as e:
            raise DriverError(f"{self._name}: cannot encode {values!r}: {e}") from e
        return can.Message(
            timestamp=diag.timestamp_s,
            arbitration_id=self.frame_id,
            is_extended_id=False,
            dlc=self._frame.length,
            data=data,
        )
