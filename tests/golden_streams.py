"""Seeded random streams in the two forms `cep-supervisor replay` reads, and their answers as
golden files (tests/data/golden/): what holds the intake, the session and the answer's
documents to the answers they gave when the files were made, byte for byte.

`write_mcap` writes a daemon-style recording of one random model's stream: plain states in the
binary array form (runs of distinct environments: one burst), states in list form, nil, plain
numbers, lock-step queries on `evaluate`, batches with and without detail (unknown and repeated
environments among their rows), seq repeats and gaps, restarts, and bad payloads of every kind
the protocol names (not msgpack, not a map, another version, a missing or mistyped field, a
shape that does not fit, an environment that is not the key's). `write_jsonl` writes the JSON
Lines form of another stream (lists and null, lines that are no JSON or no state).

Run as a script to (re)make the golden files from the code as it is:

    python tests/golden_streams.py            # writes tests/data/golden/
"""

from __future__ import annotations

import gzip
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from random_models import random_model, random_stream  # noqa: E402

GOLDEN = HERE / "data" / "golden"
ROOT = HERE.parent
# each stream judged by a random model whose conditions, corrections and terminations fire often
MCAP_MODEL_SEED, JSONL_MODEL_SEED, MCAP_SEED, JSONL_SEED = 36, 0, 11, 13
ENVS = [0, 1, 2, "arm", 4, 5]  # ids as sent: numbers and text


def model_text(seed: int) -> str:
    return random_model(np.random.default_rng(seed))


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _binary(arr) -> dict:
    arr = np.asarray(arr, dtype="<f8")
    return {"dtype": "<f8", "shape": list(arr.shape), "data": arr.tobytes()}


def _listed(arr):
    """An array as nested lists, NaN as nil."""
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim == 0:
        return None if np.isnan(arr) else float(arr)
    return [_listed(a) for a in arr]


def _ticks(seed: int, n: int, ticks: int):
    rng = np.random.default_rng(seed)
    return rng, random_stream(rng, n, ticks)


def mcap_messages(seed: int = MCAP_SEED, ticks: int = 160) -> list[tuple[str, bytes]]:
    """(topic, payload) of a random recording, in order."""
    rng, stream = _ticks(seed, len(ENVS), ticks)
    seq = np.zeros(len(ENVS), dtype=np.int64)
    out: list[tuple[str, bytes]] = []
    grouped: list[int] = []  # the batch group's environments (its first batch's)
    for tick, (rows, fields, step, episode, t, reset) in enumerate(stream):
        if tick % 9 == 4 and len(rows) > 1:  # the tick as one batch
            envs = [ENVS[r] for r in rows.tolist()]
            grouped = grouped or rows.tolist()
            msg = {
                "v": 1,
                "env": envs,
                "episode": {"dtype": "<i8", "shape": [len(rows)],
                            "data": episode.astype("<i8").tobytes()},
                "step": step.tolist(),
                "seq": seq[rows].tolist(),
                "reset": reset.tolist(),
                "fields": {k: _binary(v) for k, v in fields.items()},
            }  # fmt: skip
            if t is not None:
                msg["t"] = _binary(t)
            if rng.random() < 0.5:
                msg["detail"] = False
            if rng.random() < 0.3:
                msg["action"] = _binary(rng.uniform(-1, 1, (len(rows), 3)))
            roll = rng.random()
            if roll < 0.15:
                msg["env"] = envs[:-1] + ["stranger"]  # not of the group: unknown_env
            elif roll < 0.25 and len(envs) > 2:
                msg["env"] = envs[:-1] + [envs[0]]  # twice in the batch
            elif roll < 0.3:
                msg["seq"] = [float("nan")] + msg["seq"][1:]  # a row without a seq
            seq[rows] += 1
            out.append(("cep/batch/g/state", _pack(msg)))
            continue
        for k, r in enumerate(rows.tolist()):
            env = ENVS[r]
            row_fields = {name: v[k] for name, v in fields.items()}
            msg = {"v": 1, "env": env, "episode": int(episode[k]), "step": int(step[k]),
                   "seq": int(seq[r])}  # fmt: skip
            if t is not None:
                msg["t"] = float(t[k])
            msg["reset"] = bool(reset[k])
            if rng.random() < 0.3:
                msg["action"] = rng.uniform(-1, 1, 3).tolist()
            form = rng.random()
            if form < 0.65:  # the plain form an encoder writes
                msg["fields"] = {n: _binary(v) for n, v in row_fields.items()}
            elif form < 0.8:  # lists and nil
                msg["fields"] = {n: _listed(v) for n, v in row_fields.items()}
            else:  # scalars as numbers, the rest binary
                msg["fields"] = {
                    n: (_listed(v) if np.ndim(v) == 0 else _binary(v))
                    for n, v in row_fields.items()
                }
            seq[r] += 1
            topic = f"cep/{env}/{'evaluate' if rng.random() < 0.1 else 'state'}"
            out.append(_spoiled(rng, topic, msg, seq, r))
    return out


