"""Hardware-in-the-loop fixtures: a real kernel ``vcan0`` and the project's CLI processes.

Every test under tests/hil/ carries the ``hil`` marker. They need a kernel with SocketCAN
and ``vcan0``: created here when running as root, otherwise the tests skip with the reason.
On a machine without SocketCAN, ``tests/hil/run-in-vm`` runs them in a QEMU guest.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import pytest

ROOT = Path(__file__).resolve().parents[2]
HIL_CONFIG = Path(__file__).resolve().parent / "hil.yaml"
CHANNEL = "vcan0"
#: Generous: a Python process needs 10-120 s to import in a TCG guest.
START_TIMEOUT_S = float(os.environ.get("RECLAIMER_HIL_START_TIMEOUT_S", "300"))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).resolve().parent
    for item in items:
        if here in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.hil)


def vcan_problem(channel: str = CHANNEL) -> str | None:
    """Why real-kernel vcan tests cannot run here, or None (creates ``channel`` as root)."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as e:
        return f"the kernel has no SocketCAN ({e}); use tests/hil/run-in-vm"
    sysfs = Path("/sys/class/net") / channel
    if not sysfs.exists():
        if os.geteuid() != 0:
            return f"{channel} is missing; creating it needs root (ip link add {channel} type vcan)"
        if shutil.which("modprobe"):
            subprocess.run(["modprobe", "vcan"], capture_output=True)
        r = subprocess.run(
            ["ip", "link", "add", "dev", channel, "type", "vcan"], capture_output=True, text=True
        )
        if r.returncode != 0:
            return f"cannot create {channel}: {r.stderr.strip()}"
    if (sysfs / "operstate").read_text().strip() == "down" or "UP" not in _flags(channel):
        if os.geteuid() != 0:
            return f"{channel} is down and bringing it up needs root"
        subprocess.run(["ip", "link", "set", channel, "up"], check=False)
    return None


def _flags(channel: str) -> str:
    r = subprocess.run(["ip", "link", "show", channel], capture_output=True, text=True)
    return r.stdout


@pytest.fixture(scope="session")
def vcan() -> str:
    """The vcan channel name (skips the test with the reason when there is none)."""
    problem = vcan_problem()
    if problem is not None:
        pytest.skip(f"no real-kernel vcan: {problem}")
    return CHANNEL


def link_counters(channel: str = CHANNEL) -> dict[str, int]:
    """``ip -s link`` packet counters of ``channel``: rx/tx packets and drops."""
    out = subprocess.run(
        ["ip", "-s", "link", "show", channel], capture_output=True, text=True, check=True
    ).stdout
    lines = out.splitlines()
    res: dict[str, int] = {}
    for i, line in enumerate(lines):
        head = line.strip().split()
        if head[:1] == ["RX:"] or head[:1] == ["TX:"]:
            keys = [k.rstrip(":") for k in head[1:]]
            vals = [int(v) for v in lines[i + 1].split()]
            prefix = head[0][:2].lower()
            for k, v in zip(keys, vals, strict=False):
                res[f"{prefix}_{k}"] = v
    return res


@dataclass
class Proc:
    """A started CLI process with its log file."""

    name: str
    popen: subprocess.Popen[str]
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def wait_for_line(
        self, pattern: str, timeout_s: float = START_TIMEOUT_S, after_line: int = 0
    ) -> str:
        """Block until the process log has a line matching ``pattern`` (regex), among its
        lines from number ``after_line`` (0-based) on."""
        end = time.monotonic() + timeout_s
        rx = re.compile(pattern)
        while time.monotonic() < end:
            for line in self.text().splitlines()[after_line:]:
                if rx.search(line):
                    return line
            if self.popen.poll() is not None:
                break
            time.sleep(0.2)
        raise AssertionError(
            f"{self.name}: no line /{pattern}/ within {timeout_s:.0f} s "
            f"(exit {self.popen.poll()}):\n{self.text()[-4000:]}"
        )

    def stop(self, sig: signal.Signals = signal.SIGTERM, timeout_s: float = 120.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        return int(self.popen.returncode)


class Procs:
    """Starts processes; kills whatever is still running at teardown."""

    def __init__(self, logdir: Path) -> None:
        self.logdir = logdir
        self.started: list[Proc] = []
        self._files: list[IO[str]] = []

    def start(
        self, name: str, argv: list[str], stdin: bool = False, log: Path | None = None
    ) -> Proc:
        """Start ``argv`` with stdout+stderr to ``log`` (default: ``<logdir>/<name>.log``)."""
        log = log if log is not None else self.logdir / f"{name}.log"
        f = open(log, "w")  # noqa: SIM115 - closed at teardown
        self._files.append(f)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen(
            argv,
            cwd=ROOT,
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            text=True,
            env=env,
        )
        proc = Proc(name, p, log)
        self.started.append(proc)
        return proc

    def cli(self, name: str, *args: str, stdin: bool = False, prefix: tuple[str, ...] = ()) -> Proc:
        """``reclaimer-gateway ARGS`` with this Python, behind ``prefix`` (e.g. ``nice``)."""
        return self.start(name, [*prefix, sys.executable, "-m", "gateway", *args], stdin=stdin)

    def close(self) -> None:
        for p in self.started:
            if p.popen.poll() is None:
                p.popen.kill()
                p.popen.wait()
        for f in self._files:
            f.close()


def priority_prefix(nice: int | None = None, fifo: int | None = None) -> tuple[str, ...]:
    """A command prefix that runs a process at a higher priority (``nice -n``, or SCHED_FIFO
    with ``chrt -f``) where this process may grant it (root in the guest), else nothing."""
    if fifo is not None:
        argv = ("chrt", "-f", str(fifo))
    elif nice is not None:
        argv = ("nice", "-n", str(nice))
    else:
        return ()
    if shutil.which(argv[0]) is None:
        return ()
    probe = subprocess.run([*argv, "true"], capture_output=True, text=True)
    return argv if probe.returncode == 0 and not probe.stderr.strip() else ()


def hil_logdir(name: str) -> Path:
    d = ROOT / "logs" / "hil" / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    return d


@pytest.fixture
def procs(request: pytest.FixtureRequest) -> Iterator[Procs]:
    p = Procs(hil_logdir(request.node.name))
    try:
        yield p
    finally:
        p.close()


def wait_until(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
