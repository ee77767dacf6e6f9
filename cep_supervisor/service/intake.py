"""The one intake: every form a state comes in (a lone state, a run of streamed states, a
batch, a JSON Lines line, a recorded message) decoded into one typed columnar form, `Columns`:
the columns of engine ticks, each row's error where it is rejected (docs/architecture.md).

`decode_states` takes states each with the environment of its key (or none: JSON Lines);
`decode_batch` a batch. A state in the plain form an encoder writes (whole numbers as ints,
fields as numbers or the binary array form, nil) is decoded by msgspec straight into typed
structs (`_PlainState`), which validate as they decode; the fields of a run of them become
columns by joining their bytes. Any other state, and any that the typed form does not hold
exactly, takes the full check (`protocol.parse_state`): the one place the rules and their
messages are written, so that both give the same answers.
"""

from __future__ import annotations

import math
from functools import cached_property, lru_cache
from typing import Annotated, Literal

import msgspec
import numpy as np

from . import protocol as P
from .protocol import MAX_DIMS, MAX_WHOLE, Limits, ProtocolError

_NAN = np.nan


class Columns:
    """States as the columns of engine ticks, row i the i-th input: `env` the ids as sent,
    `key` each row's identity (its text, as in its key expression), `episode`, `step`, `seq`,
    `t` (NaN: none), `reset`, `fields` (name -> float64 array of shape (n, ...), NaN where a
    row sent none; a list of each row's array or None where the rows disagree on the shape),
    `given` (name -> the rows that sent a value, where not every row did), `action_size` (-1:
    none), `errors` (row -> why it is rejected already). A batch has its `group` and
    `detail` (false: answered without `fired` and `active`).

    Where per-source admission or a bound on the bytes decoded per source come in, they
    read and set `errors` here, before the session admits the rows."""

    __slots__ = ("env", "_key", "episode", "step", "seq", "t", "reset", "fields", "given",
                 "action_size", "actions", "errors", "group", "detail")  # fmt: skip

    def __init__(self, env, key, episode, step, seq, t, reset, fields, *, given=None,
                 action_size=None, actions=None, errors=None, group=None, detail=True):  # fmt: skip
        n = len(env)
        self.env, self._key = env, key
        self.episode = np.asarray(episode, dtype=np.int64)
        self.step = np.asarray(step, dtype=np.float64)
        self.seq = np.asarray(seq, dtype=np.int64)
        self.t = np.asarray(t, dtype=np.float64)
        self.reset = np.asarray(reset, dtype=bool)
        self.fields = fields
        self.given = given or {}
        self.action_size = np.full(n, -1) if action_size is None else action_size
        self.actions = actions  # per row (or an (n, A) array): what was sent, for row views
        self.errors: dict[int, ProtocolError] = errors or {}
        self.group, self.detail = group, detail

    def __len__(self) -> int:
        return len(self.env)

    def nbytes(self) -> int:
        """About the memory the columns hold: their arrays' bytes (the fields' `given` masks
        too) and 8 a row for the ids."""
        arrays = [self.episode, self.step, self.seq, self.t, self.reset, self.action_size]
        arrays += [v for v in self.fields.values() if isinstance(v, np.ndarray)]
        arrays += [m for m in self.given.values() if isinstance(m, np.ndarray)]
        if isinstance(self.actions, np.ndarray):
            arrays.append(self.actions)
        return sum(a.nbytes for a in arrays) + 8 * len(self.env)

    @property
    def key(self) -> list:
        """Each row's identity: the text of its environment (made when first asked for)."""
        if self._key is None:
            self._key = [None if e is None else str(e) for e in self.env]
        return self._key

    def row(self, i: int) -> P.StateSample:
        """Row i as the one state it stands for (what a timeline draws)."""
        fields = {}
        for name, values in self.fields.items():
            given = self.given.get(name)
            if values is not None and (given is None or given[i]):
                value = values[i]
                if value is not None:
                    fields[name] = value
        t = float(self.t[i])
        action = None if self.actions is None else self.actions[i]
        return P.StateSample(self.env[i], int(self.episode[i]), int(self.step[i]),
                             int(self.seq[i]), None if t != t else t, fields,
                             None if action is None else np.asarray(action, dtype=np.float64),
                             bool(self.reset[i]))  # fmt: skip


