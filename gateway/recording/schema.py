"""Flat ROS 2 message schemas and a compiled CDR (XCDR1, little-endian) codec for them.

A :class:`MessageSchema` is the recorder's description of one topic's message: a ROS 2 type
name (e.g. ``reclaimer_msgs/msg/ControlTick``) and an ordered list of :class:`Field`. From it
come the ``ros2msg`` definition text written into the MCAP Schema record (so Foxglove and
``mcap_ros2`` decode the topic natively, no plugin) and a CDR encoder/decoder that is much
faster than ``mcap_ros2``'s dynamic one (measured in ``bench/recording.py``).

Supported field types: the ROS 2 primitives ``bool, byte, char, int8..int64, uint8..uint64,
float32, float64, string``, and unbounded sequences of them (``float64[]``, ``string[]``...).
``uint8[]`` / ``byte[]`` take and return :class:`bytes`. Nested messages are not supported by
the generic codec (the CAN frame schema, which nests ``std_msgs/Header``, has its own codec in
:mod:`gateway.recording.canframe`).

Units: the codec moves numbers unchanged; a field's unit belongs in its ``comment`` (it ends up
in the message definition, e.g. ``float64 setpoint_t_h  # rate set-point [t/h]``).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import operator
import re
import struct
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final

from gateway.errors import RecordingError

__all__ = [
    "CDR_HEADER",
    "Field",
    "MessageSchema",
    "schema_from_dataclass",
    "schema_from_msgdef",
]

#: CDR encapsulation header: representation id CDR_LE (0x0001), options 0.
CDR_HEADER: Final[bytes] = b"\x00\x01\x00\x00"

#: ROS 2 primitive -> (struct format char, size in bytes == CDR alignment).
_PRIMITIVES: Final[dict[str, tuple[str, int]]] = {
    "bool": ("?", 1),
    "byte": ("B", 1),
    "char": ("B", 1),
    "int8": ("b", 1),
    "uint8": ("B", 1),
    "int16": ("h", 2),
    "uint16": ("H", 2),
    "int32": ("i", 4),
    "uint32": ("I", 4),
    "int64": ("q", 8),
    "uint64": ("Q", 8),
    "float32": ("f", 4),
    "float64": ("d", 8),
}

_NAME_RE: Final = re.compile(r"^[a-z][a-z0-9_]*$")
_TYPE_NAME_RE: Final = re.compile(r"^[a-z][a-z0-9_]*/(msg/)?[A-Z][A-Za-z0-9]*$")
_U32: Final = struct.Struct("<I")


@dataclasses.dataclass(frozen=True)
class Field:
    """One field of a flat message.

    ``name`` is a ROS field name (lower snake case); ``type`` a primitive (``float64``),
    ``string``, or a sequence of either (``float64[]``); ``comment`` (units!) goes into the
    message definition text.
    """

    name: str
    type: str
    comment: str = ""

    def __post_init__(self) -> None:
        if not _NAME_RE.match(self.name):
            raise RecordingError(f"field name {self.name!r} is not a ROS field name")
        base = self.type[:-2] if self.type.endswith("[]") else self.type
        if base != "string" and base not in _PRIMITIVES:
            raise RecordingError(f"field {self.name!r}: unsupported type {self.type!r}")

    @property
    def is_sequence(self) -> bool:
        """True for ``T[]`` types."""
        return self.type.endswith("[]")

    @property
    def base_type(self) -> str:
        """The element type of a sequence, else the type itself."""
        return self.type[:-2] if self.is_sequence else self.type


Converter = Callable[[Any], Any]


# ----------------------------------------------------------------------------- encoding steps
class _Fixed:
    """A run of fixed-size primitive fields, packed with one struct per start offset mod 8."""

    __slots__ = ("_fmts", "_getter", "_indices", "_structs", "names")

    def __init__(self, items: list[tuple[int, str, str, int]]) -> None:
        # items: (value index, field name, format char, size)
        self._indices = [i for i, _, _, _ in items]
        self.names = [n for _, n, _, _ in items]
        self._fmts = [(c, s) for _, _, c, s in items]
        self._getter = operator.itemgetter(*self._indices)
        self._structs: list[tuple[struct.Struct, int] | None] = [None] * 8

    def _layout(self, mod: int) -> tuple[struct.Struct, int]:
        fmt = ["<"]
        off = mod
        for c, s in self._fmts:
            pad = (-off) % s
            if pad:
                fmt.append(f"{pad}x")
            fmt.append(c)
            off += pad + s
        st = struct.Struct("".join(fmt))
        entry = (st, st.size)
        self._structs[mod] = entry
        return entry

    def encode(self, values: Sequence[Any], out: list[bytes], off: int) -> int:
        entry = self._structs[off & 7] or self._layout(off & 7)
        vals = self._getter(values)
        out.append(entry[0].pack(*vals) if len(self._indices) > 1 else entry[0].pack(vals))
        return off + entry[1]

    def decode(self, data: bytes, pos: int, off: int, result: dict[str, Any]) -> tuple[int, int]:
        entry = self._structs[off & 7] or self._layout(off & 7)
        vals = entry[0].unpack_from(data, pos)
        for name, v in zip(self.names, vals, strict=True):
            result[name] = v
        return pos + entry[1], off + entry[1]


def _pad(off: int, align: int) -> int:
    return (-off) % align


class _String:
    __slots__ = ("index", "name")

    def __init__(self, index: int, name: str) -> None:
        self.index = index
        self.name = name

    def encode(self, values: Sequence[Any], out: list[bytes], off: int) -> int:
        raw = str(values[self.index]).encode()
        pad = _pad(off, 4)
        out.append(b"\x00" * pad + _U32.pack(len(raw) + 1) + raw + b"\x00")
        return off + pad + 4 + len(raw) + 1

    def decode(self, data: bytes, pos: int, off: int, result: dict[str, Any]) -> tuple[int, int]:
        pad = _pad(off, 4)
        (n,) = _U32.unpack_from(data, pos + pad)
        start = pos + pad + 4
        result[self.name] = data[start : start + n - 1].decode() if n > 1 else ""
        adv = pad + 4 + n
        return pos + adv, off + adv


class _Bytes:
    __slots__ = ("index", "name")

    def __init__(self, index: int, name: str) -> None:
        self.index = index
        self.name = name

    def encode(self, values: Sequence[Any], out: list[bytes], off: int) -> int:
        raw = bytes(values[self.index])
        pad = _pad(off, 4)
        out.append(b"\x00" * pad + _U32.pack(len(raw)) + raw)
        return off + pad + 4 + len(raw)

    def decode(self, data: bytes, pos: int, off: int, result: dict[str, Any]) -> tuple[int, int]:
        pad = _pad(off, 4)
        (n,) = _U32.unpack_from(data, pos + pad)
        start = pos + pad + 4
        result[self.name] = bytes(data[start : start + n])
        adv = pad + 4 + n
        return pos + adv, off + adv


class _Sequence:
    __slots__ = ("char", "index", "name", "size")

    def __init__(self, index: int, name: str, base: str) -> None:
        self.index = index
        self.name = name
        self.char, self.size = _PRIMITIVES[base]

    def encode(self, values: Sequence[Any], out: list[bytes], off: int) -> int:
        seq = list(values[self.index])
        pad = _pad(off, 4)
        off += pad + 4
        pad2 = _pad(off, self.size) if seq else 0
        out.append(
            b"\x00" * pad
            + _U32.pack(len(seq))
            + b"\x00" * pad2
            + struct.pack(f"<{len(seq)}{self.char}", *seq)
        )
        return off + pad2 + len(seq) * self.size

    def decode(self, data: bytes, pos: int, off: int, result: dict[str, Any]) -> tuple[int, int]:
        pad = _pad(off, 4)
        (n,) = _U32.unpack_from(data, pos + pad)
        adv = pad + 4
        pad2 = _pad(off + adv, self.size) if n else 0
        adv += pad2
        result[self.name] = list(struct.unpack_from(f"<{n}{self.char}", data, pos + adv))
        adv += n * self.size
        return pos + adv, off + adv


class _StringSequence:
    __slots__ = ("index", "name")

    def __init__(self, index: int, name: str) -> None:
        self.index = index
        self.name = name

    def encode(self, values: Sequence[Any], out: list[bytes], off: int) -> int:
        seq = [str(s).encode() for s in values[self.index]]
        pad = _pad(off, 4)
        parts = [b"\x00" * pad, _U32.pack(len(seq))]
        off += pad + 4
        for raw in seq:
            p = _pad(off, 4)
            parts.append(b"\x00" * p + _U32.pack(len(raw) + 1) + raw + b"\x00")
            off += p + 4 + len(raw) + 1
        out.append(b"".join(parts))
        return off

    def decode(self, data: bytes, pos: int, off: int, result: dict[str, Any]) -> tuple[int, int]:
        pad = _pad(off, 4)
        (n,) = _U32.unpack_from(data, pos + pad)
        pos += pad + 4
        off += pad + 4
        items: list[str] = []
        for _ in range(n):
            p = _pad(off, 4)
            (m,) = _U32.unpack_from(data, pos + p)
            start = pos + p + 4
            items.append(data[start : start + m - 1].decode() if m > 1 else "")
            pos += p + 4 + m
            off += p + 4 + m
        result[self.name] = items
        return pos, off


_Step = _Fixed | _String | _Bytes | _Sequence | _StringSequence


def _compile(fields: Sequence[Field]) -> list[_Step]:
    steps: list[_Step] = []
    run: list[tuple[int, str, str, int]] = []
    for i, f in enumerate(fields):
        if not f.is_sequence and f.type != "string":
            c, s = _PRIMITIVES[f.type]
            run.append((i, f.name, c, s))
            continue
        if run:
            steps.append(_Fixed(run))
            run = []
        if f.type == "string":
            steps.append(_String(i, f.name))
        elif f.base_type in ("uint8", "byte", "char"):
            steps.append(_Bytes(i, f.name))
        elif f.base_type == "string":
            steps.append(_StringSequence(i, f.name))
        else:
            steps.append(_Sequence(i, f.name, f.base_type))
    if run:
        steps.append(_Fixed(run))
    return steps


class MessageSchema:
    """A flat ROS 2 message type with a compiled CDR codec.

    ``name`` is the ROS 2 type name (``pkg/msg/Type``), ``fields`` the ordered fields, ``doc``
    a comment placed at the top of the definition. ``converters`` maps a field name to a
    function applied to the raw value before encoding (e.g. ``Enum -> name``); values are then
    taken from a mapping (by key) or any object (by attribute).
    """

    def __init__(
        self,
        name: str,
        fields: Sequence[Field],
        doc: str = "",
        converters: Mapping[str, Converter] | None = None,
    ) -> None:
        if not _TYPE_NAME_RE.match(name):
            raise RecordingError(f"schema name {name!r} is not a ROS type name (pkg/msg/Type)")
        if not fields:
            raise RecordingError(f"schema {name!r} has no fields")
        names = [f.name for f in fields]
        if len(set(names)) != len(names):
            raise RecordingError(f"schema {name!r} has duplicate field names")
        self.name = name
        self.fields: tuple[Field, ...] = tuple(fields)
        self.doc = doc
        self.field_names: tuple[str, ...] = tuple(names)
        conv = dict(converters or {})
        unknown = set(conv) - set(names)
        if unknown:
            raise RecordingError(f"schema {name!r}: converters for unknown fields {unknown}")
        self._converters: list[tuple[int, Converter]] = [
            (names.index(k), v) for k, v in conv.items()
        ]
        self._steps = _compile(self.fields)
        self._attr_getter = operator.attrgetter(*names)
        self._item_getter = operator.itemgetter(*names)

    # ------------------------------------------------------------------ definition text
    def msgdef(self) -> str:
        """The ``ros2msg`` definition text (what goes in the MCAP Schema record's data)."""
        lines = [f"# {line}".rstrip() for line in self.doc.splitlines()] if self.doc else []
        for f in self.fields:
            lines.append(f"{f.type} {f.name}" + (f"  # {f.comment}" if f.comment else ""))
        return "\n".join(lines) + "\n"

    # ------------------------------------------------------------------ values
    def values_of(self, value: Any) -> list[Any]:
        """The field values of ``value`` (mapping by key, else object by attribute), converted."""
        got = self._item_getter(value) if isinstance(value, Mapping) else self._attr_getter(value)
        vals = list(got) if len(self.fields) > 1 else [got]
        for i, conv in self._converters:
            vals[i] = conv(vals[i])
        return vals

    def encode(self, value: Any) -> bytes:
        """CDR-encode ``value`` (mapping or object with the schema's field names)."""
        return self.encode_values(self.values_of(value))

    def encode_values(self, values: Sequence[Any]) -> bytes:
        """CDR-encode already-extracted field values, in schema order."""
        out: list[bytes] = [CDR_HEADER]
        off = 0
        try:
            for step in self._steps:
                off = step.encode(values, out, off)
        except (struct.error, TypeError, ValueError, UnicodeError) as e:
            raise RecordingError(f"{self.name}: cannot encode {values!r}: {e}") from e
        return b"".join(out)

    def decode(self, data: bytes) -> dict[str, Any]:
        """Decode a CDR payload written by :meth:`encode` into ``{field: value}``."""
        if len(data) < 4 or data[1] != 1:
            raise RecordingError(f"{self.name}: not a little-endian CDR payload")
        result: dict[str, Any] = {}
        pos, off = 4, 0
        try:
            for step in self._steps:
                pos, off = step.decode(data, pos, off, result)
        except (struct.error, UnicodeError) as e:
            raise RecordingError(f"{self.name}: truncated or corrupt CDR payload: {e}") from e
        return result

    def __repr__(self) -> str:
        return f"MessageSchema({self.name!r}, {len(self.fields)} fields)"


# ----------------------------------------------------------------------------- dataclasses
_PY_TYPES: Final[dict[type, str]] = {bool: "bool", int: "int64", float: "float64", str: "string"}


def _enum_name(v: Any) -> str:
    return "" if v is None else str(v.name)


def _none_to_nan(v: Any) -> float:
    return math.nan if v is None else float(v)


def _none_to_empty(v: Any) -> str:
    return "" if v is None else str(v)


def _map_annotation(name: str, ann: Any) -> tuple[str, Converter | None]:
    """A Python annotation -> (ROS type, converter)."""
    origin = typing.get_origin(ann)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(ann) if a is not type(None)]
        if len(args) != 1:
            raise RecordingError(f"field {name!r}: unions other than Optional[X] unsupported")
        inner = args[0]
        if inner is float:
            return "float64", _none_to_nan
        if inner is str:
            return "string", _none_to_empty
        if isinstance(inner, type) and issubclass(inner, enum.Enum):
            return "string", _enum_name
        raise RecordingError(f"field {name!r}: Optional[{inner}] has no ROS encoding")
    if origin in (tuple, list):
        args = [a for a in typing.get_args(ann) if a is not Ellipsis]
        if len(set(args)) != 1 or args[0] not in (float, int, bool, str):
            raise RecordingError(f"field {name!r}: only homogeneous sequences are supported")
        return _PY_TYPES[args[0]] + "[]", tuple
    if isinstance(ann, type):
        if issubclass(ann, enum.Enum):
            return "string", _enum_name
        if ann is bytes or ann is bytearray:
            return "uint8[]", bytes
        for py, ros in _PY_TYPES.items():
            if ann is py:
                return ros, None
    raise RecordingError(f"field {name!r}: type {ann!r} has no ROS encoding")


