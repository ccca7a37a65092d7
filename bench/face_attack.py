"""The face's OPC UA server under attack (issue 20, finding 7) -> logs/bench/face_attack.json.

The face (``gateway.face.service.Face``, shipped defaults: 20 sessions at most, failed logins
throttled per address from 0.5 s doubling to 30 s) runs in its own process, its refresh loop
stamped; real asyncua clients attack it from this process, over Aes256Sha256RsaPss /
SignAndEncrypt with a trusted client certificate (the worst case: a client the face lets as
far as the password check). Meanwhile a well-behaved SCADA client in a third process, logged
in before, reads every variable at 10 Hz. Phases, in one run:

- ``baseline``: no attack, 5 s;
- ``a_in_a_row_one_address``: wrong passwords one after another from one address, as in the
  finding; the throttle spaces them out (0.5, 1, 2, 4, 8 s ...), so only the first few are
  answered in the 12 s window;
- ``a_in_a_row_50_addresses``: 50 wrong passwords one after another, each from another
  loopback address (127.0.1.1 ...), which no per-address throttle holds back: 50 scrypt checks;
- ``a_at_once_one_address``: 50 wrong passwords at once from one address: the session limit
  refuses the surplus, the throttle makes the rest wait; after 12 s the unanswered give up;
- ``b_concurrent_sessions``: 50 sessions opened at once with the right password, held 2 s.

Measured in the face process: the gap between refreshes (``face.update_interval_s`` = 0.1 s
apart when nothing delays them) and the event loop's lag (a 20 ms sleep probe); in the SCADA
client's process: its read times (reported, no target). Targets: (a) the refresh delayed by
at most two update intervals (largest gap <= 3 x 0.1 s) while the wrong passwords are tried,
in each of the three ways; (b) largest refresh gap <= 1 s while 50 sessions are opened. Each
target also needs the attack to have happened as planned (the clients' answers and the
server's own counters), else it fails with that reason.

Run: ``python -m bench.face_attack`` (about 75 s).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import logging
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from contextvars import ContextVar
from pathlib import Path
from typing import Any

OUT = Path("logs/bench/face_attack.json")
ATTEMPTS = 50
BASELINE_S = 5.0
ONE_ADDRESS_WINDOW_S = 12.0
MANY_ADDRESSES_WINDOW_S = 40.0
SESSIONS_HOLD_S = 2.0
CLIENT_TIMEOUT_S = 30.0
READ_RATE_HZ = 10.0
PASSWORD = "bench-password"
CLIENT_URI = "urn:bench:face-attack"
TARGET_A_INTERVALS = 2.0
TARGET_B_GAP_S = 1.0

# -- the face process ------------------------------------------------------------------------


async def serve(directory: Path) -> None:
    """The face process: start the face, stamp its refreshes and probe its loop's lag; on stdin
    ``SNAP`` print the server's counters as one JSON line, on ``END`` (or EOF) stop and print
    everything measured."""
    import can

    from bench._face_helper import face_config
    from gateway.face.service import Face

    logging.basicConfig(level=logging.ERROR, stream=sys.stderr)
    cfg = face_config(directory, PASSWORD, "bench-face-attack", {"enabled": False})
    bus = can.Bus(interface="virtual", channel="bench-face-attack", ignore_config=True)
    face = Face(cfg, bus)
    stamps: list[float] = []
    lags: list[tuple[float, float]] = []
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    commands: asyncio.Queue[str] = asyncio.Queue()

    def read_stdin() -> None:
        for line in sys.stdin:
            loop.call_soon_threadsafe(commands.put_nowait, line.strip())
        loop.call_soon_threadsafe(commands.put_nowait, "END")

    async def probe() -> None:
        step = 0.02
        while not stop.is_set():
            t0 = time.monotonic()
            await asyncio.sleep(step)
            t1 = time.monotonic()
            lags.append((t1, t1 - t0 - step))

    def counters() -> dict[str, Any]:
        opcua = face.opcua
        if opcua is None or opcua.guard is None:
            return {}
        guard = opcua.guard
        return {
            "t": time.monotonic(),
            "password_checks": guard.users.passwords.checks,
            "throttled_logins": guard.users.passwords.throttled,
            "refusals": dict(guard.refusals.total),
            "live_sessions": guard.live_sessions(),
        }

    try:
        await face.start()
        (cfg.face_pki_dir / "trusted" / "client.der").write_bytes(
            (directory / "client" / "client.der").read_bytes()
        )
        runner = asyncio.create_task(
            face.run(stop, on_refresh=lambda: stamps.append(time.monotonic()))
        )
        prober = asyncio.create_task(probe())
        threading.Thread(target=read_stdin, daemon=True).start()
        print(json.dumps({"ready": face.endpoint_url, "pki": str(cfg.face_pki_dir)}), flush=True)
        while (cmd := await commands.get()) != "END":
            if cmd == "SNAP":
                print(json.dumps(counters()), flush=True)
        final = counters()
        stop.set()
        await runner
        await prober
    finally:
        await face.stop()
        bus.shutdown()
    out = {
        "interval_s": cfg.face.update_interval_s,
        "max_sessions": cfg.face.opcua.max_sessions,
        "login_delay_initial_s": cfg.face.opcua.login_delay_initial_s,
        "login_delay_max_s": cfg.face.opcua.login_delay_max_s,
        "stamps": stamps,
        "lags": lags,
        "final": final,
    }
    print(json.dumps(out), flush=True)


# -- the attacker (this process) ----------------------------------------------------------------

_SOURCE: ContextVar[str | None] = ContextVar("bench_source_address", default=None)


def _bind_sources(loop: asyncio.AbstractEventLoop) -> None:
    """Make the loop's TCP connections leave from ``_SOURCE`` (when set): many loopback
    addresses stand for many attacking hosts."""
    original = loop.create_connection

    async def create_connection(*args: Any, **kwargs: Any) -> Any:
        src = _SOURCE.get()
        if src is not None:
            kwargs.setdefault("local_addr", (src, 0))
        return await original(*args, **kwargs)

    loop.create_connection = create_connection  # type: ignore[method-assign]


class Attack:
    """asyncua clients against the face at ``url``."""

    def __init__(self, url: str, directory: Path, server_cert: Path) -> None:
        self.url = url
        self.cert = directory / "client" / "client.der"
        self.key = directory / "client" / "client.pem"
        self.server_cert = server_cert

    async def client(self, password: str) -> Any:
        from asyncua import Client, ua
        from asyncua.crypto.security_policies import SecurityPolicyAes256Sha256RsaPss

        c = Client(self.url, timeout=CLIENT_TIMEOUT_S)
        c.application_uri = CLIENT_URI
        c.set_user("bench")
        c.set_password(password)
        await c.set_security(
            SecurityPolicyAes256Sha256RsaPss,
            str(self.cert),
            str(self.key),
            server_certificate=str(self.server_cert),
            mode=ua.MessageSecurityMode.SignAndEncrypt,
        )
        return c

    async def login(self, password: str, source: str | None, hold_s: float = 0.0) -> str:
        """One login attempt: the status name the face answered (``Good``: got in)."""
        from asyncua import ua

        c = await self.client(password)
        token = _SOURCE.set(source)
        try:
            await c.connect()
        except ua.UaStatusCodeError as e:
            return str(ua.StatusCode(e.code).name)
        except asyncio.CancelledError:
            c.disconnect_socket()
            raise
        except (TimeoutError, OSError, ua.UaError) as e:
            return type(e).__name__
        finally:
            _SOURCE.reset(token)
        try:
            await c.nodes.server_state.read_value()
            await asyncio.sleep(hold_s)
        finally:
            await c.disconnect()
        return "Good"

    async def in_a_row(
        self, passwords: Sequence[str], sources: Sequence[str | None], window_s: float
    ) -> dict[str, Any]:
        """Logins one after another, each waiting for its answer; none started after
        ``window_s``, and one still unanswered then gives up."""
        t0 = time.monotonic()
        end = t0 + window_s
        outcomes: dict[str, int] = {}
        answer_s: list[float] = []
        for password, source in zip(passwords, sources, strict=True):
            left = end - time.monotonic()
            if left <= 0.0:
                break
            t = time.monotonic()
            try:
                name = await asyncio.wait_for(self.login(password, source), left)
            except TimeoutError:
                name = "gave_up_unanswered"
            else:
                answer_s.append(time.monotonic() - t)
            outcomes[name] = outcomes.get(name, 0) + 1
        return {
            "attempts": sum(outcomes.values()),
            "outcomes": outcomes,
            "answer_s": answer_s,
            "wall_s": time.monotonic() - t0,
        }

    async def wave(
        self,
        passwords: Sequence[str],
        sources: Sequence[str | None],
        window_s: float,
        hold_s: float,
    ) -> dict[str, Any]:
        """Logins at once; those unanswered after ``window_s`` give up."""
        t0 = time.monotonic()
        tasks = [
            asyncio.create_task(self.login(p, s, hold_s))
            for p, s in zip(passwords, sources, strict=True)
        ]
        done, pending = await asyncio.wait(tasks, timeout=window_s)
        answered_s = time.monotonic() - t0
        for t in pending:
            t.cancel()
        await asyncio.gather(*pending, return_exceptions=True)
        outcomes: dict[str, int] = {}
        for t in done:
            name = t.result() if t.exception() is None else type(t.exception()).__name__
            outcomes[name] = outcomes.get(name, 0) + 1
        if pending:
            outcomes["gave_up_unanswered"] = len(pending)
        return {"attempts": len(tasks), "outcomes": outcomes, "wall_s": answered_s}


class Reader:
    """The well-behaved SCADA client: every variable in one Read, at 10 Hz."""

    def __init__(self, attack: Attack) -> None:
        self.attack = attack
        self.reads: list[tuple[float, float]] = []  # (end time, duration) s
        self.errors = 0
        self._stop = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._ready = asyncio.Event()

    async def _run(self) -> None:
        from asyncua import ua

        c = await self.attack.client(PASSWORD)
        async with c:
            idx = await c.get_namespace_index("urn:reclaimer-gateway:face")
            root = await c.nodes.objects.get_child([f"{idx}:Reclaimer"])
            nodes = []
            for obj in await root.get_children():
                for var in await obj.get_children():
                    if await var.read_node_class() == ua.NodeClass.Variable:
                        nodes.append(var)
            self._ready.set()
            period = 1.0 / READ_RATE_HZ
            next_t = time.monotonic()
            while not self._stop.is_set():
                t0 = time.monotonic()
                try:
                    await c.read_attributes(nodes)
                except Exception:
                    self.errors += 1
                t1 = time.monotonic()
                self.reads.append((t1, t1 - t0))
                next_t = max(next_t + period, t1)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), max(0.0, next_t - t1))

    async def start(self) -> None:
        self._task = asyncio.create_task(self._run())
        await asyncio.wait_for(self._ready.wait(), 60.0)

    async def stop(self) -> None:
        self._stop.set()
        if self._task is not None:
            await self._task


async def read_until_eof(directory: Path, url: str, server_cert: Path) -> None:
    """The SCADA client's process: read at 10 Hz until stdin closes, then print the reads."""
    logging.basicConfig(level=logging.CRITICAL)
    reader = Reader(Attack(url, directory, server_cert))
    await reader.start()
    print(json.dumps({"ready": True}), flush=True)
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
    await reader.stop()
    print(json.dumps({"reads": reader.reads, "errors": reader.errors}), flush=True)


