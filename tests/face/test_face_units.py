"""The face's pieces on their own: config section, password hashes, users file, PKI
permissions, counter unwrapping, the CLI when the face is off."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from gateway.errors import ConfigError
from gateway.face.auth import (
    UserTable,
    hash_password,
    load_users,
    parse_users_file,
    verify_password,
)
from gateway.face.model import Unwrapper
from gateway.face.pki import PkiError, ensure_pki
from gateway.sim.composed import load_sim_config, parse_sim_config

ROOT = Path(__file__).resolve().parents[2]


def _with_face(face: dict[str, object]) -> dict[str, object]:
    data = load_sim_config().model_dump(mode="json")
    data["face"] = face
    return data


def problems(face: dict[str, object]) -> list[str]:
    with pytest.raises(ConfigError) as e:
        parse_sim_config(_with_face(face))
    return e.value.problems


def test_face_is_off_by_default_and_bound_to_localhost() -> None:
    f = load_sim_config().face
    assert not f.enabled and f.bind_address == "127.0.0.1"
    assert set(f.opcua.security_policies) <= {"Basic256Sha256", "Aes256Sha256RsaPss"}


def test_face_config_errors_name_their_path(password_hash: str) -> None:
    user = {"name": "scada", "password_hash": password_hash}
    assert any(p.startswith("face.bind_address:") for p in problems({"bind_address": "plant"}))
    assert any(
        p.startswith("face.opcua.security_policies")
        for p in problems({"opcua": {"security_policies": ["None"]}})
    )
    bad_hash = problems({"opcua": {"users": [{"name": "x", "password_hash": "hunter2"}]}})
    assert any(p.startswith("face.opcua.users[0].password_hash:") for p in bad_hash)
    assert not any("hunter2" in p for p in bad_hash)  # a pasted password is never echoed
    assert any("listed twice" in p for p in problems({"opcua": {"users": [user, user]}}))
    assert any(
        p.startswith("face.prometheus.port")
        for p in problems({"opcua": {"port": 4840}, "prometheus": {"port": 4840}})
    )
    assert any(
        p.startswith("face.no_communication_after_s")
        for p in problems({"stale_after_s": 5.0, "no_communication_after_s": 1.0})
    )
    assert any(p.startswith("face.opcua.unknown") for p in problems({"opcua": {"unknown": 1}}))
    ok = parse_sim_config(_with_face({"enabled": True, "opcua": {"users": [user]}}))
    assert ok.face.enabled


def test_password_hashes() -> None:
    h = hash_password("s3cret-pass", ln=10)
    assert h.startswith("$scrypt$ln=10,r=8,p=1$") and "s3cret" not in h
    assert verify_password("s3cret-pass", h)
    assert not verify_password("s3cret-pasS", h)
    assert hash_password("s3cret-pass", ln=10) != h  # salted
    for broken in ("", "$scrypt$ln=99,r=8,p=1$AAAA$BBBB", h[:-4], h.replace("scrypt", "md5")):
        assert not verify_password("s3cret-pass", broken)
    table = UserTable({"scada": h})
    assert table.check("scada", "s3cret-pass")
    assert not table.check("nobody", "s3cret-pass") and not table.check(None, None)


def test_users_file(tmp_path: Path, password_hash: str) -> None:
    f = tmp_path / "users"
    f.write_text(f"# SCADA logins\n\nhistorian:{password_hash}\n", encoding="utf-8")
    table = load_users([("scada", password_hash)], f)
    assert set(table.hashes) == {"scada", "historian"}
    with pytest.raises(ConfigError) as e:
        parse_users_file("ops:not-a-hash\nnocolon\nops2:" + password_hash, "users")
    assert e.value.problems[0].startswith("users:1:") and "not-a-hash" not in e.value.problems[0]
    assert e.value.problems[1].startswith("users:2:")
    with pytest.raises(ConfigError):
        load_users([("historian", password_hash)], f)  # defined twice
    with pytest.raises(ConfigError):
        load_users([], tmp_path / "missing")


def test_pki_is_private_and_a_leaked_key_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "pki"
    pki, created = ensure_pki(root, "urn:x:face", "127.0.0.1", days=10, key_bits=2048)
    assert created
    for d in (pki.root, pki.own, pki.trusted, pki.rejected):
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
    assert stat.S_IMODE(pki.key.stat().st_mode) == 0o600
    cert = pki.cert.read_bytes()
    _, again = ensure_pki(root, "urn:x:face", "127.0.0.1", days=10, key_bits=2048)
    assert not again and pki.cert.read_bytes() == cert  # made once, kept
    os.chmod(pki.key, 0o644)
    with pytest.raises(PkiError, match="0644"):
        ensure_pki(root, "urn:x:face", "127.0.0.1", days=10, key_bits=2048)


def test_unwrapper_wraps_and_detects_a_restart() -> None:
    u = Unwrapper(256, max_rate_per_s=75.0)
    assert u.update(250, 0.0) == 250
    assert u.update(4, 1.0) == 260  # wrapped: +10
    assert u.update(20, 2.0) == 276
    assert u.update(3, 3.0) == 279  # 239 in 1 s is implausible: a restart, counted from 0
    assert u.restarts == 1


def test_cli_face_off_and_hash_password() -> None:
    exe = [sys.executable, "-m", "gateway", "face"]
    off = subprocess.run(exe, capture_output=True, text=True, timeout=120, check=False, cwd=ROOT)
    assert off.returncode == 0 and "disabled" in off.stdout
    out = subprocess.run(
        [*exe, "--hash-password"],
        input="a long password\n",
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=ROOT,
    )
    assert out.returncode == 0
    h = out.stdout.strip()
    assert verify_password("a long password", h) and "a long password" not in out.stdout
