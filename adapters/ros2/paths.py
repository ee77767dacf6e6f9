"""Paths into ROS 2 messages (docs/ros2.md, "The topic map"): `pose.position`,
`position[0:7]`, `poses[*].position`, `data`; read from a message as a float64 array, written
into one from an array (the simulation's topics, the bags the tests make).

A path is checked against the message type's definition before anything runs (`compile_path`):
each name must be a field, each index must meet an array, and the path must end at numbers.
The result's shape is known then except for the lengths of sequences, which the model's
`[fields]` shape fixes; a message that does not fit it is a `FieldProblem` at run time.

Messages are read and written by attribute, so the same path serves rclpy's messages (the
node) and rosbags' (bags): both have the message definitions' field names as attributes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

#: numeric base types of the ROS 2 interface definition language
NUMERIC = {
    "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
    "uint64", "float32", "float64", "octet",
}  # fmt: skip
MULTIARRAY = re.compile(r"^std_msgs/msg/\w+MultiArray$")
_SEGMENT = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[[^\]]*\])*)$")
_INDEX = re.compile(r"\[([^\]]*)\]")

# rosbags' node kinds in a type's field definitions (rosbags.typesys.base.Nodetype)
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4


class PathError(ValueError):
    """A path that does not fit its message type (said before anything runs)."""


class FieldProblem(ValueError):
    """A message that does not fit its field (at run time): `code` and a `detail` that names
    the topic's field."""

    def __init__(self, code: str, detail: str):
        super().__init__(detail)
        self.code = code
        self.detail = detail


# problem codes, as the node's diagnostics and replay count them (docs/ros2.md, "Bad input")
BAD_LENGTH = "bad_length"
BAD_VALUE = "bad_value"
WRONG_TYPE = "wrong_type"
NO_MESSAGE = "no_message"
STALE = "stale"


@dataclass(frozen=True)
class Step:
    """One step of a compiled path: a field by name, then its indices."""

    name: str
    kind: str  # "base", "message", "array" (fixed length), "sequence"
    type: str  # the base type or the message type (of the elements, for arrays)
    length: int | None  # an array's fixed length
    index: tuple = ()  # each an int, a (start, stop) slice, or "*"


@dataclass(frozen=True)
class CompiledPath:
    """A path checked against its message type: what `read` and `write` walk."""

    msgtype: str
    text: str
    steps: tuple[Step, ...]
    leaf: tuple[str, ...]  # the numeric fields of a message the path ends at (Point: x, y, z)
    shape: tuple  # the result's shape, None for a length known only at run time
    multiarray: bool  # a MultiArray's `data`, shaped by the message's layout
    stamped: bool  # the message has a std_msgs/Header `header`
    leaf_scalar: bool = False  # point[1]: one number of the vector message the path ends at


def _fields(typestore, msgtype: str) -> list:
    try:
        return typestore.fielddefs[msgtype][1]
    except KeyError:
        raise PathError(f"unknown message type {msgtype!r}") from None


def _parse_index(text: str, where: str):
    text = text.strip()
    if text == "*":
        return "*"
    if ":" in text:
        a, _, b = text.partition(":")
        try:
            start = int(a) if a.strip() else 0
            stop = int(b) if b.strip() else None
        except ValueError:
            raise PathError(f"{where}: [{text}] is no slice of whole numbers") from None
        if start < 0 or (stop is not None and stop <= start):
            raise PathError(f"{where}: the slice [{text}] takes nothing (start >= 0, stop > start)")
        return (start, stop)
    try:
        value = int(text)
    except ValueError:
        raise PathError(f"{where}: [{text}] is no index (a whole number, a:b or *)") from None
    if value < 0:
        raise PathError(f"{where}: index {value} is negative")
    return value


