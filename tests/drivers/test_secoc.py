"""SecOC-style authentication of the PLC command: CMAC-AES-128 against RFC 4493, the
PLC_AUTH codec and its DBC layout, and verification (pure, the key passed in)."""

from __future__ import annotations

import pickle

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.codecs import Codecs, build_codecs_from_db
from drivers.common import Invalid, load_dbc
from drivers.contracts import Device
from drivers.errors import DriverError
from drivers.plc import PlcCommand, PlcMode
from drivers.secoc import (
    FRESHNESS_MAX,
    MAC_BYTES,
    PlcAuth,
    SecOcKey,
    authenticated_data,
    authenticator,
    verify,
)
from tests.drivers.conftest import DBC, NODES

# RFC 4493, section 4: AES-CMAC test vectors (K, M, T).
RFC4493_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
RFC4493_M = bytes.fromhex(
    "6bc1bee22e409f96e93d7e117393172a"
    "ae2d8a571e03ac9c9eb76fac45af8e51"
    "30c81c46a35ce411e5fbc1191a0a52ef"
    "f69f2445df4f9b17ad2b417be66c3710"
)
RFC4493_VECTORS = [
    (0, "bb1d6929e95937287fa37d129b756746"),
    (16, "070a16b46b4d4144f79bdd9dd04a287c"),
    (40, "dfa66747de9ae63030ca32611497c827"),
    (64, "51f0bebf7e3b9d92fc49741779363cfe"),
]
KEY = SecOcKey(bytes(range(16)))


@pytest.mark.parametrize(("length", "tag"), RFC4493_VECTORS)
def test_cmac_matches_rfc4493(length: int, tag: str) -> None:
    key = SecOcKey(RFC4493_KEY)
    assert key.cmac(RFC4493_M[:length]).hex() == tag


def test_truncated_mac_is_the_first_four_cmac_bytes() -> None:
    key = SecOcKey(RFC4493_KEY)
    data = bytes(range(8))
    full = key.cmac(authenticated_data(0x1C0, data, 7))
    assert authenticator(key, 0x1C0, data, 7) == full[:MAC_BYTES]
    assert authenticated_data(0x1C0, data, 7) == b"\x01\xc0" + data + b"\x00\x00\x00\x07"


def test_the_key_is_never_shown_nor_pickled() -> None:
    secret = bytes.fromhex("00112233445566778899aabbccddeeff")
    key = SecOcKey(secret)
    for text in (repr(key), str(key), f"{key}", repr([key])):
        assert secret.hex() not in text.lower() and "hidden" in text
    with pytest.raises(TypeError):
        pickle.dumps(key)


@pytest.mark.parametrize("n", [0, 15, 17, 32])
def test_a_key_must_be_16_bytes(n: int) -> None:
    with pytest.raises(DriverError, match="16"):
        SecOcKey(bytes(n))


def test_plc_auth_layout_and_id(codecs: Codecs) -> None:
    db = load_dbc(str(DBC))
    msg = db.get_message_by_name("PLC_AUTH")
    assert msg.frame_id == 0x2C0 and msg.length == 8  # PLC TPDO2: 0x280 + PLC node 0x40
    sig = {s.name: (s.start, s.length, s.byte_order, s.is_signed) for s in msg.signals}
    assert sig == {
        "Freshness": (0, 32, "little_endian", False),
        "Mac": (32, 32, "little_endian", False),
    }
    assert codecs.plc_auth.frame_id == 0x2C0
    assert codecs.routes[0x2C0][0] == Device.PLC_AUTH
    # it collides with no other DBC message at the default node ids ...
    others = [m.frame_id for m in db.messages if m.name != "PLC_AUTH"]
    assert 0x2C0 not in others
    # ... nor with any COB-ID the codecs build for other node ids
    for plc in (1, 2, 64, 127):
        nodes = {**NODES, "plc": plc}
        if list(nodes.values()).count(plc) > 1:
            continue
        c = build_codecs_from_db(db, nodes, 1 << 18)
        assert c.plc_auth.frame_id == 0x280 + plc
        assert sum(1 for fid in c.routes if fid == c.plc_auth.frame_id) == 1


def test_filters_leave_plc_auth_out_without_authentication(codecs: Codecs) -> None:
    ids = {f["can_id"] for f in codecs.filters(plc_auth=False)}
    assert 0x2C0 not in ids and 0x1C0 in ids
    assert 0x2C0 in {f["can_id"] for f in codecs.filters()}


@given(
    freshness=st.integers(0, FRESHNESS_MAX),
    mac=st.binary(min_size=4, max_size=4),
    t=st.floats(0.0, 1e6),
)
def test_plc_auth_roundtrip(codecs: Codecs, freshness: int, mac: bytes, t: float) -> None:
    msg = codecs.plc_auth.encode(PlcAuth(t, freshness, mac))
    assert msg.arbitration_id == 0x2C0 and msg.dlc == 8
    assert bytes(msg.data) == freshness.to_bytes(4, "little") + mac  # MAC bytes in order
    assert codecs.plc_auth.decode(msg) == PlcAuth(t, freshness, mac)


def test_plc_auth_decode_rejects_bad_frames(codecs: Codecs) -> None:
    short = can.Message(arbitration_id=0x2C0, data=bytes(4), is_extended_id=False)
    assert isinstance(codecs.plc_auth.decode(short), Invalid)
    with pytest.raises(DriverError):
        codecs.plc_auth.encode(PlcAuth(0.0, 1, b"\x00" * 3))
    with pytest.raises(DriverError):
        codecs.plc_auth.encode(PlcAuth(0.0, FRESHNESS_MAX + 1, b"\x00" * 4))


def _command(codecs: Codecs, counter: int = 3, mode: PlcMode = PlcMode.AUTO) -> can.Message:
    return codecs.plc_command.encode(PlcCommand(1.0, mode, 2000.0, 0.0, False, False, counter))


def test_sign_then_verify(codecs: Codecs) -> None:
    cmd = _command(codecs)
    auth = codecs.plc_auth.decode(codecs.plc_auth.sign(KEY, cmd, 41))
    assert isinstance(auth, PlcAuth) and auth.freshness == 41
    data = bytes(cmd.data)
    assert verify(KEY, cmd.arbitration_id, data, 41, auth.mac)
    # any change of id, data, freshness, MAC or key fails
    assert not verify(KEY, 0x1C1, data, 41, auth.mac)
    assert not verify(KEY, cmd.arbitration_id, bytes(_command(codecs, 4).data), 41, auth.mac)
    assert not verify(KEY, cmd.arbitration_id, data, 42, auth.mac)
    assert not verify(KEY, cmd.arbitration_id, data, 41, bytes(b ^ 1 for b in auth.mac))
    assert not verify(SecOcKey(bytes(16)), cmd.arbitration_id, data, 41, auth.mac)
    assert not verify(KEY, cmd.arbitration_id, data, 41, auth.mac[:3])
    assert not verify(KEY, cmd.arbitration_id, data, -1, auth.mac)


@given(flip=st.integers(0, 63))
def test_any_bit_flip_of_the_command_fails_verification(codecs: Codecs, flip: int) -> None:
    cmd = _command(codecs, mode=PlcMode.STOP)
    mac = authenticator(KEY, cmd.arbitration_id, bytes(cmd.data), 9)
    forged = bytearray(cmd.data)
    forged[flip // 8] ^= 1 << (flip % 8)
    assert not verify(KEY, cmd.arbitration_id, bytes(forged), 9, mac)
