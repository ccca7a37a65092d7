"""Finding 5: the ``run`` path imports no plotting or design library (start-up time)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

#: Packages the daemon must never load: python-control (with matplotlib and scipy.signal)
#: costs ~1 s on this host and 70-90 s in a slow guest before the first status frame, and
#: scipy.linalg alone ~1 s here (the ZOH discretisation uses numpy instead).
FORBIDDEN = ("control", "matplotlib", "scipy", "slycot")

_PROBE = """
import json, sys, threading
from gateway.cli.main import main
code = main(["run", "--interface", "virtual", "--channel", "import-probe", "--duration", "0.3",
             "--no-record", "--log-level", "ERROR"])
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def test_run_path_imports_no_plotting_or_design_library() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["code"] == 0
    modules = result["modules"]
    assert "gateway.daemon" in modules  # the probe really ran the daemon
    loaded = [m for m in modules if any(m == f or m.startswith(f + ".") for f in FORBIDDEN)]
    assert loaded == [], f"run imported {loaded[:10]}"
