"""Per-machine trends of the estimates, their bands, and the flags.

For each machine and each trended estimate (:data:`TRENDED`), over the machine's usable rows
(status ``ok``, value finite) in time order:

- **band**: centred on the median of the first ``baseline_n`` values (the machine as
  commissioned or as last accepted); half-width = the largest of ``k_band`` x the series'
  day-to-day noise, ``k_band`` x the median standard error the analysis reported (where it
  reports one), and the estimate's *floor*: the smallest change that matters for the
  controller, from the machine's config where it says so (the delay error the robust design
  allows, ``controller.design_delay_mismatch_s``) and otherwise a fraction of the centre
  (:class:`Estimate`). The noise is estimated from successive differences with their median
  removed (1.4826 x MAD / sqrt 2), so a steady drift does not widen the band that should
  catch it, and a band is never narrower than what matters.
- **flag**: the estimate has *left its band* when ``persist`` consecutive values (the last
  ones, or anywhere after the baseline) lie outside it on the same side; the flag names the
  estimate, the day it left, the direction, the last value and the band, and the slope per
  day of a straight-line fit over all values (a trend, not an outlier).
- **robust margin**: a recording whose Eq 18 re-check is not satisfied (``max |T_o Delta|``
  over the grid >= 1) flags ``eq18`` for its machine and day.

Times in ns since the UNIX epoch; slopes per day.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

__all__ = ["TRENDED", "Band", "Estimate", "Flag", "MachineTrends", "compute_trends"]

_DAY_NS: Final = 86_400 * 1_000_000_000


@dataclass(frozen=True)
class Estimate:
    """A trended column: ``column`` (units in its name), its standard-error column (or
    ""), a label, ``rel_floor`` (band floor as a fraction of the centre) and ``group``
    (which part of the plant it speaks for: belt, pile, boom, robustness)."""

    column: str
    std_column: str
    label: str
    rel_floor: float
    group: str


TRENDED: Final = (
    Estimate("delay_s", "delay_std_s", "belt delay (s)", 0.05, "belt"),
    Estimate("lag_s", "", "measurement lag (s)", 0.25, "belt"),
    Estimate("gain_ratio", "", "output gain / Eq 10", 0.10, "pile"),
    Estimate("boom_dc_gain_deg_s_per_ma", "", "boom gain (deg/s per mA)", 0.05, "boom"),
    Estimate("b0", "b0_std", "boom ARX b0", 0.10, "boom"),
    Estimate("eq18_worst_t_delta", "", "Eq 18 max |T Delta|", 0.25, "robustness"),
)


@dataclass(frozen=True)
class Band:
    """centre +- half (the estimate's units) from ``n`` baseline values."""

    centre: float
    half: float
    n: int

    @property
    def lo(self) -> float:
        """Lower edge."""
        return self.centre - self.half

    @property
    def hi(self) -> float:
        """Upper edge."""
        return self.centre + self.half


@dataclass(frozen=True)
class Flag:
    """A machine's estimate that left its band (or ``eq18``: a robust margin violated)."""

    machine: str
    estimate: str
    label: str
    day: str
    direction: str  # "above" | "below" | "violated"
    value: float
    band_lo: float
    band_hi: float
    slope_per_day: float
    message: str


@dataclass
class MachineTrends:
    """One machine's series: per estimate (t_ns, values, std errors), bands and flags."""

    machine: str
    t_ns: dict[str, np.ndarray[Any, Any]]
    values: dict[str, np.ndarray[Any, Any]]
    stds: dict[str, np.ndarray[Any, Any]]
    days: dict[str, list[str]]
    bands: dict[str, Band]
    flags: list[Flag]


def _noise(values: np.ndarray[Any, Any]) -> float:
    """Day-to-day noise (1 sigma) of a series, insensitive to a linear trend and outliers."""
    d = np.diff(values)
    if d.size < 2:
        return 0.0
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))


