"""The face's Prometheus metrics: built at each scrape from what the face knows.

* ``reclaimer_<device>_<key>_<unit>`` gauges for every value of
  :func:`gateway.face.model.build_specs` (:attr:`~gateway.face.model.VarSpec.metric_name`):
  in base units where the Prometheus naming guide has one (``_seconds``, ``_amperes``,
  ``_meters_per_second``: mA and ms are converted), else in the plant's unit, named
  (``_tonnes_per_hour``, ``_kilograms_per_meter``, ``_degrees``, ``_degrees_per_second``);
  booleans 0/1, enumerations as their integer plus a ``reclaimer_gateway_state_info``
  style ``..._info{name=...}`` series; counters as ``..._total`` (unwrapped from the bus's
  modular counters, so they only grow - Prometheus' ``rate()`` copes with the face restarting).
  Every HELP text states the unit of the number.
* ``reclaimer_gateway_loop_lateness_seconds``: a histogram of the loop's wake-up lateness since
  the gateway started (buckets and ``_count`` from GATEWAY_DIAG page 1, ``_sum`` from page 3).
* ``reclaimer_face_source_age_seconds{source}``, ``reclaimer_face_source_up{source}``: how old
  each source's last frame is, and whether it is fresher than ``face.stale_after_s``.
  A value whose source is stale is **absent** from the scrape, not frozen at its last value.
* ``reclaimer_face_frames_total``, ``..._invalid_frames_total``, ``..._unknown_frames_total``.
* the bus as the face's own socket sees it (no id filter, error frames on):
  ``reclaimer_bus_error_frames_total{class}`` (:mod:`gateway.can_errors`),
  ``reclaimer_bus_controller_state`` (0 active .. 3 bus-off), ``reclaimer_bus_tec`` /
  ``reclaimer_bus_rec``, ``reclaimer_bus_bits_total{id}`` and
  ``reclaimer_bus_worst_case_bits_total{id}`` (``rate()`` gives bit/s per id,
  :mod:`gateway.busload`), ``reclaimer_bus_frames_total{id}``, and
  ``reclaimer_bus_load_ratio{stuffing}`` since the previous scrape.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from enum import IntEnum

from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)
from prometheus_client.registry import Collector

from gateway.busload import EXTENDED_KEY, LoadTotals, rates
from gateway.can_errors import COUNTED_CLASSES, COUNTED_CTRL
from gateway.face.model import (
    _READING_TYPES,
    METRIC_PREFIX,
    FaceState,
    Kind,
    Quality,
    VarSpec,
    View,
)

PREFIX = METRIC_PREFIX


class FaceCollector(Collector):
    """A prometheus_client collector over a :class:`FaceState` (thread-safe: it takes one
    consistent view per scrape)."""

    def __init__(self, state: FaceState, specs: Sequence[VarSpec]) -> None:
        self.state = state
        self.specs = list(specs)
        self.bitrate_bit_s = state.cfg.bus.bitrate_bit_s
        self._load_before: LoadTotals | None = None

    def describe(self) -> Iterator[Metric]:
        """Nothing up front: the registry then calls :meth:`collect` to learn the names."""
        return iter(())

    def collect(self) -> Iterator[Metric]:
        """The metrics of this instant."""
        state = self.state
        view = state.view()
        fresh: dict[str, bool] = {}
        age = GaugeMetricFamily(
            f"{PREFIX}_face_source_age_seconds",
            "time since the face last received a valid frame from this source, in seconds",
            labels=["source"],
        )
        up = GaugeMetricFamily(
            f"{PREFIX}_face_source_up",
            "1 if this source's last frame is fresher than face.stale_after_s, else 0",
            labels=["source"],
        )
        for source in _READING_TYPES:
            slot = view.slots.get(source)
            q = state.quality(source, slot, view.now_s)
            fresh[source] = q is Quality.GOOD
            up.add_metric([source], 1.0 if q is Quality.GOOD else 0.0)
            if slot is not None and slot.reading is not None:
                age.add_metric([source], max(view.now_s - slot.rx_monotonic_s, 0.0))
        yield age
        yield up

        for spec in self.specs:
            slot = view.slots.get(spec.source)
            name = spec.metric_name
            if spec.counter:
                c = CounterMetricFamily(name, spec.metric_help)
                total = view.totals.get(spec.key)
                if total is not None:
                    c.add_metric([], float(total))
                yield c
                continue
            g = GaugeMetricFamily(name, spec.metric_help)
            if fresh.get(spec.source) and slot is not None and slot.reading is not None:
                raw = spec.get(slot.reading)
                value = spec.metric_value(raw)
                if math.isfinite(value):
                    g.add_metric([], value)
                if spec.kind is Kind.ENUM and isinstance(raw, IntEnum):
                    info = GaugeMetricFamily(
                        f"{name}_info", f"{spec.text} (by name)", labels=["name"]
                    )
                    info.add_metric([raw.name], 1.0)
                    yield info
            yield g

        if view.histogram is not None and view.histogram_count is not None:
            buckets = [(_le(bound_ms), float(n)) for bound_ms, n in view.histogram]
            buckets.append(("+Inf", float(view.histogram_count)))
            name = f"{PREFIX}_gateway_loop_lateness_seconds"
            h = HistogramMetricFamily(
                name,
                "loop wake-up lateness since the gateway started, in seconds (GATEWAY_DIAG: "
                "buckets and _count from page 1, _sum from page 3)",
            )
            if view.histogram_sum_us is not None:
                h.add_metric([], buckets, sum_value=view.histogram_sum_us / 1e6)
            else:
                # A gateway without page 3 (or none heard yet): no sum to give. prometheus_client
                # writes _count only with a _sum; the count is on the bus (the +Inf bucket).
                h.add_metric([], buckets, sum_value=None)
                h.add_sample(f"{name}_count", {}, float(view.histogram_count))
            yield h

        frames = CounterMetricFamily(
            f"{PREFIX}_face_frames", "frames the face has received from the bus"
        )
        frames.add_metric([], float(view.frames))
        yield frames
        invalid = CounterMetricFamily(
            f"{PREFIX}_face_invalid_frames", "frames with a known id that did not decode"
        )
        invalid.add_metric([], float(view.invalid))
        yield invalid
        unknown = CounterMetricFamily(f"{PREFIX}_face_unknown_frames", "frames with unknown ids")
        unknown.add_metric([], float(view.unknown))
        yield unknown
        yield from self._bus(view)

    def _bus(self, view: View) -> Iterator[Metric]:
        """The CAN controller's error frames and the bus load, as the face's socket sees them."""
        ce = view.can_errors
        errors = CounterMetricFamily(
            f"{PREFIX}_bus_error_frames",
            "CAN error frames by class (linux/can/error.h), as the face's socket received them",
            labels=["class"],
        )
        for name, _ in (*COUNTED_CLASSES, *COUNTED_CTRL):
            errors.add_metric([name], float(getattr(ce, name)))
        yield errors
        state = GaugeMetricFamily(
            f"{PREFIX}_bus_controller_state",
            "CAN controller state by its error frames (0 error-active, 1 warning, "
            "2 error-passive, 3 bus-off)",
        )
        state.add_metric([], float(int(ce.state)))
        yield state
        info = GaugeMetricFamily(
            f"{PREFIX}_bus_controller_state_info", "CAN controller state (by name)", labels=["name"]
        )
        info.add_metric([ce.state.name], 1.0)
        yield info
        for key, value, text in (
            (
                "tec",
                ce.tec,
                "transmit error counter (count), by the latest error frame carrying it",
            ),
            ("rec", ce.rec, "receive error counter (count), by the latest error frame carrying it"),
        ):
            g = GaugeMetricFamily(f"{PREFIX}_bus_{key}", text)
            if value is not None:
                g.add_metric([], float(value))
            yield g
        load = view.load
        bits = CounterMetricFamily(
            f"{PREFIX}_bus_bits",
            "bits on the wire per CAN id, with each frame's own stuff bits (rate() = bit/s)",
            labels=["id"],
        )
        worst = CounterMetricFamily(
            f"{PREFIX}_bus_worst_case_bits",
            "bits on the wire per CAN id with worst-case stuffing (rate() = bit/s)",
            labels=["id"],
        )
        frames = CounterMetricFamily(
            f"{PREFIX}_bus_frames", "frames on the wire per CAN id", labels=["id"]
        )
        for can_key, n, b, w in load.by_id:
            label = f"0x{can_key & 0x1FFFFFFF:03x}" + ("x" if can_key & EXTENDED_KEY else "")
            bits.add_metric([label], float(b))
            worst.add_metric([label], float(w))
            frames.add_metric([label], float(n))
        yield bits
        yield worst
        yield frames
        ratio = GaugeMetricFamily(
            f"{PREFIX}_bus_load_ratio",
            "bus load since the previous scrape: stuffed bits/s over bus.bitrate_bit_s, as a ratio "
            "(0..1)",
            labels=["stuffing"],
        )
        previous, self._load_before = self._load_before, load
        if previous is not None and load.time_s > previous.time_s:
            r = rates(previous, load, float(self.bitrate_bit_s))
            ratio.add_metric(["frame"], r.load)
            ratio.add_metric(["worst_case"], r.worst_load)
        yield ratio


def _le(bound_ms: float) -> str:
    return repr(bound_ms / 1000.0)
