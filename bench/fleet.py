"""Fleet benchmark -> logs/bench/fleet.json.

On the simulated fleet of the tests (:mod:`tests.analysis.fleet_spec`, cached under
``logs/test-cache``; ``--quick`` takes the first few files), in one run:

1. **Scaling**: the whole job (discovery, one Dask task per file, Parquet, report) on a
   LocalCluster with 1 worker and with 2 workers, each into a fresh output directory: files
   per second, MB per second, and their ratio (target >= 1.7x on this 2-core machine). The
   tables of both runs must be identical (checked, reported).
2. **Bytes per CAN frame on disk** of the fleet's recordings (the recorder's batched
   ``/can/frames``, the other topics and the summary included: what a fleet has to keep)
   against python-can's ``BLFWriter`` on the same frames (read back from the recordings and
   written to a BLF file in this run), and the frames alone (``/can/frames`` through the
   python-can MCAP plugin) for a like-for-like ratio (target <= BLF's).
3. **Cost**: worker-seconds per GB of recording (1 worker), and from it, with the measured
   recording rate (bytes per hour of operation), how long a year of a 10-reclaimer fleet
   takes on N workers (assuming the measured 2-worker efficiency holds per added worker).

Run: ``python -m bench.fleet [--quick]``.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import platform
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can

from gateway.analysis.fleet import FleetOptions, FleetStore, fleet_job
from gateway.recording import RecordingReader
from gateway.recording.canio import McapWriter
from gateway.sim.composed import load_sim_config
from gateway.sim.fleet import cached_fleet

OUT = Path("logs/bench/fleet.json")
TMP = Path("logs/bench/tmp-fleet")
TARGET_SPEEDUP = 1.7
TARGET_BYTES_RATIO = 1.0
FLEET_MACHINES_N = 10
HOURS_PER_DAY = 24.0


def _bytes_per_frame(paths: list[Path]) -> dict[str, Any]:
    """Recorded bytes per frame against BLF and the plugin on the same frames."""
    frames: list[can.Message] = []
    total_bytes = 0
    for p in paths:
        frames.extend(RecordingReader(p).frames())
        total_bytes += p.stat().st_size
    blf = TMP / "same-frames.blf"
    with can.BLFWriter(blf) as w:
        for m in frames:
            w.on_message_received(m)
    plug = TMP / "same-frames.mcap"
    with McapWriter(plug) as w:
        for m in frames:
            w.on_message_received(m)
    n = len(frames)
    blf_b = blf.stat().st_size / n
    plug_b = plug.stat().st_size / n
    return {
        "frames": n,
        "recording_bytes_per_frame_all_topics": round(total_bytes / n, 2),
        "mcap_frames_only_bytes_per_frame": round(plug_b, 2),
        "blf_bytes_per_frame": round(blf_b, 2),
        "ratio_frames_only_to_blf": round(plug_b / blf_b, 3),
        "met": plug_b <= TARGET_BYTES_RATIO * blf_b,
    }


def _run(files: list[Path], workers: int) -> tuple[dict[str, Any], list[Any]]:
    src = TMP / f"in-{workers}"
    shutil.rmtree(src, ignore_errors=True)
    src.mkdir(parents=True)
    for f in files:
        os.link(f, src / f.name)
    out = TMP / f"out-{workers}"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    job = fleet_job(
        [str(src)],
        out,
        scheduler="local",
        workers=workers,
        options=FleetOptions(config=load_sim_config()),
        stream=io.StringIO(),
    )
    wall = time.perf_counter() - t0
    mb = sum(f.stat().st_size for f in files) / 1e6
    rows = FleetStore(out).table().to_pylist()
    for r in rows:
        r["path"] = Path(r["path"]).name
    return {
        "workers": workers,
        "files": len(files),
        "failed": len(job.run.failed),
        "wall_s": round(wall, 2),
        "tasks_wall_s": round(job.run.wall_s, 2),
        "files_per_s": round(len(files) / wall, 4),
        "mb_per_s": round(mb / wall, 4),
        "mb": round(mb, 3),
    }, rows


def _same(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    def norm(v: Any) -> Any:
        return "nan" if isinstance(v, float) and math.isnan(v) else v

    return [{k: norm(v) for k, v in r.items()} for r in a] == [
        {k: norm(v) for k, v in r.items()} for r in b
    ]


def main(argv: Sequence[str] | None = None) -> None:
    """Run the benchmark, write logs/bench/fleet.json, print the headline figures."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.analysis.fleet_spec import (
        CACHE_ROOT,
        FLEET_DAYS,
        FLEET_EXCITATION_S,
        FLEET_MACHINES,
    )

    parser = argparse.ArgumentParser(description="Fleet benchmark")
    parser.add_argument("--quick", action="store_true", help="4 files (smoke test)")
    parser.add_argument("--files", type=int, default=0, help="files to use (0: all)")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    t0 = time.monotonic()
    _root, recs = cached_fleet(
        load_sim_config(), FLEET_MACHINES, FLEET_DAYS, CACHE_ROOT, excitation_s=FLEET_EXCITATION_S
    )
    n = 4 if args.quick else (args.files or len(recs))
    # spread the sample over machines and days
    ordered = sorted(recs, key=lambda r: (r.day, r.machine))
    files = [r.path for r in ordered[:n]]
    shutil.rmtree(TMP, ignore_errors=True)
    TMP.mkdir(parents=True)
    try:
        one, rows1 = _run(files, 1)
        print(f"  1 worker: {one['files_per_s']} files/s, {one['mb_per_s']} MB/s", flush=True)
        two, rows2 = _run(files, 2)
        print(f"  2 workers: {two['files_per_s']} files/s, {two['mb_per_s']} MB/s", flush=True)
        size = _bytes_per_frame(files[:2])
    finally:
        shutil.rmtree(TMP, ignore_errors=True)
    speedup = two["files_per_s"] / one["files_per_s"]
    # cost: worker-seconds per GB (1 worker) and the recording rate at the shipped rates
    s_per_gb = one["wall_s"] / (one["mb"] / 1000.0)
    span_h = sum(r["span_s"] for r in rows1) / 3600.0
    gb_per_hour = one["mb"] / 1000.0 / span_h
    gb_year = gb_per_hour * HOURS_PER_DAY * 365.0 * FLEET_MACHINES_N
    efficiency = min(speedup / 2.0, 1.0)
    year = {}
    for workers in (1, 2, 8, 32):
        eff = 1.0 if workers == 1 else efficiency
        year[str(workers)] = round(gb_year * s_per_gb / (workers * eff) / 3600.0, 1)
    report = {
        "benchmark": "fleet",
        "baseline": "the same job on 1 worker, same files, same run; BLFWriter on the same frames",
        "targets": {
            "speedup_2_workers": {
                "target": TARGET_SPEEDUP,
                "measured": round(speedup, 3),
                "met": speedup >= TARGET_SPEEDUP,
            },
            "bytes_per_frame_ratio_to_blf": {
                "target": TARGET_BYTES_RATIO,
                "measured": size["ratio_frames_only_to_blf"],
                "met": size["met"],
            },
            "tables_identical_1_vs_2_workers": {"measured": _same(rows1, rows2)},
        },
        "runs": [one, two],
        "bytes_per_frame": size,
        "cost": {
            "worker_s_per_gb": round(s_per_gb, 1),
            "recording_gb_per_hour_of_operation": round(gb_per_hour, 4),
            "fleet_machines": FLEET_MACHINES_N,
            "fleet_gb_per_year": round(gb_year, 1),
            "year_of_fleet_hours_on_n_workers": year,
            "assumes": "24 h/day recording at the shipped rates; the measured 2-worker "
            "efficiency for every added worker; cost linear in bytes",
        },
        "machine": {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load_average_1min": round(os.getloadavg()[0], 2),
        },
        "wall_s": round(time.monotonic() - t0, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    for name, t in report["targets"].items():  # type: ignore[attr-defined]
        print(f"{name}: {json.dumps(t)}")
    print(f"year of a {FLEET_MACHINES_N}-reclaimer fleet (h on N workers): {json.dumps(year)}")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
