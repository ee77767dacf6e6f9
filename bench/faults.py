"""The daemon under faults and attack, each in a daemon of its own over Zenoh on loopback:

- valid samples lost among 10,000 malformed messages of every kind, deep nesting among them;
- valid samples lost when SIGTERM comes with the queue full;
- messages of a recording cut by `kill -9` while states stream in: how many `recover` reads,
  and how old the newest one was when the daemon died (the flush interval bounds it);
- a daemon with `--snapshot` and `--record` killed by `kill -9` mid-episode and started again
  with `--resume`, or taken over by a `--standby`: how many of the later answers differ from
  an uninterrupted run's, and how long from the kill to an answer again;
- the daemon's RSS before, at the peak of, and after 1,000,000 environments that go idle past
  `--env-idle-timeout`;
- its peak RSS under a flood of large messages, against `--max-queue-bytes`;
- its RSS after states that bring thousands of new field names the model does not read;
- a lock-step client's latency alone and while another floods 64 environments;
- a lock-step client's latency while a subscriber to every environment's feedback never
  keeps up, with the daemon's answers dropped for that subscriber (the default) and, as the
  baseline, blocking on it (`--congestion block`);
- its peak RSS under a burst of states whose `|u1` arrays decode to 8 times their size;
- `recover` and `replay` of crafted recordings (a resync bait every 9 bytes, nested chunks,
  a zstd bomb): seconds and peak RSS.

    python bench/faults.py [--only NAME ...] [--envs 1000000] [--json]

`--compat` runs the daemon without this version's options (to measure an older version, e.g.
with `PYTHONPATH` pointing at its checkout); the rows that need them are left out.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh
from rich.console import Console
from rich.table import Table

from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.service import protocol as P
from cep_supervisor.service.client import SupervisorClient
from cep_supervisor.service.transport import ZenohOptions, make_config

BLOCK = zenoh.CongestionControl.BLOCK
COMPAT = False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def daemon_command(listen: str, *options: str, log_level: str = "warning") -> list[str]:
    return [sys.executable, "-m", "cep_supervisor.cli", "serve", "--model", "hri_disassembly",
            "--listen", listen, "--id", "faults", "--log-level", log_level,
            *options]  # fmt: skip


def start_daemon(port: int, *options: str, log_level: str = "warning") -> subprocess.Popen:
    cmd = daemon_command(f"tcp/127.0.0.1:{port}", *options, log_level=log_level)
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    with SupervisorClient(connect=[f"tcp/127.0.0.1:{port}"]) as c:
        c.wait_for_supervisor(timeout=60)
    return proc


def stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return err


def session(port: int) -> zenoh.Session:
    opts = ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])
    return zenoh.open(make_config(opts, default_listen=False))


def rss(pid: int) -> tuple[float, float]:
    """(resident, peak resident) MiB of a process, from /proc."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        fields[key] = value.strip()
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def counted(z: zenoh.Session, key: str) -> list:
    got: list = []
    z.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    return got


