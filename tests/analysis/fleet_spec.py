"""The simulated fleet the fleet tests and ``bench/fleet.py`` run on (cached on disk)."""

from __future__ import annotations

from pathlib import Path

from gateway.sim.fleet import MachineSpec

#: a clean machine, one whose slew damping grows 40 % of day 0 a day, one whose belt delay
#: grows 0.25 s a day
FLEET_MACHINES = [
    MachineSpec("rcl-clean", seed=11),
    MachineSpec("rcl-hydraulic", seed=12, damping_drift_per_day=0.4),
    MachineSpec("rcl-belt", seed=13, delay_drift_s_per_day=0.25),
]
FLEET_DAYS = 8
#: s of PRBS per recording: the delay estimate needs >= 60 s of usable data
FLEET_EXCITATION_S = 62.0
CACHE_ROOT = Path(__file__).resolve().parents[2] / "logs" / "test-cache"
