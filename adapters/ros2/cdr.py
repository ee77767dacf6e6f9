"""A topic map's numbers read straight out of serialized ROS 2 messages (CDR, the bytes DDS
carries and rosbag2 stores), without making a message object (docs/ros2.md, "Performance"):
the node subscribes to its topics' bytes (rclpy's conversion of each message into Python
objects was most of its work), and a bag's messages are read a topic at a time, as columns.

Where a message's numbers lie follows from the lengths of the strings and sequences before
them. The first message of a topic is walked field by field by the CDR rules (each number
aligned to its size from the start of the payload; a string or a sequence starts with its
uint32 length) and what it gives is kept as a `Layout`: the places and values of those
lengths, and the offset of every number a path reads. A later message with the same lengths at
the same places has the same layout, so its numbers are gathered at the same offsets (one
numpy gather for all of a bag's messages of the topic that share it); one with other lengths is
walked again. The paths are applied to the walked offsets by `paths.py`'s own walk, so an index
past a sequence's end is the same `FieldProblem`, with the same words, as on a message object.

What this does not read (a payload other than little-endian plain CDR, a wide string or a
float128 on the way) is left to the caller's deserialiser (`None`, or `slow` rows).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from .paths import CompiledPath, FieldProblem, _walk, layout_part

_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4  # rosbags' node kinds (paths.py's)
CDR_LE = b"\x00\x01"  # the encapsulation of little-endian plain CDR (every ROS 2 middleware's)
_U32 = struct.Struct("<I")
_DTYPES = {
    "bool": "u1", "byte": "u1", "char": "u1", "octet": "u1", "int8": "i1", "uint8": "u1",
    "int16": "<i2", "uint16": "<u2", "int32": "<i4", "uint32": "<u4", "int64": "<i8",
    "uint64": "<u8", "float32": "<f4", "float64": "<f8",
}  # fmt: skip
_SIZES = {name: np.dtype(code).itemsize for name, code in _DTYPES.items()}
MAX_LAYOUTS = 8  # a topic's layouts kept (its messages' lengths vary seldom)


class Unreadable(ValueError):
    """A message this reader does not read (the caller deserialises it), or one cut short."""


@dataclass
class Decoded:
    """One message's numbers: each path's value (float64) or the FieldProblem it has, the
    header stamp (s) where asked for, the episodes topic's value where asked for."""

    values: dict
    stamp: float | None = None
    episode: int | bool | None = None


class _Walk:
    """One message walked: the lengths read on the way, and the numbers' offsets (ids into
    `offsets` / `kinds`). Positions are the payload's (CDR aligns from its start, after the
    4 bytes of the encapsulation); what is recorded is the byte's place in the message."""

    def __init__(self, store, raw: bytes):
        self.store, self.raw, self.end = store, raw, len(raw) - 4
        self.lengths: list[tuple[int, int]] = []  # (byte, value) of each uint32 length read
        self.offsets: list[int] = []
        self.kinds: list[str] = []

    def _length(self, pos: int) -> tuple[int, int]:
        pos = (pos + 3) & -4
        if pos + 4 > self.end:
            raise Unreadable("cut short")
        (n,) = _U32.unpack_from(self.raw, 4 + pos)
        self.lengths.append((4 + pos, n))
        return pos + 4, n

    def message(self, msgtype: str, pos: int, record: bool, upto: int | None = None):
        """Walk a message from `pos`: (its tree of ids, where it ends). `upto`: walk only its
        first fields (the rest are read by nobody)."""
        fields = self.store.fielddefs[msgtype][1]
        tree = SimpleNamespace() if record else None
        for k, (name, node) in enumerate(fields):
            if upto is not None and k >= upto:
                break
            value, pos = self.node(node, pos, record)
            if record:
                setattr(tree, name, value)
        return tree, pos

    def node(self, node, pos: int, record: bool):
        kind, detail = node
        if kind == _NAME:
            return self.message(detail, pos, record)
        if kind == _BASE:
            base = detail[0]
            if base == "string":
                pos, n = self._length(pos)
                if n < 1 or pos + n > self.end:
                    raise Unreadable(f"a string of length {n} at {pos}")
                return None, pos + n
            return self.numbers(base, pos, 1, record, scalar=True)
        inner, size = detail
        if kind == _SEQUENCE:
            pos, size = self._length(pos)
        if inner[0] == _BASE and inner[1][0] != "string":
            return self.numbers(inner[1][0], pos, size, record)
        items = []
        for _ in range(size):
            value, pos = self.node(inner, pos, record)
            items.append(value)
        return (items if record else None), pos

    def numbers(self, base: str, pos: int, count: int, record: bool, scalar: bool = False):
        size = _SIZES.get(base)
        if size is None:
            raise Unreadable(f"{base} is not read here")
        if count:
            pos = (pos + size - 1) & -size
        end = pos + size * count
        if end > self.end:
            raise Unreadable(f"{count} x {base} at {pos}: cut short")
        if not record:
            return None, end
        first = len(self.offsets)
        self.offsets.extend(range(4 + pos, 4 + end, size))
        self.kinds.extend([base] * count)
        if scalar:
            return first, end
        return np.arange(first, first + count), end