def _spoiled(rng, topic: str, msg: dict, seq: np.ndarray, r: int) -> tuple[str, bytes]:
    """The message, or (a few times in a hundred) one of the ways it may be wrong."""
    kind = int(rng.integers(0, 120))
    fields = dict(msg["fields"])
    if kind == 0:
        return topic, b"\xc1\x00"  # not msgpack (0xc1 is never used)
    if kind == 1:
        return topic, _pack([1, 2, 3])  # not a map
    if kind == 2:
        return topic, _pack(dict(msg, v=2))
    if kind == 3:
        return topic, _pack({k: v for k, v in msg.items() if k != "step"})
    if kind == 4:
        return topic, _pack(dict(msg, step="four"))
    if kind == 5:
        return topic, _pack(dict(msg, env=f"{msg['env']}x"))  # not the key's environment
    if kind == 6:
        return topic, _pack(dict(msg, t=float("inf")))
    if kind == 7:
        fields["v"] = _binary(np.zeros(2))  # another shape
        return topic, _pack(dict(msg, fields=fields))
    if kind == 8:
        return topic, _pack(dict(msg, action=[0.0]))  # an action of the wrong length
    if kind == 9:
        return topic, _pack(dict(msg, seq=msg["seq"] - 1))  # a repeat
    if kind == 10:
        seq[r] += 1
        return topic, _pack(dict(msg, seq=msg["seq"] + 1))  # a gap
    if kind == 11:
        fields["a"] = True
        return topic, _pack(dict(msg, fields=fields))
    if kind == 12:
        fields["v"] = dict(_binary(np.zeros(3)), data=b"\x00" * 16)  # short data
        return topic, _pack(dict(msg, fields=fields))
    if kind == 13:
        return topic, _pack(dict(msg, seq=float(msg["seq"])))  # a whole float: accepted
    if kind == 14:
        return topic, _pack(dict(msg, fields={**fields, "extra": 1.0}))  # a field of no use
    return topic, _pack(msg)


def write_mcap(path: Path, messages: list[tuple[str, bytes]] | None = None) -> Path:
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.NONE)
        writer.start(profile="cep-supervisor", library="tests/golden_streams.py")
        channels: dict[str, int] = {}
        for i, (topic, payload) in enumerate(messages or mcap_messages()):
            if topic not in channels:
                channels[topic] = writer.register_channel(topic, message_encoding="msgpack",
                                                          schema_id=0)  # fmt: skip
            at = 1_000_000_000 + i * 1_000_000
            writer.add_message(channels[topic], log_time=at, data=payload, publish_time=at,
                               sequence=i)  # fmt: skip
        writer.finish()
    return path