# -------------------------------------------------------------------------- the plain form
class _Array(msgspec.Struct):
    """The binary array form of a field."""

    dtype: Literal["<f8", "<f4", "<i8", "|u1"]
    shape: Annotated[list[Annotated[int, msgspec.Meta(ge=0)]], msgspec.Meta(max_length=MAX_DIMS)]
    data: bytes


_Whole = Annotated[int, msgspec.Meta(ge=-MAX_WHOLE, le=MAX_WHOLE)]


@lru_cache(maxsize=8)
def _plain_decoder(max_elements: int) -> msgspec.msgpack.Decoder:
    """The decoder of a state in the plain form, its fields left as their bytes (`Raw`):
    what `parse_state` accepts, decoded to the same values; what it would reject, or read
    otherwise, it does not decode."""
    action = Annotated[list[float], msgspec.Meta(max_length=max_elements)]
    plain = msgspec.defstruct("PlainState", [
        ("v", Literal[1]), ("env", int | str), ("episode", _Whole), ("step", _Whole),
        ("seq", _Whole), ("fields", msgspec.Raw), ("t", float | None, None),
        ("reset", bool | None, None), ("action", action | None, None),
    ], gc=False)  # fmt: skip
    return msgspec.msgpack.Decoder(plain)


@lru_cache(maxsize=8)
def _fields_decoder(max_fields: int) -> msgspec.msgpack.Decoder:
    """The decoder of a plain state's fields: numbers, nil, the binary array form, and
    lists (each read by `protocol.decode_array`, the rule of the full check)."""
    fields = Annotated[dict[str, float | _Array | list | None], msgspec.Meta(max_length=max_fields)]
    return msgspec.msgpack.Decoder(fields)


def _plain(entries, limits: Limits) -> list:
    """Each entry's plain state, or None where it is not one (or not bytes)."""
    decode = _plain_decoder(limits.max_array_elements).decode
    out = []
    for key, payload in entries:
        state = None
        if type(payload) is bytes and len(payload) <= limits.max_message_bytes:
            try:
                state = decode(payload)
            except (msgspec.DecodeError, RecursionError):
                pass  # the full check says why
            if state is not None and key is not None and str(state.env) != key:
                state = None  # (checked in full: its error names both)
        out.append(state)
    return out


def _full(key, payload, limits: Limits) -> P.StateSample | ProtocolError:
    """The full check of one state: its sample, or why it is rejected."""
    try:
        msg = P.unpack(payload, limits) if isinstance(payload, bytes | bytearray) else payload
        return P.parse_state(msg, limits, key)
    except ProtocolError as err:
        err.env = key if err.env is None else err.env
        err.__traceback__ = None  # kept in the columns: not the frames (and the payload)
        return err
    except Exception as exc:  # noqa: BLE001 - whatever it holds, it is this state's problem
        return P.internal_error(exc, env=key)


def decode_states(entries: list[tuple[str | None, object]], limits: Limits | None = None):
    """States, each (the environment of its key, or None; its payload: msgpack bytes or an
    already decoded map), as one `Columns` in their order."""
    limits = limits or Limits()
    n = len(entries)
    plain = _plain(entries, limits)
    at = [i for i, s in enumerate(plain) if s is not None]
    source = entries[at[0]][0] if len(at) == 1 else None
    fields, given, demoted = _plain_fields([plain[i] for i in at], limits, source)
    for j in demoted:
        plain[at[j]] = None
    ts = [None if s is None else s.t for s in plain]
    for i in [i for i, x in enumerate(ts) if x is not None and not math.isfinite(x)]:
        plain[i] = None  # (an infinite or NaN t: the full check says so)
    rows = list(plain)
    errors = {}
    for i in [i for i, s in enumerate(plain) if s is None]:
        rows[i] = _full(*entries[i], limits)
        if isinstance(rows[i], ProtocolError):
            errors[i], rows[i] = rows[i], None
    if any(p is None for p in plain):  # some took the full check: fields as each row's arrays
        fields, given = _every_row(rows, plain, at, fields, given)
    env = [None if r is None else r.env for r in rows]
    key = [k if k is not None else (None if e is None else str(e))
           for (k, _), e in zip(entries, env, strict=True)]  # fmt: skip
    counters = np.array([(0, 0, 0) if r is None else (r.episode, r.step, r.seq) for r in rows],
                        dtype=np.int64).reshape(n, 3)  # fmt: skip
    actions = [None if r is None else r.action for r in rows]
    return Columns(
        env, key, counters[:, 0], counters[:, 1], counters[:, 2],
        np.array([None if r is None else r.t for r in rows], dtype=np.float64),
        [False if r is None else bool(r.reset) for r in rows], fields, given=given,
        action_size=np.array([-1 if a is None else len(a) for a in actions], dtype=np.int64),
        actions=actions, errors=errors,
    )  # fmt: skip


