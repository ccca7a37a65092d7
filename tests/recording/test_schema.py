"""Schemas: our CDR encoder agrees with mcap_ros2's standard decoder, and round-trips."""

from __future__ import annotations

import dataclasses
import enum
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from drivers.encoder import EncoderReading
from drivers.heartbeat import Heartbeat
from drivers.loadcell import LoadCellReading
from drivers.plc import PlcCommand
from drivers.valve import ValveStatus
from gateway.errors import RecordingError
from gateway.recording.schema import Field, MessageSchema, schema_from_dataclass, schema_from_msgdef
from gateway.recording.schemas import CONTROL_TICK_SCHEMA, SAFETY_EVENT_SCHEMA
from gateway.recording.sink import RECORDER_STATUS_SCHEMA

ALL = MessageSchema(
    "test_msgs/msg/All",
    [
        Field("b", "bool"),
        Field("u8", "uint8"),
        Field("s", "string", "a string"),
        Field("i16", "int16"),
        Field("f64", "float64", "[t/h]"),
        Field("i8", "int8"),
        Field("u64", "uint64"),
        Field("f32", "float32"),
        Field("i32", "int32"),
        Field("u16", "uint16"),
        Field("i64", "int64"),
        Field("u32", "uint32"),
        Field("raw", "uint8[]"),
        Field("xs", "float64[]"),
        Field("ns", "int16[]"),
        Field("names", "string[]"),
        Field("last", "uint8"),
    ],
    doc="every supported field type, misaligned on purpose",
)

_text = st.text(
    st.characters(blacklist_categories=["Cs"], blacklist_characters="\x00"), max_size=12
)
values = st.fixed_dictionaries(
    {
        "b": st.booleans(),
        "u8": st.integers(0, 255),
        "s": _text,
        "i16": st.integers(-(2**15), 2**15 - 1),
        "f64": st.floats(allow_nan=False),
        "i8": st.integers(-128, 127),
        "u64": st.integers(0, 2**64 - 1),
        "f32": st.floats(width=32, allow_nan=False),
        "i32": st.integers(-(2**31), 2**31 - 1),
        "u16": st.integers(0, 2**16 - 1),
        "i64": st.integers(-(2**63), 2**63 - 1),
        "u32": st.integers(0, 2**32 - 1),
        "raw": st.binary(max_size=20),
        "xs": st.lists(st.floats(allow_nan=False), max_size=5),
        "ns": st.lists(st.integers(-(2**15), 2**15 - 1), max_size=5),
        "names": st.lists(_text, max_size=4),
        "last": st.integers(0, 255),
    }
)


def _standard_decode(schema: MessageSchema, data: bytes) -> dict[str, object]:
    decoder = generate_dynamic(schema.name, schema.msgdef())[schema.name]
    msg = decoder(data)
    return {f: getattr(msg, f) for f in schema.field_names}


@settings(max_examples=150, deadline=None)
@given(values)
def test_encoding_matches_the_standard_decoder_and_encoder(v: dict[str, object]) -> None:
    data = ALL.encode(v)
    assert _standard_decode(ALL, data) == v
    assert ALL.decode(data) == v
    # byte-identical to mcap_ros2's own encoder
    assert serialize_dynamic(ALL.name, ALL.msgdef())[ALL.name](v) == data


def test_objects_with_attributes_encode_like_dicts() -> None:
    @dataclasses.dataclass
    class Two:
        a: float
        s: str

    schema = MessageSchema("t/msg/Two", [Field("a", "float64"), Field("s", "string")])
    assert schema.encode(Two(1.5, "x")) == schema.encode({"a": 1.5, "s": "x"})


def test_single_field_schema() -> None:
    schema = MessageSchema("t/msg/One", [Field("x", "float64")])
    assert schema.decode(schema.encode({"x": 2.5})) == {"x": 2.5}


def test_bad_values_raise_recording_error() -> None:
    with pytest.raises(RecordingError, match="cannot encode"):
        ALL.encode_values([1] * 11 + ["not a number"] + [b"", [], [], [], 0])
    schema = MessageSchema("t/msg/U8", [Field("x", "uint8")])
    with pytest.raises(RecordingError):
        schema.encode({"x": 300})


