"""A simulated fleet's recordings: several reclaimers, one short experiment a day each.

For the fleet tests and ``bench/fleet.py``: each machine is the shipped simulated reclaimer
with its own host name, noise seed and, optionally, a slow drift day by day:

- ``damping_drift_per_day``: the slew drive's viscous friction (damping,
  ``sim.hydraulics.viscous_friction_n_m_s_rad``) grows by this fraction of its day-0 value
  each day (bearing wear, cold or wrong gear oil): a lower-gain, better-damped boom drive.
  (Leakage was tried first: even 10x the motor leakage moves the boom's gain by 1 %, so on
  this drive it is not a drift the identification can see);
- ``delay_drift_s_per_day``: the true belt delay ``sim.belt.delay_s`` grows by this many
  seconds a day (a slower belt, a moved scale).

Each recording is a real ``experiment --sim`` run (:func:`gateway.experiment.run_sim`: the
whole gateway in MANUAL with a PRBS on top, recorded by the real recorder) dated on its day:
the recorder's wall clock is shifted so the file name, metadata and every record time fall on
that UTC day (``start_day_unix_s + day * 86400``), and its ``host`` is the machine's name.
The configs written into the files are the gateway's, which does not know about the drift.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from unittest import mock

from gateway.sim.composed import SimGatewayConfig, parse_sim_config

__all__ = ["FleetRecording", "MachineSpec", "cached_fleet", "make_fleet"]

_DAY_NS = 86_400 * 1_000_000_000


@dataclass(frozen=True)
class MachineSpec:
    """One simulated reclaimer: ``name`` (the recordings' host), noise ``seed`` and drifts
    (``leakage_drift_per_day``: fraction of day-0 leakage conductance per day;
    ``delay_drift_s_per_day``: s of belt delay per day)."""

    name: str
    seed: int
    damping_drift_per_day: float = 0.0
    delay_drift_s_per_day: float = 0.0


@dataclass(frozen=True)
class FleetRecording:
    """One generated file and the truth behind it (``true_delay_s`` in s,
    ``damping_factor``: viscous friction relative to day 0)."""

    machine: str
    day: int
    path: Path
    true_delay_s: float
    damping_factor: float


def machine_config(base: SimGatewayConfig, spec: MachineSpec, day: int) -> SimGatewayConfig:
    """``base`` with ``spec``'s simulated plant on ``day`` (gateway-side config unchanged)."""
    data = base.model_dump(mode="json")
    sim = data["sim"]
    sim["seed"] = spec.seed * 1000 + day
    sim["belt"]["delay_s"] = sim["belt"]["delay_s"] + spec.delay_drift_s_per_day * day
    sim["belt"]["max_delay_s"] = max(sim["belt"]["max_delay_s"], sim["belt"]["delay_s"] + 1.0)
    sim["hydraulics"]["viscous_friction_n_m_s_rad"] *= 1.0 + spec.damping_drift_per_day * day
    return parse_sim_config(data, base_dir=base.base_dir)


@contextmanager
def _dated_recorder(host: str, wall_ns: Callable[[], int]) -> Iterator[None]:
    """Make :func:`run_sim`'s recorder write as ``host`` on the shifted wall clock (an
    in-process thread writer, so names, metadata and records share that clock)."""
    from gateway.recording import recorder as recmod

    real = recmod.open_recorder

    def dated(cfg: SimGatewayConfig, **kw: Any) -> recmod.Recorder:
        kw.setdefault("host", host)
        kw.setdefault("writer", "thread")
        kw.setdefault("fsync", False)
        return real(cfg, wall_ns=wall_ns, **kw)

    with mock.patch.object(recmod, "open_recorder", dated):
        yield


def make_fleet(
    base: SimGatewayConfig,
    machines: list[MachineSpec],
    days: int,
    out_root: Path,
    *,
    excitation_s: float = 60.0,
    start_day_unix_s: int = 1_764_547_200,  # 2025-12-01T00:00:00Z
    hour_utc: float = 8.0,
    progress: Callable[[str], None] | None = None,
) -> list[FleetRecording]:
    """Record ``days`` experiments of ``excitation_s`` s per machine under
    ``out_root/<machine>/``; returns what was written with its truth."""
    from gateway.experiment import Excitation, run_sim

    out: list[FleetRecording] = []
    for spec in machines:
        for day in range(days):
            cfg = machine_config(base, spec, day)
            target = (start_day_unix_s + round(hour_utc * 3600)) * 1_000_000_000 + day * _DAY_NS
            shift = target - time.time_ns()

            def wall(shift: int = shift) -> int:
                return time.time_ns() + shift

            directory = out_root / spec.name
            with _dated_recorder(spec.name, wall):
                res = run_sim(
                    cfg,
                    Excitation("prbs", 3.0, clock_s=2.0, seed=spec.seed + day),
                    excitation_s,
                    directory,
                    seed=cfg.sim.seed,
                )
            for f in res.files:
                out.append(
                    FleetRecording(
                        spec.name,
                        day,
                        f,
                        cfg.sim.belt.delay_s,
                        1.0 + spec.damping_drift_per_day * day,
                    )
                )
            if progress is not None:
                progress(f"{spec.name} day {day}: {len(res.files)} file(s)")
    return out


def _source_key(parts: list[str]) -> str:
    """A hash of everything that shapes a simulated recording: the gateway's code (analysis
    and command line excluded), the drivers, the shipped config and DBC, and ``parts``."""
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256("|".join(parts).encode())
    files = sorted(
        [p for p in (root / "gateway").rglob("*.py") if not {"analysis", "cli"} & set(p.parts)]
        + list((root / "drivers").rglob("*.py"))
        + list((root / "config").glob("*.*"))
    )
    for f in files:
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def cached_fleet(
    base: SimGatewayConfig,
    machines: list[MachineSpec],
    days: int,
    cache_root: Path,
    *,
    excitation_s: float = 60.0,
    progress: Callable[[str], None] | None = None,
) -> tuple[Path, list[FleetRecording]]:
    """:func:`make_fleet` into ``cache_root/fleet-<key>/``, reusing a complete earlier run
    with the same key (same code, config, machines, days and length). Returns the directory
    and the recordings."""
    key = _source_key([repr(machines), str(days), repr(excitation_s), base.model_dump_json()])
    root = cache_root / f"fleet-{key}"
    manifest = root / "manifest.json"
    if manifest.exists():
        rows = json.loads(manifest.read_text())
        recs = [FleetRecording(**{**r, "path": root / r["path"]}) for r in rows]
        if all(r.path.exists() for r in recs):
            return root, recs
    tmp = cache_root / f"fleet-{key}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    recs = make_fleet(base, machines, days, tmp, excitation_s=excitation_s, progress=progress)
    rows = [{**dataclasses.asdict(r), "path": str(r.path.relative_to(tmp))} for r in recs]
    (tmp / "manifest.json").write_text(json.dumps(rows, indent=1))
    shutil.rmtree(root, ignore_errors=True)
    os.replace(tmp, root)
    return root, [FleetRecording(**{**r, "path": root / r["path"]}) for r in rows]
