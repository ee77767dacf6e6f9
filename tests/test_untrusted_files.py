"""Untrusted files cost time and memory linear in their size (docs/protocol.md, "Replay"):
a recording crafted to make the search for a sound chunk re-read the rest of the file at
every candidate, a chunk that decompresses to far more than it holds, a JSON Lines line of
hundreds of MiB. What is measured is work and memory, never time."""

from __future__ import annotations

import json
import struct
import tracemalloc
import zlib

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
