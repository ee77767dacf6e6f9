"""The documents the supervisor answers with (docs/protocol.md), all from one schema: a state's
feedback map (also the replay's JSON Lines), a batch's feedback as columns, their events, and
the other side's reading of them (`FeedbackColumns`, `batch_rows`).

`FEEDBACK` lists the feedback's keys in the order they travel, each with its kind and the
engine `Feedback` attribute it comes from: a key added to the feedback (on both executors'
Feedback) is one entry there, and every document, per state or per batch, and every reader
here carries it.
"""

from __future__ import annotations

import numpy as np

from ..engine.feedback import TERMINATE_NAMES
from .protocol import VERSION, Packed, decode_native, encode_array, pack, unpacked

# key, kind, the Feedback attribute ("" for what the answer, not the tick, knows: the env id
# as sent, the seq answered). Kinds: id (as sent), int, float, bool (each numeric: a list per
# state, the binary array form in a batch), terminate (a name or nil), detail (per-row lists
# of fired conditions and active intervals; a batch may ask for none)
FEEDBACK = (
    ("env", "id", ""), ("episode", "int", "episode"), ("step", "int", "step"), ("seq", "int", ""),
    ("reward", "float", "reward"), ("shaping", "float", "shaping"),
    ("has_reward", "bool", "has_reward"),
    ("terminate", "terminate", "terminate"), ("hint", "int", "hint"),
    ("correction", "float", "correction"), ("corrected", "bool", "corrected"),
    ("fired", "detail", "fired"), ("active", "detail", "active"),
)  # fmt: skip
# keys a document carries only where the tick's Feedback has them (not None): `shaping` where
# the model has a potential, so that a model without one answers as it always did
OPTIONAL = frozenset({"shaping"})
# the key of the answer to a sample of an environment the supervisor held no state for, in
# the middle of an episode (not in the schema: it is the session's, not the tick's, and only
# on such rows): `"restarted": true` in a state's feedback, a batch's list of those env ids
RESTARTED = "restarted"
EVENT = ("kind", "element", "name", "episode", "step", "t", "env")
_DTYPES = {"int": np.int64, "float": np.float64, "bool": bool}
_KINDS = {"int": "iu", "float": "f", "bool": "b"}  # numpy's kinds that tolist() gives as such
_TERMINATE_BY_CODE = np.array(TERMINATE_NAMES, dtype=object)


def _maker(keys: tuple[str, ...]):
    """A function of a row's values that makes its map {"v": 1, key: value, ...}: written out
    from the schema once, as a dict display (twice as fast as dict(zip(...)) per row)."""
    args = [f"a{k}" for k in range(len(keys))]
    items = ", ".join(
        [f'"v": {VERSION}', *(f"{key!r}: {a}" for key, a in zip(keys, args, strict=True))]
    )
    return eval(f"lambda {', '.join(args)}: {{{items}}}")  # noqa: S307 - the schema's own keys


_MAKERS: dict[tuple[str, ...], object] = {}
_EVENT = _maker(EVENT)


def _schema(fb) -> tuple:
    """The rows of `FEEDBACK` that a tick's Feedback carries: all but the optional keys it
    has no value for."""
    if all(getattr(fb, attr) is not None for key, _, attr in FEEDBACK if key in OPTIONAL):
        return FEEDBACK
    return tuple(
        row for row in FEEDBACK if row[0] not in OPTIONAL or getattr(fb, row[2]) is not None
    )


def _make(keys: tuple[str, ...]):
    """The map maker of these keys (made once per set of keys)."""
    found = _MAKERS.get(keys)
    if found is None:
        found = _MAKERS[keys] = _maker(keys)
    return found


