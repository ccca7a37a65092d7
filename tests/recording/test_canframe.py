"""/can/frames: the fast record encoder, the standard ROS 2 decoder and ours agree."""

from __future__ import annotations

import struct
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from gateway.errors import RecordingError
from gateway.recording.canframe import (
    CAN_FRAME_MSGDEF,
    CAN_FRAME_SCHEMA_NAME,
    Direction,
    FrameRecordEncoder,
    decode_frame,
    frame_to_message,
    split_timestamp,
)

STD = generate_dynamic(CAN_FRAME_SCHEMA_NAME, CAN_FRAME_MSGDEF)[CAN_FRAME_SCHEMA_NAME]

frames = st.fixed_dictionaries(
    {
        "ts": st.floats(0.0, 2**31 - 1, allow_nan=False),  # builtin_interfaces/Time: int32 s
        "aid": st.integers(0, 2**29 - 1),
        "ext": st.booleans(),
        "rtr": st.booleans(),
        "err": st.booleans(),
        "fd": st.booleans(),
        "brs": st.booleans(),
        "esi": st.booleans(),
        "dir": st.sampled_from([Direction.RX, Direction.TX]),
        "dlc": st.integers(0, 64),
        "data": st.binary(max_size=64),
        "channel": st.sampled_from(["", "c", "can0", "vcan12", "can_fd_long_name"]),
        "seq": st.integers(0, 2**32 - 1),
    }
)


@settings(max_examples=300, deadline=None)
@given(frames)
def test_record_decodes_with_the_standard_decoder(f: dict[str, Any]) -> None:
    enc = FrameRecordEncoder(7)
    log_ns, rec = enc.pack(
        f["ts"],
        f["aid"],
        f["ext"],
        f["rtr"],
        f["err"],
        f["fd"],
        f["brs"],
        f["esi"],
        f["dir"],
        f["dlc"],
        f["data"],
        f["channel"],
        f["seq"],
    )
    op, length, cid, seq, lt, pt = struct.unpack_from("<BQHIQQ", rec)
    assert (op, length, cid, seq, lt, pt) == (5, len(rec) - 9, 7, f["seq"], log_ns, log_ns)
    payload = rec[31:]
    m = STD(payload)
    assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == log_ns
    assert abs(log_ns - f["ts"] * 1e9) <= max(1.0, f["ts"] * 1e9 * 2**-52)
    assert m.header.frame_id == f["channel"]
    assert (m.id, m.is_rtr, m.is_extended, m.is_error, m.dlc, m.data) == (
        f["aid"],
        f["rtr"],
        f["ext"],
        f["err"],
        f["dlc"],
        f["data"],
    )
    assert (m.is_fd, m.bitrate_switch, m.error_state_indicator, m.direction) == (
        f["fd"],
        f["brs"],
        f["esi"],
        int(f["dir"]),
    )
    ours = decode_frame(payload)
    assert (ours.sec, ours.nanosec) == (m.header.stamp.sec, m.header.stamp.nanosec)
    assert (ours.channel, ours.id, ours.data, ours.direction, ours.dlc) == (
        m.header.frame_id,
        m.id,
        m.data,
        m.direction,
        m.dlc,
    )
    # and byte-identical to mcap_ros2's own encoder of the same message
    std_enc = serialize_dynamic(CAN_FRAME_SCHEMA_NAME, CAN_FRAME_MSGDEF)[CAN_FRAME_SCHEMA_NAME]
    d = {k: getattr(m, k) for k in m.__slots__}
    d["header"] = {
        "stamp": {"sec": m.header.stamp.sec, "nanosec": m.header.stamp.nanosec},
        "frame_id": m.header.frame_id,
    }
    assert std_enc(d) == payload


@pytest.mark.parametrize("ts", [1_765_500_000.123456789, 0.5, 1e9 - 1e-7, 1_765_500_000.9999999999])
def test_timestamp_round_trip_is_exact_for_epoch_times(ts: float) -> None:
    log_ns, sec, nsec = split_timestamp(ts)
    assert 0 <= nsec < 10**9 and sec * 10**9 + nsec == log_ns
    if ts > 1e9:
        assert sec + nsec * 1e-9 == ts  # epoch floats have ~240 ns resolution: exact
    assert abs((sec + nsec * 1e-9) - ts) <= 1e-9


def test_frame_to_message_preserves_everything() -> None:
    enc = FrameRecordEncoder(1)
    _, rec = enc.pack(
        1_765_500_000.25,
        0x1ABCDE,
        True,
        False,
        False,
        True,
        True,
        False,
        Direction.TX,
        12,
        bytes(range(12)),
        "can1",
        0,
    )
    msg = frame_to_message(decode_frame(rec[31:]))
    expected = can.Message(
        timestamp=1_765_500_000.25,
        arbitration_id=0x1ABCDE,
        is_extended_id=True,
        is_fd=True,
        bitrate_switch=True,
        data=bytes(range(12)),
        channel="can1",
        is_rx=False,
    )
    assert msg.equals(expected, timestamp_delta=0)
    assert msg.is_rx is False


def test_corrupt_payload_raises_recording_error() -> None:
    enc = FrameRecordEncoder(1)
    _, rec = enc.pack(1.0, 1, False, False, False, False, False, False, 0, 8, b"x" * 8, "can0", 0)
    with pytest.raises(RecordingError):
        decode_frame(rec[31:-6])
    with pytest.raises(RecordingError):
        decode_frame(b"\x00\x00\x00\x00" + rec[35:])