def sample_columns(samples: list[P.StateSample], limits: Limits | None = None) -> Columns:
    """States an adapter formed itself (`StateSample`s: typed fields, no wire form, such as
    the ROS 2 node's) as one `Columns`, without the trip through msgpack. What this takes is
    what `decode_states` takes of the same states packed, value for value; a state it cannot
    say so of (a field past the limits, a t that is not finite, a name that is no text) goes
    the wire's way, for that check's error."""
    limits = limits or Limits()
    if not all(_taken_as_is(s, limits) for s in samples):
        return decode_states([(None, P.pack(P.state_message(
            s.env, s.episode, s.step, s.seq, s.fields, t=s.t, action=s.action, reset=s.reset,
        ))) for s in samples])  # fmt: skip
    names = dict.fromkeys(name for s in samples for name in s.fields)
    fields, given = {}, {}
    for name in names:
        fields[name], sent = stacked([s.fields.get(name) for s in samples])
        if sent is not None:
            given[name] = sent
    actions = [s.action for s in samples]
    return Columns(
        [s.env for s in samples], None, [s.episode for s in samples],
        [s.step for s in samples], [s.seq for s in samples],
        [_NAN if s.t is None else s.t for s in samples], [s.reset for s in samples],
        fields, given=given,
        action_size=np.array([-1 if a is None else len(a) for a in actions], dtype=np.int64),
        actions=actions if any(a is not None for a in actions) else None,
    )  # fmt: skip


def _taken_as_is(s: P.StateSample, limits: Limits) -> bool:
    """Whether the wire's check would take this state's values as they are."""
    if s.t is not None and not math.isfinite(s.t) or len(s.fields) > limits.max_fields:
        return False
    if not all(abs(v) <= MAX_WHOLE for v in (s.episode, s.step, s.seq)):
        return False
    size = 0
    for name, value in s.fields.items():
        if type(name) is not str or value.size > limits.max_array_elements:
            return False
        if value.ndim > MAX_DIMS or value.dtype != np.float64:
            return False
        size += value.nbytes + len(name) + 64
    if s.action is not None and (s.action.ndim != 1 or s.action.dtype != np.float64):
        return False
    return size < limits.max_message_bytes // 2  # (the packed state is smaller than this)


def _plain_fields(states: list, limits: Limits, source=None):
    """The fields of plain states as columns: ({name: column}, {name: the rows that sent
    it, where not all did}, the states whose fields are not what they say). A run whose
    fields are byte for byte those of its first but for their values (`_Template`) is read
    as one matrix; any other, each state's fields decoded on its own. `source`: a lone
    state's environment."""
    if not states:
        return {}, {}, []
    raws = [s.fields for s in states]
    columns = _Template.columns(raws, limits, source)
    if columns is not None:
        return columns, {}, []
    decode = _fields_decoder(limits.max_fields).decode
    maps, demoted = [], set()
    for j, raw in enumerate(raws):
        try:
            maps.append(decode(raw))
        except (msgspec.DecodeError, RecursionError):
            maps.append({})
            demoted.add(j)
    names = dict.fromkeys(maps[0])
    if any(m.keys() != names.keys() for m in maps):
        names = dict.fromkeys(name for m in maps for name in m)
    fields, given = {}, {}
    for name in names:
        values = [m.get(name) for m in maps]
        kinds = set(map(type, values))
        column, sent, bad = None, None, ()
        if kinds == {_Array}:
            column = _joined(values, limits)
        elif kinds <= {float, type(None)}:
            column = np.array(values, dtype=np.float64)
        if column is None:  # mixed forms, or a value that is not what it says: one by one
            column, sent, bad = _one_by_one(values, limits)
        fields[name] = column
        if sent is not None:
            given[name] = sent
        demoted.update(bad)
    return fields, given, sorted(demoted)