def _values(fb, key: str, kind: str, attr: str, env: list, seq: list):
    """One key's column of a tick's Feedback, as per-state values."""
    if kind == "id":
        return env
    if key == "seq":
        return seq
    if kind == "terminate":
        return _TERMINATE_BY_CODE[fb.terminate].tolist()
    if kind == "detail":
        if len(fb) < 16:  # (sharing a few rows' lists costs more than it saves)
            get = fb.fired if attr == "fired" else fb.active
            return [get(i) for i in range(len(fb))]
        return fb.fired_lists() if attr == "fired" else fb.active_lists()
    column = getattr(fb, attr)
    if column.dtype.kind not in _KINDS[kind]:  # (a copy only where the type changes)
        column = column.astype(_DTYPES[kind])
    return column.tolist()


def feedback_maps(fb, seq: list, env: list, detail: bool = True) -> list[dict]:
    """The `<prefix>/<env>/feedback` map of every row of an engine `Feedback`, row i answering
    the state of `env[i]` with `seq[i]`; without `fired` and `active` unless `detail`."""
    schema = [row for row in _schema(fb) if detail or row[1] != "detail"]
    columns = [_values(fb, key, kind, attr, env, seq) for key, kind, attr in schema]
    make = _make(tuple(key for key, _, _ in schema))
    return [make(*row) for row in zip(*columns, strict=True)]


def feedback_map(fb, i: int, seq=None, env=None) -> dict:
    """Row i of a `Feedback` as its feedback map (`env`: the row's engine index if not
    given): the map of that row alone (`OneRow`)."""
    return feedback_maps(OneRow(fb, i), [seq], [int(fb.env[i]) if env is None else env])[0]


def batch_map(parts: list, group: str, detail: bool, packed: bool) -> dict:
    """The `<prefix>/batch/<group>/feedback` map of a batch's accepted rows, from the engine's
    `Feedback` of each tick that answered some of them: `parts` is [(feedback, env ids, seq)]
    in row order. Numeric columns in the binary array form; `fired` and `active` per row
    unless the batch asked for no detail, already in msgpack with `packed` (each distinct
    row value packed once: send the map with `protocol.pack_map`)."""

    def column(key, attr):
        if key == "env":
            return parts[0][1] if len(parts) == 1 else [e for _, env, _ in parts for e in env]
        arrays = [np.asarray(s) if key == "seq" else getattr(fb, attr) for fb, _, s in parts]
        return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)

    message = {"v": VERSION, "group": group}
    for key, kind, attr in _schema(parts[0][0]):
        if kind == "id":
            message[key] = column(key, attr)
        elif kind == "terminate":
            message[key] = _TERMINATE_BY_CODE[column(key, attr)].tolist()
        elif kind != "detail":
            message[key] = encode_array(column(key, attr).astype(_DTYPES[kind]))
        elif detail:  # per-row lists: the costly part of a large batch's answer
            distinct, index = _joined([getattr(fb, f"{attr}_table")() for fb, _, _ in parts])
            message[key] = (
                packed_rows(distinct, index) if packed else [distinct[i] for i in index.tolist()]
            )
    return message


def packed_rows(distinct: list, index: np.ndarray) -> Packed:
    """The msgpack array [distinct[i] for i in index], each distinct value packed once: a
    batch's `fired` and `active` lists, thousands of rows of a few distinct values."""
    import msgpack

    header = msgpack.Packer().pack_array_header(len(index))
    return Packed(header + _joined_rows([pack(value) for value in distinct], index))


def _joined_rows(parts: list[bytes], index: np.ndarray) -> bytes:
    """b"".join(parts[i] for i in index), the rows gathered by numpy (an object array's
    fancy index), not a Python loop over them."""
    pieces = np.empty(len(parts), dtype=object)
    pieces[:] = parts
    return b"".join(pieces[index].tolist())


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


def event_maps(fb, env_ids, skip: tuple[str, ...] = ()) -> list[list[dict]]:
    """The `<prefix>/<env>/events` maps of a tick (but those of the kinds in `skip`), row i's
    with `env_ids[i]`, each row's in the order the levels made them."""
    rows, kinds, elements, names, episodes, steps, times = fb.event_columns(skip)
    per_row: list[list[dict]] = [[] for _ in range(len(fb))]
    for row, kind, element, name, ep, st, at in zip(
        rows, kinds, elements, names, episodes, steps, times, strict=True
    ):
        per_row[row].append(_EVENT(kind, element, name, ep, st, at, env_ids[row]))
    return per_row