@dataclass
class _Gather:
    """The numbers of one base type in a layout: their byte offsets, and how to read them."""

    base: str
    index: np.ndarray  # (K, size) byte offsets

    def read(self, data: np.ndarray, starts: np.ndarray | None = None) -> np.ndarray:
        """(K,) values from one message's bytes, or (M, K) from the messages at `starts` in
        `data` (all of them, one after the other)."""
        raw = data[self.index] if starts is None else data[starts[:, None, None] + self.index]
        values = np.ascontiguousarray(raw).view(_DTYPES[self.base])[..., 0]
        if self.base == "bool":
            values = values != 0
        return values.astype(np.float64)


@dataclass
class Layout:
    """Where one message's numbers are (see the module's docstring); every message with the
    same `lengths` shares it."""

    lengths: tuple[tuple[int, int], ...]
    need: int  # bytes a message must have
    gathers: list[_Gather]
    paths: dict  # name -> (gather number, columns, shape) or FieldProblem, or a MultiArray's
    stamp: tuple | None = None  # (gather, column) of sec and of nanosec
    episode: tuple | None = None  # (gather, column)
    one: list | None = None  # how `TopicReader.one` reads each path (`_one_message`)

    def matches(self, raw: bytes) -> bool:
        if len(raw) < self.need:
            return False
        for pos, n in self.lengths:
            if _U32.unpack_from(raw, pos)[0] != n:
                return False
        return True


@dataclass
class _MultiArray:
    """A MultiArray's `data`, shaped by the layout each message carries."""

    data: tuple  # (gather, columns) of every element of data
    dims: list  # (gather, column) of each dimension's size
    offset: tuple  # (gather, column) of data_offset


