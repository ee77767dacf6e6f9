"""The wire protocol (docs/protocol.md): every message the supervisor and its peers exchange,
parsed and built here alone.

States in (`parse_state`, `parse_batch`, and the plain-form fast check `plain_envelope` with
`FieldLayout`), feedback, events and errors out (`feedback_messages`, `batch_feedback`,
`event_messages`, `ProtocolError.message`), and the other direction for agents and adapters
(`state_message`, `batch_state_message`, `FeedbackColumns`). Shared by the daemon, replay, the
client and the adapters, so that all accept, reject and write exactly the same messages (the
JSONL replay is the conformance interface for what the daemon sends). Every rejection is a
`ProtocolError` with a stable `code` and a `detail` that names the offending field.
"""

from __future__ import annotations

import math
import reprlib
from dataclasses import dataclass, field
from itertools import chain

import msgpack
import numpy as np

from ..engine.feedback import TERMINATE_NAMES

VERSION = 1

# rejection codes (docs/protocol.md, "Errors")
NOT_MSGPACK = "not_msgpack"
NOT_JSON = "not_json"
NOT_A_MAP = "not_a_map"
BAD_VERSION = "bad_version"
MISSING_FIELD = "missing_field"
BAD_TYPE = "bad_type"
BAD_SHAPE = "bad_shape"
NON_FINITE = "non_finite"
TOO_LARGE = "too_large"
UNKNOWN_ENV = "unknown_env"
SEQ_REPEAT = "seq_repeat"
SEQ_GAP = "seq_gap"  # reported, the sample is still accepted
EVALUATION = "evaluation_error"
TOO_MANY_ENVS = "too_many_envs"  # a new environment past the daemon's --max-envs
INTERNAL = "internal_error"  # the supervisor failed on an input in a way it did not foresee

DTYPES = {"<f8": np.float64, "<f4": np.float32, "<i8": np.int64, "|u1": np.uint8}
_ITEMSIZE = {name: np.dtype(dtype).itemsize for name, dtype in DTYPES.items()}


@dataclass
class Limits:
    """Bounds on what one message may hold."""

    max_message_bytes: int = 16 * 1024 * 1024
    max_array_elements: int = 1 << 20
    max_fields: int = 256
    max_batch: int = 1 << 16


class ProtocolError(Exception):
    def __init__(self, code: str, detail: str, seq=None, env=None):
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail
        self.seq = seq
        self.env = env

    def message(self) -> dict:
        """The `cep/<env>/errors` payload."""
        return {
            "v": VERSION,
            "env": self.env,
            "seq": self.seq,
            "code": self.code,
            "detail": self.detail,
        }


@dataclass
class StateSample:
    """One decoded, checked `cep/<env>/state` message."""

    env: object  # int or str, as the sender named it
    episode: int
    step: int
    seq: int
    t: float | None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    action: np.ndarray | None = None
    reset: bool = False


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother = 3, 60, 60


def shown(value) -> str:
    """A value of untrusted input as an error message shows it: its repr, cut short (a list
    nested 1000 deep, or a string of megabytes, is valid msgpack)."""
    return _REPR.repr(value)


MAX_WHOLE = 2**53  # |episode|, |step|, |seq| up to this: exact as float64 and as int64
MAX_DIMS = 32  # dimensions of an array, nested lists or binary (numpy's own limit is 64)


def _whole(msg: dict, key: str, seq, env) -> int:
    if key not in msg or msg[key] is None:
        raise ProtocolError(MISSING_FIELD, f"missing field {key!r}", seq, env)
    value = msg[key]
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ProtocolError(NON_FINITE, f"field {key!r} is not finite", seq, env)
        if value != int(value):
            raise ProtocolError(
                BAD_TYPE, f"field {key!r} must be a whole number, got {value}", seq, env
            )
        value = int(value)
    elif not _is_int(value):
        raise ProtocolError(
            BAD_TYPE, f"field {key!r} must be an integer, got {type(value).__name__}", seq, env
        )
    if abs(value) > MAX_WHOLE:
        raise ProtocolError(
            BAD_TYPE, f"field {key!r} = {value} is outside the range +-2**53", seq, env
        )
    return value