def compile_path(typestore, msgtype: str, text: str) -> CompiledPath:
    """Check `text` against `msgtype`'s definition (a rosbags typestore's) and compile it."""
    fields = _fields(typestore, msgtype)
    stamped = any(
        name == "header" and node[0] == _NAME and node[1] == "std_msgs/msg/Header"
        for name, node in fields
    )
    steps: list[Step] = []
    shape: list = []
    vector_index = None
    current = msgtype
    kind = "message"
    parts = text.split(".") if text else []
    if not parts:
        raise PathError(f"an empty path into {msgtype}")
    for n, part in enumerate(parts):
        m = _SEGMENT.match(part.strip())
        if not m:
            raise PathError(f"{part!r} is no field name (in path {text!r})")
        name = m[1]
        if kind != "message":
            raise PathError(f"{'.'.join(parts[:n])} is a number, it has no field {name!r}")
        defs = dict(_fields(typestore, current))
        if name not in defs:
            known = ", ".join(defs) or "none"
            raise PathError(f"{current} has no field {name!r} (its fields: {known})")
        node = defs[name]
        length = None
        if node[0] == _BASE:
            kind, current = "base", node[1][0]
        elif node[0] == _NAME:
            kind, current = "message", node[1]
        else:
            inner, size = node[1]
            kind = "array" if node[0] == _ARRAY else "sequence"
            length = size if node[0] == _ARRAY else None
            current = inner[1][0] if inner[0] == _BASE else inner[1]
            elem_kind = "base" if inner[0] == _BASE else "message"
        index = tuple(_parse_index(i, f"{name}") for i in _INDEX.findall(m[2]))
        if len(index) > 1:
            raise PathError(f"{name}{m[2]}: one index per field")
        if index and kind == "message" and n == len(parts) - 1:
            vector_index = index[0]  # point[0:2]: an index into the vector the path ends at
            index = ()
        elif index and kind not in ("array", "sequence"):
            raise PathError(f"{name} is no array: it takes no index [{m[2][1:-1]}]")
        steps.append(Step(name, kind, current, length, index))
        if kind in ("array", "sequence"):
            ix = index[0] if index else None
            if isinstance(ix, int):
                if length is not None and ix >= length:
                    raise PathError(f"{name} has {length} elements: no index {ix}")
                kind = elem_kind
            else:
                if isinstance(ix, tuple):
                    start, stop = ix
                    stop = length if stop is None else stop
                    if length is not None and stop is not None and stop > length:
                        raise PathError(f"{name} has {length} elements: no slice [{start}:{stop}]")
                    shape.append(None if stop is None else stop - start)
                else:
                    shape.append(length)
                if elem_kind == "message" and n == len(parts) - 1:
                    kind = "message"  # an array of messages, each read as a vector below
                elif elem_kind == "message":
                    kind = "message"
                else:
                    kind = "base"
                    if n != len(parts) - 1:
                        raise PathError(f"{name} holds numbers: nothing follows it in a path")
    multiarray = bool(MULTIARRAY.match(msgtype)) and text.strip() == "data"
    leaf: tuple[str, ...] = ()
    if kind == "message":
        defs = _fields(typestore, current)
        leaf = tuple(name for name, node in defs if node[0] == _BASE and node[1][0] in NUMERIC)
        if not leaf or len(leaf) != len(defs):
            parts_of = ", ".join(name for name, _ in defs)
            raise PathError(
                f"path {text!r} ends at a {current}, which is no vector of numbers: name one "
                f"of its fields ({parts_of})"
            )
        scalar = isinstance(vector_index, int)
        if vector_index is not None:
            if vector_index == "*":
                raise PathError(f"{current} is no array: [*] takes nothing from it")
            start, stop = (vector_index, vector_index + 1) if scalar else vector_index
            stop = len(leaf) if stop is None else stop
            if stop > len(leaf):
                raise PathError(
                    f"a {current} has {len(leaf)} numbers ({', '.join(leaf)}): no "
                    f"{'index' if scalar else 'slice'} {m[2]}"
                )
            leaf = leaf[start:stop]
        if not scalar:
            shape.append(len(leaf))
    elif current not in NUMERIC:
        raise PathError(f"path {text!r} ends at a {current}, not at numbers")
    else:
        scalar = False
    return CompiledPath(
        msgtype, text, tuple(steps), leaf, tuple(shape), multiarray, stamped, scalar
    )


# ------------------------------------------------------------------------------ reading
def read(path: CompiledPath, msg) -> np.ndarray:
    """The path's value in `msg` as float64 (a MultiArray's data reshaped by its layout)."""
    value = _walk(path.steps, 0, msg, path.leaf)
    arr = np.asarray(value, dtype=np.float64)
    if path.leaf_scalar:
        arr = arr[..., 0]
    if path.multiarray:
        arr = _by_layout(msg, arr)
    return arr


def _walk(steps, i: int, obj, leaf):
    if i == len(steps):
        if leaf:
            return [getattr(obj, f) for f in leaf]
        return obj
    step = steps[i]
    value = getattr(obj, step.name)
    if step.kind in ("array", "sequence"):
        ix = step.index[0] if step.index else "*"
        count = len(value)
        if isinstance(ix, int):
            if ix >= count:
                raise FieldProblem(
                    BAD_LENGTH, f"{step.name} has {count} elements, the map reads [{ix}]"
                )
            return _walk(steps, i + 1, value[ix], leaf)
        if isinstance(ix, tuple):
            start, stop = ix
            stop = count if stop is None else stop
            if stop > count:
                raise FieldProblem(
                    BAD_LENGTH,
                    f"{step.name} has {count} elements, the map reads [{start}:{stop}]",
                )
            value = value[start:stop]
        if i + 1 == len(steps) and not leaf:
            return value
        return [_walk(steps, i + 1, v, leaf) for v in value]
    return _walk(steps, i + 1, value, leaf)


