"""The face and a SCADA-like client, in one helper process of the loop benchmark.

``python -m bench._face_helper DIR [--cpus 0,1] [--nice 10] [--policy batch]``: a UDP relay
on 127.0.0.1 (the benchmark's feeder forwards our frames to it, standing for the kernel's
fan-out of a real CAN interface to every socket) puts them on a virtual channel; the face
(``gateway.face.service.Face``, OPC UA + Prometheus on loopback, ephemeral ports) listens
there; an asyncua client logged in over
Aes256Sha256RsaPss/SignAndEncrypt reads every variable at 10 Hz in one Read request.

Protocol with the benchmark: prints ``READY <udp port>`` once the client reads, then runs
until stdin closes, then prints one JSON line of counters.

``--cpus``, ``--nice`` and ``--policy`` place the process as its systemd unit would
(``CPUAffinity=``, ``Nice=``, ``CPUSchedulingPolicy=``), before any thread starts, so that
every thread inherits the placement; a placement the OS refuses is one line on stderr and
exit 2.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import socket
import struct
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import can

if TYPE_CHECKING:
    from gateway.sim.composed import SimGatewayConfig

FRAME = struct.Struct("<IB8s")
"""One relayed frame: arbitration id, DLC, data."""

READ_RATE_HZ = 10.0


def relay(sock: socket.socket, bus: can.BusABC, stop: threading.Event, count: list[int]) -> None:
    """UDP datagrams -> frames on the virtual bus."""
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            data = sock.recv(64)
        except TimeoutError:
            continue
        except OSError:
            return
        arb, dlc, payload = FRAME.unpack(data)
        bus.send(can.Message(arbitration_id=arb, data=payload[:dlc], is_extended_id=False))
        count[0] += 1


def face_config(
    directory: Path, password: str, channel: str, prometheus: dict[str, object]
) -> SimGatewayConfig:
    """The shipped config with the face on 127.0.0.1: OPC UA on a free port, its PKI and cache
    in ``directory``, one user ``bench`` with ``password``, ``prometheus`` over its section,
    the bus on the virtual ``channel`` (the benchmarks' face, :mod:`bench.face_attack` too)."""
    from gateway.face.auth import hash_password
    from gateway.sim.composed import load_sim_config, parse_sim_config

    shipped = load_sim_config()  # config/reclaimer.yaml carries the simulated plant's section
    data = shipped.model_dump(mode="json")
    # The shipped face section with only what the benchmark needs changed (its session limit,
    # login delays and refresh interval stay the shipped ones).
    face = data["face"]
    face |= {"enabled": True, "bind_address": "127.0.0.1"}
    face["opcua"] |= {
        "port": 0,
        "pki_directory": str(directory / "pki"),
        "address_space_cache": str(directory / "cache"),
        "users": [{"name": "bench", "password_hash": hash_password(password)}],
        "users_file": None,
    }
    face["prometheus"] |= prometheus
    data["bus"]["channel"] = channel
    return parse_sim_config(data, base_dir=shipped.base_dir)


async def main(directory: Path) -> dict[str, float]:
    from asyncua import Client, ua
    from asyncua.crypto.security_policies import SecurityPolicyAes256Sha256RsaPss

    from gateway.face.opcua import OBJECT_NAMES
    from gateway.face.pki import make_certificate, write_private
    from gateway.face.service import Face

    logging.basicConfig(level=logging.ERROR)
    password = "bench-password"
    cfg = face_config(directory, password, "bench-face", {"port": 0})
    der, key = make_certificate("bench client", "urn:bench:client", server=False, days=2)
    (directory / "client").mkdir(parents=True, exist_ok=True)
    (directory / "client" / "c.der").write_bytes(der)
    write_private(directory / "client" / "c.pem", key)

    relay_bus = can.Bus(interface="virtual", channel="bench-face", ignore_config=True)
    face_bus = can.Bus(interface="virtual", channel="bench-face", ignore_config=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    stop_relay = threading.Event()
    relayed = [0]
    t = threading.Thread(target=relay, args=(sock, relay_bus, stop_relay, relayed), daemon=True)
    t.start()
    face = Face(cfg, face_bus)
    stop = asyncio.Event()
    reads = errors = 0
    try:
        await face.start()
        (cfg.face_pki_dir / "trusted" / "c.der").write_bytes(der)
        runner = asyncio.create_task(face.run(stop))
        assert face.endpoint_url is not None
        client = Client(face.endpoint_url, timeout=10)
        client.application_uri = "urn:bench:client"
        client.set_user("bench")
        client.set_password(password)
        await client.set_security(
            SecurityPolicyAes256Sha256RsaPss,
            str(directory / "client" / "c.der"),
            str(directory / "client" / "c.pem"),
            server_certificate=str(cfg.face_pki_dir / "own" / "cert.der"),
            mode=ua.MessageSecurityMode.SignAndEncrypt,
        )
        async with client:
            idx = await client.get_namespace_index(cfg.face.opcua.application_uri)
            nodes = [
                client.get_node(ua.NodeId(f"{OBJECT_NAMES[s.device]}.{s.browse}", idx))
                for s in face.specs
            ]
            print(f"READY {sock.getsockname()[1]}", flush=True)
            eof = asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
            period = 1.0 / READ_RATE_HZ
            next_t = time.monotonic()
            t0 = next_t
            while not eof.done():
                try:
                    await client.read_attributes(nodes)
                    reads += 1
                except Exception:
                    errors += 1
                next_t += period
                now = time.monotonic()
                if now - next_t > period:
                    next_t = now  # stopped (SIGSTOP between segments): no catch-up burst
                await asyncio.sleep(max(0.0, next_t - now))
            elapsed = time.monotonic() - t0
        stop.set()
        await runner
    finally:
        await face.stop()
        stop_relay.set()
        sock.close()
        t.join(timeout=2.0)
        relay_bus.shutdown()
        face_bus.shutdown()
    return {
        "variables_read_per_request": float(len(face.specs)),
        "client_reads": float(reads),
        "client_run_s": elapsed,
        "client_read_errors": float(errors),
        "frames_relayed": float(relayed[0]),
        "face_frames": float(face.state.frames),
    }


POLICIES = {"other": os.SCHED_OTHER, "batch": os.SCHED_BATCH, "idle": os.SCHED_IDLE}
"""``CPUSchedulingPolicy=`` values a helper may be given (the non-realtime ones)."""


def place(cpus: set[int] | None, nice: int | None, policy: str | None) -> None:
    """Place the calling thread (and every thread it starts): CPU affinity, scheduling policy,
    then nice (kept by SCHED_BATCH / SCHED_IDLE). Raises OSError or ValueError if refused."""
    if cpus is not None:
        os.sched_setaffinity(0, cpus)
    if policy is not None:
        os.sched_setscheduler(0, POLICIES[policy], os.sched_param(0))
    if nice is not None:
        os.setpriority(os.PRIO_PROCESS, 0, nice)


def cpu_set(text: str) -> set[int]:
    """``"0,2"`` -> {0, 2} (argparse type)."""
    try:
        return {int(c) for c in text.split(",")}
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated CPU list: {text!r}") from None


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="face + OPC UA client for bench.loop")
    parser.add_argument("directory", type=Path)
    parser.add_argument("--cpus", type=cpu_set, default=None, help="CPU affinity, e.g. 0,1")
    parser.add_argument("--nice", type=int, default=None, help="nice value")
    parser.add_argument("--policy", choices=sorted(POLICIES), default=None)
    args = parser.parse_args()
    try:
        place(args.cpus, args.nice, args.policy)
    except (OSError, ValueError) as e:
        print(f"placement refused: {e}", file=sys.stderr)
        sys.exit(2)
    out = asyncio.run(main(args.directory))
    print(json.dumps(out), flush=True)
