"""A fleet task: one file in, one compact row out (never raises).

:func:`process_file` is what each Dask task runs. It reads the file's identity and quality
(:func:`~gateway.analysis.fleet.summary.summarize_recording`), then the per-recording
re-identification of ``analyze`` (:func:`gateway.analysis.pipeline.analyze_file`, issue 11),
and flattens the estimates into the columns of :data:`ROW_SCHEMA`. Only this row travels
back to the scheduler: no frames, no series. Units are in the column names (s, ns, rad/s,
deg/s per mA, t/h); a float the analysis could not compute is NaN, never a guess.

``status``: ``ok`` | ``not_identifiable`` (the analysis says why in ``reason``) | ``error``
(the analysis failed on this data) | ``failed`` (not a recording / unreadable: no estimates,
and ``machine``/``day`` may be empty).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import pyarrow as pa

from gateway.errors import GatewayError

if TYPE_CHECKING:
    from gateway.analysis.pipeline import AnalysisOptions
    from gateway.config import GatewayConfig

__all__ = ["ROW_SCHEMA", "FleetOptions", "process_file"]

_F: Final = pa.float64()
_I: Final = pa.int64()
_S: Final = pa.string()
_B: Final = pa.bool_()

#: Every column of the fleet table, in order (units in the names).
ROW_SCHEMA: Final = pa.schema(
    [
        ("path", _S), ("size_bytes", _I), ("mtime_ns", _I), ("format", _S),
        ("machine", _S), ("day", _S), ("config_hash", _S), ("design_delay_mismatch_s", _F),
        ("start_ns", _I), ("end_ns", _I), ("span_s", _F),
        ("frames", _I), ("messages", _I), ("gaps", _I), ("largest_gap_s", _F),
        ("drops", _I), ("sequence_missing", _I), ("finished", _B), ("recovered", _B),
        ("problem", _S), ("status", _S), ("reason", _S), ("warnings", _S),
        ("delay_s", _F), ("delay_std_s", _F), ("delay_lo_s", _F), ("delay_hi_s", _F),
        ("nominal_delay_s", _F), ("lag_s", _F), ("nominal_lag_s", _F),
        ("gain_ratio", _F), ("rho_h_L_t_m", _F),
        ("arx_method", _S), ("arx_rate_hz", _F),
        ("a1", _F), ("a1_std", _F), ("a0", _F), ("a0_std", _F), ("b0", _F), ("b0_std", _F),
        ("boom_dc_gain_deg_s_per_ma", _F), ("boom_wn_rad_s", _F), ("boom_zeta", _F),
        ("boom_pole1_re", _F), ("boom_pole1_im", _F),
        ("boom_pole2_re", _F), ("boom_pole2_im", _F),
        ("simulation_fit_percent", _F),
        ("emb_M", _F), ("emb_zeta", _F), ("emb_sigma_v", _F), ("delta_max", _F),
        ("eq18_worst_t_delta", _F), ("eq18_margin_min", _F), ("eq18_satisfied", _B),
    ]
)  # fmt: skip

_NAN: Final = math.nan


@dataclass(frozen=True)
class FleetOptions:
    """What each task does: the analysis knobs (``analysis``, default: issue 11's with
    re-tuning off: the fleet re-checks the controller in use, it does not re-tune), the
    config for files that carry none (CSV), the gap threshold (s) and ``identify`` (False:
    identity and quality only, no re-identification)."""

    analysis: AnalysisOptions | None = None
    config: GatewayConfig | None = None
    gap_s: float = 1.0
    identify: bool = True


def _empty(path: str, size: int, mtime_ns: int) -> dict[str, Any]:
    row: dict[str, Any] = {}
    for f in ROW_SCHEMA:
        if pa.types.is_floating(f.type):
            row[f.name] = _NAN
        elif pa.types.is_integer(f.type):
            row[f.name] = 0
        elif pa.types.is_boolean(f.type):
            row[f.name] = False
        else:
            row[f.name] = ""
    row.update(path=path, size_bytes=size, mtime_ns=mtime_ns)
    return row


def _num(d: Any, *keys: str) -> float:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return _NAN
        d = d[k]
    try:
        v = float(d)
    except (TypeError, ValueError):
        return _NAN
    return v


def _fill_estimates(row: dict[str, Any], res: dict[str, Any]) -> None:
    """Flatten :func:`analyze_file`'s result into ``row`` (missing stages stay NaN)."""
    d = res.get("delay", {})
    row["delay_s"] = _num(d, "delay_s")
    row["delay_std_s"] = _num(d, "delay_std_s")
    iv = d.get("delay_interval_s") if isinstance(d, dict) else None
    if isinstance(iv, list) and len(iv) == 2:
        row["delay_lo_s"], row["delay_hi_s"] = float(iv[0]), float(iv[1])
    row["nominal_delay_s"] = _num(d, "nominal_delay_s")
    row["lag_s"] = _num(d, "lag_s")
    row["nominal_lag_s"] = _num(d, "nominal_lag_s")
    g = res.get("gain", {})
    row["gain_ratio"] = _num(g, "ratio_measured_to_nominal")
    row["rho_h_L_t_m"] = _num(g, "rho_h_L_t_m")
    a = res.get("arx", {})
    if isinstance(a, dict):
        row["arx_method"] = str(a.get("chosen", a.get("method", "")))
    row["arx_rate_hz"] = _num(a, "sample_rate_hz")
    for k in ("a1", "a1_std", "a0", "a0_std", "b0", "b0_std"):
        row[k] = _num(a, k)
    row["boom_dc_gain_deg_s_per_ma"] = _num(a, "dc_gain_deg_s_per_ma")
    row["simulation_fit_percent"] = _num(a, "simulation_fit_percent")
    den = a.get("continuous", {}).get("den_s") if isinstance(a, dict) else None
    if isinstance(den, list) and len(den) >= 2 and all(math.isfinite(float(x)) for x in den):
        poles = sorted(np.roots(np.asarray(den, dtype=float)), key=lambda p: (abs(p), p.imag))
        for i, p in enumerate(poles[:2], start=1):
            row[f"boom_pole{i}_re"] = float(p.real)
            row[f"boom_pole{i}_im"] = float(abs(p.imag)) if i == 1 else -float(abs(p.imag))
        if len(poles) == 2:
            wn = math.sqrt(abs(poles[0] * poles[1]))
            row["boom_wn_rad_s"] = wn
            row["boom_zeta"] = float(-(poles[0] + poles[1]).real / (2.0 * wn)) if wn else _NAN
    e = res.get("embedding", {})
    row["emb_M"] = _num(e, "M")
    row["emb_zeta"] = _num(e, "zeta")
    row["emb_sigma_v"] = _num(e, "sigma_v")
    db = res.get("delta_bound", {})
    dc = db.get("delta_config") if isinstance(db, dict) else None
    if isinstance(dc, list) and dc:
        row["delta_max"] = float(np.nanmax(np.asarray(dc, dtype=float)))
    eq = res.get("recheck", {}).get("old", {}).get("eq18", {})
    if isinstance(eq, dict) and eq:
        row["eq18_worst_t_delta"] = _num(eq, "worst_t_delta")
        m = eq.get("margin")
        if isinstance(m, list) and m:
            row["eq18_margin_min"] = float(np.nanmin(np.asarray(m, dtype=float)))
        row["eq18_satisfied"] = bool(eq.get("satisfied", False))


