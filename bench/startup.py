"""Start-up benchmark (finding 5) -> logs/bench/startup.json.

Measures ``reclaimer-gateway run`` from process spawn to its first status frame, the time a
systemd restart after a watchdog kill waits. The daemon sends its first status frames in its
first tick and tells systemd READY=1 right after that tick (``gateway/cli/run.py``), so the
benchmark spawns ``python -m gateway run --interface virtual --no-record`` with
``NOTIFY_SOCKET`` pointing at a socket of its own and times spawn -> READY=1.

Same-run baselines, spawned the same way and interleaved with the gateway's runs:

- ``import_can``: ``python -c 'import can'`` to exit, the floor any python-can daemon pays;
- ``import_control``: ``python -c 'import control'`` to exit, what the ``run`` path no longer
  imports (python-control pulls in matplotlib and scipy.signal).

Target: median spawn -> first status <= 1 s on this machine. The ratio to ``import_can`` is
reported. Run: ``python -m bench.startup [--repeats N]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

OUT = Path("logs/bench/startup.json")
TARGET_S = 1.0


def _spawn_to_exit(code: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _spawn_to_first_status(timeout_s: float = 120.0) -> float:
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        env = dict(os.environ, NOTIFY_SOCKET=path)
        env.pop("WATCHDOG_USEC", None)
        argv = [sys.executable, "-m", "gateway", "run", "--interface", "virtual"]
        argv += ["--channel", "startup-bench", "--no-record", "--duration", "0.2"]
        argv += ["--log-level", "ERROR"]
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL)
        try:
            end = t0 + timeout_s
            while True:
                sock.settimeout(max(0.01, end - time.perf_counter()))
                data = sock.recv(4096)
                if b"READY=1" in data.split(b"\n"):
                    return time.perf_counter() - t0
        finally:
            proc.wait(timeout=timeout_s)
            sock.close()


def main(argv: Sequence[str] | None = None) -> None:
    """Measure, write logs/bench/startup.json, print the headline figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    runs: dict[str, list[float]] = {"run_first_status": [], "import_can": [], "import_control": []}
    _spawn_to_exit("import can")  # warm the page cache for everyone alike
    for _ in range(args.repeats):
        runs["import_can"].append(_spawn_to_exit("import can"))
        runs["run_first_status"].append(_spawn_to_first_status())
        runs["import_control"].append(_spawn_to_exit("import control"))
    med = {k: statistics.median(v) for k, v in runs.items()}
    ok = med["run_first_status"] <= TARGET_S
    report: dict[str, Any] = {
        "benchmark": "startup",
        "machine": {"python": sys.version.split()[0], "platform": platform.platform()},
        "repeats": args.repeats,
        "seconds": runs,
        "median_s": med,
        "ratio_run_to_import_can": med["run_first_status"] / med["import_can"],
        "targets": {
            "run_first_status_s": {
                "target": TARGET_S,
                "measured": med["run_first_status"],
                "passed": ok,
                "reason": None
                if ok
                else "spawn -> first status frame is slower than 1 s on this (shared) machine",
            }
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(
        f"run -> first status: median {med['run_first_status']:.3f} s "
        f"(import can {med['import_can']:.3f} s, x{report['ratio_run_to_import_can']:.2f}; "
        f"import control {med['import_control']:.3f} s); target <= {TARGET_S:g} s: "
        f"{'passed' if ok else 'FAILED'}"
    )


if __name__ == "__main__":
    main()