class Helper:
    """A subprocess of this module (``--serve`` or ``--read``), talked to over stdin/stdout."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bench.face_attack", *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )

    def line(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        text = self.proc.stdout.readline()
        if not text:
            raise RuntimeError(f"the face process ended (exit code {self.proc.wait()})")
        out: dict[str, Any] = json.loads(text)
        return out

    def command(self, cmd: str) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        return self.line()

    def end(self) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write("END\n")
        self.proc.stdin.close()
        out = self.line()
        self.proc.wait(timeout=30)
        return out

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _window(
    face: dict[str, Any], scada: dict[str, Any], t0: float, t1: float
) -> dict[str, float | int | None]:
    """What was measured between t0 and t1 (monotonic, s; one clock for both processes)."""
    stamps = face["stamps"]
    gaps = [b - a for a, b in itertools.pairwise(stamps) if b >= t0 and a <= t1]
    lags = [lag for t, lag in face["lags"] if t0 <= t <= t1]
    reads = [d for t, d in scada["reads"] if t0 <= t <= t1]
    return {
        "seconds": t1 - t0,
        "refreshes": len(gaps),
        "refresh_gap_max_s": max(gaps) if gaps else None,
        "refresh_gap_median_s": statistics.median(gaps) if gaps else None,
        "loop_lag_max_s": max(lags) if lags else None,
        "scada_reads": len(reads),
        "scada_read_max_s": max(reads) if reads else None,
        "scada_read_median_s": statistics.median(reads) if reads else None,
    }


def _delta(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    kinds = set(before.get("refusals", {})) | set(after.get("refusals", {}))
    return {
        "password_checks": after["password_checks"] - before["password_checks"],
        "throttled_logins": after["throttled_logins"] - before["throttled_logins"],
        "refusals": {
            k: after["refusals"].get(k, 0) - before["refusals"].get(k, 0) for k in sorted(kinds)
        },
    }


async def attack(face: Helper, directory: Path, ready: dict[str, Any]) -> dict[str, Any]:
    """Run the phases; return their times, the attacks' outcomes and the server counters."""
    _bind_sources(asyncio.get_running_loop())
    atk = Attack(ready["ready"], directory, Path(ready["pki"]) / "own" / "cert.der")
    phases: dict[str, dict[str, Any]] = {}

    async def phase(name: str, coro: Any) -> None:
        before = face.command("SNAP")
        t0 = time.monotonic()
        outcome = await coro
        t1 = time.monotonic()
        after = face.command("SNAP")
        phases[name] = {
            "t0": t0,
            "t1": t1,
            "attack": outcome,
            "server": _delta(before, after),
            "live_sessions_before": before["live_sessions"],
        }

    await phase("baseline", asyncio.sleep(BASELINE_S))
    wrong = [f"wrong-{i}" for i in range(ATTEMPTS)]
    # Each attacking phase from addresses of its own: the throttle remembers the earlier ones.
    await asyncio.sleep(1.0)
    await phase(
        "a_in_a_row_one_address",
        atk.in_a_row(wrong, ["127.0.0.1"] * ATTEMPTS, ONE_ADDRESS_WINDOW_S),
    )
    await asyncio.sleep(1.0)
    await phase(
        "a_in_a_row_50_addresses",
        atk.in_a_row(wrong, [f"127.0.1.{i + 1}" for i in range(ATTEMPTS)], MANY_ADDRESSES_WINDOW_S),
    )
    await asyncio.sleep(1.0)
    await phase(
        "a_at_once_one_address",
        atk.wave(wrong, ["127.0.3.1"] * ATTEMPTS, ONE_ADDRESS_WINDOW_S, 0.0),
    )
    await asyncio.sleep(1.0)
    await phase(
        "b_concurrent_sessions",
        atk.wave(
            [PASSWORD] * ATTEMPTS,
            ["127.0.2.1"] * ATTEMPTS,
            MANY_ADDRESSES_WINDOW_S,
            SESSIONS_HOLD_S,
        ),
    )
    await asyncio.sleep(0.5)
    return phases