def jsonl_lines(seed: int = JSONL_SEED, ticks: int = 120) -> list[str]:
    rng, stream = _ticks(seed, 4, ticks)
    seq = np.zeros(4, dtype=np.int64)
    lines = []
    for rows, fields, step, episode, t, reset in stream:
        for k, r in enumerate(rows.tolist()):
            msg = {"v": 1, "env": ENVS[r], "episode": int(episode[k]), "step": int(step[k]),
                   "seq": int(seq[r]), "reset": bool(reset[k])}  # fmt: skip
            if t is not None:
                msg["t"] = float(t[k])
            msg["fields"] = {n: _listed(v[k]) for n, v in fields.items()}
            if rng.random() < 0.2:
                msg["action"] = rng.uniform(-1, 1, 3).tolist()
            seq[r] += 1
            roll = int(rng.integers(0, 80))
            if roll == 0:
                lines.append("{not json")
                continue
            if roll == 1:
                lines.append("[1, 2]")
                continue
            if roll == 2:
                msg["seq"] -= 1  # a repeat
            elif roll == 3:
                msg["fields"]["v"] = [1.0, 2.0]  # another shape
            elif roll == 4:
                msg["step"] = 1.5
            elif roll == 5:
                del msg["episode"]
            lines.append(json.dumps(msg))
    return lines


def write_jsonl(path: Path) -> Path:
    path.write_text("\n".join(jsonl_lines()) + "\n")
    return path


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def replay(model: Path, source: Path, out_dir: Path, backend: str) -> dict[str, bytes]:
    """The feedback, events and stderr of `cep-supervisor replay` on `source`."""
    stem = f"{source.stem}.{backend}"
    fb, ev = out_dir / f"{stem}.feedback.jsonl", out_dir / f"{stem}.events.jsonl"
    proc = subprocess.run(
        [sys.executable, "-m", "cep_supervisor.cli", "replay", "--model", str(model),
         "--backend", backend, "--out", str(fb), "--events", str(ev), str(source)],
        capture_output=True, cwd=ROOT, timeout=600,
    )  # fmt: skip
    if proc.returncode not in (0, 3):  # 3: some input rejected (it is, on purpose)
        raise RuntimeError(proc.stderr.decode())
    errors = [
        line for line in proc.stderr.decode().splitlines() if ": error: " in line
        or ": warning: " in line
    ]  # fmt: skip
    return {
        "feedback": fb.read_bytes(),
        "events": ev.read_bytes(),
        "errors": ("\n".join(errors) + "\n").encode(),
    }


def inputs(tmp: Path) -> dict[str, tuple[Path, Path]]:
    """name -> (model file, input file): the random streams and the shipped recordings."""
    models = {}
    for name, seed in (("mcap", MCAP_MODEL_SEED), ("jsonl", JSONL_MODEL_SEED)):
        models[name] = tmp / f"random-{name}.toml"
        models[name].write_text(model_text(seed))
    hri = ROOT / "cep_supervisor" / "models" / "hri_disassembly.toml"
    out = {
        "random-mcap": (models["mcap"], write_mcap(tmp / "random-mcap.mcap")),
        "random-jsonl": (models["jsonl"], write_jsonl(tmp / "random-jsonl.jsonl")),
    }
    for rec in sorted((ROOT / "recordings").glob("*.mcap")):
        out[rec.stem] = (hri, rec)
    return out


def golden_file(name: str, part: str) -> Path:
    return GOLDEN / f"{name}.{part}.{'txt' if part == 'errors' else 'jsonl'}.gz"


def main() -> None:
    """Replay every input on both executors (which must agree) and write what they answered."""
    import tempfile

    GOLDEN.mkdir(parents=True, exist_ok=True)
    manifest = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, (model, source) in inputs(tmp).items():
            manifest[name] = {"input_sha256": sha256(source), "model_sha256": sha256(model)}
            numpy, compiled = (replay(model, source, tmp, b) for b in ("numpy", "compiled"))
            if numpy != compiled:
                raise SystemExit(f"{name}: the executors answer differently")
            for part, data in numpy.items():
                golden_file(name, part).write_bytes(gzip.compress(data, mtime=0))
                manifest[name][part] = hashlib.sha256(data).hexdigest()
            print(name, {k: len(v) for k, v in numpy.items()})
    (GOLDEN / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