def _by_layout(msg, data: np.ndarray) -> np.ndarray:
    """A MultiArray's data in the shape its layout gives (`layout_part`)."""
    dims = [int(d.size) for d in msg.layout.dim]
    start, stop, shape = layout_part(len(data), dims, int(msg.layout.data_offset))
    return data[start:stop].reshape(shape)


def layout_part(n: int, dims: list[int], offset: int) -> tuple[int, int, tuple]:
    """Where a MultiArray's data of `n` elements has its array, and its shape: the sizes of
    `layout.dim`, from `data_offset`; flat where the layout names no dimension."""
    if not dims:
        return offset, max(n, offset), (max(n - offset, 0),)
    count = int(np.prod(dims))
    if offset + count > n:
        raise FieldProblem(
            BAD_LENGTH,
            f"data has {n} elements, the layout {dims} from offset {offset} needs {offset + count}",
        )
    return offset, offset + count, tuple(dims)


def stamp_of(msg) -> float:
    """A stamped message's header stamp in seconds."""
    stamp = msg.header.stamp
    return stamp.sec + stamp.nanosec * 1e-9


# ------------------------------------------------------------------------------ writing
def write(path: CompiledPath, msg, value, new) -> None:
    """Put `value` at the path in `msg` (the inverse of `read`). `new(msgtype)` makes an empty
    message of a type: an array of messages is made as long as the value needs."""
    value = np.asarray(value, dtype=np.float64)
    if path.multiarray:
        from_dims = list(value.shape)
        _set_layout(msg, from_dims, new)
        _assign(msg, path.steps[0], value.reshape(-1))
        return
    _put(path.steps, 0, msg, value, path.leaf, new)


def _assign(obj, step: Step, value: np.ndarray) -> None:
    current = getattr(obj, step.name)
    if isinstance(current, np.ndarray):
        setattr(obj, step.name, value.astype(current.dtype))
    elif step.type.startswith("float"):
        setattr(obj, step.name, [float(v) for v in value])
    else:
        setattr(obj, step.name, [int(v) for v in value])


def _put(steps, i: int, obj, value: np.ndarray, leaf, new) -> None:
    if i == len(steps):
        for f, v in zip(leaf, value.reshape(-1), strict=True):
            setattr(obj, f, float(v))
        return
    step = steps[i]
    if step.kind in ("array", "sequence"):
        ix = step.index[0] if step.index else "*"
        items = list(getattr(obj, step.name))
        if isinstance(ix, int):
            start, stop = ix, ix + 1
            rows = value.reshape(1, *value.shape)
        else:
            start = ix[0] if isinstance(ix, tuple) else 0
            stop = start + len(value)
            rows = value
        if step.kind == "sequence" and len(items) < stop:
            fill = (lambda: new(step.type)) if i + 1 < len(steps) or leaf else (lambda: 0.0)
            items.extend(fill() for _ in range(stop - len(items)))
        if i + 1 == len(steps) and not leaf:  # numbers
            arr = np.asarray(items, dtype=np.float64)
            arr[start:stop] = rows
            _assign(obj, step, arr)
            return
        for k, row in enumerate(rows):
            _put(steps, i + 1, items[start + k], np.asarray(row), leaf, new)
        if step.kind == "sequence":
            setattr(obj, step.name, items)
        return
    if step.kind == "base":
        setattr(obj, step.name, float(value) if step.type.startswith("float") else int(value))
        return
    _put(steps, i + 1, getattr(obj, step.name), value, leaf, new)


def _set_layout(msg, dims: list[int], new) -> None:
    layout = msg.layout
    layout.dim = []
    stride = int(np.prod(dims)) if dims else 0
    for n, size in enumerate(dims):
        d = new("std_msgs/msg/MultiArrayDimension")
        d.label, d.size, d.stride = f"dim{n}", int(size), int(stride)
        stride //= max(int(size), 1)
        layout.dim.append(d)
    layout.data_offset = 0


def set_stamp(msg, t: float, frame_id: str | None = None) -> None:
    """A stamped message's header: stamp `t` seconds (and the frame, where given)."""
    sec = int(np.floor(t))
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = min(int(round((t - sec) * 1e9)), 999_999_999)
    if frame_id is not None:
        msg.header.frame_id = frame_id
