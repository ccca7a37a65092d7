"""/can/frames: the fast encoders, the standard ROS 2 decoder and ours agree (format 1: one
CanFrame per message, still read; format 2: CanFrameBatch, written)."""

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
    CAN_FRAME_BATCH_MSGDEF,
    CAN_FRAME_BATCH_SCHEMA_NAME,
    CAN_FRAME_MSGDEF,
    CAN_FRAME_SCHEMA_NAME,
    MAX_STAMP_NS,
    Direction,
    FrameBatcher,
    FrameRecordEncoder,
    decode_frame,
    decode_frame_batch,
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


# ------------------------------------------------------------------ format 2: CanFrameBatch

BATCH_STD = generate_dynamic(CAN_FRAME_BATCH_SCHEMA_NAME, CAN_FRAME_BATCH_MSGDEF)[
    CAN_FRAME_BATCH_SCHEMA_NAME
]

batch_frames = st.lists(
    st.fixed_dictionaries(
        {
            # ns around t0: any two frames lie within 250 ms of each other (the batch span below),
            # so every frame goes into the one batch whatever order the lanes deliver them in
            "dt": st.integers(-125_000_000, 125_000_000),
            "aid": st.integers(0, 2**29 - 1),
            "flags": st.lists(st.booleans(), min_size=6, max_size=6),
            "dir": st.sampled_from([Direction.RX, Direction.TX]),
            "dlc": st.integers(0, 64),
            "data": st.binary(max_size=64),
        }
    ),
    min_size=1,
    max_size=40,
)


@settings(max_examples=200, deadline=None)
@given(
    batch_frames,
    st.integers(200_000_000, MAX_STAMP_NS - 200_000_000),
    st.sampled_from(["", "c", "can0", "vcan12", "can_fd_long_name"]),
)
def test_batch_decodes_with_the_standard_decoder(
    fs: list[dict[str, Any]], t0: int, channel: str
) -> None:
    batcher = FrameBatcher(max_frames=1000, max_span_ns=250_000_000)
    b = batcher.batch(channel)
    want = []
    for f in fs:
        rtr, ext, err, fd, brs, esi = f["flags"]
        t = t0 + f["dt"]
        assert batcher.add(b, t, f["aid"], rtr, ext, err, f["dlc"], fd, brs, esi, f["dir"],
                           f["data"]) is None  # fmt: skip
        want.append((t, f["aid"], rtr, ext, err, f["dlc"], fd, brs, esi, int(f["dir"]), f["data"]))
    ((log_ns, payload, n),) = batcher.drain()
    assert n == len(fs) and log_ns == t0 + fs[0]["dt"]
    std = BATCH_STD(payload)  # the standard ROS 2 CDR decoder
    assert std.header.frame_id == channel
    base = std.header.stamp.sec * 1_000_000_000 + std.header.stamp.nanosec
    assert base == log_ns
    got_std = [
        (base + e.offset_ns, e.id, e.is_rtr, e.is_extended, e.is_error, e.dlc, e.is_fd,
         e.bitrate_switch, e.error_state_indicator, e.direction, bytes(e.data))
        for e in std.frames
    ]  # fmt: skip
    assert got_std == want
    ours = decode_frame_batch(payload)
    assert [
        (d.sec * 1_000_000_000 + d.nanosec, d.id, d.is_rtr, d.is_extended, d.is_error, d.dlc,
         d.is_fd, d.bitrate_switch, d.error_state_indicator, d.direction, d.data)
        for d in ours
    ] == want  # fmt: skip
    assert all(d.channel == channel for d in ours)
    # and the standard encoder's bytes decode with ours
    ser = serialize_dynamic(CAN_FRAME_BATCH_SCHEMA_NAME, CAN_FRAME_BATCH_MSGDEF)[
        CAN_FRAME_BATCH_SCHEMA_NAME
    ]
    again = decode_frame_batch(ser(std))
    assert [(d.id, d.data, d.nanosec) for d in again] == [(d.id, d.data, d.nanosec) for d in ours]


def test_batcher_closes_on_count_and_span_either_way() -> None:
    batcher = FrameBatcher(max_frames=3, max_span_ns=1_000_000)
    b = batcher.batch("can0")
    t0 = 1_765_500_000 * 1_000_000_000
    args = (False, False, False, 1, False, False, False, 0, b"\x01")
    out = [batcher.add(b, t0 + i, 0x10 + i, *args) for i in range(4)]
    assert out[:3] == [None, None, None] and out[3] is not None and out[3][2] == 3
    assert batcher.add(b, t0 - 1_000_001, 1, *args) is not None  # more than the span, earlier
    assert batcher.add(b, t0 - 1_000_001 + 1_000_000, 2, *args) is None  # just inside it
    with pytest.raises(RecordingError, match=r"1970\.\.2038"):
        batcher.add(b, -1, 1, *args)
    with pytest.raises(RecordingError, match=r"1970\.\.2038"):
        batcher.add(b, MAX_STAMP_NS + 1, 1, *args)
    assert batcher.pending_frames == 2 and batcher.discard() == 2 and batcher.drain() == []


def test_corrupt_batch_is_a_clear_error() -> None:
    batcher = FrameBatcher()
    b = batcher.batch("can0")
    batcher.add(b, 10**18, 1, False, False, False, 8, False, False, False, 0, bytes(8))
    ((_, payload, _),) = batcher.drain()
    assert len(decode_frame_batch(payload)) == 1
    with pytest.raises(RecordingError, match=r"corrupt CanFrameBatch|truncated"):
        decode_frame_batch(payload[:-8])
    with pytest.raises(RecordingError, match="little-endian"):
        decode_frame_batch(b"\x00\x00\x00\x00" + payload[4:])