class _Template:
    """The bytes of one plain state's fields, and where in them each value is (a binary
    array's data, a float64, the float64s of a list): another state's fields that are the
    same bytes but there hold the same fields of the same shapes, each with its own values
    there. The first state's fields are decoded and checked in full; the others are
    compared, not decoded."""

    def __init__(self, raw: bytes, fields: dict, values: dict):
        self.raw, self.fields, self.values = raw, fields, values  # name -> (start, dtype, shape)
        fixed = np.ones(len(raw), dtype=bool)
        self.gathers = {}  # name -> the bytes of a list's values, in order
        for name, (start, dtype, shape) in values.items():
            size = np.dtype(dtype).itemsize
            if isinstance(start, np.ndarray):  # a list: each value's first byte
                self.gathers[name] = (start[:, None] + np.arange(size)).ravel()
                fixed[self.gathers[name]] = False
            else:
                fixed[start : start + size * math.prod(shape)] = False
        self.fixed, self.bytes = fixed, np.frombuffer(raw, dtype=np.uint8)

    _last: dict = {}  # limits -> the template of the last run
    # lone states (lock-step agents send one layout each), the least recently used going
    # first: (limits, bytes) -> the last template made for fields of that size, shared by
    # every source (a fleet of one layout); and (that, source) -> the source's own, or None
    # where its fields make none (so that it is not tried again for each of its states, and
    # another source's fields of the same size are not read the slow way for it)
    _lone: dict = {}
    _lone_own: dict = {}

    def holds(self, raw: bytes) -> bool:
        """Whether these fields' bytes are the template's but for the values."""
        return not (np.frombuffer(raw, dtype=np.uint8) != self.bytes)[self.fixed].any()

    @classmethod
    def of(cls, raw: bytes, limits: Limits) -> _Template | None:
        try:
            fields = _fields_decoder(limits.max_fields).decode(raw)
        except (msgspec.DecodeError, RecursionError):
            return None
        values = _value_places(raw)
        if values is None or set(values) - set(fields):
            return None
        for name, value in fields.items():  # (one row: the checks of a run's column)
            if isinstance(value, _Array) and _joined([value], limits) is None:
                return None
            if type(value) is list:  # the full check's rule, and the shape found here
                try:
                    if P.decode_array(value, name, limits).shape != values[name][2]:
                        return None
                except ProtocolError:
                    return None
        return cls(raw, fields, values)

    @classmethod
    def _of_lone(cls, first: bytes, limits: Limits, source) -> _Template | None:
        """The template of a lone state's fields (a small one's: a lock-step agent's) from
        `source` (its key's environment)."""
        if len(first) > _LONE_BYTES:
            return None
        slot = (limits.max_fields, limits.max_array_elements, len(first))
        shared = cls._lone.get(slot)
        if shared is not None and shared.holds(first):
            return _newest(cls._lone, slot, shared, _LONE_TEMPLATES)
        template = cls._lone_own.get((slot, source), _UNSEEN)
        if template is _UNSEEN or (template is not None and not template.holds(first)):
            template = cls.of(first, limits)
        if template is not None:
            _newest(cls._lone, slot, template, _LONE_TEMPLATES)
        return _newest(cls._lone_own, (slot, source), template, _LONE_OWN)

    @cached_property
    def _by_dtype(self) -> tuple:
        """How a lone state's values are read a dtype at a time, not a field at a time (a
        dozen numpy calls less): ((dtype, the bytes of its values in order), ...) and, per
        field, (which of them, its first value and its end there, its shape) or None for
        nil."""
        gathers: dict[str, list] = {}
        places = {}
        for name in self.fields:
            place = self.values.get(name)
            if place is None:
                places[name] = None
                continue
            start, dtype, shape = place
            size, count = np.dtype(dtype).itemsize, math.prod(shape)
            index = self.gathers.get(name)
            if index is None:
                index = np.arange(start, start + size * count)
            parts = gathers.setdefault(dtype, [])
            lo = sum(len(part) for part in parts) // size
            parts.append(index)
            places[name] = (list(gathers).index(dtype), lo, lo + count, shape)
        groups = tuple((dtype, np.concatenate(parts)) for dtype, parts in gathers.items())
        return groups, places

    def _lone_columns(self, first: bytes) -> dict:
        """The fields of one state that this template holds, as columns of one row."""
        groups, places = self._by_dtype
        buffer = np.frombuffer(first, dtype=np.uint8)
        read = [buffer[index].view(dtype).astype(np.float64) for dtype, index in groups]
        return {
            name: np.full(1, _NAN) if place is None
            else read[place[0]][place[1] : place[2]].reshape((1, *place[3]))
            for name, place in places.items()
        }  # fmt: skip

    @classmethod
    def columns(cls, raws: list, limits: Limits, source=None) -> dict | None:
        """The fields of states whose fields are the first's but for their values, as
        columns; None where they are not (or the first's are not what it takes). `source`:
        a lone state's environment."""
        first, k = bytes(raws[0]), len(raws)
        if k == 1:
            template = cls._of_lone(first, limits, source)
            return None if template is None else template._lone_columns(first)
        if list(map(len, raws)).count(len(first)) != k:
            return None
        key = (limits.max_fields, limits.max_array_elements)
        template = cls._last.get(key)  # (a stream sends one layout run after run)
        if template is None or len(template.raw) != len(first) or not template.holds(first):
            template = cls._last[key] = cls.of(first, limits)
            if template is None:
                return None
        rows = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(k, len(first))
        if ((rows != template.bytes).any(axis=0) & template.fixed).any():
            return None
        out = {}
        for name in template.fields:
            place = template.values.get(name)
            if place is None:  # nil in every row
                out[name] = np.full(k, _NAN)
                continue
            start, dtype, shape = place
            gather = template.gathers.get(name)
            if gather is not None:
                block = rows.take(gather, axis=1)
            else:
                size = np.dtype(dtype).itemsize * math.prod(shape)
                block = np.ascontiguousarray(rows[:, start : start + size])
            out[name] = block.view(dtype).reshape((k, *shape)).astype(np.float64)
        return out


