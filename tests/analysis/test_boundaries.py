"""The analysis reads only recordings and configs: it never imports the daemon, the loop or
the simulator. The experiment's excitation acts only in MANUAL."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import numpy as np

from gateway.control.reclaim import Mode, ReclaimInputs
from gateway.experiment import Excitation, ExcitingController


def test_analysis_imports_no_daemon_loop_or_simulator() -> None:
    code = (
        "import sys, gateway.analysis.run, gateway.analysis.report, gateway.cli.analyze;"
        "bad=[m for m in sys.modules if m in ('gateway.daemon','gateway.loop','gateway.cosim')"
        " or m.startswith('gateway.sim')]; print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stdout + r.stderr


def test_signals() -> None:
    prbs = Excitation("prbs", 1.5, clock_s=0.2)
    seq = list(prbs.sequence())
    v = np.array([prbs.value(t, seq) for t in np.arange(0, 60, 0.02)])
    assert set(np.unique(v)) == {-1.5, 1.5}
    assert abs(v.mean()) < 0.2
    # the level holds for one clock period
    assert np.all(v[:10] == v[0])
    ms = Excitation("multisine", 1.0, freqs_hz=(0.1, 0.3, 0.9))
    w = np.array([ms.value(t) for t in np.arange(0, 100, 0.01)])
    assert np.max(np.abs(w)) <= 1.0 + 1e-12
    spec = np.abs(np.fft.rfft(w))
    f = np.fft.rfftfreq(w.size, 0.01)
    peaks = sorted(f[np.argsort(spec)[-3:]])
    assert np.allclose(peaks, [0.1, 0.3, 0.9], atol=0.011)


class _Inner:
    def __init__(self) -> None:
        self.seen: list[float] = []

    def initial_state(self) -> None:
        return None

    def step(self, state: Any, inp: ReclaimInputs) -> tuple[Any, Any]:
        self.seen.append(inp.manual_current_ma)
        return state, None


def test_excitation_only_in_manual_and_inside_the_soft_limits() -> None:
    inner = _Inner()
    now = [0.0]
    marks: list[dict[str, Any]] = []
    exc = ExcitingController(
        inner,  # type: ignore[arg-type]
        Excitation("prbs", 1.0, clock_s=0.1),
        lambda: now[0],
        (-55.0, 55.0),
        3.0,
        1.0,
        marks.append,
    )

    def tick(mode: Mode, angle: float) -> float:
        now[0] += 0.02
        exc.step(None, ReclaimInputs(mode, 0.0, 0.0, angle, 0.1, 2.0))
        return inner.seen[-1]

    assert tick(Mode.AUTO, 0.0) == 2.0
    assert abs(tick(Mode.MANUAL, 0.0) - 2.0) == 1.0
    assert tick(Mode.SAFE, 0.0) == 2.0  # a trip ends it at once
    assert tick(Mode.MANUAL, 53.0) == 2.0  # inside the deceleration zone: paused
    for _ in range(200):
        tick(Mode.MANUAL, 10.0)
    assert exc.done and inner.seen[-1] == 2.0
    actives = [m["active"] for m in marks]
    assert actives[0] is True and actives[-1] is False
    assert actives.count(True) == actives.count(False) >= 2
