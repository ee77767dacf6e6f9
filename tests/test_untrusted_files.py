"""Untrusted files cost time and memory linear in their size (docs/protocol.md, "Replay"):
a recording crafted to make the search for a sound chunk re-read the rest of the file at
every candidate, a chunk that decompresses to far more than it holds, a JSON Lines line of
hundreds of MiB. What is measured is work and memory, never time."""

from __future__ import annotations

import json
import struct
import tracemalloc
import zlib

import pytest
import zstandard
from test_faults import _small_recording

from cep_supervisor.cli import main as cli_main
from cep_supervisor.service import protocol as P
from cep_supervisor.service.recording import MAGIC, Damage, read_messages
from cep_supervisor.service.replay import read_jsonl


def chunk_record(records: bytes, *, compression: str = "", payload: bytes | None = None,
                 crc: int | None = None, size: int | None = None) -> bytes:  # fmt: skip
    """One MCAP chunk record holding `records` (compressed as `payload` if given)."""
    payload = records if payload is None else payload
    name = compression.encode()
    body = struct.pack("<QQQII", 0, 1, len(records) if size is None else size,
                       zlib.crc32(records) if crc is None else crc, len(name))  # fmt: skip
    body += name + struct.pack("<Q", len(payload)) + payload
    return struct.pack("<BQ", 6, len(body)) + body


def nested_candidates(n: int) -> bytes:
    """n chunk records, each laid out as one and holding the next as its records, every CRC
    wrong: each looks like a chunk from its byte to the end of the file."""
    inner = b""
    for _ in range(n):
        inner = chunk_record(inner, crc=1)
    return inner


def test_the_search_after_damage_reads_the_file_a_bounded_number_of_times(tmp_path):
    """A bad first record, then thousands of nested candidate chunks whose CRCs fail: the
    search checks at most twice the file's size (plus its fixed allowance) and then gives
    the rest up, where re-reading the rest at every candidate would be quadratic."""
    good = tmp_path / "good.mcap"
    n = _small_recording(good, chunks=1)
    data = good.read_bytes()
    crafted = MAGIC + struct.pack("<BQ", 0x50, 0) + nested_candidates(4000) + data[len(MAGIC) :]
    path = tmp_path / "crafted.mcap"
    path.write_bytes(crafted)
    damage = Damage()
    read = sum(1 for _ in read_messages(path, damage))
    assert damage.skipped_bytes > 0
    assert damage.searched_bytes <= damage.search_budget == 2 * len(crafted) + (64 << 20)
    assert read in (0, n)  # the good part after it, where the search got there
    # the quadratic search would read sum(rest) bytes: far past the bound
    assert sum(range(0, 4000 * 49, 49)) > 2 * len(crafted) + (64 << 20)
    assert "gave up" in " ".join(damage.problems)