def _newest(cache: dict, key, value, most: int):
    """`value` as `cache`'s newest entry under `key`, the oldest dropped past `most`."""
    cache.pop(key, None)
    cache[key] = value
    while len(cache) > most:
        del cache[next(iter(cache))]
    return value


_UNSEEN = object()
_LONE_BYTES = 1 << 16  # lone states' fields of at most this many bytes get a template
_LONE_TEMPLATES = 16  # sizes of lone states' fields, shared by all sources
_LONE_OWN = 64  # sources' own (one of the largest fields holds under 1 MB)
# a template reads at most this many float64s of lists in place: finding their places is a
# Python loop over the lists (a few ms at this many, once per layout, on the worker everyone
# shares) and their index 64 bytes a value; a state of longer lists is decoded, where numpy's
# reading of them dominates anyway
_LIST_VALUES = 1 << 12


def _value_places(raw: bytes) -> dict | None:
    """Where each field's value is in the msgpack bytes of a fields map: name -> (first
    byte, dtype, shape) of a binary array's data or a float64 (big-endian), or (the first
    byte of each float64, ">f8", shape) of a rectangular list of them; None for a form this
    does not read (a value as an int, a float32, ...). Nil has no place (it is NaN)."""
    room = _LIST_VALUES  # (the float64s of lists read in place, in all)
    try:
        n, at = _header(raw, 0, _MAPS)
        out = {}
        for _ in range(n):
            name, at = _string(raw, at)
            if raw[at] == 0xC0:  # nil
                at += 1
            elif raw[at] == 0xCB:  # float64
                out[name], at = (at + 1, ">f8", ()), at + 9
            elif _is_list(raw[at]):
                found = _list_places(raw, at, 1, room)
                if found is None:
                    return None
                starts, shape, at = found
                room -= math.prod(shape)
                out[name] = (np.concatenate(starts), ">f8", shape)
            else:
                entries, at = _header(raw, at, _MAPS)
                dtype = shape = start = None
                for _ in range(entries):
                    key, at = _string(raw, at)
                    if key == "data":
                        size, at = _header(raw, at, _BINS)
                        start, at = at, at + size
                    elif key == "dtype":
                        dtype, at = _string(raw, at)
                    elif key == "shape":
                        count, at = _header(raw, at, _ARRAYS)
                        shape = []
                        for _ in range(count):
                            if raw[at] > 0x7F:  # (not a positive fixint: read in full)
                                return None
                            shape.append(raw[at])
                            at += 1
                    else:
                        return None
                if start is None or dtype is None or shape is None:
                    return None
                out[name] = (start, dtype, tuple(shape))  # (the wire's dtypes are numpy's)
        return out if at == len(raw) else None
    except (IndexError, KeyError, UnicodeDecodeError):
        return None