class TopicReader:
    """Reads one topic's mapped numbers from its messages' bytes: `paths` (name ->
    CompiledPath of this topic's type), its header stamp with `stamp`, the episodes topic's
    `data` with `episode` ("number" or "reset")."""

    def __init__(
        self, store, msgtype: str, paths: dict[str, CompiledPath], stamp: bool = False,
        episode: str | None = None,
    ):  # fmt: skip
        self.store, self.msgtype, self.paths = store, msgtype, paths
        self.episode_kind = episode
        defs = dict(store.fielddefs[msgtype][1])
        fields = list(defs)
        self.stamp_path = None  # as paths.stamp_of reads it: header.stamp, or a Header's stamp
        if stamp and defs.get("header") == (_NAME, "std_msgs/msg/Header"):
            self.stamp_path = ("header", "stamp")
        elif stamp and defs.get("stamp") == (_NAME, "builtin_interfaces/msg/Time"):
            self.stamp_path = ("stamp",)
        wanted = {p.steps[0].name for p in paths.values()}
        if self.stamp_path:
            wanted.add(self.stamp_path[0])
        if episode == "number" or (episode == "reset" and "data" in fields):
            wanted.add("data")
        last = max((fields.index(name) for name in wanted), default=-1)
        self.upto = last + 1  # the fields walked: the rest are read by nobody
        self.layouts: list[Layout] = []
        self.walked = 0  # layouts walked so far

    # ------------------------------------------------------------------------------ layouts
    def layout(self, raw: bytes) -> Layout:
        """The layout of `raw`: a known one it matches, else walked (Unreadable where it is
        not readable here)."""
        for known in self.layouts:
            if known.matches(raw):
                return known
        if raw[:2] != CDR_LE:
            raise Unreadable("not little-endian plain CDR")
        walk = _Walk(self.store, raw)
        try:
            tree, _ = walk.message(self.msgtype, 0, True, self.upto)
            layout = self._layout(walk, tree)
        except (struct.error, IndexError, KeyError, AttributeError, ValueError) as exc:
            if isinstance(exc, Unreadable):
                raise
            raise Unreadable(f"{type(exc).__name__}: {exc}") from None
        self.walked += 1
        self.layouts.insert(0, layout)
        del self.layouts[MAX_LAYOUTS:]
        return layout

    def _layout(self, walk: _Walk, tree) -> Layout:
        kinds = walk.kinds
        groups: dict[str, list[int]] = {}  # base -> ids
        column: dict[int, tuple[int, int]] = {}

        def place(ids) -> None:
            for i in np.asarray(ids, dtype=np.int64).reshape(-1).tolist():
                if i not in column:
                    group = groups.setdefault(kinds[i], [])
                    column[i] = (kinds[i], len(group))
                    group.append(i)

        paths: dict = {}
        for name, path in self.paths.items():
            if path.multiarray:
                data_ids = np.asarray(tree.data, dtype=np.int64)
                dim_ids = [d.size for d in tree.layout.dim]
                place(data_ids)
                place(dim_ids + [tree.layout.data_offset])
                paths[name] = ("multiarray", data_ids, dim_ids, tree.layout.data_offset)
                continue
            try:
                ids = np.asarray(_walk(path.steps, 0, tree, path.leaf), dtype=np.int64)
            except FieldProblem as exc:
                paths[name] = exc
                continue
            if path.leaf_scalar:
                ids = ids[..., 0]
            place(ids)
            paths[name] = ("ids", ids)
        stamp = episode = None
        if self.stamp_path:
            t = tree
            for part in self.stamp_path:
                t = getattr(t, part)
            place([t.sec, t.nanosec])
            stamp = (t.sec, t.nanosec)
        if self.episode_kind and hasattr(tree, "data"):
            place([tree.data])
            episode = tree.data
        order = sorted(groups)
        gathers = []
        for base in order:
            ids = groups[base]
            size = _SIZES[base]
            starts = np.asarray([walk.offsets[i] for i in ids], dtype=np.int64)
            gathers.append(_Gather(base, starts[:, None] + np.arange(size)))
        number = {base: g for g, base in enumerate(order)}

        def where(ids):
            """(gather, columns) of an array of ids of one base type, else per element."""
            ids = np.asarray(ids, dtype=np.int64)
            flat = ids.reshape(-1).tolist()
            bases = {column[i][0] for i in flat}
            if len(bases) == 1:
                base = bases.pop()
                cols = np.asarray([column[i][1] for i in flat], dtype=np.int64)
                return number[base], cols.reshape(ids.shape)
            return None, [(number[column[i][0]], column[i][1]) for i in flat], ids.shape

        placed: dict = {}
        for name, entry in paths.items():
            if isinstance(entry, FieldProblem):
                placed[name] = entry
            elif entry[0] == "ids":
                placed[name] = where(entry[1])
            else:
                _, data_ids, dim_ids, offset_id = entry
                placed[name] = _MultiArray(
                    where(data_ids), [where([d]) for d in dim_ids], where([offset_id])
                )
        ends = [walk.offsets[i] + _SIZES[kinds[i]] for i in column]
        need = max([*ends, *(pos + 4 for pos, _ in walk.lengths), 4])
        layout = Layout(
            tuple(walk.lengths), need, gathers, placed,
            stamp=(where([stamp[0]]), where([stamp[1]])) if stamp else None,
            episode=where([episode]) if episode is not None else None,
        )  # fmt: skip
        layout.one = _one_message(walk, paths, stamp, episode)
        return layout

    # ------------------------------------------------------------------------------ reading
    def one(self, raw: bytes) -> Decoded | None:
        """One message's numbers, or None where it is not read here (deserialise it)."""
        try:
            layout = self.layout(raw)
        except Unreadable:
            return None
        if layout.one is not None:  # numbers at offsets and strides: views of the bytes
            readers, stamp, episode = layout.one
            values = {name: read(raw) for name, read in readers}
            if stamp is not None:
                sec, nanosec = _TIME.unpack_from(raw, stamp)
                stamp = sec + nanosec * 1e-9  # (as paths.stamp_of)
            if episode is not None:
                fmt, at = episode
                (value,) = fmt.unpack_from(raw, at)
                episode = int(value) if self.episode_kind == "number" else bool(value)
            elif self.episode_kind == "reset":
                episode = True
            return Decoded(values, stamp, episode)
        data = np.frombuffer(raw, dtype=np.uint8)
        group = self._group(layout, [g.read(data)[None] for g in layout.gathers], np.zeros(1))
        (part,) = group
        values = {k: v if isinstance(v, FieldProblem) else v[0] for k, v in part.values.items()}
        stamp = None if part.stamps is None else float(part.stamps[0])
        episode = None if part.episodes is None else part.episodes[0]
        return Decoded(values, stamp, episode)

    def many(self, raws: list[bytes]) -> tuple[list[Group], np.ndarray]:
        """The messages' numbers as columns, a `Group` per layout, and the messages not read
        here (their indices: deserialise them)."""
        if not raws:
            return [], np.zeros(0, dtype=np.int64)
        lengths = np.fromiter((len(r) for r in raws), dtype=np.int64, count=len(raws))
        starts = np.zeros(len(raws), dtype=np.int64)
        np.cumsum(lengths[:-1], out=starts[1:])
        buf = np.frombuffer(b"".join(raws), dtype=np.uint8)
        left = np.arange(len(raws))
        groups: list[Group] = []
        unread: list[int] = []
        while len(left):
            first = int(left[0])
            try:
                layout = self.layout(raws[first])
            except Unreadable:
                unread.append(first)
                left = left[1:]
                continue
            mine = left[self._matching(layout, buf, starts[left], lengths[left])]
            columns = [g.read(buf, starts[mine]) for g in layout.gathers]
            groups += self._group(layout, columns, mine)
            left = np.setdiff1d(left, mine, assume_unique=True)
        return groups, np.asarray(unread, dtype=np.int64)

    @staticmethod
    def _matching(layout: Layout, buf, starts, lengths) -> np.ndarray:
        ok = lengths >= layout.need
        for pos, n in layout.lengths:
            at = np.where(ok, starts + pos, 0)[:, None] + np.arange(4)
            ok &= buf[at].copy().view("<u4")[:, 0] == n
        return np.flatnonzero(ok)

    def _group(self, layout: Layout, columns: list, rows: np.ndarray) -> list[Group]:
        """The values of messages of one layout (columns: each gather's (m, K) numbers): one
        Group, or one per MultiArray layout among them."""

        def at(where, sub=slice(None)):
            number, cols = where[0], where[1]
            if number is not None:
                return columns[number][sub][:, cols]
            m = len(rows) if isinstance(sub, slice) else len(sub)
            out = np.empty((m, len(cols)))
            for j, (g, c) in enumerate(cols):
                out[:, j] = columns[g][sub][:, c]
            return out.reshape((m, *where[2]))

        stamps = episodes = None
        if layout.stamp is not None:
            sec, nanosec = (at(w)[:, 0] for w in layout.stamp)
            stamps = sec + nanosec * 1e-9  # (as paths.stamp_of: sec + nanosec * 1e-9)
        if layout.episode is not None:
            data = at(layout.episode)[:, 0]
            number = self.episode_kind == "number"
            episodes = [int(v) if number else bool(v) for v in data.tolist()]
        elif self.episode_kind == "reset":  # an Empty: each message starts an episode
            episodes = [True] * len(rows)
        values: dict = {}
        arrays = [(n, e) for n, e in layout.paths.items() if isinstance(e, _MultiArray)]
        for name, entry in layout.paths.items():
            if not isinstance(entry, _MultiArray):
                values[name] = entry if isinstance(entry, FieldProblem) else at(entry)
        if not arrays:
            return [Group(rows, values, stamps, episodes)]
        # a MultiArray's shape is in each message: the messages split by their layouts
        keys = np.concatenate(
            [np.concatenate([at(d) for d in e.dims] + [at(e.offset)], axis=1) for _, e in arrays],
            axis=1,
        ).astype(np.int64)
        distinct, which = np.unique(keys, axis=0, return_inverse=True)
        out = []
        for g, key in enumerate(distinct.tolist()):
            sub = np.flatnonzero(which.reshape(-1) == g)
            part = {n: (v if isinstance(v, FieldProblem) else v[sub]) for n, v in values.items()}
            k = 0
            for name, entry in arrays:
                dims, offset = key[k : k + len(entry.dims)], key[k + len(entry.dims)]
                k += len(entry.dims) + 1
                data = at(entry.data, sub)
                try:
                    start, stop, shape = layout_part(data.shape[1], dims, offset)
                except FieldProblem as exc:
                    part[name] = exc
                    continue
                part[name] = data[:, start:stop].reshape((len(sub), *shape))
            out.append(
                Group(
                    rows[sub], part, None if stamps is None else stamps[sub],
                    None if episodes is None else [episodes[i] for i in sub.tolist()],
                )
            )  # fmt: skip
        return out