def _verdict(
    name: str,
    window: dict[str, Any],
    limit_s: float,
    target: str,
    proven: str | None,
    baseline: dict[str, Any],
) -> dict[str, Any]:
    gap = window["refresh_gap_max_s"]
    passed = proven is None and gap is not None and gap <= limit_s
    reason = None
    if proven is not None:
        reason = f"the attack was not delivered as planned: {proven}"
    elif gap is None:
        reason = "no refresh at all during the attack"
    elif gap > limit_s:
        reason = (
            f"largest refresh gap {gap:.3f} s > {limit_s:.3f} s "
            f"(baseline's largest {baseline['refresh_gap_max_s']:.3f} s)"
        )
    return {
        "phase": name,
        "target": target,
        "limit_s": limit_s,
        "measured_refresh_gap_max_s": gap,
        "passed": passed,
        "reason": reason,
    }


def main(argv: Sequence[str] | None = None) -> None:
    """Run the benchmark, write logs/bench/face_attack.json, print the headline figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--serve", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--read", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve is not None:
        asyncio.run(serve(args.serve))
        return
    if args.read is not None:
        directory, url, cert = args.read
        asyncio.run(read_until_eof(Path(directory), url, Path(cert)))
        return
    from gateway.face.pki import make_certificate, write_private

    logging.basicConfig(level=logging.CRITICAL)  # the attacking clients' refusals are expected
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="face-attack-") as tmp:
        directory = Path(tmp)
        der, key = make_certificate("bench attacker", CLIENT_URI, server=False, days=2)
        (directory / "client").mkdir()
        (directory / "client" / "client.der").write_bytes(der)
        write_private(directory / "client" / "client.pem", key)
        face = Helper("--serve", str(directory))
        scada: Helper | None = None
        try:
            ready = face.line()
            server_cert = str(Path(ready["pki"]) / "own" / "cert.der")
            scada = Helper("--read", str(directory), ready["ready"], server_cert)
            scada.line()
            phases = asyncio.run(attack(face, directory, ready))
            reads = scada.end()
            measured = face.end()
        finally:
            face.kill()
            if scada is not None:
                scada.kill()
    interval = float(measured["interval_s"])
    windows = {n: _window(measured, reads, p["t0"], p["t1"]) for n, p in phases.items()}
    base = windows["baseline"]
    max_sessions = int(measured["max_sessions"])

    def outcomes(name: str) -> dict[str, int]:
        out: dict[str, int] = phases[name]["attack"]["outcomes"]
        return out

    def server(name: str) -> dict[str, Any]:
        out: dict[str, Any] = phases[name]["server"]
        return out

    proofs: dict[str, str | None] = {}
    o = outcomes("a_in_a_row_one_address")
    proofs["a_in_a_row_one_address"] = (
        None
        if o.get("BadUserAccessDenied", 0) >= 2
        and "Good" not in o
        and server("a_in_a_row_one_address")["throttled_logins"] >= 1
        else f"outcomes {o}, server {server('a_in_a_row_one_address')} (want refusals, throttled)"
    )
    o = outcomes("a_in_a_row_50_addresses")
    proofs["a_in_a_row_50_addresses"] = (
        None
        if o.get("BadUserAccessDenied", 0) == ATTEMPTS
        and server("a_in_a_row_50_addresses")["password_checks"] == ATTEMPTS
        else f"outcomes {o}, server {server('a_in_a_row_50_addresses')} (want {ATTEMPTS} "
        "passwords checked and refused)"
    )
    o = outcomes("a_at_once_one_address")
    proofs["a_at_once_one_address"] = (
        None
        if o.get("BadUserAccessDenied", 0) >= 1 and "Good" not in o
        else f"outcomes {o} (want refusals)"
    )
    o = outcomes("b_concurrent_sessions")
    open_before = int(phases["b_concurrent_sessions"]["live_sessions_before"])
    free = min(ATTEMPTS, max_sessions - open_before)
    proofs["b_concurrent_sessions"] = (
        None
        if o.get("Good", 0) == free and o.get("BadTooManySessions", 0) == ATTEMPTS - free
        else f"outcomes {o} (want {free} in: {max_sessions} sessions at most, the SCADA "
        "client's open; the rest BadTooManySessions)"
    )
    limit_a = interval * (1.0 + TARGET_A_INTERVALS)
    a_target = (
        f"value refresh delayed by at most {TARGET_A_INTERVALS:g} update intervals "
        f"(largest gap <= {limit_a:.2f} s) while {ATTEMPTS} wrong passwords are tried"
    )
    what = {
        "a_in_a_row_one_address": (limit_a, a_target + " in a row from one address (throttled)"),
        "a_in_a_row_50_addresses": (
            limit_a,
            a_target + " in a row, each from another address (all checked: no throttle)",
        ),
        "a_at_once_one_address": (limit_a, a_target + " at once from one address"),
        "b_concurrent_sessions": (
            TARGET_B_GAP_S,
            f"largest refresh gap <= {TARGET_B_GAP_S:g} s while {ATTEMPTS} sessions are opened "
            "at once",
        ),
    }
    targets = {
        name: _verdict(name, windows[name], limit, target, proofs[name], base)
        for name, (limit, target) in what.items()
    }
    report: dict[str, Any] = {
        "benchmark": "face_attack",
        "machine": {"python": sys.version.split()[0], "platform": platform.platform()},
        "setup": (
            "face (shipped defaults) in its own process on a silent virtual bus; asyncua "
            "clients from this process over Aes256Sha256RsaPss SignAndEncrypt with a trusted "
            "certificate; a SCADA client in a third process reading every variable at 10 Hz "
            "throughout"
        ),
        "face": {k: measured[k] for k in ("interval_s", "max_sessions")}
        | {k: measured[k] for k in ("login_delay_initial_s", "login_delay_max_s")},
        "reported_before_the_fix": {
            "source": "issue 20, finding 7 (not measured in this run)",
            "wrong_passwords_50_in_a_row_s": 16.0,
            "refresh_interval_during_wrong_passwords_s": 0.41,
            "refresh_stall_during_50_sessions_s": 9.3,
            "loop_lag_max_during_50_sessions_s": 6.9,
        },
        "windows": windows,
        "attacks": {n: p["attack"] for n, p in phases.items() if n != "baseline"},
        "server_counters": {n: p["server"] for n, p in phases.items()},
        "scada_read_errors": reads["errors"],
        "targets": targets,
        "wall_s": time.monotonic() - t_start,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    for name, w in windows.items():
        print(
            f"{name}: largest refresh gap {w['refresh_gap_max_s']:.3f} s, loop lag max "
            f"{w['loop_lag_max_s']:.3f} s, SCADA read max {w['scada_read_max_s']:.3f} s"
            + (f"; {phases[name]['attack']['outcomes']}" if name != "baseline" else "")
        )
    for name, t in targets.items():
        verdict = "passed" if t["passed"] else f"FAILED ({t['reason']})"
        print(f"target {name}: {t['target']}: {verdict}")


if __name__ == "__main__":
    main()