def _list_places(raw: bytes, at: int, depth: int, room: int):
    """(the first bytes of the float64s of the list at `at` (arrays, in order), its shape,
    where what follows begins) for a rectangular list of float64s nested at most MAX_DIMS
    deep, of at most `room` of them; None for any other list (an empty one, an int in it)."""
    count, at = _header(raw, at, _ARRAYS)
    if not count or depth > MAX_DIMS or count > room:
        return None
    if raw[at] == 0xCB:  # numbers: float64s, 9 bytes apart
        end = at + 9 * count
        if raw[at:end:9] != b"\xcb" * count:
            return None
        return [np.arange(at + 1, end, 9)], (count,), end
    inner = raw[at] - 0x90
    if 0 < inner <= 15 and count * inner <= room and raw[at + 1] == 0xCB:
        # short lists of numbers (a matrix's rows, keypoints): each `1 + 9 * inner` bytes,
        # compared a column at a time rather than read one by one
        stride, end = 1 + 9 * inner, at + count * (1 + 9 * inner)
        if raw[at:end:stride] == bytes([raw[at]]) * count and all(
            raw[at + 1 + 9 * j : end : stride] == b"\xcb" * count for j in range(inner)
        ):
            rows = at + 2 + stride * np.arange(count)[:, None]
            return [(rows + 9 * np.arange(inner)).ravel()], (count, inner), end
    starts, shape = [], None
    for _ in range(count):
        if not _is_list(raw[at]):
            return None
        found = _list_places(raw, at, depth + 1, room)
        if found is None or (shape is not None and found[1] != shape):
            return None
        part, shape, at = found
        starts += part
        room -= math.prod(shape)
    return starts, (count, *shape), at


def _is_list(first: int) -> bool:
    """Whether a msgpack value beginning with this byte is an array (one of `_ARRAYS`)."""
    return 0x90 <= first <= 0x9F or first in (0xDC, 0xDD)


# msgpack headers: (first byte, last byte or None, length bytes) of the maps, arrays, bins
_MAPS = ((0x80, 0x8F, 0), (0xDE, None, 2), (0xDF, None, 4))
_ARRAYS = ((0x90, 0x9F, 0), (0xDC, None, 2), (0xDD, None, 4))
_BINS = ((0xC4, None, 1), (0xC5, None, 2), (0xC6, None, 4))
_STRS = ((0xA0, 0xBF, 0), (0xD9, None, 1), (0xDA, None, 2), (0xDB, None, 4))


def _header(raw: bytes, at: int, kinds) -> tuple[int, int]:
    """(the count or size a header of one of `kinds` says, where what follows begins)."""
    byte = raw[at]
    for first, last, width in kinds:
        if last is not None and first <= byte <= last:
            return byte - first, at + 1
        if byte == first:
            return int.from_bytes(raw[at + 1 : at + 1 + width], "big"), at + 1 + width
    raise KeyError(byte)


def _string(raw: bytes, at: int) -> tuple[str, int]:
    size, at = _header(raw, at, _STRS)
    return raw[at : at + size].decode("utf-8"), at + size


def _joined(values: list, limits: Limits) -> np.ndarray | None:
    """Binary arrays of one field as one column, their bytes joined; None unless they are
    all of one dtype and shape, each holding it."""
    first = values[0]
    n = len(values)
    if [v.dtype for v in values].count(first.dtype) != n:
        return None
    if [v.shape for v in values].count(first.shape) != n:
        return None
    count = math.prod(first.shape)
    datas = [v.data for v in values]
    if count > limits.max_array_elements:
        return None
    if list(map(len, datas)).count(count * P._ITEMSIZE[first.dtype]) != n:
        return None
    try:
        arr = np.frombuffer(b"".join(datas), dtype=P.DTYPES[first.dtype])
        return arr.reshape((n, *first.shape)).astype(np.float64)
    except ValueError:  # (a dimension past what numpy indexes, beside a 0)
        return None


