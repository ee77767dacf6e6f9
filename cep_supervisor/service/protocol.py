"""The wire protocol's rules (docs/protocol.md): the rejection codes, the limits, how a value
travels (numbers, nested lists, the binary array form; nil as missing data), msgpack in and out,
the full check of one state map (`parse_state`), and the states an agent sends
(`state_message`, `batch_state_message`).

Every rejection is a `ProtocolError` with a stable `code` and a `detail` that names the
offending field. What the daemon and replay take in goes through `intake.py` (every input form
to one columnar form, with these rules); what they answer comes from `documents.py`.
"""

from __future__ import annotations

import logging
import math
import reprlib
from dataclasses import dataclass, field
from itertools import chain

import msgpack
import msgspec
import numpy as np

from .options import at_least_one, option

log = logging.getLogger("cep_supervisor.protocol")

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
OVERLOADED = "overloaded"  # shed unevaluated: its source held more than its share under load

DTYPES = {"<f8": np.float64, "<f4": np.float32, "<i8": np.int64, "|u1": np.uint8}
_ITEMSIZE = {name: np.dtype(dtype).itemsize for name, dtype in DTYPES.items()}


@dataclass
class Limits:
    """Bounds on what one message may hold."""

    max_message_bytes: int = option(
        16 * 1024 * 1024, "the largest message taken; larger ones are too_large (default "
        "16777216: 16 MiB)", type=at_least_one,
    )  # fmt: skip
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


_logged_kinds: set[type] = set()  # the unexpected exceptions already logged


def internal_error(exc: Exception, seq=None, env=None) -> ProtocolError:
    """The error of one input on which the supervisor failed unforeseen (a bug, logged with
    its traceback once per kind): the input is rejected, and every other one answered."""
    if type(exc) not in _logged_kinds:
        _logged_kinds.add(type(exc))
        log.error("an input made the supervisor fail: %s", type(exc).__name__, exc_info=exc)
    return ProtocolError(
        INTERNAL, f"the supervisor failed on this input: {type(exc).__name__}", seq, env
    )


@dataclass
class StateSample:
    """One checked `cep/<env>/state` message (a row of `intake.Columns`, as one state)."""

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


_NUMBERS = {int, float, type(None)}  # what an array's elements may be (a bool is no number)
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


def parse_state(msg, limits: Limits | None = None, key: str | None = None) -> StateSample:
    """The full check of a decoded `cep/<env>/state` map; one that came on the key of an
    environment (`<prefix>/<key>/state`, or `/evaluate`) must name it as its `env` (compared
    as text)."""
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
    if key is not None and str(env) != key:
        raise ProtocolError(
            BAD_TYPE, f"env {shown(env)} of the payload is not the env {shown(key)} of the key",
            seq, key,
        )  # fmt: skip
    return StateSample(env, episode, step, seq, t, fields, action, reset)


def unpack(payload: bytes, limits: Limits | None = None):
    """msgpack bytes -> object, or ProtocolError (not msgpack / too large)."""
    limits = limits or Limits()
    if len(payload) > limits.max_message_bytes:
        raise ProtocolError(
            TOO_LARGE,
            f"message of {len(payload)} bytes exceeds the limit of {limits.max_message_bytes}",
        )
    try:  # msgspec decodes the same bytes to the same values, faster; msgpack says what is wrong
        return _decode(payload)
    except Exception:  # noqa: BLE001
        pass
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
    """msgpack bytes of an object (bytes as binary values): msgspec's encoder, which writes
    what msgpack's `packb(use_bin_type=True)` writes, four times as fast (but for values
    nested deeper than it recurses)."""
    try:
        return _encode(obj)
    except RecursionError:
        return msgpack.packb(obj, use_bin_type=True)


_encode = msgspec.msgpack.Encoder().encode
_decode = msgspec.msgpack.Decoder(
    ext_hook=lambda code, data: msgpack.ExtType(code, bytes(data))  # (as msgpack reads them)
).decode


class Packed:
    """A value already in msgpack, which `pack_map` writes as it is. Not bytes: `pack` would
    write bytes as a binary value, and fails on this instead."""

    __slots__ = ("data",)

    def __init__(self, data: bytes):
        self.data = data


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
