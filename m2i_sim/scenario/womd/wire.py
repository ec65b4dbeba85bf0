"""A small protobuf wire-format decoder: just what the WOMD schemas need, fast where it matters.

Positions are byte offsets into one `bytes` buffer; every function takes the end of the message it
reads so that nothing runs past a length-delimited field into its neighbours. Malformed input raises
`DecodeError` naming the byte offset; the file-level callers turn it into a `FormatError` naming the
file and the record.

Hot paths avoid per-element Python work:
- packed float / double arrays are `np.frombuffer` views; packed varints decode vectorised;
- sub-messages made of scalar fields only (WOMD's `ObjectState` and `MapPoint`, tens of thousands
  per scene) are decoded in one batch: `scan(..., collect=...)` only notes where each element lies
  (a tight loop over element headers), and `decode_elements` then groups the elements by byte
  layout (same length, same tags at the same offsets, same varint widths) and reads each field of
  a whole group with one numpy gather.
"""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Mapping
from typing import Literal

import numpy as np

VARINT, I64, LEN, SGROUP, EGROUP, I32 = 0, 1, 2, 3, 4, 5
COLLECTED = -1  # pseudo wire type of the entry `scan(..., collect=...)` leaves for collected elements

ScalarKind = Literal["double", "float", "int32", "int64", "uint64", "bool"]
Schema = Mapping[int, "ScalarKind | Schema"]  # field number -> scalar kind, or a nested message's schema
# One field of an element's byte layout: (key path, kind or None if unknown, wire type, tag offset,
# value offset, value width); a nested message appears as a LEN slot followed by its own slots.
_Slot = tuple[tuple[int, ...], "ScalarKind | Schema | None", int, int, int, int]
_KIND_WIRE: dict[str, int] = {"double": I64, "float": I32, "int32": VARINT, "int64": VARINT,
                              "uint64": VARINT, "bool": VARINT}
_WIRE_NAME = {VARINT: "varint", I64: "64-bit", LEN: "length-delimited", SGROUP: "start-group",
              EGROUP: "end-group", I32: "32-bit", COLLECTED: "length-delimited (message)"}
_DOUBLE = struct.Struct("<d")
_FLOAT = struct.Struct("<f")
_MAX_GROUP_DEPTH = 64
_SMALL_PACKED = 48  # packed varint payloads up to this many bytes decode in a plain loop
_MAX_LAYOUTS = 32  # beyond this many distinct element layouts, decode elements one by one

# One decoded field: (field number, wire type, a, b) where, by wire type,
#   VARINT: a = value (unsigned, < 2**64), b = 0     I64 / I32: a = offset of the value, b = 0
#   LEN:    a, b = start and stop of the payload     SGROUP: a, b = the group's body and end tag
#   COLLECTED: a = how many consecutive elements were collected, b = 0
Field = tuple[int, int, int, int]


class DecodeError(ValueError):
    """The bytes are not a well-formed message of the expected schema; says where and why."""


@dataclasses.dataclass(eq=False)
class Spans:
    """A growing list of where collected sub-message elements lie: element k is buf[starts[k]:stops[k]].

    Built by one decoder call and filled by `scan(..., collect=...)`; not shared beyond it.
    """

    starts: list[int] = dataclasses.field(default_factory=list)
    stops: list[int] = dataclasses.field(default_factory=list)

    def __len__(self) -> int:
        return len(self.starts)


def wire_name(wire_type: int) -> str:
    return _WIRE_NAME.get(wire_type, f"wire type {wire_type}")