class OneRow:
    """Row k of a tick's `Feedback` as the Feedback of one row: what a row's documents are made
    of where those of the whole tick could not be (each row on its own finds whose they were)."""

    def __init__(self, fb, k: int):
        self._fb, self._k = fb, k

    def __len__(self) -> int:
        return 1

    def __getattr__(self, name: str):
        value = getattr(self._fb, name)
        return None if value is None else value[self._k : self._k + 1]

    def fired(self, i: int) -> list[dict]:
        return self._fb.fired(self._k)

    def active(self, i: int) -> dict:
        return self._fb.active(self._k)

    def event_columns(self, skip=()):
        columns = self._fb.event_columns(skip)
        mine = [j for j, row in enumerate(columns[0]) if row == self._k]
        return [[0] * len(mine)] + [[c[j] for j in mine] for c in columns[1:]]


def event_map(event, env=None) -> dict:
    """An engine `Event` as its `<prefix>/<env>/events` map (`env`: its row, if not given)."""
    return _EVENT(event.kind, event.element, event.name, event.episode, event.step, event.t,
                  event.env if env is None else env)  # fmt: skip


def batch_rows(message: dict) -> list[dict]:
    """A batch's feedback map as the per-environment feedback maps it stands for (without
    `fired` and `active` where the batch asked for no detail)."""
    columns = {}
    for key, kind, _ in FEEDBACK:
        if key in message:
            value = message[key]
            numeric = kind in _DTYPES
            columns[key] = decode_native(value).tolist() if numeric else unpacked(value)
    rows = [{"v": message["v"], **{k: c[i] for k, c in columns.items()}}
            for i in range(len(message["env"]))]  # fmt: skip
    restarted = {str(e) for e in message.get(RESTARTED, ())}
    for row in rows if restarted else ():
        if str(row["env"]) in restarted:
            row[RESTARTED] = True
    return rows


class FeedbackColumns:
    """Feedback messages received (one per environment, or a batch's), as the arrays the
    engine's `Feedback` holds: what an agent over the wire executes and learns from. Every
    numeric key of the schema but the counters is an attribute (an int one as int8, terminate
    as its code; an optional one, `shaping`, None where the messages do not carry it)."""

    _KEYS = [(key, kind) for key, kind, attr in FEEDBACK if kind in (*_DTYPES, "terminate")
             and attr not in ("", "episode", "step")]  # fmt: skip

    def __init__(self, messages: list[dict] | None = None, batch: dict | None = None):
        if batch is not None:
            got = {key: decode_native(batch[key]) if kind in _DTYPES else batch[key]
                   for key, kind in self._KEYS if key in batch}  # fmt: skip
            self._fired = unpacked(batch["fired"]) if "fired" in batch else None
        else:
            messages = messages or []
            got = {key: [m[key] for m in messages] for key, _ in self._KEYS
                   if all(key in m for m in messages)}  # fmt: skip
            self._fired = [m["fired"] for m in messages]
        for key, kind in self._KEYS:
            if key in got and kind == "terminate":
                setattr(self, key, np.array([_CODES[t] for t in got[key]], dtype=np.int8))
            elif key in got:
                setattr(self, key, np.asarray(got[key], dtype=_AGENT_DTYPES[kind]))
        for key in OPTIONAL:
            if key not in got:
                setattr(self, key, None)
        self.correction = self.correction.reshape(self.hint.shape)
        if "corrected" not in got:  # a supervisor from before `corrected`: a correction
            self.corrected = (self.hint != 0) & (self.correction != 0)  # to 0 reads as none
        self.corrected = self.corrected.reshape(self.hint.shape)

    def __len__(self) -> int:
        return len(self.reward)

    def fired(self, i: int) -> list[dict]:
        return [] if self._fired is None else self._fired[i]


_AGENT_DTYPES = {**_DTYPES, "int": np.int8}
_CODES = {name: code for code, name in enumerate(TERMINATE_NAMES)}
