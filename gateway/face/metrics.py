"""The face's Prometheus metrics: built at each scrape from what the face knows.

* ``reclaimer_<device>_<key>`` gauges for every value of :func:`gateway.face.model.build_specs`
  (booleans 0/1, enumerations as their integer plus a ``reclaimer_gateway_state_info``
  style ``..._info{name=...}`` series); counters as ``..._total`` (unwrapped from the bus's
  modular counters, so they only grow - Prometheus' ``rate()`` copes with the face restarting).
* ``reclaimer_gateway_loop_lateness_seconds``: a histogram of the loop's wake-up lateness since
  the gateway started (buckets from GATEWAY_DIAG page 1).
* ``reclaimer_face_source_age_seconds{source}``, ``reclaimer_face_source_up{source}``: how old
  each source's last frame is, and whether it is fresher than ``face.stale_after_s``.
  A value whose source is stale is **absent** from the scrape, not frozen at its last value.
* ``reclaimer_face_frames_total``, ``..._invalid_frames_total``, ``..._unknown_frames_total``.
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

from gateway.face.model import _READING_TYPES, FaceState, Kind, Quality, VarSpec

PREFIX = "reclaimer"


class FaceCollector(Collector):
    """A prometheus_client collector over a :class:`FaceState` (thread-safe: it takes one
    consistent view per scrape)."""

    def __init__(self, state: FaceState, specs: Sequence[VarSpec]) -> None:
        self.state = state
        self.specs = list(specs)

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
            "time since the face last received a valid frame from this source, s",
            labels=["source"],
        )
        up = GaugeMetricFamily(
            f"{PREFIX}_face_source_up",
            "1 if this source's last frame is fresher than face.stale_after_s",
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
            name = f"{PREFIX}_{spec.device}_{spec.key}"
            if spec.counter:
                c = CounterMetricFamily(name, spec.description)
                total = view.totals.get(spec.key)
                if total is not None:
                    c.add_metric([], float(total))
                yield c
                continue
            g = GaugeMetricFamily(name, _help(spec))
            if fresh.get(spec.source) and slot is not None and slot.reading is not None:
                raw = spec.get(slot.reading)
                value = float(int(raw)) if isinstance(raw, IntEnum) else float(raw)
                if math.isfinite(value):
                    g.add_metric([], value)
                if spec.kind is Kind.ENUM and isinstance(raw, IntEnum):
                    info = GaugeMetricFamily(
                        f"{name}_info", f"{spec.description} (by name)", labels=["name"]
                    )
                    info.add_metric([raw.name], 1.0)
                    yield info
            yield g

        if view.histogram is not None and view.histogram_count is not None:
            buckets = [(_le(bound_ms), float(n)) for bound_ms, n in view.histogram]
            buckets.append(("+Inf", float(view.histogram_count)))
            h = HistogramMetricFamily(
                f"{PREFIX}_gateway_loop_lateness_seconds",
                "loop wake-up lateness since the gateway started, s (from GATEWAY_DIAG; "
                "no sum is carried on the bus)",
            )
            h.add_metric([], buckets, sum_value=None)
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


def _le(bound_ms: float) -> str:
    return repr(bound_ms / 1000.0)


def _help(spec: VarSpec) -> str:
    text = spec.description
    if spec.kind is Kind.BOOL:
        text += " (1 = true)"
    elif spec.kind is Kind.ENUM and spec.enum is not None:
        text += " (" + ", ".join(f"{int(m)} {m.name}" for m in spec.enum) + ")"
    return text
