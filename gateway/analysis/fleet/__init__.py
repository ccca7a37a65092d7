"""Fleet re-identification: months of recordings from many reclaimers as one Dask job.

``reclaimer-gateway fleet ROOT_OR_GLOB... --out DIR [--scheduler local|ADDRESS] [--workers N]``:
:func:`fleet_job` finds the recordings (:func:`engine.discover`), runs one task per new file
(:func:`rows.process_file`: identity, data quality and issue 11's re-identification,
``gateway.analysis.pipeline.analyze_file``) on a Dask scheduler, keeps the rows in a Parquet
dataset partitioned by machine and day (:class:`store.FleetStore`), and writes
``fleet-report.html`` with each machine's trends, bands and flags (:mod:`trends`, :mod:`report`).
Reads only recordings and configs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from gateway.analysis.fleet.engine import FleetRun, discover, run_fleet
from gateway.analysis.fleet.rows import ROW_SCHEMA, FleetOptions, process_file
from gateway.analysis.fleet.store import FleetStore
from gateway.analysis.fleet.trends import TRENDED, Flag, MachineTrends, compute_trends

__all__ = [
    "ROW_SCHEMA",
    "TRENDED",
    "Flag",
    "FleetJob",
    "FleetOptions",
    "FleetRun",
    "FleetStore",
    "MachineTrends",
    "compute_trends",
    "discover",
    "fleet_job",
    "process_file",
    "run_fleet",
]


@dataclass
class FleetJob:
    """A finished job: the run (what was processed), the whole table (this run and earlier
    ones), the trends with their flags, and the report's path."""

    run: FleetRun
    rows: list[dict[str, Any]]
    trends: list[MachineTrends]
    report: Path


def _delay_floors(rows: list[dict[str, Any]], options: FleetOptions) -> dict[str, float]:
    """machine -> the delay error its controller was designed for (s): from its recordings'
    configs (the latest that says), else from the job's config, else 0."""
    default = (
        float(options.config.controller.design_delay_mismatch_s)
        if options.config is not None
        else 0.0
    )
    out: dict[str, float] = {}
    for r in sorted(rows, key=lambda r: r.get("start_ns", 0)):
        m = r.get("machine")
        if not m:
            continue
        v = r.get("design_delay_mismatch_s", math.nan)
        out[m] = float(v) if isinstance(v, float) and math.isfinite(v) else out.get(m, default)
    return out


def fleet_job(
    roots: list[str],
    out: Path,
    *,
    scheduler: str = "local",
    workers: int | None = None,
    options: FleetOptions | None = None,
    stream: IO[str] | None = None,
) -> FleetJob:
    """Run the job and write ``out/fleet-report.html`` (see the module doc)."""
    from gateway.analysis.fleet.report import write_report

    opts = options or FleetOptions()
    run = run_fleet(roots, out, scheduler=scheduler, workers=workers, options=opts, stream=stream)
    store = FleetStore(out)
    rows = store.table().to_pylist()
    trends = compute_trends(rows, delay_floor_s=_delay_floors(rows, opts))
    report = write_report(out / "fleet-report.html", rows, trends, store.failures())
    return FleetJob(run, rows, trends, report)