def decode_array(value, name: str, limits: Limits, seq=None, env=None) -> np.ndarray:
    """A field value as float64: a number, nested lists (nil/None = missing), or the
    `{"dtype", "shape", "data"}` form."""
    if isinstance(value, dict):
        try:
            dtype = DTYPES[value["dtype"]]
            shape = value["shape"]
            if type(shape) is not list or not all(map(_is_int, shape)):
                raise TypeError("shape must be a list of integers")
            shape = tuple(shape)
            data = value["data"]
        except (KeyError, TypeError):
            raise ProtocolError(
                BAD_TYPE,
                f"field {name!r}: an array map needs dtype (one of "
                f"{', '.join(DTYPES)}), shape and data",
                seq,
                env,
            ) from None
        if not isinstance(data, bytes | bytearray) or min(shape, default=0) < 0:
            raise ProtocolError(BAD_TYPE, f"field {name!r}: data must be bytes", seq, env)
        count = math.prod(shape)
        if count > limits.max_array_elements or len(shape) > MAX_DIMS:
            raise ProtocolError(
                TOO_LARGE,
                f"field {name!r}: {count} elements in {len(shape)} dimensions exceed the limit "
                f"of {limits.max_array_elements} elements in {MAX_DIMS}",
                seq,
                env,
            )
        if len(data) != count * _ITEMSIZE[value["dtype"]]:
            raise ProtocolError(
                BAD_SHAPE,
                f"field {name!r}: {len(data)} bytes do not hold shape "
                f"{list(shape)} of {value['dtype']}",
                seq,
                env,
            )
        try:  # (a dimension past what numpy indexes, beside a 0: no elements, yet no array)
            return np.frombuffer(data, dtype=dtype).reshape(shape).astype(np.float64)
        except ValueError:
            raise ProtocolError(
                BAD_SHAPE, f"field {name!r}: shape {list(shape)} is not an array", seq, env
            ) from None
    if value is None:
        return np.array(np.nan)
    if isinstance(value, bool) or not isinstance(value, int | float | list):
        raise ProtocolError(
            BAD_TYPE,
            f"field {name!r} must be a number or an array, got {type(value).__name__}",
            seq,
            env,
        )
    if isinstance(value, list) and len(value) > limits.max_array_elements:
        raise ProtocolError(TOO_LARGE, f"field {name!r} is too large", seq, env)
    try:
        arr = np.array(value, dtype=np.float64)
    except OverflowError:  # an integer beyond float64 (JSON has them)
        raise ProtocolError(
            BAD_TYPE, f"field {name!r}: a number beyond float64", seq, env
        ) from None
    except (ValueError, TypeError):
        leaves = _leaf_types(value, MAX_DIMS)
        if leaves is None:
            raise ProtocolError(
                TOO_LARGE, f"field {name!r}: lists nested deeper than {MAX_DIMS} levels", seq, env
            ) from None
        if not leaves <= _NUMBERS:
            raise ProtocolError(
                BAD_TYPE, f"field {name!r}: an array's elements are numbers or nil", seq, env
            ) from None
        raise ProtocolError(
            BAD_SHAPE, f"field {name!r} is not a rectangular array of numbers", seq, env
        ) from None
    if arr.ndim > MAX_DIMS:
        raise ProtocolError(
            TOO_LARGE, f"field {name!r}: lists nested deeper than {MAX_DIMS} levels", seq, env
        )
    if arr.ndim and not _numbers_only(value, arr.ndim):
        raise ProtocolError(
            BAD_TYPE, f"field {name!r}: an array's elements are numbers or nil", seq, env
        )
    if arr.size > limits.max_array_elements:
        raise ProtocolError(
            TOO_LARGE, f"field {name!r}: {arr.size} elements exceed the limit", seq, env
        )
    return arr


def _numbers_only(value: list, ndim: int) -> bool:
    """Whether a rectangular nested list (numpy read it as `ndim` dimensions of float64)
    holds only numbers and nil: numpy reads "0.5" and true as numbers, the protocol does not
    (a bool is no number)."""
    leaves = value
    for _ in range(ndim - 1):
        leaves = chain.from_iterable(leaves)
    return set(map(type, leaves)) <= _NUMBERS


def _leaf_types(value, max_depth: int) -> set[type] | None:
    """The types of a nested list's elements that are not lists, level by level and without
    recursion (untrusted data); None where lists nest deeper than `max_depth`."""
    types: set[type] = set()
    level = value if type(value) is list else [value]
    for _ in range(max_depth + 1):
        inner = []
        for v in level:
            if type(v) is list:
                inner.extend(v)
            else:
                types.add(type(v))
        if not inner:
            return types
        level = inner
    return None


def _check_version(msg: dict, seq=None, env=None) -> None:
    if not _is_int(msg.get("v")) or msg["v"] != VERSION:  # (true == 1 in Python)
        raise ProtocolError(
            BAD_VERSION,
            f"unsupported protocol version {shown(msg.get('v'))} (this supervisor speaks "
            f"v={VERSION})",
            seq,
            env,
        )


