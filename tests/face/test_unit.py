"""The face's systemd unit: beside the gateway's, hardened, with network families only here."""

from __future__ import annotations

from pathlib import Path

from tests.test_systemd import UNIT as GATEWAY_UNIT
from tests.test_systemd import one, parse_unit, systemd_verify, words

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
    systemd_verify(UNIT, tmp_path)
