"""Snapshots of what a daemon holds of its environments (docs/protocol.md, "Snapshots and
--resume"): the session's bookkeeping and the engine's state of every live environment,
written to one msgpack file, atomically (a temporary file beside it, fsync, `os.replace`), and
read back by `serve --resume`.

A snapshot is untrusted input when it is read: every key is checked for its type, every array
for its dtype and for data that holds exactly its shape, before anything is made of it, and
what is wrong is a `SnapshotError` whose one-line message names the file. It is read whole:
memory about three times its size while it loads. A snapshot names the model it was taken
with (its name and the SHA-256 of its text) and the layout of the engine's state; one of
another model is refused. Where the daemon records, it names the recording too (its id) and
the sequence number its next message had then: the messages from there on are the tail that
`--resume` runs through the session again.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from ..lang import Model
from .session import Session, SessionState

FORMAT = "cep-supervisor snapshot"
VERSION = 1
_DTYPES = {"<f8": np.dtype("<f8"), "<i8": np.dtype("<i8"), "|b1": np.dtype(bool)}
_NAMES = {dtype: name for name, dtype in _DTYPES.items()}
MAX_DIMS = 32  # of one array (the protocol's limit too)


class SnapshotError(Exception):
    """A snapshot that cannot be read, or not by this daemon: the message (one line) names
    the file and says what is wrong."""


@dataclass
class Snapshot:
    """A snapshot's contents: the model it was taken with (name, SHA-256 of its text), the
    layout of the engine's state (`Supervisor.state_keys`), the session's state, the
    recording it goes with (its id and the sequence number of the first message after the
    snapshot) if the daemon recorded, and when it was written (Unix time)."""

    model: str
    sha256: str
    layout: list[str]
    state: SessionState
    recording: dict | None = None
    written: float = 0.0


def of_session(session: Session, model: Model, recording: dict | None = None) -> Snapshot:
    """A snapshot of what `session` holds now (copies: the session goes on meanwhile)."""
    return Snapshot(model.name, model.sha256, session.sup.state_keys(), session.snapshot(),
                    recording, time.time())  # fmt: skip


def _array(arr: np.ndarray) -> dict:
    arr = np.ascontiguousarray(arr)
    return {"dtype": _NAMES[arr.dtype], "shape": list(arr.shape), "data": arr.tobytes()}


def encode(snapshot: Snapshot) -> bytes:
    """The msgpack bytes of a snapshot."""
    state = snapshot.state
    return msgpack.packb(
        {
            "format": FORMAT,
            "version": VERSION,
            "model": {"name": snapshot.model, "sha256": snapshot.sha256},
            "written": snapshot.written,
            "layout": snapshot.layout,
            "envs": state.envs,
            "last": _array(state.last),
            "episode": _array(state.episode),
            "fixed": [
                [row, name, list(shape)]
                for row, shapes in state.fixed.items()
                for name, shape in shapes.items()
            ],  # fmt: skip
            "groups": state.groups,
            "columns": [None if c is None else _array(c) for c in state.columns],
            "recording": snapshot.recording,
        },
        use_bin_type=True,
    )


def write(path: str | Path, snapshot: Snapshot) -> int:
    """Write the snapshot to `path` atomically: to a temporary file beside it, synced, then
    put in its place (a reader sees the old file or the new one, never part of one; a crash
    leaves the old one). Returns the bytes written; OSError where it cannot."""
    path = Path(path)
    payload = encode(snapshot)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    try:  # the rename itself, on the disk
        folder = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return len(payload)
    try:
        os.fsync(folder)
    except OSError:
        pass
    finally:
        os.close(folder)
    return len(payload)


# ----------------------------------------------------------------------------- reading
class _Bad(Exception):
    """What is wrong with a snapshot's contents (SnapshotError names the file)."""


def _get(doc: dict, key: str, kind, what: str):
    value = doc.get(key)
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise _Bad(f"{key!r} is not {what}")
    return value


def _strings(value, key: str) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise _Bad(f"{key!r} is not a list of strings")
    return value


def _shape(value, key: str) -> tuple:
    if not (isinstance(value, list) and len(value) <= MAX_DIMS and all(
            type(d) is int and d >= 0 for d in value)):  # fmt: skip
        raise _Bad(f"{key!r} has no shape (a list of at most {MAX_DIMS} whole numbers >= 0)")
    return tuple(value)