def _nil_rows(value, n: int):
    """A batch field whose row is nil for some environments (missing data there) with those
    rows as NaN of the other rows' shape; any other value as it is."""
    if type(value) is not list or len(value) != n or None not in value:
        return value
    rows = [v for v in value if v is not None]
    if not rows or type(rows[0]) is not list:
        return value  # numbers and nil: read as they are, nil as NaN
    try:
        nan = np.full(np.shape(rows[0]), np.nan).tolist()
    except ValueError:  # not rectangular: decode_array says so
        return value
    return [nan if v is None else v for v in value]


def _decode_fields(
    msg: dict, limits: Limits, seq=None, env=None, rows: int | None = None
) -> dict[str, np.ndarray]:
    """The `fields` map of a state or a batch (of `rows` environments), each value decoded to
    float64."""
    raw = msg.get("fields")
    if not isinstance(raw, dict):
        raise ProtocolError(
            MISSING_FIELD if raw is None else BAD_TYPE,
            "field 'fields' must be a map of name -> number or array",
            seq,
            env,
        )
    if len(raw) > limits.max_fields:
        raise ProtocolError(
            TOO_LARGE, f"{len(raw)} fields exceed the limit of {limits.max_fields}", seq, env
        )
    fields = {}
    for name, value in raw.items():
        if not isinstance(name, str):
            raise ProtocolError(BAD_TYPE, f"field names are strings, got {shown(name)}", seq, env)
        if rows is not None:
            value = _nil_rows(value, rows)
        label = f"fields.{name}" if len(name) <= 80 else f"fields.{name[:80]}..."
        fields[name] = decode_array(value, label, limits, seq, env)
    return fields


def parse_state(msg, limits: Limits | None = None) -> StateSample:
    """Check a decoded `cep/<env>/state` map."""
    limits = limits or Limits()
    if not isinstance(msg, dict):
        raise ProtocolError(NOT_A_MAP, f"a state is a map, got {type(msg).__name__}")
    seq = msg.get("seq")
    seq = seq if _is_int(seq) and abs(seq) <= MAX_WHOLE else None  # for the error messages
    env = msg.get("env")
    if env is None:
        raise ProtocolError(MISSING_FIELD, "missing field 'env' (an integer or a string)", seq)
    if not isinstance(env, int | str) or isinstance(env, bool):
        raise ProtocolError(
            BAD_TYPE, f"field 'env' must be an integer or a string, got {type(env).__name__}", seq
        )
    _check_version(msg, seq, env)
    seq = _whole(msg, "seq", None, env)
    episode = _whole(msg, "episode", seq, env)
    step = _whole(msg, "step", seq, env)
    t = msg.get("t")
    if t is not None:
        if isinstance(t, bool) or not isinstance(t, int | float):
            raise ProtocolError(BAD_TYPE, "field 't' must be a number of seconds", seq, env)
        if not math.isfinite(t):
            raise ProtocolError(NON_FINITE, "field 't' is not finite", seq, env)
        t = float(t)
    reset = msg.get("reset", False)
    if reset is None:
        reset = False
    if not isinstance(reset, bool):
        raise ProtocolError(BAD_TYPE, "field 'reset' must be a boolean", seq, env)
    fields = _decode_fields(msg, limits, seq, env)
    action = msg.get("action")
    if action is not None:
        action = decode_array(action, "action", limits, seq, env)
        if action.ndim != 1:
            raise ProtocolError(BAD_SHAPE, "field 'action' must be a flat array", seq, env)
    return StateSample(env, episode, step, seq, t, fields, action, reset)


def parse_keyed_state(msg, key_env: str, limits: Limits | None = None) -> StateSample:
    """A state that came on `<prefix>/<key_env>/state` (or `/evaluate`): its payload's `env`
    must be the key's (compared as text)."""
    sample = parse_state(msg, limits)
    if str(sample.env) != key_env:
        raise ProtocolError(
            BAD_TYPE,
            f"env {shown(sample.env)} of the payload is not the env {shown(key_env)} of the key",
            sample.seq,
            key_env,
        )
    return sample


def plain_envelope(msg, key_env: str, limits: Limits) -> tuple | None:
    """(env, episode, step, seq, t, reset) of a state whose envelope has the plain form an
    encoder writes (v = 1, whole numbers as ints, t a float or absent, reset a bool or absent,
    no action or a flat list of floats), sent on the key of its own env; None for any other
    state, which `parse_keyed_state` then checks in full (and accepts or rejects)."""
    if type(msg) is not dict:
        return None
    v, env = msg.get("v"), msg.get("env")
    if type(v) is not int or v != VERSION:
        return None
    if type(env) is str:
        if env != key_env:
            return None
    elif type(env) is not int or str(env) != key_env:
        return None
    seq, episode, step = msg.get("seq"), msg.get("episode"), msg.get("step")
    if type(seq) is not int or type(episode) is not int or type(step) is not int:
        return None
    if max(abs(seq), abs(episode), abs(step)) > MAX_WHOLE:
        return None
    t = msg.get("t")
    if t is not None and (type(t) is not float or not math.isfinite(t)):
        return None
    reset = msg.get("reset")
    if reset is None:
        reset = False
    elif type(reset) is not bool:
        return None
    action = msg.get("action")
    if action is not None and (
        type(action) is not list
        or len(action) > limits.max_array_elements
        or set(map(type, action)) - {float}
    ):
        return None
    return env, episode, step, seq, t, reset