def test_a_chunk_that_grows_past_its_ratio_is_skipped_unread(tmp_path):
    """A zstd chunk of a few KiB whose CRC and claimed size are consistent with 8 MiB of
    minimal message records: refused for its ratio before it is decompressed, at a few MiB
    of memory; the chunk after it is read."""
    good = tmp_path / "good.mcap"
    n = _small_recording(good, chunks=2)
    data = good.read_bytes()
    message = struct.pack("<BQHIQQ", 5, 22, 1, 0, 0, 0)  # channel 1, no data
    records = message * ((8 << 20) // len(message))
    bomb = chunk_record(records, compression="zstd",
                        payload=zstandard.ZstdCompressor().compress(records))  # fmt: skip
    assert len(bomb) < 16 << 10
    at = data.index(b"\x06", len(MAGIC) + 1)
    while data[at] != 6 or at + 9 + struct.unpack_from("<Q", data, at + 1)[0] > len(data):
        at = data.index(b"\x06", at + 1)
    path = tmp_path / "bomb.mcap"
    path.write_bytes(data[:at] + bomb + data[at:])
    damage = Damage()
    tracemalloc.start()
    read = sum(1 for _ in read_messages(path, damage))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert read == n and damage.skipped_chunks == 1
    assert "times as many" in " ".join(damage.problems)
    assert peak < 4 << 20


def test_a_line_past_the_limit_is_too_large_and_the_next_line_replays(tmp_path, capfd):
    """A JSON Lines line longer than MAX_LINE is too_large, read a piece at a time (never
    whole), and the lines after it replay."""
    from cep_supervisor.service.replay import MAX_LINE

    state = {"v": 1, "env": 0, "episode": 0, "step": 0, "seq": 0,
             "fields": {"tcp": [0.0, 0.0, 1.0]}}  # fmt: skip
    path = tmp_path / "long.jsonl"
    with open(path, "wb") as fh:
        piece = b"x" * (1 << 20)
        for _ in range(MAX_LINE // len(piece) + 2):
            fh.write(piece)
        fh.write(b"\n" + json.dumps(state).encode() + b"\n")
    tracemalloc.start()
    lines = [(n, value) for n, _, value, _ in read_jsonl(path)]
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert [n for n, _ in lines] == [1, 2]
    assert isinstance(lines[0][1], P.ProtocolError) and lines[0][1].code == P.TOO_LARGE
    assert lines[1][1] == state
    assert peak < MAX_LINE * 5 // 4  # (a bytearray grows by an eighth or so at a time)
    out = tmp_path / "fb.jsonl"
    assert cli_main(["replay", "--model", "hri_disassembly", str(path), "--out", str(out)]) == 3
    assert "line 1: error: too_large" in capfd.readouterr().err
    assert [json.loads(x)["seq"] for x in out.read_text().splitlines()] == [0]


# ----------------------------------------------------------------------------- snapshots
def _snapshot_doc() -> tuple[dict, object]:
    """The decoded map of a snapshot of a session with three environments, and the model."""
    import msgpack

    from cep_supervisor import Supervisor, load_model
    from cep_supervisor.adapters.sim.scripted import hri_episode
    from cep_supervisor.service import snapshot as S
    from cep_supervisor.service.intake import decode_states
    from cep_supervisor.service.session import Session

    model = load_model("hri_disassembly")
    session = Session(Supervisor(model, backend="numpy"))
    for k in range(5):
        session.admit(decode_states([(None, hri_episode("cooperative-left", env=e)[k])
                                     for e in range(3)]))  # fmt: skip
    return msgpack.unpackb(S.encode(S.of_session(session, model))), model


def _first_column(doc: dict, kind: str) -> dict:
    return next(c for c in doc["columns"] if c is not None and c["dtype"] == kind)


SPOILED = {
    "cut in half": (lambda doc, raw: raw[: len(raw) // 2], "not msgpack"),
    "other bytes": (lambda doc, raw: b"\x93\x01\x02\x03", "not a snapshot"),
    "another model": (lambda doc, raw: doc["model"].update(sha256="0" * 64),
                      "it was taken with model 'hri-disassembly' (sha256 000000000000"),
    "another layout": (lambda doc, raw: doc["layout"].reverse(), "layout is not the model's"),
    "another version": (lambda doc, raw: doc.update(version=2), "of version 2"),
    "data short of its shape": (lambda doc, raw: _first_column(doc, "<f8").update(
        data=_first_column(doc, "<f8")["data"][:-8]), "does not hold its shape"),
    "a shape that claims more": (lambda doc, raw: _first_column(doc, "<f8").update(
        shape=[3, 1 << 40]), "does not hold its shape"),
    "a boolean of 2": (lambda doc, raw: _first_column(doc, "|b1").update(
        data=b"\x02" + _first_column(doc, "|b1")["data"][1:]), "other bytes than 0 and 1"),
    "another dtype": (lambda doc, raw: _first_column(doc, "<f8").update(dtype="<f4"),
                      "not one of"),
    "rows of another count": (lambda doc, raw: doc["envs"].pop(), "not 2 rows"),
    "an environment twice": (lambda doc, raw: doc["envs"].__setitem__(1, doc["envs"][0]),
                             "appears twice"),
    "a column missing": (lambda doc, raw: doc["columns"].pop(), "state columns, the layout"),
    "a fixed shape of no row": (lambda doc, raw: doc.update(fixed=[[7, "tcp", [3]]]),
                                "not [row, field, shape]"),
    "a recording without id": (lambda doc, raw: doc.update(recording={"sequence": 3}),
                               "'recording' is not a map"),
    "deep nesting": (lambda doc, raw: b"\x91" * 100_000 + b"\xc0", "not msgpack"),
}  # fmt: skip


@pytest.mark.parametrize("spoiled", list(SPOILED))
def test_a_snapshot_that_is_not_right_is_refused_with_its_reason(tmp_path, spoiled):
    """A snapshot is untrusted input: whatever is wrong with it (bytes, structure, arrays
    whose data does not hold their shape, another model's), reading it is a SnapshotError
    that names the file and what is wrong, never another exception."""
    import msgpack

    from cep_supervisor.service import snapshot as S

    doc, model = _snapshot_doc()
    raw = msgpack.packb(doc)
    spoil, reason = SPOILED[spoiled]
    changed = spoil(doc, raw)
    path = tmp_path / "bad.snapshot"
    path.write_bytes(changed if isinstance(changed, bytes) else msgpack.packb(doc))
    layout = doc["layout"] if spoiled != "another layout" else list(reversed(doc["layout"]))
    with pytest.raises(S.SnapshotError) as err:
        S.read(path, model, layout)
    assert str(path) in str(err.value) and reason in str(err.value), str(err.value)


def test_a_snapshot_whose_columns_do_not_fit_the_engine_is_refused_unchanged(tmp_path):
    """Well-formed arrays of the wrong dtype for their slot: refused by the engine's restore
    (naming the slot), and the session holds what it held."""
    import msgpack

    from cep_supervisor import Supervisor
    from cep_supervisor.service import snapshot as S
    from cep_supervisor.service.session import Session

    doc, model = _snapshot_doc()
    floats = _first_column(doc, "<f8")
    ints = _first_column(doc, "<i8")
    floats["dtype"], ints["dtype"] = "<i8", "<f8"
    path = tmp_path / "swapped.snapshot"
    path.write_bytes(msgpack.packb(doc))
    session = Session(Supervisor(model, backend="numpy"))
    snap = S.read(path, model, session.sup.state_keys())
    with pytest.raises(S.SnapshotError, match="state slot .* has dtype"):
        S.restore(path, snap, session)
    assert session.environments() == 0 and not session.slots