def test_schema_validation() -> None:
    with pytest.raises(RecordingError, match="ROS type name"):
        MessageSchema("nope", [Field("x", "float64")])
    with pytest.raises(RecordingError, match="unsupported type"):
        Field("x", "complex128")
    with pytest.raises(RecordingError, match="duplicate"):
        MessageSchema("a/msg/B", [Field("x", "bool"), Field("x", "bool")])


def test_msgdef_carries_comments_and_rebuilds() -> None:
    text = ALL.msgdef()
    assert "float64 f64  # [t/h]" in text
    assert text.startswith("# every supported field type")
    rebuilt = schema_from_msgdef(ALL.name, text)
    assert rebuilt is not None
    assert [(f.name, f.type) for f in rebuilt.fields] == [(f.name, f.type) for f in ALL.fields]
    assert schema_from_msgdef("a/msg/N", "std_msgs/Header header\nuint8 x\n") is None
    assert schema_from_msgdef("a/msg/N", "uint8[8] fixed\n") is None
    assert schema_from_msgdef("a/msg/N", "uint8 A=1\nuint8 x 3\n") is not None


class Color(enum.Enum):
    RED = 1
    BLUE = 2


@dataclasses.dataclass(frozen=True, slots=True)
class Sample:
    t_s: float
    n: int
    ok: bool
    label: str
    color: Color
    maybe: float | None
    tag: Color | None
    xs: tuple[float, ...]
    raw: bytes


def test_schema_from_dataclass_types_and_conversions() -> None:
    schema = schema_from_dataclass(Sample, comments={"t_s": "time [s]"})
    assert schema.name == "reclaimer_msgs/msg/Sample"
    assert [f.type for f in schema.fields] == [
        "float64",
        "int64",
        "bool",
        "string",
        "string",
        "float64",
        "string",
        "float64[]",
        "uint8[]",
    ]
    assert "float64 t_s  # time [s]" in schema.msgdef()
    got = _standard_decode(
        schema,
        schema.encode(Sample(1.0, -3, True, "a", Color.BLUE, None, None, (1.0, 2.0), b"\x01")),
    )
    assert got["color"] == "BLUE" and got["tag"] == ""
    assert math.isnan(float(got["maybe"]))  # type: ignore[arg-type]
    assert got["xs"] == [1.0, 2.0] and got["raw"] == b"\x01"


def test_driver_readings_all_have_schemas() -> None:
    for cls in (EncoderReading, LoadCellReading, ValveStatus, PlcCommand, Heartbeat):
        schema = schema_from_dataclass(cls)
        generate_dynamic(schema.name, schema.msgdef())  # the standard parser accepts it


def test_standard_schemas_parse_with_the_standard_decoder() -> None:
    for schema in (CONTROL_TICK_SCHEMA, SAFETY_EVENT_SCHEMA, RECORDER_STATUS_SCHEMA):
        assert schema.name in generate_dynamic(schema.name, schema.msgdef())


def test_control_and_event_schemas_match_what_the_daemon_records() -> None:
    """The daemon's tick record and event dict carry exactly the schema's fields."""
    import dataclasses

    from gateway.daemon import TickReport, event_record
    from gateway.recording.schemas import CONTROL_TICK_SCHEMA, SAFETY_EVENT_SCHEMA
    from gateway.safety import SafetyEvent, State, TripCode

    values = {f.name: 0 for f in dataclasses.fields(TickReport)}
    values["state"] = State.AUTO
    record = TickReport(**values).as_record()  # type: ignore[arg-type]
    assert set(record) == {f.name for f in CONTROL_TICK_SCHEMA.fields}
    CONTROL_TICK_SCHEMA.encode(record)
    event = SafetyEvent(1.0, "trip", TripCode.VALVE_FAULT, State.AUTO, State.TRIPPED, "x")
    assert set(event_record(event)) == {f.name for f in SAFETY_EVENT_SCHEMA.fields}
    SAFETY_EVENT_SCHEMA.encode(event_record(event))