class FieldLayout:
    """The layout of a state's `fields` where every value is a number (a float) or the binary
    array form: what `fits` compares later states against, so that the fields of many states
    become batch columns (`columns`) without decoding each array on its own. A layout is made
    from one state (`of`), whose fields `decode_array` checks in full."""

    __slots__ = ("names", "binary", "floats", "shapes", "limits")

    def __init__(self, names, binary: dict, floats: tuple, shapes: dict, limits: Limits):
        self.names = names  # the set of the fields' names
        self.binary = binary  # name -> (dtype, shape as sent, number of bytes)
        self.floats = floats  # names of the fields sent as numbers
        self.shapes = shapes  # name -> the shape of one sample's array
        self.limits = limits  # what the exemplar was checked against

    @classmethod
    def of(cls, msg: dict, limits: Limits) -> FieldLayout | None:
        """The layout of a plain state's fields; None where a value has another form (nil, a
        list, ...) or is not valid (then `parse_state` says why)."""
        raw = msg.get("fields")
        if type(raw) is not dict or len(raw) > limits.max_fields:
            return None
        binary, floats, shapes = {}, [], {}
        for name, value in raw.items():
            if type(name) is not str:
                return None
            if type(value) is float:
                floats.append(name)
                shapes[name] = ()
                continue
            if type(value) is not dict or type(value.get("data")) is not bytes:
                return None
            try:
                arr = decode_array(value, name, limits)
            except ProtocolError:
                return None
            binary[name] = (value["dtype"], value["shape"], len(value["data"]))
            shapes[name] = arr.shape
        return cls(set(raw), binary, tuple(floats), shapes, limits)

    def fits(self, msg: dict) -> bool:
        """Whether a plain state's fields have this layout (names, dtypes, shapes)."""
        raw = msg.get("fields")
        if type(raw) is not dict or raw.keys() != self.names:
            return False
        for name in self.floats:
            if type(raw[name]) is not float:
                return False
        for name, (dtype, shape, size) in self.binary.items():
            value = raw[name]
            if (
                type(value) is not dict
                or value.get("dtype") != dtype
                or value.get("shape") != shape
                or type(value.get("data")) is not bytes
                or len(value["data"]) != size
            ):
                return False
        return True

    def columns(self, msgs: list[dict]) -> dict[str, np.ndarray]:
        """The fields of states that fit this layout, as float64 arrays of shape (k, ...)."""
        k = len(msgs)
        out = {}
        for name in self.floats:
            out[name] = np.array([m["fields"][name] for m in msgs], dtype=np.float64)
        for name, (dtype, _, _) in self.binary.items():
            data = b"".join([m["fields"][name]["data"] for m in msgs])
            arr = np.frombuffer(data, dtype=DTYPES[dtype]).reshape((k, *self.shapes[name]))
            out[name] = arr.astype(np.float64)  # a copy: writable, as decode_array's
        return out


def unpack(payload: bytes, limits: Limits | None = None):
    """msgpack bytes -> object, or ProtocolError (not msgpack / too large)."""
    limits = limits or Limits()
    if len(payload) > limits.max_message_bytes:
        raise ProtocolError(
            TOO_LARGE,
            f"message of {len(payload)} bytes exceeds the limit of {limits.max_message_bytes}",
        )
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types, some saying nothing
        said = str(exc) or _MSGPACK_FAULTS.get(type(exc).__name__, type(exc).__name__)
        raise ProtocolError(NOT_MSGPACK, f"payload is not msgpack: {said}") from None


_MSGPACK_FAULTS = {  # what msgpack's exceptions that carry no message mean
    "FormatError": "a byte that starts no msgpack value (0xc1 is never used)",
    "StackError": "arrays or maps nested deeper than msgpack reads",
}


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


class Packed:
    """A value already in msgpack, which `pack_map` writes as it is. Not bytes: `pack` would
    write bytes as a binary value, and fails on this instead."""

    __slots__ = ("data",)

    def __init__(self, data: bytes):
        self.data = data


def packed_rows(distinct: list, index: np.ndarray) -> Packed:
    """The msgpack array [distinct[i] for i in index], each distinct value packed once: a
    batch's `fired` and `active` lists, thousands of rows of a few distinct values."""
    parts = [pack(value) for value in distinct]
    header = msgpack.Packer().pack_array_header(len(index))
    return Packed(header + b"".join([parts[i] for i in index.tolist()]))