def process_file(path: str, size: int, mtime_ns: int, options: FleetOptions) -> dict[str, Any]:
    """One file -> one row of :data:`ROW_SCHEMA` (see the module doc) plus ``task_s``, the
    task's own time (s, kept in the index, not in the table: tables from two runs compare
    equal). Never raises for the file's content; ``size`` (B) and ``mtime_ns`` are what the
    index keys on."""
    from gateway.analysis.fleet.summary import summarize_recording

    row = _empty(path, size, mtime_ns)
    t0 = time.perf_counter()
    p = Path(path)
    try:
        row.update(summarize_recording(p, options.gap_s))
    except (GatewayError, OSError, ValueError, KeyError, IndexError) as e:
        row["status"] = "failed"
        row["reason"] = f"{type(e).__name__}: {e}" if not isinstance(e, GatewayError) else str(e)
        row["format"] = row["format"] or p.suffix.lower().lstrip(".")
        row["task_s"] = time.perf_counter() - t0
        return row
    row["status"] = "ok"
    if options.identify:
        from gateway.analysis.pipeline import AnalysisOptions, analyze_file

        # Trend rows need the identification, not a closed-loop recheck (most of a file's
        # time) nor a re-tune.
        opts = options.analysis or AnalysisOptions(retune=False, closed_loop=False)
        try:
            res = analyze_file(p, options.config, opts)
        except Exception as e:  # a bug in one file's analysis must not stop the fleet
            res = {"status": "error", "reason": f"{type(e).__name__}: {e}"}
        res.pop("_arrays", None)
        row["status"] = str(res.get("status", "error"))
        row["reason"] = str(res.get("reason", "") or "")
        row["warnings"] = "; ".join(str(w) for w in res.get("warnings", []) or [])
        _fill_estimates(row, res)
    row["task_s"] = time.perf_counter() - t0
    return row
