"""Running a piece of the test suite in a network namespace of its own, so that multicast
traffic never leaves it: only ``lo`` up, a route for 239.0.0.0/8 (and, when asked, an
Ethernet-like bridge with no ports, like a host's LAN interface) and nothing else.

``unshare -n`` as root, ``unshare -rn`` (a user namespace too) otherwise. Where neither can be
made, :func:`require_netns` skips the test with the reason.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
GROUP = "239.74.163.2"
"""The multicast group of the tests (python-can's IPv4 default, as in udp_multicast.yaml)."""

LO_SETUP = "ip link set lo up && ip route add 239.0.0.0/8 dev lo"
BRIDGE_SETUP = (
    "ip link set lo up && ip link add nsbr0 type bridge && ip addr add 10.99.0.1/24 dev nsbr0 "
    "&& ip link set nsbr0 up && ip route add 239.0.0.0/8 dev nsbr0"
)
"""An Ethernet-like interface (a bridge without ports: what it transmits goes nowhere)."""
BRIDGE6_SETUP = (
    "ip link set lo up && ip link add nsbr0 type bridge "
    "&& ip addr add fd00:99::1/64 dev nsbr0 nodad && ip link set nsbr0 up"
)
"""The same for IPv6 (Linux's lo carries no IPv6 multicast), with an address at once (nodad)."""


def _unshare() -> list[str]:
    return ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-rn"]


@functools.cache
def netns_problem(setup: str = LO_SETUP) -> str | None:
    """Why a namespace with ``setup`` cannot be made here, or None if it can."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs unshare(1) and ip(8) (util-linux, iproute2)"
    try:
        r = subprocess.run(
            [*_unshare(), "sh", "-c", setup],
            capture_output=True,
            text=True,
            timeout=20,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"cannot run unshare: {e}"
    if r.returncode != 0:
        return f"cannot make a network namespace ({setup}): {r.stderr.strip()[:200]}"
    return None


def require_netns(setup: str = LO_SETUP) -> None:
    """Skip the calling test, with the reason, where the namespace cannot be made."""
    problem = netns_problem(setup)
    if problem is not None:
        pytest.skip(problem)


def popen_in_netns(args: list[str], setup: str = LO_SETUP, **kwargs: Any) -> subprocess.Popen[str]:
    """Start ``args`` inside a fresh network namespace made by ``setup`` (this checkout first
    on PYTHONPATH)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [*_unshare(), "sh", "-c", f'{setup} && exec "$0" "$@"', *args],
        env=env,
        text=True,
        cwd=ROOT,
        **kwargs,
    )


def call_in_netns(function: str, setup: str = LO_SETUP, timeout_s: float = 60.0) -> Any:
    """Run ``module:function`` (no arguments, returns JSON data) in a fresh namespace made by
    ``setup``; its return value. A failure inside is a test failure, with its output."""
    require_netns(setup)
    module, name = function.split(":")
    code = (
        "import json, importlib, sys\n"
        f"r = getattr(importlib.import_module({module!r}), {name!r})()\n"
        "sys.stdout.write('\\nRESULT ' + json.dumps(r) + '\\n')\n"
    )
    p = popen_in_netns(
        [sys.executable, "-c", code],
        setup,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        out, err = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        pytest.fail(f"{function} did not finish in {timeout_s:g} s:\n{out}\n{err}")
    lines = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
    if p.returncode != 0 or not lines:
        pytest.fail(f"{function} failed in the namespace (exit {p.returncode}):\n{out}\n{err}")
    return json.loads(lines[-1][len("RESULT ") :])