def pack_map(message: dict) -> bytes:
    """`pack(message)` for a map some of whose values are `Packed`: the same bytes as packing
    the map of the values they stand for."""
    packer = msgpack.Packer(use_bin_type=True)
    parts = [packer.pack_map_header(len(message))]
    for key, value in message.items():
        parts += (packer.pack(key), value.data if type(value) is Packed else packer.pack(value))
    return b"".join(parts)


def unpacked(value):
    """The value a `Packed` stands for; any other value as it is."""
    return unpack(value.data) if type(value) is Packed else value


@dataclass
class BatchSample:
    """A decoded `cep/batch/<group>/state` message: one row per environment."""

    group: str
    env: list
    episode: np.ndarray
    step: np.ndarray
    seq: np.ndarray
    t: np.ndarray  # NaN where the sender gave none
    reset: np.ndarray
    fields: dict[str, np.ndarray]
    errors: dict[int, ProtocolError] = field(default_factory=dict)  # row -> why it is rejected
    detail: bool = True  # answer with `fired` and `active` (false: the numeric columns only)
    action: np.ndarray | None = None  # (N, actions): the actions executed, if sent

    def __len__(self) -> int:
        return len(self.env)

    def sample(self, i: int) -> StateSample:
        """Row i as the per-environment state it stands for."""
        t = float(self.t[i])
        return StateSample(
            env=self.env[i],
            episode=int(self.episode[i]),
            step=int(self.step[i]),
            seq=int(self.seq[i]),
            t=None if t != t else t,
            fields={k: v[i] for k, v in self.fields.items()},
            action=None if self.action is None else self.action[i],
            reset=bool(self.reset[i]),
        )


_FLAGS, _IDS, _NUMBERS = {bool, type(None)}, {int, str}, {int, float, type(None)}


def _column(msg: dict, key: str, n: int, required: bool) -> np.ndarray:
    value = msg.get(key)
    if value is None:
        if required:
            raise ProtocolError(MISSING_FIELD, f"missing field {key!r} (an array of {n})")
        return np.full(n, np.nan)
    if isinstance(value, dict):
        arr = decode_array(value, key, Limits())
    elif isinstance(value, list):
        if not set(map(type, value)) <= _NUMBERS:  # a bool is not a number here
            raise ProtocolError(BAD_TYPE, f"field {key!r} must be an array of numbers")
        # None becomes NaN: missing, rejected below for the columns that need a value
        arr = np.array(value, dtype=np.float64)
    else:
        raise ProtocolError(BAD_TYPE, f"field {key!r} must be an array of {n}")
    if arr.shape != (n,):
        raise ProtocolError(
            BAD_SHAPE, f"field {key!r} has shape {list(arr.shape)}, the batch has {n} environments"
        )
    return arr


def _known_seq(value: float) -> int | None:
    """A batch row's seq for its error message, if it is one."""
    return int(value) if np.isfinite(value) and abs(value) <= MAX_WHOLE else None