def _decoded(value, key: str, rows: int) -> np.ndarray:
    """An array of the file: its dtype one of ours, its data exactly its shape's, `rows`
    rows (a bool array holding 0 and 1 only)."""
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise _Bad(f"{key} is not an array (a map of dtype, shape and data)")
    dtype = _DTYPES.get(value["dtype"]) if isinstance(value["dtype"], str) else None
    if dtype is None:
        raise _Bad(f"{key} has dtype {value['dtype']!r}, not one of {', '.join(_DTYPES)}")
    shape = _shape(value["shape"], f"{key} shape")
    data = value["data"]
    if not isinstance(data, bytes) or len(data) != math.prod(shape) * dtype.itemsize:
        raise _Bad(f"{key}: its data does not hold its shape {list(shape)} of {dtype}")
    if not shape or shape[0] != rows:
        raise _Bad(f"{key} has shape {list(shape)}: not {rows} rows")
    if dtype.kind == "b" and data and np.frombuffer(data, dtype=np.uint8).max() > 1:
        raise _Bad(f"{key}: a boolean array holds other bytes than 0 and 1")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def decode(payload: bytes, model: Model, layout: list[str]) -> Snapshot:
    """The snapshot of `payload`, checked, and checked against the daemon's model and its
    state's layout; `_Bad` says what is wrong."""
    try:
        doc = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:  # noqa: BLE001 - msgpack raises several unrelated types
        raise _Bad(f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise _Bad(f"not a snapshot (no 'format': {FORMAT!r})")
    if doc.get("version") != VERSION:
        raise _Bad(f"a snapshot of version {doc.get('version')!r}; this daemon reads {VERSION}")
    taken = _get(doc, "model", dict, "a map")
    name, sha = taken.get("name"), taken.get("sha256")
    if sha != model.sha256:
        raise _Bad(f"it was taken with model {name!r} (sha256 {str(sha)[:12]}...), this daemon "
                   f"serves {model.name!r} (sha256 {model.sha256[:12]}...)")  # fmt: skip
    if _strings(doc.get("layout"), "layout") != layout:
        raise _Bad("its engine state's layout is not the model's (another version's plan)")
    envs = _strings(doc.get("envs"), "envs")
    n = len(envs)
    if len(set(envs)) != n:
        raise _Bad("an environment appears twice")
    last = _decoded(doc.get("last"), "'last'", n)
    episode = _decoded(doc.get("episode"), "'episode'", n)
    if last.dtype != np.int64 or episode.dtype != np.int64 or last.ndim != 1 or episode.ndim != 1:
        raise _Bad("'last' and 'episode' are not int64 arrays of one dimension")
    fixed: dict[int, dict[str, tuple]] = {}
    for entry in _get(doc, "fixed", list, "a list"):
        if not (isinstance(entry, list) and len(entry) == 3 and type(entry[0]) is int
                and 0 <= entry[0] < n and isinstance(entry[1], str)):  # fmt: skip
            raise _Bad("'fixed' holds an entry that is not [row, field, shape]")
        fixed.setdefault(entry[0], {})[entry[1]] = _shape(entry[2], "a fixed shape")
    groups = {}
    for group, members in _get(doc, "groups", dict, "a map").items():
        if not isinstance(group, str):
            raise _Bad("'groups' has a name that is not a string")
        groups[group] = _strings(members, f"group {group!r}")
    raw = _get(doc, "columns", list, "a list")
    if len(raw) != len(layout):
        raise _Bad(f"{len(raw)} state columns, the layout has {len(layout)}")
    columns = [None if c is None else _decoded(c, f"column {layout[k]!r}", n)
               for k, c in enumerate(raw)]  # fmt: skip
    recording = doc.get("recording")
    if recording is not None and not (
        isinstance(recording, dict) and isinstance(recording.get("id"), str)
        and type(recording.get("sequence")) is int and recording["sequence"] >= 0
    ):  # fmt: skip
        raise _Bad("'recording' is not a map of id and sequence")
    written = doc.get("written")
    written = float(written) if type(written) in (int, float) else 0.0
    state = SessionState(envs, last, episode, fixed, groups, columns)
    return Snapshot(str(name), str(sha), layout, state, recording, written)


def read(path: str | Path, model: Model, layout: list[str]) -> Snapshot:
    """The snapshot in `path`, checked, for a daemon of `model` whose engine state has
    `layout`; SnapshotError (naming the file) where it cannot be read or is not for it."""
    try:
        payload = Path(path).read_bytes()
    except OSError as exc:
        raise SnapshotError(f"{path}: cannot read the snapshot: {exc.strerror or exc}") from None
    try:
        return decode(payload, model, layout)
    except _Bad as exc:
        raise SnapshotError(f"{path}: cannot resume from this snapshot: {exc}") from None


def restore(path: str | Path, snapshot: Snapshot, session: Session) -> None:
    """The session made of the snapshot read from `path`; SnapshotError (naming the file)
    where its state does not fit the session's model (its engine state, its shapes)."""
    try:
        session.restore(snapshot.state)
    except ValueError as exc:
        raise SnapshotError(f"{path}: cannot resume from this snapshot: {exc}") from None