def _one_by_one(values: list, limits: Limits):
    """Values of one field in several forms, each decoded on its own: (column, rows given,
    rows whose value is not what it says)."""
    arrays, bad = [], []
    for j, v in enumerate(values):
        if v is not None and type(v) is not float:
            if isinstance(v, _Array):
                v = {"dtype": v.dtype, "shape": v.shape, "data": v.data}
            try:
                v = P.decode_array(v, "", limits)
            except ProtocolError:
                bad.append(j)
                v = None
        elif v is not None:
            v = np.array(v, dtype=np.float64)
        arrays.append(v)
    column, sent = stacked(arrays)
    return column, sent, bad


def stacked(values: list):
    """Each row's value of one field (an array, or None: not sent) as one column: (float64
    array (n, ...) with NaN where a row sent none, the rows that sent one or None for all),
    or (the list itself, None) where the rows disagree on the shape. nil (a NaN number) is
    missing data: it fits any shape."""
    n = len(values)
    if n == 1:  # a lone state (lock-step): a view of its value
        v = values[0]
        sent = v is not None and not (v.shape == () and v != v)
        return (v[None] if sent else np.full(1, _NAN)), None
    sent = [v is not None and not (v.shape == () and v != v) for v in values]
    shapes = {v.shape for v, s in zip(values, sent, strict=True) if s}
    if len(shapes) > 1:
        return [v if s else None for v, s in zip(values, sent, strict=True)], None
    shape = shapes.pop() if shapes else ()
    if all(sent):
        return np.stack(values).astype(np.float64, copy=False), None
    column = np.full((n, *shape), _NAN)
    for j, (v, s) in enumerate(zip(values, sent, strict=True)):
        if s:
            column[j] = v
    return column, (None if not shape else np.array(sent))


def _every_row(rows: list, plain: list, at: list[int], fields: dict, given: dict):
    """The columns of all rows, where some took the full check (their fields as arrays)
    beside the plain ones (`fields` of the plain rows `at`)."""
    if len(rows) == 1 and rows[0] is not None and plain[0] is None:  # a lone state (lock-step):
        return {name: value[None] for name, value in rows[0].fields.items()}, {}  # its views
    position = {i: j for j, i in enumerate(at)}
    names = dict.fromkeys(fields)
    for r, p in zip(rows, plain, strict=True):
        if r is not None and p is None:
            names.update(dict.fromkeys(r.fields))
    out, marks = {}, {}
    for name in names:
        column, mark = fields.get(name), given.get(name)
        values = []
        for i, (r, p) in enumerate(zip(rows, plain, strict=True)):
            if r is None:
                values.append(None)
            elif p is None:
                values.append(r.fields.get(name))
            else:
                j = position[i]
                sent = column is not None and (mark is None or mark[j])
                values.append(column[j] if sent else None)
        out[name], sent = stacked(values)
        if sent is not None:
            marks[name] = sent
    return out, marks


# -------------------------------------------------------------------------------- batches
_FLAGS, _IDS, _NUMBERS = {bool, type(None)}, {int, str}, P._NUMBERS