def schema_from_dataclass(
    cls: type,
    name: str | None = None,
    comments: Mapping[str, str] | None = None,
    doc: str | None = None,
) -> MessageSchema:
    """Derive a :class:`MessageSchema` from a dataclass's annotated fields.

    ``bool -> bool``, ``int -> int64``, ``float -> float64``, ``str -> string``,
    ``Enum -> string`` (its name), ``bytes -> uint8[]``, ``tuple[float, ...] -> float64[]``,
    ``Optional[float] -> float64`` (None as NaN), ``Optional[str|Enum] -> string`` (None as "").
    ``name`` defaults to ``reclaimer_msgs/msg/<ClassName>``; ``comments`` maps field names to
    comments (put the units there); a field's ``metadata["unit"]`` is used when present.
    """
    if not dataclasses.is_dataclass(cls):
        raise RecordingError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    fields: list[Field] = []
    converters: dict[str, Converter] = {}
    comments = dict(comments or {})
    for f in dataclasses.fields(cls):
        ros_type, conv = _map_annotation(f.name, hints[f.name])
        comment = comments.get(f.name) or str(f.metadata.get("unit", ""))
        fields.append(Field(f.name, ros_type, comment))
        if conv is not None:
            converters[f.name] = conv
    type_name = name or f"reclaimer_msgs/msg/{cls.__name__}"
    return MessageSchema(
        type_name,
        fields,
        doc=doc or (cls.__doc__ or "").strip().split("\n")[0],
        converters=converters,
    )


_MSGDEF_LINE: Final = re.compile(
    r"^(?P<type>[a-z0-9]+(?:\[\])?)\s+(?P<name>[a-z][a-z0-9_]*)(?:\s+\S.*)?$"
)


def schema_from_msgdef(name: str, text: str) -> MessageSchema | None:
    """Rebuild a flat :class:`MessageSchema` from ``ros2msg`` text, or None if not flat.

    Constants and default values are ignored (they do not change the encoding); nested types,
    bounded or fixed-size arrays give None (decode those with ``mcap_ros2``).
    """
    fields: list[Field] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith("MSG:") or line.startswith("==="):
            return None
        m = _MSGDEF_LINE.match(line)
        if m is None:
            if "=" in line and "/" not in line.split()[0]:
                continue  # a constant
            return None
        base = m.group("type").removesuffix("[]")
        if base != "string" and base not in _PRIMITIVES:
            return None
        fields.append(Field(m.group("name"), m.group("type")))
    if not fields or not _TYPE_NAME_RE.match(name):
        return None
    try:
        return MessageSchema(name, fields)
    except RecordingError:
        return None