def read_varint(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    """(value, position after it) of the varint at `pos`; at most 10 bytes, all before `end`."""
    if pos < end:
        byte = buf[pos]
        if byte < 0x80:
            return byte, pos + 1
    value = 0
    shift = 0
    start = pos
    while True:
        if pos >= end:
            raise DecodeError(f"byte {start}: varint runs past the end of its message (byte {end})")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value & 0xFFFFFFFFFFFFFFFF, pos
        shift += 7
        if shift >= 70:
            raise DecodeError(f"byte {start}: varint longer than 10 bytes")


def read_tag(buf: bytes, pos: int, end: int) -> tuple[int, int, int]:
    """(field number, wire type, position after the tag)."""
    key, after = read_varint(buf, pos, end)
    field, wire_type = key >> 3, key & 7
    if field == 0 or field >= 1 << 29:
        raise DecodeError(f"byte {pos}: invalid field number {field}")
    if wire_type > I32:
        raise DecodeError(f"byte {pos}: invalid wire type {wire_type} (field {field})")
    return field, wire_type, after


def read_span(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    """(start, stop) of the length-delimited payload whose length varint is at `pos`."""
    length, start = read_varint(buf, pos, end)
    stop = start + length
    if stop > end:
        raise DecodeError(f"byte {pos}: length {length} runs past the end of its message (byte {end})")
    return start, stop


def skip_group(buf: bytes, pos: int, end: int, field: int, depth: int = 0) -> int:
    """Position after the end-group tag that closes group `field` whose body starts at `pos`."""
    if depth > _MAX_GROUP_DEPTH:
        raise DecodeError(f"byte {pos}: groups nested deeper than {_MAX_GROUP_DEPTH}")
    while True:
        if pos >= end:
            raise DecodeError(f"byte {pos}: group {field} is not closed before the end of its message")
        inner, wire_type, pos = read_tag(buf, pos, end)
        if wire_type == EGROUP:
            if inner != field:
                raise DecodeError(f"byte {pos}: end-group {inner} closes group {field}")
            return pos
        pos = skip_value(buf, pos, end, inner, wire_type, depth + 1)


def skip_value(buf: bytes, pos: int, end: int, field: int, wire_type: int, depth: int = 0) -> int:
    """Position after the value of a field whose tag ended at `pos`."""
    if wire_type == VARINT:
        return read_varint(buf, pos, end)[1]
    if wire_type == LEN:
        return read_span(buf, pos, end)[1]
    if wire_type == I64 or wire_type == I32:
        stop = pos + (8 if wire_type == I64 else 4)
        if stop > end:
            raise DecodeError(f"byte {pos}: {wire_name(wire_type)} value runs past the end (byte {end})")
        return stop
    if wire_type == SGROUP:
        return skip_group(buf, pos, end, field, depth)
    raise DecodeError(f"byte {pos}: end-group {field} without a start-group")


def scan(buf: bytes, start: int, end: int, collect: Mapping[int, Spans] | None = None) -> list[Field]:
    """All fields of the message in buf[start:end], in order (see `Field` for the tuple layout).

    `collect` maps field numbers of repeated sub-messages to `Spans` that receive the content
    spans of their elements (to decode later with `decode_elements`); each stretch of consecutive
    elements then appears once, as a `COLLECTED` entry holding the number of elements.
    """
    out: list[Field] = []
    pos = start
    while pos < end:
        tag_pos = pos
        field, wire_type, pos = read_tag(buf, pos, end)
        if wire_type == VARINT:
            value, pos = read_varint(buf, pos, end)
            out.append((field, VARINT, value, 0))
        elif wire_type == LEN:
            if collect is not None and field in collect:
                spans = collect[field]
                before = len(spans)
                pos = walk_elements(buf, tag_pos, pos, end, spans)
                out.append((field, COLLECTED, len(spans) - before, 0))
            else:
                a, pos = read_span(buf, pos, end)
                out.append((field, LEN, a, pos))
        elif wire_type == I64 or wire_type == I32:
            stop = pos + (8 if wire_type == I64 else 4)
            if stop > end:
                raise DecodeError(f"byte {pos}: {wire_name(wire_type)} value runs past the end (byte {end})")
            out.append((field, wire_type, pos, 0))
            pos = stop
        elif wire_type == SGROUP:
            body = pos
            pos = skip_group(buf, pos, end, field)
            out.append((field, SGROUP, body, pos))
        else:
            raise DecodeError(f"byte {tag_pos}: end-group {field} without a start-group")
    return out


def walk_elements(buf: bytes, tag_pos: int, pos: int, end: int, spans: Spans) -> int:
    """Append the content spans of consecutive occurrences of the length-delimited field whose tag
    occupies buf[tag_pos:pos]; return the position after the last of them.

    A tight loop over element headers only (about 0.3 us per element here; a numpy probe for
    stretches of equal elements was measured and lost: polylines and tracks are too short).
    """
    tag = bytes(buf[tag_pos:pos])
    first_byte, tag_len = tag[0], len(tag)
    add_start, add_stop = spans.starts.append, spans.stops.append
    while True:
        length = buf[pos] if pos < end else 0x80
        if length < 0x80:  # a one-byte length: the common case
            pos += 1
            stop = pos + length
        else:
            pos, stop = read_span(buf, pos, end)
        add_start(pos)
        add_stop(stop)
        if stop >= end or buf[stop] != first_byte or (tag_len > 1 and buf[stop : stop + tag_len] != tag):
            if stop > end:
                raise DecodeError(f"byte {pos}: length {stop - pos} runs past the end of its message (byte {end})")
            return stop
        pos = stop + tag_len


def wrong_wire(context: str, field: int, wire_type: int, expected: int) -> DecodeError:
    """The error for a known field carrying an unexpected wire type."""
    return DecodeError(f"{context} field {field}: {wire_name(wire_type)} value where the schema "
                       f"has {wire_name(expected)}")


def expect(context: str, field: int, wire_type: int, *expected: int) -> None:
    """Raise `DecodeError` unless `wire_type` is one of `expected` for this known field."""
    if wire_type not in expected:
        raise wrong_wire(context, field, wire_type, expected[0])


def double_at(buf: bytes, pos: int) -> float:
    return _DOUBLE.unpack_from(buf, pos)[0]


def float_at(buf: bytes, pos: int) -> float:
    return _FLOAT.unpack_from(buf, pos)[0]


def as_int64(value: int) -> int:
    """A varint as a two's-complement int64 (how int64 and negative int32 are encoded)."""
    return value - (1 << 64) if value >= 1 << 63 else value


def as_int32(value: int) -> int:
    """A varint as int32 (negative int32 values travel as 10-byte varints; truncate like protoc)."""
    value &= 0xFFFFFFFF
    return value - (1 << 32) if value >= 1 << 31 else value


def text_at(buf: bytes, start: int, stop: int) -> str:
    """A `string` field's UTF-8 text."""
    try:
        return bytes(buf[start:stop]).decode("utf-8")
    except UnicodeDecodeError as err:
        raise DecodeError(f"byte {start}: string is not valid UTF-8 ({err.reason})") from None


def packed_fixed(buf: bytes, start: int, stop: int, dtype: str) -> np.ndarray:
    """(n,) array of a packed '<f8' / '<f4' field (a copy, native byte order)."""
    width = np.dtype(dtype).itemsize
    if (stop - start) % width:
        raise DecodeError(f"byte {start}: packed {dtype} payload of {stop - start} bytes is not a "
                          f"multiple of {width}")
    return np.frombuffer(buf, dtype, count=(stop - start) // width, offset=start).astype(dtype[1:])


def packed_varints(buf: bytes, start: int, stop: int) -> np.ndarray:
    """(n,) int64 values of a packed varint field (two's complement, as int64 fields are encoded)."""
    if stop - start <= _SMALL_PACKED:
        values = []
        pos = start
        while pos < stop:
            value, pos = read_varint(buf, pos, stop)
            values.append(as_int64(value))
        return np.asarray(values, np.int64)
    data = np.frombuffer(buf, np.uint8, count=stop - start, offset=start)
    if data.size == 0:
        return np.zeros(0, np.int64)
    if data[-1] & 0x80:
        raise DecodeError(f"byte {stop - 1}: packed varint runs past the end of its field")
    last = np.flatnonzero(data < 0x80)  # (n,) last byte of each value
    if last.size == data.size:
        return data.astype(np.int64)
    first = np.concatenate([[0], last[:-1] + 1])
    widths = last - first + 1
    if widths.max() > 10:
        raise DecodeError(f"byte {start + int(first[np.argmax(widths > 10)])}: varint longer than 10 bytes")
    position = np.arange(data.size) - np.repeat(first, widths)  # byte index within its value
    parts = (data & 0x7F).astype(np.uint64) << (np.uint64(7) * position.astype(np.uint64))
    return np.bitwise_or.reduceat(parts, first).view(np.int64)


def _template(buf: bytes, start: int, stop: int, schema: Schema,
              prefix: tuple[int, ...] = ()) -> list[_Slot] | None:
    """The byte layout of one element (see `_Slot`), offsets absolute; None when the element has
    no fixed layout: a group, or a length-delimited field that is not a nested schema message."""
    layout: list[_Slot] = []
    pos = start
    while pos < stop:
        tag_pos = pos
        field, wire_type, pos = read_tag(buf, pos, stop)
        kind = schema.get(field)
        key = prefix + (field,)
        if wire_type == VARINT:
            value_stop = read_varint(buf, pos, stop)[1]
        elif wire_type == I64 or wire_type == I32:
            value_stop = pos + (8 if wire_type == I64 else 4)
            if value_stop > stop:
                raise DecodeError(f"byte {pos}: {wire_name(wire_type)} value runs past the end (byte {stop})")
        elif wire_type == LEN and isinstance(kind, Mapping):
            content, value_stop = read_span(buf, pos, stop)
            inner = _template(buf, content, value_stop, kind, key)
            if inner is None:
                return None
            layout.append((key, kind, LEN, tag_pos, content, 0))  # tag and length bytes are layout
            layout.extend(inner)
            pos = value_stop
            continue
        else:
            skip_value(buf, pos, stop, field, wire_type)  # reports malformed values first
            return None
        layout.append((key, kind, wire_type, tag_pos, pos, value_stop - pos))
        pos = value_stop
    return layout


def _columns(schema: Schema, n: int, prefix: tuple[int, ...] = ()) -> dict[tuple[int, ...], np.ndarray]:
    out: dict[tuple[int, ...], np.ndarray] = {}
    for field, kind in schema.items():
        if isinstance(kind, Mapping):
            out.update(_columns(kind, n, prefix + (field,)))
        else:
            out[prefix + (field,)] = np.zeros(n, _KIND_DTYPE[kind])
    return out


def _check_wire(key: tuple[int, ...], kind: ScalarKind | Schema | None, wire_type: int, where: int) -> None:
    """A known field (kind not None) must carry the wire type of its kind (LEN for a message)."""
    if kind is None:
        return
    expected = LEN if isinstance(kind, Mapping) else _KIND_WIRE[kind]
    if wire_type != expected:
        raise wrong_wire(f"byte {where}: sub-message", key[-1], wire_type, expected)


_KIND_DTYPE: dict[str, type] = {"double": np.float64, "float": np.float32, "int32": np.int64,
                               "int64": np.int64, "uint64": np.int64, "bool": np.bool_}


def _typed(kind: ScalarKind, raw: np.ndarray) -> np.ndarray:
    """A column of raw values (float arrays, or uint64 varints) in the kind's dtype."""
    if kind in ("double", "float"):
        return raw
    if kind == "bool":
        return raw != 0
    values = raw.view(np.int64)
    if kind == "int32":
        values = values.astype(np.int32).astype(np.int64)  # wraps like a protoc cast
    return values


def _decode_one(buf: bytes, start: int, stop: int, schema: Schema, out: dict[tuple[int, ...], np.ndarray],
                index: int, prefix: tuple[int, ...] = ()) -> None:
    """Decode element `index` field by field into the columns `out` (any layout, last value wins)."""
    for field, wire_type, a, b in scan(buf, start, stop):
        kind = schema.get(field)
        key = prefix + (field,)
        _check_wire(key, kind, wire_type, start)
        if kind is None:
            continue
        if isinstance(kind, Mapping):
            _decode_one(buf, a, b, kind, out, index, key)
        elif kind == "double":
            out[key][index] = double_at(buf, a)
        elif kind == "float":
            out[key][index] = float_at(buf, a)
        else:
            out[key][index] = _typed(kind, np.asarray([a], np.uint64))[0]


def decode_elements(buf: bytes, spans: Spans, schema: Schema) -> dict[tuple[int, ...], np.ndarray]:
    """(n,) columns of the n sub-messages at `spans`, keyed by field path: (2,) is field 2, (3, 1)
    is field 1 of the nested message in field 3 (a `Schema` value that is itself a schema).

    Fields absent from an element read as 0 / False (the proto defaults); fields outside `schema`
    are skipped; a schema field with the wrong wire type raises `DecodeError`. Elements are decoded
    a layout group at a time: the first pending element fixes a layout, and every pending element
    of the same length whose tag and length bytes and varint widths match it is read with numpy
    gathers. Elements without a fixed layout (unknown length-delimited fields) go one by one.
    """
    n = len(spans)
    out = _columns(schema, n)
    if n == 0:
        return out
    starts = np.asarray(spans.starts, np.int64)
    lengths = np.asarray(spans.stops, np.int64) - starts
    data = np.frombuffer(buf, np.uint8)
    todo = np.ones(n, bool)
    layouts = 0
    while True:
        pending = np.flatnonzero(todo)
        if pending.size == 0:
            return out
        first = int(pending[0])
        start = int(starts[first])
        stop = start + int(lengths[first])
        layout = _template(buf, start, stop, schema)
        if layout is None or layouts >= _MAX_LAYOUTS:
            _decode_one(buf, start, stop, schema, out, first)
            todo[first] = False
            continue
        layouts += 1
        chosen: dict[tuple[int, ...], tuple[ScalarKind, int, int, int]] = {}  # key -> (kind, wire, offset, width)
        fixed: list[int] = []
        varints: list[tuple[int, int]] = []
        for key, kind, wire_type, tag_pos, value_pos, width in layout:
            _check_wire(key, kind, wire_type, start)
            fixed.extend(range(tag_pos - start, value_pos - start))
            if wire_type == VARINT:
                varints.append((value_pos - start, width))
            if kind is not None and not isinstance(kind, Mapping):
                chosen[key] = (kind, wire_type, value_pos - start, width)  # a repeated key: last wins
        group = pending[lengths[pending] == lengths[first]]
        base = starts[group][:, None]  # (g, 1)
        if fixed:
            cols = np.asarray(fixed, np.int64)
            same = (data[base + cols] == data[start + cols]).all(axis=1)  # (g,)
        else:
            same = np.ones(group.size, bool)
        for offset, width in varints:
            raw = data[base + np.arange(offset, offset + width)]  # (g, width)
            same &= (raw[:, -1] < 0x80) & (raw[:, :-1] >= 0x80).all(axis=1)
        members = group[same]
        todo[members] = False
        base = starts[members][:, None]
        for key, (kind, wire_type, offset, width) in chosen.items():
            raw = data[base + np.arange(offset, offset + width)]  # (m, width) uint8
            if wire_type == VARINT:
                shifts = np.arange(width, dtype=np.uint64) * np.uint64(7)
                value = np.bitwise_or.reduce((raw & 0x7F).astype(np.uint64) << shifts, axis=1)
            else:
                value = raw.view("<f8" if kind == "double" else "<f4")[:, 0]
            out[key][members] = _typed(kind, value)
