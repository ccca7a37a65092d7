"""The face's systemd unit: beside the gateway's, hardened, with network families only here."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from tests.test_systemd import UNIT as GATEWAY_UNIT
from tests.test_systemd import one, parse_unit, words

UNIT = GATEWAY_UNIT.parent / "reclaimer-gateway-face.service"


def test_face_unit_is_separate_and_hardened() -> None:
    unit = parse_unit(UNIT)
    svc = unit["Service"]
    assert one(svc, "Type") == "notify"
    assert one(svc, "ExecStart") == (
        "/opt/reclaimer-gateway/.venv/bin/reclaimer-gateway face"
        " --config /etc/reclaimer-gateway/reclaimer.yaml"
    )
    assert one(svc, "Restart") == "on-failure"
    assert one(svc, "User") == "reclaimer-face"  # not the gateway's user
    assert one(svc, "User") != one(parse_unit(GATEWAY_UNIT)["Service"], "User")
    assert one(svc, "UMask") == "0077"
    assert one(svc, "StateDirectory") == "reclaimer-gateway-face"
    assert one(svc, "StateDirectoryMode") == "0700"
    assert words(svc, "CapabilityBoundingSet") == set()  # no capability at all
    assert words(svc, "RestrictAddressFamilies") == {
        "AF_CAN",
        "AF_UNIX",
        "AF_NETLINK",
        "AF_INET",
        "AF_INET6",
    }
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "PrivateDevices"):
        assert one(svc, key) == "yes", key
    assert one(svc, "ProtectSystem") == "strict"
    assert svc.get("PrivateNetwork", ["no"]) == ["no"]  # would hide can0
    assert int(one(svc, "Nice")) > 0  # yields the CPU to the control loop
    # Ordered after the gateway but not bound to it: it survives the gateway's restarts.
    u = unit["Unit"]
    assert "reclaimer-gateway.service" in words(u, "After")
    for key in ("Requires", "BindsTo", "PartOf", "Requisite"):
        assert "reclaimer-gateway.service" not in words(u, key)
    assert one(unit["Install"], "WantedBy") == "multi-user.target"
    # The gateway's own unit still has no network family.
    gw = parse_unit(GATEWAY_UNIT)["Service"]
    assert not {w for w in words(gw, "RestrictAddressFamilies") if w.startswith("AF_INET")}


def test_face_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd)")
    exe = one(parse_unit(UNIT)["Service"], "ExecStart").split()[0]
    root = tmp_path / "root"
    fake = root / exe.lstrip("/")
    fake.parent.mkdir(parents=True)
    fake.write_text("#!/bin/sh\nexit 0\n", encoding="utf-8")
    fake.chmod(0o755)
    units = root / "etc" / "systemd" / "system"
    units.mkdir(parents=True)
    shutil.copy(UNIT, units / UNIT.name)
    proc = subprocess.run(
        [tool, "verify", f"--root={root}", "--recursive-errors=no", "--man=no", UNIT.name],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    output = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 0, output
    assert output == "", f"systemd-analyze warnings: {output}"