def parse_batch(msg, group: str, limits: Limits | None = None) -> BatchSample:
    """Check a decoded batch map. Message-wide problems raise; a bad row is recorded in
    `errors` and the other rows stand."""
    limits = limits or Limits()
    if not isinstance(msg, dict):
        raise ProtocolError(NOT_A_MAP, f"a batch is a map, got {type(msg).__name__}")
    _check_version(msg)
    env = msg.get("env")
    if not isinstance(env, list) or not env:
        raise ProtocolError(MISSING_FIELD, "field 'env' must be a non-empty array of ids")
    n = len(env)
    if n > limits.max_batch:
        raise ProtocolError(
            TOO_LARGE, f"{n} environments exceed the batch limit of {limits.max_batch}"
        )
    columns = {
        k: _column(msg, k, n, required=k in ("episode", "step", "seq"))
        for k in ("episode", "step", "seq", "t")
    }
    reset = msg.get("reset")
    if reset is None:
        reset = [False] * n
    # type sets rather than a Python loop per row: msgpack gives exact bool, int, str, None
    if not isinstance(reset, list) or len(reset) != n or not set(map(type, reset)) <= _FLAGS:
        raise ProtocolError(BAD_TYPE, f"field 'reset' must be an array of {n} booleans")
    detail = msg.get("detail", True)
    if not isinstance(detail, bool):
        raise ProtocolError(
            BAD_TYPE, "field 'detail' must be a boolean (false: no 'fired' and 'active' back)"
        )
    fields = _decode_fields(msg, limits, rows=n)
    for name, arr in fields.items():
        if arr.ndim == 0 or arr.shape[0] != n:
            raise ProtocolError(
                BAD_SHAPE,
                f"field 'fields.{name}' has shape {list(arr.shape)}; "
                f"its leading dimension must be the batch's {n}",
            )
    action = msg.get("action")
    if action is not None:  # not evaluated, but a malformed one is still bad input
        action = decode_array(action, "action", limits)
        if action.ndim != 2 or action.shape[0] != n:
            raise ProtocolError(
                BAD_SHAPE, f"field 'action' has shape {list(action.shape)}, not [{n}, actions]"
            )
    errors: dict[int, ProtocolError] = {}
    if not set(map(type, env)) <= _IDS:
        for i, e in enumerate(env):
            if e is None or isinstance(e, bool) or not isinstance(e, int | str):
                errors[i] = ProtocolError(BAD_TYPE, f"env[{i}] must be an integer or a string")
    seq = columns["seq"]
    for key in ("seq", "episode", "step"):
        col = columns[key]
        bad = ~np.isfinite(col)
        frac = np.isfinite(col) & ((col != np.round(col)) | (np.abs(col) > MAX_WHOLE))
        for i in np.flatnonzero(bad | frac):
            if int(i) in errors:
                continue
            code = NON_FINITE if bad[i] else BAD_TYPE
            what = "is missing or not finite" if bad[i] else "must be a whole number (+-2**53)"
            s = _known_seq(seq[i])
            errors[int(i)] = ProtocolError(code, f"{key}[{i}] {what}", s, env[i])
    t = columns["t"]
    for i in np.flatnonzero(np.isinf(t)):
        errors.setdefault(
            int(i),
            ProtocolError(
                NON_FINITE,
                f"t[{i}] is not finite",
                _known_seq(seq[i]),
                env[i],
            ),
        )
    return BatchSample(
        group,
        list(env),
        columns["episode"],
        columns["step"],
        seq,
        t,
        np.array(reset, dtype=bool),  # None (no reset) is False
        fields,
        errors,
        detail,
        action,
    )


def encode_array(arr: np.ndarray) -> dict:
    """The binary form of a numeric array (float64, int64, or bool as |u1)."""
    arr = np.asarray(arr)
    if arr.dtype == bool:
        arr, dtype = arr.astype(np.uint8), "|u1"
    elif np.issubdtype(arr.dtype, np.integer):
        arr, dtype = arr.astype("<i8"), "<i8"
    else:
        arr, dtype = arr.astype("<f8"), "<f8"
    return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}


def decode_native(value) -> np.ndarray:
    """A numeric array in either wire form, in its own dtype (|u1 as bool)."""
    if isinstance(value, dict):
        arr = np.frombuffer(value["data"], dtype=DTYPES[value["dtype"]]).reshape(value["shape"])
        return arr.astype(bool) if value["dtype"] == "|u1" else arr
    return np.asarray(value)


def batch_rows(message: dict) -> list[dict]:
    """A batched feedback map as the per-environment feedback maps it stands for (without
    `fired` and `active` where the batch asked for no detail)."""
    numeric = ("episode", "step", "seq", "reward", "has_reward", "hint", "correction", "corrected")
    columns = {k: decode_native(message[k]).tolist() for k in numeric if k in message}
    columns.update(
        {k: unpacked(message[k]) for k in ("env", "terminate", "fired", "active") if k in message}
    )
    order = (
        "env",
        "episode",
        "step",
        "seq",
        "reward",
        "has_reward",
        "terminate",
        "hint",
        "correction",
        "corrected",
        "fired",
        "active",
    )
    order = [k for k in order if k in columns]
    return [
        {"v": message["v"], **{k: columns[k][i] for k in order}} for i in range(len(message["env"]))
    ]


# ----------------------------------------------------------------------- feedback, events out
_TERMINATE_BY_CODE = np.array(TERMINATE_NAMES, dtype=object)


def feedback_messages(fb, seq: list, env: list) -> list[dict]:
    """The `<prefix>/<env>/feedback` map of every row of an engine `Feedback` (also the replay
    JSONL lines), row i answering the state of `env[i]` with `seq[i]`; built from whole
    columns (the lists of fired conditions and active intervals row by row for a few rows,
    where sharing them between rows costs more than it saves)."""
    n = len(fb)
    few = n < 16
    columns = (
        env,
        fb.episode.astype(np.int64).tolist(),
        fb.step.astype(np.int64).tolist(),
        seq,
        fb.reward.astype(np.float64).tolist(),
        fb.has_reward.astype(bool).tolist(),
        _TERMINATE_BY_CODE[fb.terminate].tolist(),
        fb.hint.astype(np.int64).tolist(),
        fb.correction.astype(np.float64).tolist(),
        fb.corrected.astype(bool).tolist(),
        [fb.fired(i) for i in range(n)] if few else fb.fired_lists(),
        [fb.active(i) for i in range(n)] if few else fb.active_lists(),
    )
    return [
        {"v": VERSION, "env": e, "episode": ep, "step": st, "seq": s, "reward": r,
         "has_reward": h, "terminate": term, "hint": hi, "correction": c, "corrected": k,
         "fired": f, "active": a}
        for e, ep, st, s, r, h, term, hi, c, k, f, a in zip(*columns, strict=True)
    ]  # fmt: skip