def decode_batch(payload, group: str, limits: Limits | None = None) -> Columns:
    """A `cep/batch/<group>/state` message (msgpack bytes or a decoded map) as `Columns`.
    Message-wide problems raise ProtocolError; a bad row is one of the columns' `errors`
    and the other rows stand."""
    limits = limits or Limits()
    msg = P.unpack(payload, limits) if isinstance(payload, bytes | bytearray) else payload
    if not isinstance(msg, dict):
        raise ProtocolError(P.NOT_A_MAP, f"a batch is a map, got {type(msg).__name__}")
    P._check_version(msg)
    env = msg.get("env")
    if not isinstance(env, list) or not env:
        raise ProtocolError(P.MISSING_FIELD, "field 'env' must be a non-empty array of ids")
    n = len(env)
    if n > limits.max_batch:
        raise ProtocolError(
            P.TOO_LARGE, f"{n} environments exceed the batch limit of {limits.max_batch}"
        )
    columns = {
        k: _column(msg, k, n, required=k in ("episode", "step", "seq"))
        for k in ("episode", "step", "seq", "t")
    }
    reset = msg.get("reset")
    # type sets rather than a Python loop per row: msgpack gives exact bool, int, str, None
    if reset is None:
        reset = np.zeros(n, dtype=bool)
    elif not isinstance(reset, list) or len(reset) != n or not set(map(type, reset)) <= _FLAGS:
        raise ProtocolError(P.BAD_TYPE, f"field 'reset' must be an array of {n} booleans")
    detail = msg.get("detail", True)
    if not isinstance(detail, bool):
        raise ProtocolError(
            P.BAD_TYPE, "field 'detail' must be a boolean (false: no 'fired' and 'active' back)"
        )
    fields = P._decode_fields(msg, limits, rows=n)
    for name, arr in fields.items():
        if arr.ndim == 0 or arr.shape[0] != n:
            raise ProtocolError(
                P.BAD_SHAPE,
                f"field 'fields.{name}' has shape {list(arr.shape)}; "
                f"its leading dimension must be the batch's {n}",
            )
    action = msg.get("action")
    if action is not None:  # not evaluated, but a malformed one is still bad input
        action = P.decode_array(action, "action", limits)
        if action.ndim != 2 or action.shape[0] != n:
            raise ProtocolError(
                P.BAD_SHAPE, f"field 'action' has shape {list(action.shape)}, not [{n}, actions]"
            )
    errors: dict[int, ProtocolError] = {}
    if not set(map(type, env)) <= _IDS:
        for i, e in enumerate(env):
            if e is None or isinstance(e, bool) or not isinstance(e, int | str):
                errors[i] = ProtocolError(P.BAD_TYPE, f"env[{i}] must be an integer or a string")
    seq = columns["seq"]
    for key in ("seq", "episode", "step"):
        col = columns[key]
        bad = ~np.isfinite(col)
        frac = np.isfinite(col) & ((col != np.round(col)) | (np.abs(col) > MAX_WHOLE))
        for i in np.flatnonzero(bad | frac):
            if int(i) in errors:
                continue
            code = P.NON_FINITE if bad[i] else P.BAD_TYPE
            what = "is missing or not finite" if bad[i] else "must be a whole number (+-2**53)"
            errors[int(i)] = ProtocolError(code, f"{key}[{i}] {what}", _known_seq(seq[i]), env[i])
    t = columns["t"]
    for i in np.flatnonzero(np.isinf(t)):
        errors.setdefault(
            int(i), ProtocolError(P.NON_FINITE, f"t[{i}] is not finite", _known_seq(seq[i]), env[i])
        )
    whole = {k: np.where(np.isfinite(c) & (np.abs(c) <= MAX_WHOLE), c, 0.0)
             for k, c in columns.items() if k != "t"}  # fmt: skip
    sizes = np.full(n, -1 if action is None else action.shape[1], dtype=np.int64)
    return Columns(
        list(env), None, whole["episode"], whole["step"], whole["seq"], t,
        np.array(reset, dtype=bool), fields, action_size=sizes, actions=action, errors=errors,
        group=group, detail=detail,
    )  # fmt: skip


def _column(msg: dict, key: str, n: int, required: bool) -> np.ndarray:
    value = msg.get(key)
    if value is None:
        if required:
            raise ProtocolError(P.MISSING_FIELD, f"missing field {key!r} (an array of {n})")
        return np.full(n, _NAN)
    if isinstance(value, dict):
        arr = P.decode_array(value, key, Limits())
    elif isinstance(value, list):
        if not set(map(type, value)) <= _NUMBERS:  # a bool is not a number here
            raise ProtocolError(P.BAD_TYPE, f"field {key!r} must be an array of numbers")
        # None becomes NaN: missing, rejected below for the columns that need a value
        arr = np.array(value, dtype=np.float64)
    else:
        raise ProtocolError(P.BAD_TYPE, f"field {key!r} must be an array of {n}")
    if arr.shape != (n,):
        raise ProtocolError(
            P.BAD_SHAPE,
            f"field {key!r} has shape {list(arr.shape)}, the batch has {n} environments",
        )
    return arr


def _known_seq(value: float) -> int | None:
    """A batch row's seq for its error message, if it is one."""
    return int(value) if np.isfinite(value) and abs(value) <= MAX_WHOLE else None