def _band(values: np.ndarray[Any, Any], stds: np.ndarray[Any, Any], est: Estimate,
          baseline_n: int, abs_floor: float, k_band: float) -> Band:  # fmt: skip
    centre = float(np.median(values[:baseline_n]))
    base_se = stds[:baseline_n]
    se = float(np.median(base_se)) if base_se.size and np.all(np.isfinite(base_se)) else 0.0
    half = max(k_band * _noise(values), k_band * se, est.rel_floor * abs(centre), abs_floor)
    return Band(centre, half, baseline_n)


def compute_trends(
    rows: list[dict[str, Any]],
    *,
    baseline_n: int = 3,
    persist: int = 2,
    k_band: float = 4.0,
    delay_floor_s: dict[str, float] | None = None,
) -> list[MachineTrends]:
    """Trends, bands and flags per machine (see the module doc). ``rows``: the fleet table
    as dicts; ``delay_floor_s``: machine -> the delay error its design allows (s)."""
    if baseline_n < 2 or persist < 1:
        raise ValueError("baseline_n must be >= 2 and persist >= 1")
    out: list[MachineTrends] = []
    machines = sorted({r["machine"] for r in rows if r.get("machine")})
    for m in machines:
        mine = sorted(
            (r for r in rows if r.get("machine") == m and r.get("status") == "ok"),
            key=lambda r: (r["start_ns"], r["path"]),
        )
        mt = MachineTrends(m, {}, {}, {}, {}, {}, [])
        for est in TRENDED:
            sel = [r for r in mine if _finite(r.get(est.column))]
            t = np.asarray([r["start_ns"] for r in sel], dtype=np.int64)
            v = np.asarray([r[est.column] for r in sel], dtype=float)
            s = np.asarray(
                [r.get(est.std_column, math.nan) if est.std_column else math.nan for r in sel],
                dtype=float,
            )
            mt.t_ns[est.column], mt.values[est.column], mt.stds[est.column] = t, v, s
            mt.days[est.column] = [r["day"] for r in sel]
            if v.size < baseline_n + persist:
                continue
            floor = (delay_floor_s or {}).get(m, 0.0) if est.column == "delay_s" else 0.0
            band = _band(v, s, est, baseline_n, floor, k_band)
            mt.bands[est.column] = band
            side = np.where(v > band.hi, 1, np.where(v < band.lo, -1, 0))
            run = 0
            first_out = None
            for i in range(baseline_n, v.size):
                if side[i] != 0 and (run == 0 or side[i] == side[i - 1]):
                    run += 1
                else:
                    run = 1 if side[i] != 0 else 0
                if run == 1:
                    first_out = i
                if run >= persist:
                    break
            if run >= persist and first_out is not None:
                days = (t - t[0]) / _DAY_NS
                slope = float(np.polyfit(days, v, 1)[0]) if np.ptp(days) > 0 else math.nan
                direction = "above" if side[first_out] > 0 else "below"
                mt.flags.append(
                    Flag(
                        m, est.column, est.label, mt.days[est.column][first_out], direction,
                        float(v[-1]), band.lo, band.hi, slope,
                        f"{est.label} left its band {direction} on "
                        f"{mt.days[est.column][first_out]}: now {v[-1]:.4g} against "
                        f"[{band.lo:.4g}, {band.hi:.4g}], trend {slope:+.3g}/day",
                    )
                )  # fmt: skip
        for r in mine:
            if _finite(r.get("eq18_worst_t_delta")) and not r.get("eq18_satisfied", True):
                mt.flags.append(
                    Flag(
                        m, "eq18", "robust criterion (Eq 18)", r["day"], "violated",
                        float(r["eq18_worst_t_delta"]), 0.0, 1.0, math.nan,
                        f"Eq 18 violated on {r['day']}: max |T Delta| = "
                        f"{r['eq18_worst_t_delta']:.3g} >= 1 ({r['path']})",
                    )
                )  # fmt: skip
        out.append(mt)
    return out


def _finite(v: Any) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False
