"""``reclaimer-gateway fleet ROOT_OR_GLOB... --out DIR [--scheduler local|ADDRESS] [--workers N]``.

Re-identifies every recording of a fleet as one Dask job (see :mod:`gateway.analysis.fleet`):
a Parquet dataset partitioned by machine and day under ``DIR/rows``, the index of processed
files ``DIR/files.parquet`` (a re-run only processes new or changed files) and
``DIR/fleet-report.html``. Exit 0 when the job ran (failed files are listed, never fatal),
1 when any estimate of any machine is flagged, 2 for bad arguments or no scheduler.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gateway.cli.common import EXIT_BAD_INPUT

HELP = (
    "re-identify a fleet's recordings on Dask: Parquet table by machine and day, "
    "incremental, fleet-report.html with per-machine trends, bands and flags"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: roots, --out, --scheduler, --workers, --config, --no-identify."""
    parser.add_argument("roots", nargs="+", help="folders, files or globs of MCAP/CSV")
    parser.add_argument("--out", required=True, help="output folder (created if missing)")
    parser.add_argument(
        "--scheduler",
        default="local",
        help="'local' (an in-process LocalCluster, the default), a Dask scheduler address "
        "such as tcp://10.0.0.5:8786, or 'sync' (no cluster, for debugging)",
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="LocalCluster worker processes (cores)"
    )
    parser.add_argument("--config", default=None, help="config for files that carry none (CSV)")
    parser.add_argument(
        "--no-identify",
        action="store_true",
        help="identity and data quality only (no re-identification)",
    )


def run(args: argparse.Namespace) -> int:
    """Run the job; 0 clean, 1 flags raised, 2 bad input."""
    from gateway.analysis.fleet import FleetOptions, fleet_job
    from gateway.analysis.fleet.engine import FleetError
    from gateway.cli.common import load_or_report, say_writing

    if args.workers is not None and args.workers < 1:
        print("fleet: --workers must be >= 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    cfg = load_or_report(args.config)
    if cfg is None:
        return EXIT_BAD_INPUT
    say_writing("fleet", Path(args.out))
    opts = FleetOptions(config=cfg, identify=not args.no_identify)
    try:
        job = fleet_job(
            list(args.roots),
            Path(args.out),
            scheduler=args.scheduler,
            workers=args.workers,
            options=opts,
        )
    except FleetError as e:
        print(f"fleet: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    r = job.run
    print(
        f"fleet: {r.found} files, {r.skipped} already done, {r.processed} processed "
        f"({len(r.failed)} failed) in {r.wall_s:.1f} s on {r.workers} worker(s)"
    )
    for path, reason in r.failed:
        print(f"  failed: {path}: {reason}")
    flags = [f for mt in job.trends for f in mt.flags]
    for f in flags:
        print(f"  FLAG {f.machine}: {f.message}")
    print(f"fleet: table {Path(args.out) / 'rows'}, report {job.report}")
    return 1 if flags else 0