def feedback_message(fb, i: int, seq=None, env=None) -> dict:
    """Row i of a `Feedback` as its feedback map (`env`: the row's engine index if not
    given)."""
    return {
        "v": VERSION,
        "env": int(fb.env[i]) if env is None else env,
        "episode": int(fb.episode[i]),
        "step": int(fb.step[i]),
        "seq": seq,
        "reward": float(fb.reward[i]),
        "has_reward": bool(fb.has_reward[i]),
        "terminate": fb.terminate_name(i),
        "hint": fb.hint[i].astype(np.int64).tolist(),
        "correction": fb.correction[i].astype(np.float64).tolist(),
        "corrected": fb.corrected[i].astype(bool).tolist(),
        "fired": fb.fired(i),
        "active": fb.active(i),
    }


def event_message(event, env=None) -> dict:
    """An engine `Event` as its `<prefix>/<env>/events` message (`env`: its row, if not
    given)."""
    return {
        "v": VERSION,
        "kind": event.kind,
        "element": event.element,
        "name": event.name,
        "episode": event.episode,
        "step": event.step,
        "t": event.t,
        "env": event.env if env is None else env,
    }


def batch_feedback(parts: list, group: str, detail: bool, packed: bool) -> dict:
    """The `<prefix>/batch/<group>/feedback` map of a batch's accepted rows, from the engine's
    `Feedback` of each tick that answered some of them: `parts` is [(feedback, env ids, seq)]
    in row order (one, unless a tick failed and was tried again on parts of the batch).
    Numeric columns in the binary array form; `fired` and `active` per row unless the batch
    asked for no detail, already in msgpack with `packed` (`Packed`, each distinct row value
    packed once: send the map with `pack_map`)."""

    def column(get, dtype=None):
        arrays = [get(fb) for fb, _, _ in parts]
        out = arrays[0] if len(arrays) == 1 else np.concatenate(arrays)
        return out if dtype is None else out.astype(dtype)

    message = {
        "v": VERSION,
        "group": group,
        "env": parts[0][1] if len(parts) == 1 else [e for _, env, _ in parts for e in env],
        "episode": encode_array(column(lambda fb: fb.episode)),
        "step": encode_array(column(lambda fb: fb.step, np.int64)),
        "seq": encode_array(np.concatenate([np.asarray(s, dtype=np.int64) for *_, s in parts])),
        "reward": encode_array(column(lambda fb: fb.reward)),
        "has_reward": encode_array(column(lambda fb: fb.has_reward)),
        "terminate": _TERMINATE_BY_CODE[column(lambda fb: fb.terminate)].tolist(),
        "hint": encode_array(column(lambda fb: fb.hint, np.int64)),
        "correction": encode_array(column(lambda fb: fb.correction)),
        "corrected": encode_array(column(lambda fb: fb.corrected)),
    }
    if detail:  # per-row lists: the costly part of a large batch's answer
        for key, table in (("fired", "fired_table"), ("active", "active_table")):
            distinct, index = _joined([getattr(fb, table)() for fb, _, _ in parts])
            message[key] = (
                packed_rows(distinct, index) if packed else [distinct[i] for i in index.tolist()]
            )
    return message


def _joined(tables: list[tuple[list, np.ndarray]]) -> tuple[list, np.ndarray]:
    """(distinct values, each row's index) of tables one after the other."""
    if len(tables) == 1:
        return tables[0]
    distinct, index, offset = [], [], 0
    for values, rows in tables:
        distinct += values
        index.append(rows + offset)
        offset += len(values)
    return distinct, np.concatenate(index)


def _events(fb, env_ids, skip) -> tuple[list[int], list[dict]]:
    rows, kinds, elements, names, episodes, steps, times = fb.event_columns(skip)
    out = [
        {"v": VERSION, "kind": kind, "element": element, "name": name, "episode": ep,
         "step": st, "t": at, "env": env_ids[row]}
        for row, kind, element, name, ep, st, at in zip(
            rows, kinds, elements, names, episodes, steps, times, strict=True
        )
    ]  # fmt: skip
    return rows, out