@dataclass
class Group:
    """Messages of one layout, as columns: their indices among those read, each path's values
    ((m, *shape) float64) or the FieldProblem all of them have, their header stamps (s), the
    episodes topic's values."""

    rows: np.ndarray
    values: dict
    stamps: np.ndarray | None = None
    episodes: list | None = None


_TIME = struct.Struct("<iI")  # builtin_interfaces/msg/Time: sec, nanosec
_FORMATS = {
    "bool": "?", "byte": "B", "char": "B", "octet": "B", "int8": "b", "uint8": "B",
    "int16": "<h", "uint16": "<H", "int32": "<i", "uint32": "<I", "int64": "<q",
    "uint64": "<Q", "float32": "<f", "float64": "<d",
}  # fmt: skip


def _one_message(walk: _Walk, paths: dict, stamp, episode):
    """How one message of this layout is read the quickest: each path's numbers as an array
    view of the bytes (an offset, a shape and strides: a slice, every pose's position), the
    stamp and the episode by `struct`; None where a path's numbers are not so (of several
    types, or a MultiArray's)."""
    offsets, kinds = walk.offsets, walk.kinds
    readers = []
    for name, entry in paths.items():
        if isinstance(entry, FieldProblem):
            readers.append((name, lambda raw, problem=entry: problem))
            continue
        if entry[0] != "ids":
            return None
        ids = entry[1]
        flat = ids.reshape(-1).tolist()
        bases = {kinds[i] for i in flat}
        if len(bases) > 1:
            return None
        base = bases.pop() if bases else "float64"
        dtype = np.dtype(_DTYPES[base])
        at = np.asarray([offsets[i] for i in flat], dtype=np.int64).reshape(ids.shape)
        view = _strided(at, dtype.itemsize)
        if view is None:
            return None
        start, strides = view
        readers.append((name, _viewer(ids.shape, dtype, start, strides, base == "bool")))
    stamp_at = None
    if stamp is not None:
        sec, nanosec = offsets[stamp[0]], offsets[stamp[1]]
        if nanosec != sec + 4:
            return None
        stamp_at = sec
    episode_at = None
    if episode is not None:
        episode_at = (struct.Struct(_FORMATS[kinds[episode]]), offsets[episode])
    return readers, stamp_at, episode_at


def _strided(at: np.ndarray, itemsize: int) -> tuple[int, tuple] | None:
    """(offset, strides) where the byte offsets `at` are those of an array view, else None."""
    if at.size == 0:
        return 0, (itemsize,) * at.ndim
    start = int(at.reshape(-1)[0])
    if at.ndim == 0:  # one number
        return start, ()
    strides = [
        int(np.take(at, 1, axis=axis).reshape(-1)[0]) - start if at.shape[axis] > 1 else itemsize
        for axis in range(at.ndim)
    ]
    grid = np.indices(at.shape).reshape(at.ndim, -1)
    expected = start + (np.asarray(strides, dtype=np.int64)[:, None] * grid).sum(axis=0)
    if not np.array_equal(expected, at.reshape(-1)) or any(s <= 0 for s in strides):
        return None
    return start, tuple(strides)


def _viewer(shape: tuple, dtype: np.dtype, start: int, strides: tuple, boolean: bool):
    def read(raw: bytes) -> np.ndarray:
        view = np.ndarray(shape, dtype, buffer=raw, offset=start, strides=strides)
        return (view != 0 if boolean else view).astype(np.float64)

    return read
