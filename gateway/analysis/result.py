"""``result.json``: every number computed, per file and pooled (keys in
docs/reference/result-json.md).

Layout::

    {"schema": "reclaimer-gateway/analysis/1", "files": [row, ...], "pooled": row | null,
     "proposed_config": "proposed.yaml" | null, "config_diff": [...],
     "proposal": {"written": bool, "forced": bool, "refused_because": [...],
                  "checks": {...}, "side_by_side": {...}, "diff": "proposed.diff" |
                  "refused.diff", "source": ...} | null}

``proposal`` is :func:`gateway.analysis.proposal.decide` (null without a re-tune); a refused
proposal has ``proposed_config: null`` and its diff in ``refused.diff``.

Each row is :func:`gateway.analysis.pipeline.analyze_file`'s output without ``_arrays``.
Non-finite numbers are written as ``null`` (JSON has no NaN or infinity).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA = "reclaimer-gateway/analysis/1"


def json_ready(value: Any) -> Any:
    """``value`` with private keys (``_...``) dropped, numpy scalars/arrays as lists and
    non-finite floats as None."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items() if not str(k).startswith("_")}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return [json_ready(v) for v in value.tolist()]
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


def pool(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Pool the files that share a model (same identification rate and nominal ARX):
    inverse-variance weighted ARX coefficients, the union of the delay intervals, the mean
    lag and gain ratio, and the largest |Delta| bound at each frequency. None for < 2 files."""
    ok = [r for r in rows if r.get("status") == "ok" and "arx" in r]
    if len(ok) < 2:
        return None
    key = (ok[0]["arx"]["sample_rate_hz"], json.dumps(ok[0]["arx"]["nominal"], sort_keys=True))
    same = [
        r
        for r in ok
        if (r["arx"]["sample_rate_hz"], json.dumps(r["arx"]["nominal"], sort_keys=True)) == key
    ]
    if len(same) < 2:
        return None
    out: dict[str, Any] = {
        "source": [r["source"] for r in same],
        "status": "ok",
        "files_pooled": len(same),
    }
    arx: dict[str, Any] = {"sample_rate_hz": key[0], "nominal": same[0]["arx"]["nominal"]}
    for name in ("a1", "a0", "b0"):
        vals = np.array([r["arx"][name] for r in same], dtype=float)
        se = np.array([r["arx"][f"{name}_std"] or math.inf for r in same], dtype=float)
        w = 1.0 / np.maximum(se, 1e-300) ** 2
        arx[name] = float(np.sum(w * vals) / np.sum(w))
        arx[f"{name}_std"] = float(1.0 / math.sqrt(np.sum(w)))
        arx[f"{name}_spread"] = float(np.std(vals))
    out["arx"] = arx
    delays = [r["delay"] for r in same if "delay_interval_s" in r.get("delay", {})]
    if delays:
        out["delay"] = {
            "delay_s": float(np.mean([d["delay_s"] for d in delays])),
            "delay_interval_s": [
                float(min(d["delay_interval_s"][0] for d in delays)),
                float(max(d["delay_interval_s"][1] for d in delays)),
            ],
            "lag_s": float(np.mean([d["lag_s"] for d in delays])),
            "lag_time_constants_s": [
                float(np.mean([d["lag_time_constants_s"][i] for d in delays])) for i in (0, 1)
            ],
            "gain_ratio": float(np.mean([d["gain_ratio"] for d in delays])),
        }
    gains = [r["gain"] for r in same if "ratio_measured_to_nominal" in r.get("gain", {})]
    if gains:
        out["gain"] = {
            "ratio_measured_to_nominal": float(
                np.mean([g["ratio_measured_to_nominal"] for g in gains])
            ),
            "rho_h_L_t_m": float(np.mean([g["rho_h_L_t_m"] for g in gains])),
        }
    bounds = [r["delta_bound"] for r in same if "delta_bound" in r]
    if bounds:
        w0 = np.asarray(bounds[0]["omega_rad_s"], dtype=float)
        db: dict[str, Any] = {"omega_rad_s": [float(v) for v in w0]}
        for k in ("delta_identified", "delta_config"):
            stack = [
                np.interp(w0, np.asarray(b["omega_rad_s"]), np.asarray(b[k], dtype=float))
                for b in bounds
            ]
            db[k] = [float(v) for v in np.max(stack, axis=0)]
        db["note"] = "largest bound over the pooled files at each frequency"
        out["delta_bound"] = db
    return out


def write_result(
    rows: list[dict[str, Any]],
    out_dir: Path,
    *,
    pooled: dict[str, Any] | None,
    proposed: str | None = None,
    diff: list[str] | None = None,
    proposal: dict[str, Any] | None = None,
) -> Path:
    """Write ``result.json`` into ``out_dir`` (``proposal``: the decision on the proposal);
    returns its path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {
        "schema": SCHEMA,
        "files": [json_ready(r) for r in rows],
        "pooled": json_ready(pooled) if pooled is not None else None,
        "proposed_config": proposed,
        "config_diff": diff or [],
        "proposal": json_ready(proposal) if proposal is not None else None,
    }
    path = out_dir / "result.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=False), encoding="utf-8")
    tmp.replace(path)
    return path


__all__ = ["SCHEMA", "json_ready", "pool", "write_result"]