def wait(check, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while not check():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def binary(msg: dict) -> dict:
    fields = {k: P.encode_array(np.asarray(v, dtype=np.float64)) for k, v in msg["fields"].items()}
    return dict(msg, fields=fields)


# ----------------------------------------------------------------------------- the studies
def nested(depth: int):
    value = 1.0
    for _ in range(depth):
        value = [value]
    return value


def malformed(good: dict, kind: int, rng) -> bytes:
    """One bad message of 16 kinds (deep nesting among them), for the environment "bad"."""
    m = dict(good, env="bad")
    fields = dict(m["fields"])
    variants = [
        lambda: b"\xc1\xff not msgpack",
        lambda: P.pack([1, 2, 3]),
        lambda: P.pack({**m, "v": 2}),
        lambda: P.pack({k: v for k, v in m.items() if k != "episode"}),
        lambda: P.pack({**m, "step": "seven"}),
        lambda: P.pack({**m, "fields": {**fields, "tcp": [1.0, 2.0]}}),
        lambda: P.pack({**m, "seq": float("nan")}),
        lambda: P.pack({**m, "t": float("inf")}),
        lambda: P.pack({**m, "seq": 2**63}),
        lambda: P.pack({**m, "fields": {**fields, "tcp": nested(1000)}}),  # deep nesting
        lambda: P.pack({**m, "v": nested(900)}),
        lambda: P.pack({**m, "action": nested(500)}),
        lambda: P.pack({**m, "fields": {**fields, "x": [nested(400), nested(400)]}}),
        lambda: P.pack({**m, "env": "e" * 100_000}),
        lambda: P.pack({**m, "fields": {"k" * 1000: 1.0}}) + b"\x00",
        lambda: rng.bytes(int(rng.integers(1, 200))),
    ]
    return variants[kind % len(variants)]()


def malformed_flood(n_bad: int = 10_000) -> dict:
    """Valid states of 8 environments (fields in the binary form) among n_bad malformed ones."""
    rng = np.random.default_rng(0)
    port = free_port()
    proc = start_daemon(port)
    try:
        z = session(port)
        feedback = counted(z, "cep/*/feedback")
        errors = counted(z, "cep/bad/errors")
        time.sleep(0.5)
        episodes = [[binary(m) for m in hri_episode("cooperative-left", env=e)] for e in range(8)]
        valid = sum(map(len, episodes))
        per_good = max(1, n_bad // max(map(len, episodes)))
        sent_bad = 0
        for k in range(max(map(len, episodes))):
            for e, episode in enumerate(episodes):
                if k < len(episode):
                    z.put(f"cep/{e}/state", P.pack(episode[k]), congestion_control=BLOCK)
            for _ in range(per_good):
                if sent_bad < n_bad:
                    payload = malformed(episodes[0][0], int(rng.integers(0, 16)), rng)
                    z.put("cep/bad/state", payload, congestion_control=BLOCK)
                    sent_bad += 1
        while sent_bad < n_bad:
            z.put("cep/bad/state", malformed(episodes[0][0], sent_bad, rng),
                  congestion_control=BLOCK)  # fmt: skip
            sent_bad += 1
        wait(lambda: len(feedback) >= valid and len(errors) >= n_bad, 120)
        (status,) = SupervisorClient(session=z).status()
        z.close()
    finally:
        stop(proc)
    return {"valid sent": valid, "valid answered": len(feedback), "lost": valid - len(feedback),
            "malformed sent": n_bad, "errors": len(errors),
            "internal errors": status["rejected"].get("internal_error", 0)}  # fmt: skip


def sigterm_full_queue(n: int = 32_000, envs: int = 1) -> dict:
    """n states of `envs` environments (fields as lists: the full check of each, one tick per
    state of an environment) sent as fast as Zenoh takes them, SIGTERM once the daemon holds
    thousands; every state it took in must be answered."""
    port = free_port()
    folder = Path(tempfile.mkdtemp())
    options = [] if COMPAT else ["--max-queue", "65536"]
    proc = start_daemon(port, "--record", str(folder / "r.mcap"), *options, log_level="info")
    try:
        z = session(port)
        got = counted(z, "cep/*/feedback")
        time.sleep(0.5)
        episode = hri_episode("cooperative-left", env=0)
        for k in range(n):
            env, j = k % envs, k // envs
            m = dict(episode[j % len(episode)], env=env, seq=j, episode=j // len(episode))
            z.put(f"cep/{env}/state", P.pack(m), congestion_control=BLOCK)
        time.sleep(0.2)
        (status,) = SupervisorClient(session=z).status()
        queued = status["queue"]
        signalled = time.monotonic()
        err = stop(proc)
        took = time.monotonic() - signalled
        time.sleep(0.5)
        z.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    stopped = next((x for x in err.splitlines() if '"event": "stopped"' in x), None)
    counters = json.loads(stopped[stopped.index("{") :])["counters"] if stopped else {}
    taken = counters.get("samples_in", 0)
    return {"sent": n, "queued at SIGTERM": queued, "evaluated": taken,
            "answered (received)": len(got), "unanswered": n - len(got),
            "exit status": proc.returncode, "stop took s": round(took, 1)}  # fmt: skip


def kill_9_recording(seconds: float = 5.0, rate: float = 2000.0) -> dict:
    """States stream in at `rate` a second; after `seconds`, `kill -9`. What the recording
    holds against what the daemon answered, and the age of its newest message at the kill."""
    from cep_supervisor.service.recording import Damage, read_messages

    port = free_port()
    folder = Path(tempfile.mkdtemp())
    record = folder / "cut.mcap"
    proc = start_daemon(port, "--record", str(record))
    z = session(port)
    got = counted(z, "cep/*/feedback")
    time.sleep(0.5)
    episode = [binary(m) for m in hri_episode("cooperative-left", env=0)]
    started, k = time.monotonic(), 0
    while time.monotonic() - started < seconds:
        for env in range(4):
            m = dict(episode[k % len(episode)], env=env, seq=k, episode=k // len(episode))
            z.put(f"cep/{env}/state", P.pack(m), congestion_control=BLOCK)
        k += 1
        time.sleep(max(0.0, started + k * 4 / rate - time.monotonic()))
    killed_ns = time.time_ns()
    proc.kill()
    proc.wait()
    answered = len(got)
    z.close()
    damage = Damage()
    messages = list(read_messages(record, damage))
    states = sum(1 for topic, _, _ in messages if topic.endswith("/state"))
    feedback = sum(1 for topic, _, _ in messages if topic.endswith("/feedback"))
    newest = max((t for _, t, _ in messages), default=None)
    return {"states sent": 4 * k, "feedback received": answered,
            "states recovered": states, "feedback recovered": feedback,
            "newest message age at kill s":
                None if newest is None else round((killed_ns - newest) / 1e9, 2),
            "damage": damage.summary()}  # fmt: skip


def kill_9_resume(envs: int = 16, every: float = 2.0, standby: bool = False) -> dict:
    """`envs` environments stream their episodes to a daemon with `--snapshot` (every `every`
    seconds) and `--record`; after 45 ticks, `kill -9`; a daemon started then with `--resume`
    (or, `standby`, one that stood by from the start, connected to it) answers the rest. Its
    answers against those of an uninterrupted run (a session in this process), and the
    seconds from the kill to its first status reply (the resume in it: the log's `resumed`
    line)."""
    import threading

    from cep_supervisor import Supervisor, load_model
    from cep_supervisor.service.intake import decode_states
    from cep_supervisor.service.session import Session

    names = ["cooperative-left", "switch-side", "collaborative-right", "wrong-way"]
    episodes = [[binary(m) for m in hri_episode(names[e % 4], env=e)] for e in range(envs)]
    ticks = max(map(len, episodes))
    whole = Session(Supervisor(load_model("hri_disassembly")))
    want = {}
    for k in range(ticks):
        states = [e[k] for e in episodes if k < len(e)]
        for m, r in zip(states, whole.admit(decode_states([(None, m) for m in states])).results,
                        strict=True):  # fmt: skip
            want[(m["env"], m["seq"])] = r.feedback
    port, second, folder = free_port(), free_port(), Path(tempfile.mkdtemp())
    options = ["--snapshot", str(folder / "state.snapshot"), "--snapshot-every", str(every),
               "--record", str(folder / "run.mcap"), "--record-flush", "0.2"]  # fmt: skip
    ends = [f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{second}"]
    z = zenoh.open(make_config(ZenohOptions(connect=ends), default_listen=False))
    got = counted(z, "cep/*/feedback")
    client = SupervisorClient(session=z)

    def send(part: range) -> None:
        sent = [e[k] for k in part for e in episodes if k < len(e)]
        before = len(got)
        for m in sent:
            z.put(f"cep/{m['env']}/state", P.pack(m), congestion_control=BLOCK)
        wait(lambda: len(got) >= before + len(sent), 120)

    def matched() -> None:  # (the daemon's subscription has reached this session)
        probe = z.declare_publisher("cep/0/state", congestion_control=BLOCK)
        wait(lambda: probe.matching_status.matching, 30)
        probe.undeclare()

    def successor(*args: str) -> tuple[subprocess.Popen, list[str]]:
        cmd = daemon_command(ends[1], *options, *args, log_level="info")
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
        lines: list[str] = []
        threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")),
                         daemon=True).start()  # fmt: skip
        return proc, lines

    proc = start_daemon(port, *options)
    if standby:
        again, lines = successor("--connect", ends[0], "--standby")
        wait(lambda: any('"event": "standby"' in x for x in lines), 120)
    matched()
    send(range(0, 30))
    time.sleep(every + 0.2)  # (a snapshot in between)
    send(range(30, 45))
    time.sleep(0.5)  # (the recording flushed)
    (dead,) = client.status(timeout=5)
    proc.kill()
    started = time.monotonic()
    proc.wait()
    answered_before = len(got)
    if not standby:
        again, lines = successor("--resume")
    wait(lambda: any(s["zid"] != dead["zid"] for s in client.status(timeout=0.5)), 120)
    resume_s = time.monotonic() - started
    matched()
    send(range(45, ticks))
    (status,) = [s for s in client.status(timeout=5) if s["zid"] != dead["zid"]]
    z.close()
    again.send_signal(signal.SIGTERM)
    again.wait(timeout=120)
    after = [P.unpack(payload) for payload in got[answered_before:]]
    differing = sum(fb != want[(fb["env"], fb["seq"])] for fb in after)
    line = next((x for x in lines if '"event": "resumed"' in x), "{}")
    resumed = json.loads(line[line.index("{") :]) if "{" in line else {}
    return {"environments": envs, "answers before the kill": answered_before,
            "answers after": len(after), "differing": differing,
            "restarted": status["restarted"], "seq gaps": status["seq_gaps"],
            "tail inputs run again": resumed.get("replayed"),
            "snapshot age s": resumed.get("age_s"), "resume in the log s": resumed.get("seconds"),
            "kill to status reply s": round(resume_s, 2)}  # fmt: skip


def idle_environments(n_envs: int = 1_000_000, batch: int = 20_000, idle: float = 60.0) -> dict:
    """n_envs environments, each one batch row (groups of `batch`), then silence past the idle
    timeout: the daemon's RSS before, at the peak and after."""
    port = free_port()
    proc = start_daemon(port, "--env-idle-timeout", str(idle), "--max-message-bytes",
                        str(64 << 20), "--events", "none")  # fmt: skip
    try:
        z = session(port)
        client = SupervisorClient(session=z)
        answers = counted(z, "cep/batch/*/feedback")
        time.sleep(0.5)
        start_rss, _ = rss(proc.pid)
        one = hri_episode("cooperative-left")[0]
        fields = {k: np.asarray(v, dtype=np.float64) for k, v in one["fields"].items()}
        for g in range(n_envs // batch):
            envs = list(range(g * batch, (g + 1) * batch))
            msg = P.batch_state_message(
                envs, np.zeros(batch), np.zeros(batch), np.zeros(batch),
                {k: np.broadcast_to(v, (batch, *v.shape)) for k, v in fields.items()},
                detail=False,
            )  # fmt: skip
            z.put(f"cep/batch/g{g}/state", P.pack(msg), congestion_control=BLOCK)
            wait(lambda g=g: len(answers) > g - 2, 600)
            if g == 0:  # the buffers of the traffic itself, beside 20,000 environments
                wait(lambda: len(answers) >= 1, 600)
                first_rss, _ = rss(proc.pid)
        wait(lambda: len(answers) >= n_envs // batch, 600)
        (full,) = client.status()
        peak_rss, _ = rss(proc.pid)
        wait(lambda: client.status()[0]["environments"] == 0, idle * 4 + 120)
        time.sleep(1.0)
        (after,) = client.status()
        after_rss, hwm = rss(proc.pid)
        z.close()
    finally:
        stop(proc)
    return {"environments": full["environments"], "state MiB at peak":
            round(full["state_bytes"] / 2**20), "RSS MiB at start": round(start_rss),
            f"RSS MiB after the first {batch:,}": round(first_rss),
            "RSS MiB with all live": round(peak_rss), "RSS MiB after idle": round(after_rss),
            "peak RSS MiB": round(hwm), "forgotten": after["environments_forgotten"],
            "state MiB after": round(after["state_bytes"] / 2**20, 2)}  # fmt: skip


def large_flood(count: int = 120, size: int = 15 << 20) -> dict:
    """`count` messages of `size` bytes (one binary field, too many elements: each is answered
    with too_large after it is unpacked) sent as fast as Zenoh takes them."""
    port = free_port()
    proc = start_daemon(port)
    try:
        z = session(port)
        errors = counted(z, "cep/big/errors")
        time.sleep(0.5)
        start_rss, _ = rss(proc.pid)
        data = np.zeros(size // 8 - 64).tobytes()
        state = {
            "v": 1,
            "env": "big",
            "episode": 0,
            "step": 0,
            "seq": 0,
            "fields": {"blob": {"dtype": "<f8", "shape": [len(data) // 8], "data": data}},
        }
        payload = P.pack(state)  # fmt: skip
        started = time.monotonic()
        for _ in range(count):
            z.put("cep/big/state", payload, congestion_control=BLOCK)
        wait(lambda: len(errors) >= count, 600)
        took = time.monotonic() - started
        _, hwm = rss(proc.pid)
        z.close()
    finally:
        stop(proc)
    bound = None if COMPAT else 256
    return {"messages": count, "MiB each": round(len(payload) / 2**20, 1),
            "answered": len(errors), "RSS MiB at start": round(start_rss),
            "peak RSS MiB": round(hwm), "peak - start MiB": round(hwm - start_rss),
            "--max-queue-bytes MiB": bound, "seconds": round(took, 1)}  # fmt: skip


def field_names(states: int = 120, names: int = 128, length: int = 16 << 10) -> dict:
    """One environment's valid states in lock-step, each with `names` extra fields under new
    names of `length` characters that the model does not read: the daemon's RSS after the
    first tenth of them and after all (a supervisor that remembered every name grows by
    their total between the two; one that does not stays flat)."""
    port = free_port()
    proc = start_daemon(port)
    try:
        client = SupervisorClient(connect=[f"tcp/127.0.0.1:{port}"])
        client.wait_for_supervisor(timeout=60)
        start_rss, _ = rss(proc.pid)
        episode = [binary(m) for m in hri_episode("cooperative-left", env=0)]
        answered, tenth_rss = 0, None
        for k in range(states):
            msg = episode[k % len(episode)]
            extra = {f"{k:05d}{i:05d}".ljust(length, "x"): 1.0 for i in range(names)}
            msg = dict(msg, seq=k, step=k, fields={**msg["fields"], **extra})
            answered += client.evaluate(msg, timeout=30) is not None
            if k + 1 == states // 10:
                tenth_rss, _ = rss(proc.pid)
        end_rss, hwm = rss(proc.pid)
        client.close()
    finally:
        stop(proc)
    later = (states - states // 10) * names * length / 2**20
    return {"states": states, "new names": states * names, "MiB of names after the tenth":
            round(later), "answered": answered, "RSS MiB at start": round(start_rss),
            "RSS MiB after a tenth": round(tenth_rss), "RSS MiB after all": round(end_rss),
            "growth MiB after the tenth": round(end_rss - tenth_rss),
            "peak RSS MiB": round(hwm)}  # fmt: skip


MAGIC = b"\x89MCAP0\r\n"


def _chunk(records: bytes, payload: bytes, compression: str, crc: int | None = None) -> bytes:
    import zlib

    name = compression.encode()
    body = struct.pack("<QQQII", 0, 1, len(records),
                       zlib.crc32(records) if crc is None else crc, len(name))  # fmt: skip
    body += name + struct.pack("<Q", len(payload)) + payload
    return struct.pack("<BQ", 6, len(body)) + body


def crafted_files(folder: Path) -> dict[str, Path]:
    """The crafted recordings: a bad first record, then a chunk opcode every 9 bytes each
    claiming the rest of the file (1 and 4 MB); the same with nested chunks laid out as
    such, CRCs wrong (4 MB); one zstd chunk of about 22 KB that decompresses to 256 MiB of
    minimal state messages."""
    import zstandard

    out = {}
    header = struct.pack("<BQ", 1, 8) + struct.pack("<II", 0, 0)  # (profile, library: "")
    sound = _chunk(b"", b"", "")  # (a baseline: a file of nothing but sound chunks)
    out["baseline: 1 MB of sound chunks"] = MAGIC + header + sound * ((1 << 20) // len(sound))
    bad = struct.pack("<BQ", 0x50, 0)
    for mb in (1, 4):
        size = mb << 20
        head = MAGIC + header + bad
        body = bytearray()
        while len(head) + len(body) + 9 <= size:
            at = len(head) + len(body)
            body += b"\x06" + struct.pack("<Q", size - at - 9)
        out[f"opcode every 9 bytes, {mb} MB"] = head + bytes(body).ljust(size - len(head), b"\0")
    inner = b""
    while len(inner) < 4 << 20:
        inner = _chunk(inner, inner, "", crc=1)
    out["nested chunks, 4 MB"] = MAGIC + header + bad + inner
    topic = b"cep/0/state"
    channel = struct.pack("<HHI", 1, 0, len(topic)) + topic + struct.pack("<I", 7) + b"msgpack"
    channel += struct.pack("<I", 0)  # (no metadata)
    records = struct.pack("<BQ", 4, len(channel)) + channel
    message = struct.pack("<BQHIQQ", 5, 22, 1, 0, 0, 0)
    records += message * (((256 << 20) - len(records)) // len(message))
    bomb = _chunk(records, zstandard.ZstdCompressor().compress(records), "zstd")
    out[f"zstd chunk of {len(bomb) // 1024} KB to 256 MiB"] = MAGIC + header + bomb
    paths = {}
    for k, (name, data) in enumerate(out.items()):
        paths[name] = folder / f"crafted{k}.mcap"
        paths[name].write_bytes(data)
    return paths


# runs a command and prints its own peak RSS (KiB) and exit status: a small process to fork
# from, so that the peak is the command's (a child's ru_maxrss starts at its parent's RSS)
_MEASURE = ("import resource, subprocess, sys; code = subprocess.call(sys.argv[1:], "
            "stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL); print(resource.getrusage("
            "resource.RUSAGE_CHILDREN).ru_maxrss, code)")  # fmt: skip


def timed(cmd: list[str], limit: float = 30.0) -> tuple[float | str, float]:
    """(seconds, or ">limit" where it was killed; its peak RSS MiB) of a command."""
    started = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-c", _MEASURE, *cmd], stdout=subprocess.PIPE,
                            text=True, start_new_session=True)  # fmt: skip
    try:
        out, _ = proc.communicate(timeout=limit)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return f">{limit:.0f}", None
    took = time.monotonic() - started
    return round(took, 2), round(int(out.split()[0]) / 1024)


def crafted_mcap() -> dict:
    """`recover` and `replay --model` of each crafted recording: seconds and peak RSS."""
    cli = [sys.executable, "-m", "cep_supervisor.cli"]
    row = {}
    with tempfile.TemporaryDirectory() as folder:
        for name, path in crafted_files(Path(folder)).items():
            seconds, mib = timed([*cli, "recover", str(path), str(path.with_suffix(".out"))])
            row[f"{name}: recover s"], row[f"{name}: recover MiB"] = seconds, mib
            seconds, mib = timed([*cli, "replay", "-q", "--model", "hri_disassembly", str(path),
                                  "--out", os.devnull])  # fmt: skip
            row[f"{name}: replay s"], row[f"{name}: replay MiB"] = seconds, mib
    return row


_FLOODER = r"""
import sys, zenoh
from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.service import protocol as P
from cep_supervisor.service.transport import ZenohOptions, make_config
port, envs, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
z = zenoh.open(make_config(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"]), default_listen=False))
import time
BASE = 2**40  # seq: msgpack's uint64, 8 bytes written in place for each state
mark = b"\xcf" + BASE.to_bytes(8, "big")
episode = hri_episode("cooperative-left", env=0)
msgs = [[P.pack(dict(m, env=e, seq=BASE)).split(mark) for m in episode] for e in range(envs)]
end, k, block = time.monotonic() + seconds, 0, zenoh.CongestionControl.BLOCK
while time.monotonic() < end:
    seq = b"\xcf" + (BASE + k).to_bytes(8, "big")
    for e in range(envs):
        head, tail = msgs[e][k % len(episode)]
        z.put(f"cep/{e}/state", head + seq + tail, congestion_control=block)
    k += 1
z.close()
"""


def lockstep(client: SupervisorClient, calm: list[dict], count: int, offset: int) -> list[float]:
    """`count` evaluates one after the other (seq and step from `offset`): each one's ms."""
    took = []
    for k in range(count):
        m = dict(calm[k % len(calm)], seq=offset + k, step=offset + k)
        started = time.perf_counter()
        client.evaluate(m, timeout=60)
        took.append((time.perf_counter() - started) * 1000)
    return took


def flood_lockstep(envs: int = 64, seconds: float = 20.0, n: int = 200) -> dict:
    """A well-behaved lock-step client's latency (p50, p90 of `n` evaluates, on an
    environment of its own) alone, then while another process streams states on `envs`
    environments as fast as Zenoh takes them: the ratio is what the flood costs it."""
    port = free_port()
    proc = start_daemon(port)
    try:
        client = SupervisorClient(connect=[f"tcp/127.0.0.1:{port}"])
        client.wait_for_supervisor(timeout=60)
        calm = hri_episode("cooperative-right", env=1000)
        lockstep(client, calm, 20, 0)  # (warm)
        alone = lockstep(client, calm, n, 20)
        flooder = subprocess.Popen([sys.executable, "-c", _FLOODER, str(port), str(envs),
                                    "3600"])  # fmt: skip
        (before,) = client.status(timeout=10)
        wait(lambda: client.status(timeout=10)[0]["samples_in"] > before["samples_in"] + 5000,
             120)  # (the flood is on)  # fmt: skip
        (flowing,) = client.status(timeout=10)
        during, offset, end = [], 20 + n, time.monotonic() + seconds
        while time.monotonic() < end and len(during) < n:
            during += lockstep(client, calm, 1, offset)
            offset += 1
        (status,) = client.status(timeout=10)
        flooder.kill()
        flooder.wait()
        client.close()
    finally:
        stop(proc)
    p50, p50_flood = float(np.median(alone)), float(np.median(during))
    return {"flood envs": envs, "lock-step p50 ms alone": round(p50, 2),
            "p90 alone": round(float(np.percentile(alone, 90)), 2),
            "answers in the flood": len(during), "p50 ms in the flood": round(p50_flood, 2),
            "p90 in the flood": round(float(np.percentile(during, 90)), 2),
            "p50 ratio": round(p50_flood / p50, 1),
            "flood states in meanwhile": status["samples_in"] - flowing["samples_in"],
            "overloaded": status["rejected"].get("overloaded", 0)}  # fmt: skip


_STUCK = r"""
import sys, time, zenoh
from cep_supervisor.service.transport import ZenohOptions, make_config
port, nap = int(sys.argv[1]), float(sys.argv[2])
z = zenoh.open(make_config(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"]), default_listen=False))
z.declare_subscriber("cep/*/feedback", lambda sample: time.sleep(nap))
time.sleep(3600)
"""


def slow_subscriber(
    congestion: str, envs: int = 64, seconds: float = 10.0, nap: float = 0.05
) -> dict:
    """A lock-step client's latency while another process streams on `envs` environments and
    a third subscribes to every environment's feedback but takes `nap` seconds over each
    sample (it never keeps up), with the daemon's `--congestion` `congestion`."""
    port = free_port()
    proc = start_daemon(port, *(() if COMPAT else ("--congestion", congestion)))
    try:
        client = SupervisorClient(connect=[f"tcp/127.0.0.1:{port}"])
        client.wait_for_supervisor(timeout=60)
        calm = hri_episode("cooperative-right", env=1000)
        lockstep(client, calm, 20, 0)  # (warm)
        alone = lockstep(client, calm, 100, 20)
        stuck = subprocess.Popen([sys.executable, "-c", _STUCK, str(port), str(nap)])
        flooder = subprocess.Popen([sys.executable, "-c", _FLOODER, str(port), str(envs),
                                    "3600"])  # fmt: skip
        (before,) = client.status(timeout=10)
        wait(lambda: client.status(timeout=10)[0]["samples_in"] > before["samples_in"] + 5000,
             120)  # (the stream is on)  # fmt: skip
        (flowing,), started = client.status(timeout=30), time.monotonic()
        during, offset, timeouts = [], 120, 0
        while time.monotonic() < started + seconds:
            try:
                during += lockstep(client, calm, 1, offset)
            except TimeoutError:  # (SupervisorTimeout: 60 s went by)
                timeouts += 1
            offset += 1
        (status,), took = client.status(timeout=30), time.monotonic() - started
        for p in (flooder, stuck):
            p.kill()
            p.wait()
        client.close()
    finally:
        stop(proc)
    answered = status["feedback_out"] - flowing["feedback_out"]
    return {"congestion": congestion, "lock-step p50 ms alone": round(float(np.median(alone)), 2),
            "answers beside the slow one": len(during),
            "p50 ms": round(float(np.median(during)), 2) if during else None,
            "max ms": round(max(during), 1) if during else None, "timeouts": timeouts,
            "stream answered/s": round(answered / took)}  # fmt: skip


def decoded_burst(count: int = 64, fields: int = 15) -> dict:
    """`count` valid states, each with `fields` extra `|u1` arrays of 2**20 elements (15 MiB
    a state; 8 times as much decoded as float64), sent as fast as Zenoh takes them: the
    daemon's peak RSS, against what it holds by the limits (docs/protocol.md)."""
    port = free_port()
    proc = start_daemon(port)
    try:
        z = session(port)
        answers = counted(z, "cep/big/feedback")
        errors = counted(z, "cep/big/errors")
        time.sleep(0.5)
        start_rss, _ = rss(proc.pid)
        blob = {"dtype": "|u1", "shape": [1 << 20], "data": bytes(1 << 20)}
        episode = [binary(m) for m in hri_episode("cooperative-left", env="big")]
        started = time.monotonic()
        for k in range(count):
            m = episode[k % len(episode)]
            extra = {f"blob{i}": blob for i in range(fields)}
            msg = dict(m, seq=k, step=k, fields={**m["fields"], **extra})
            z.put("cep/big/state", P.pack(msg), congestion_control=BLOCK)
        wait(lambda: len(answers) + len(errors) >= count, 600)
        took = time.monotonic() - started
        _, hwm = rss(proc.pid)
        z.close()
    finally:
        stop(proc)
    return {"states": count, "MiB each": round(fields * (1 << 20) / 2**20),
            "answered": len(answers), "errors": len(errors), "RSS MiB at start": round(start_rss),
            "peak RSS MiB": round(hwm), "peak - start MiB": round(hwm - start_rss),
            "seconds": round(took, 1)}  # fmt: skip


STUDIES = {
    "decoded": decoded_burst,
    "flood-lockstep": flood_lockstep,
    "slow-subscriber": lambda: slow_subscriber("drop"),
    "slow-subscriber-block": lambda: slow_subscriber("block"),
    "crafted-mcap": crafted_mcap,
    "field-names": field_names,
    "malformed": malformed_flood,
    "sigterm": sigterm_full_queue,
    "kill-9": kill_9_recording,
    "kill-9-resume": kill_9_resume,
    "kill-9-standby": lambda: kill_9_resume(standby=True),
    "idle": idle_environments,
    "flood": large_flood,
}


def main() -> None:
    global COMPAT
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=list(STUDIES), help="run only these")
    parser.add_argument("--envs", type=int, default=1_000_000, help="environments that idle")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--compat", action="store_true", help="no options of this version")
    args = parser.parse_args()
    COMPAT = args.compat
    names = args.only or list(STUDIES)
    if COMPAT:
        names = [n for n in names if n not in ("kill-9", "kill-9-resume", "kill-9-standby",
                                               "idle")]  # fmt: skip
    results = {}
    for name in names:
        started = time.monotonic()
        results[name] = STUDIES[name](n_envs=args.envs) if name == "idle" else STUDIES[name]()
        results[name]["bench seconds"] = round(time.monotonic() - started)
        print(f"{name}: {results[name]}", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps(results, indent=2))
        return
    console = Console(width=max(Console().width, 120))
    for name, row in results.items():
        table = Table(title=name)
        for col in row:
            table.add_column(col, justify="right")
        table.add_row(*(str(v) for v in row.values()))
        console.print(table)


if __name__ == "__main__":
    main()