def event_messages(fb, env_ids, skip: tuple[str, ...] = ()) -> list[dict]:
    """The `<prefix>/<env>/events` messages of a tick (but those of the kinds in `skip`), each
    with its row's id from `env_ids`, grouped by row in the order the levels made them."""
    rows, out = _events(fb, env_ids, skip)
    if not rows:
        return out
    order = np.argsort(np.array(rows), kind="stable")
    return [out[k] for k in order.tolist()]


def event_lists(fb, env_ids, skip: tuple[str, ...] = ()) -> list[list[dict]]:
    """`event_messages` split by row: row i's events, in level order."""
    per_row: list[list[dict]] = [[] for _ in range(len(fb))]
    for row, message in zip(*_events(fb, env_ids, skip), strict=True):
        per_row[row].append(message)
    return per_row


# --------------------------------------------------------------------- states out, feedback in
def state_message(env, episode: int, step: int, seq: int, fields: dict, *, t=None, action=None,
                  reset: bool = False) -> dict:  # fmt: skip
    """A `<prefix>/<env>/state` map in the plain form the daemon checks fastest: whole numbers
    as ints, `t` a float, numeric fields in the binary array form (NaN is missing data, as nil
    is), the action a list of floats."""
    msg = {"v": VERSION, "env": env, "episode": int(episode), "step": int(step), "seq": int(seq)}
    if t is not None:
        msg["t"] = float(t)
    msg["reset"] = bool(reset)
    if action is not None:
        msg["action"] = np.asarray(action, dtype=np.float64).tolist()
    msg["fields"] = {k: encode_array(np.asarray(v, dtype=np.float64)) for k, v in fields.items()}
    return msg


def batch_state_message(env: list, episode, step, seq, fields: dict, *, t=None, action=None,
                        reset=None, detail: bool = True) -> dict:  # fmt: skip
    """A `<prefix>/batch/<group>/state` map: one row per environment, columns in the binary
    array form."""
    n = len(env)
    msg = {
        "v": VERSION,
        "env": list(env),
        "episode": encode_array(np.asarray(episode, dtype=np.int64)),
        "step": encode_array(np.asarray(step, dtype=np.int64)),
        "seq": encode_array(np.asarray(seq, dtype=np.int64)),
    }
    if t is not None:
        msg["t"] = encode_array(np.asarray(t, dtype=np.float64))
    msg["reset"] = [False] * n if reset is None else [bool(r) for r in np.broadcast_to(reset, n)]
    if action is not None:
        msg["action"] = encode_array(np.asarray(action, dtype=np.float64))
    if not detail:
        msg["detail"] = False
    msg["fields"] = {k: encode_array(np.asarray(v, dtype=np.float64)) for k, v in fields.items()}
    return msg


class FeedbackColumns:
    """Feedback messages received (one per environment, or a batch's), as the arrays the
    engine's `Feedback` holds: what an agent over the wire executes and learns from."""

    def __init__(self, messages: list[dict] | None = None, batch: dict | None = None):
        if batch is not None:
            self.reward = decode_native(batch["reward"]).astype(np.float64)
            self.has_reward = decode_native(batch["has_reward"]).astype(bool)
            self.hint = decode_native(batch["hint"]).astype(np.int8)
            self.correction = decode_native(batch["correction"]).astype(np.float64)
            corrected = decode_native(batch["corrected"]) if "corrected" in batch else None
            terminate = batch["terminate"]
            self._fired = unpacked(batch["fired"]) if "fired" in batch else None
        else:
            messages = messages or []
            self.reward = np.array([m["reward"] for m in messages], dtype=np.float64)
            self.has_reward = np.array([m["has_reward"] for m in messages], dtype=bool)
            self.hint = np.array([m["hint"] for m in messages], dtype=np.int8).reshape(
                len(messages), -1
            )
            self.correction = np.array([m["correction"] for m in messages], dtype=np.float64)
            self.correction = self.correction.reshape(self.hint.shape)
            corrected = None
            if messages and all("corrected" in m for m in messages):
                corrected = np.array([m["corrected"] for m in messages], dtype=bool)
            terminate = [m["terminate"] for m in messages]
            self._fired = [m["fired"] for m in messages]
        self.terminate = np.array([_TERMINATE_CODES[t] for t in terminate], dtype=np.int8)
        if corrected is None:  # a supervisor from before `corrected`: a correction to 0 reads
            corrected = (self.hint != 0) & (self.correction != 0)  # as none
        self.corrected = np.asarray(corrected, dtype=bool).reshape(self.hint.shape)

    def __len__(self) -> int:
        return len(self.reward)

    def fired(self, i: int) -> list[dict]:
        return [] if self._fired is None else self._fired[i]


_TERMINATE_CODES = {name: code for code, name in enumerate(TERMINATE_NAMES)}
