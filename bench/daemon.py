"""The daemon end to end over Zenoh on loopback, beside a bare Zenoh echo in the same run, with
each of the engine's executors (`--backends numpy compiled`).

- lock-step `evaluate` latency for one environment, p50/p99, against a bare queryable that
  echoes its payload (target, compiled: p50 at most 1.5x the echo's), with the fields as lists
  and in the binary array form the simulation's agent sends;
- the daemon's own work per streamed sample in process (no Zenoh), for states in the plain form
  (evaluated as batch columns) beside the same states with their fields as lists (the full
  check of each);
- sustained streaming: 64 environments at 1 kHz each, counting lost and reordered feedback,
  beside a bare Zenoh relay that answers each state with its own payload (target, compiled: at
  least 0.5x the relay's decoded rate, none lost or reordered); with `--daemons K`
  also through K daemons behind a Zenoh router, each serving a K-th of the environments by
  key expression (how the daemon scales past one core: worth it where K + 2 cores are free);
- batched throughput at N = 4096 (binary arrays), env-samples per second end to end, beside a
  bare Zenoh relay of the same messages, with and without `"detail": false`, and lean from a
  daemon that publishes no events (`serve --events none`) and from one that keeps freed
  memory (`serve --keep-freed-memory`) (target, compiled, `"detail": false`: 1,000,000).

    python bench/daemon.py [--seconds 60] [--quick] [--daemons K] [--backends ...] [--json]
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from functools import cache

import msgpack
import numpy as np
import zenoh
from rich.console import Console
from rich.table import Table

from cep_supervisor.adapters.sim.scripted import SCENARIOS, hri_episode
from cep_supervisor.service import protocol as P
from cep_supervisor.service.client import SupervisorClient
from cep_supervisor.service.transport import ZenohOptions

ECHO = """
import sys, time, zenoh, json, msgpack
c = zenoh.Config()
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
s = zenoh.open(c)
def echo(q):
    q.reply(q.key_expr, q.payload.to_bytes() if q.payload is not None else b"")
    q.drop()
qa = s.declare_queryable("echo/*/evaluate", echo)
ack = s.declare_publisher("echo/batch/feedback")
n = int(sys.argv[2])
def relay(sample):  # the transport floor of a batch: take it in, answer with its env list
    sample.payload.to_bytes()
    ack.put(msgpack.packb({"env": list(range(n))}))
sub = s.declare_subscriber("echo/batch/state", relay)
def answer(sample):  # the transport floor of streaming: each state back on its feedback key
    key = str(sample.key_expr)
    s.put(key[: -len("state")] + "feedback", sample.payload.to_bytes(),
          congestion_control=zenoh.CongestionControl.BLOCK)
stream = s.declare_subscriber("echo/stream/*/state", answer)
print("ready", flush=True)
sys.stdin.read()
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


ROUTER = """
import sys, json, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
s = zenoh.open(c)
print("ready", flush=True)
sys.stdin.read()
"""


def start_daemon(port: int, *options: str, sid: str = "bench") -> subprocess.Popen:
    """A daemon listening on `port` (port None: `options` say how it connects)."""
    listen = [] if port is None else ["--listen", f"tcp/127.0.0.1:{port}"]
    return subprocess.Popen(
        [sys.executable, "-m", "cep_supervisor.cli", "serve", "--model", "hri_disassembly",
         *listen, "--id", sid, "--log-level", "warning", *options]
    )  # fmt: skip


def start_python(script: str, *argv: str) -> subprocess.Popen:
    """A helper process (the echo, the router) that says "ready" and runs until stdin closes."""
    proc = subprocess.Popen([sys.executable, "-c", script, *argv], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    proc.stdout.readline()
    return proc


def end_python(proc: subprocess.Popen) -> None:
    proc.terminate()
    proc.wait(timeout=10)


def behind_a_router(daemons: int, seconds: float) -> dict:
    """Streaming through `daemons` daemons, Zenoh clients of one router, daemon k serving the
    environments `k<k>-<e>` (`--envs 'k<k>-$*'`), the sender a client of the router too."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = start_python(ROUTER, endpoint)
    procs, client = [], None
    try:
        for k in range(daemons):
            procs.append(start_daemon(None, "--mode", "client", "--connect", endpoint,
                                      "--envs", f"k{k}-$*", sid=f"bench-{k}"))  # fmt: skip
        client = SupervisorClient(options=ZenohOptions(mode="client", connect=[endpoint]))
        deadline = time.monotonic() + 60
        while len(client.supervisors()) < daemons:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{len(client.supervisors())} of {daemons} daemons came up")
            time.sleep(0.2)
        names = [f"k{e % daemons}-{e}" for e in range(64)]
        return streaming(client.z, "cep", names, 1000.0, seconds)
    finally:
        if client is not None:
            client.close()
        for proc in procs:
            stop(proc)
        end_python(router)


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()


def states(env, episodes: int = 50):
    """An endless-enough stream of scripted states for one environment, seq increasing."""
    seq = 0
    names = list(SCENARIOS)
    for ep in range(episodes):
        for m in hri_episode(names[ep % len(names)], env=env, episode=ep, seq0=seq):
            seq += 1
            yield m


@cache
def _encoded_episodes() -> tuple[list[dict], ...]:
    """One scripted episode of each scenario (two waits each), fields in the binary form, as
    an agent process (the simulation's Zenoh supervisor) sends them."""

    def encoded(m: dict) -> dict:
        fields = {
            k: P.encode_array(np.asarray(v, dtype=np.float64)) for k, v in m["fields"].items()
        }
        return dict(m, fields=fields)

    return tuple(
        [encoded(m) for m in hri_episode(name, wait=wait)]
        for name in SCENARIOS
        for wait in (10, 23)
    )


class Restamped:
    """An endless stream of one environment's states, packed: the scripted episodes in turn,
    each message stamped with the environment, its episode and the next seq. Each state is
    packed once ahead of time with its episode and seq left out; a message is that map with
    the two appended (a msgpack map's keys may come in any order), so that the sender is not
    what limits the rate it offers."""

    def __init__(self, env: str, first: int):
        self.episodes = [[_without_counters(dict(m, env=env)) for m in ep]
                         for ep in _encoded_episodes()]  # fmt: skip
        self.which, self.pos, self.episode, self.seq = first % len(self.episodes), 0, 0, 0

    def next_payload(self) -> bytes:
        episode = self.episodes[self.which]
        payload = episode[self.pos] + msgpack.packb(self.episode) + _SEQ + msgpack.packb(self.seq)
        self.seq += 1
        self.pos += 1
        if self.pos == len(episode):
            self.pos, self.episode = 0, self.episode + 1
            self.which = (self.which + 1) % len(self.episodes)
        return payload


_SEQ = msgpack.packb("seq")


def _without_counters(msg: dict) -> bytes:
    """msg packed without its episode and seq, as a map header that counts them and the
    other entries, followed by the key "episode": the value, "seq" and its value follow."""
    rest = {k: v for k, v in msg.items() if k not in ("episode", "seq")}
    assert len(rest) + 2 < 16  # a fixmap: its header is one byte
    packed = P.pack(rest)
    return bytes([0x80 | (len(rest) + 2)]) + packed[1:] + msgpack.packb("episode")


def in_process(envs: int, ticks: int, backend: str) -> dict[str, float]:
    """The daemon's own work per streamed sample, without Zenoh: decoding, checking,
    evaluating `envs` environments' states per call, making their events (the kinds a daemon
    publishes by default, `serve --events changes`) and packing each feedback, for states in
    the plain form (decoded typed, binary fields joined into batch columns) and the same
    states with their fields as lists (the full check of each), the two alternating call by
    call. Median us per sample."""
    from cep_supervisor import Supervisor, load_model
    from cep_supervisor.service.intake import decode_states
    from cep_supervisor.service.session import Session

    streams = [Restamped(f"s{e}", e) for e in range(envs)]
    plain = [[s.next_payload() for s in streams] for _ in range(ticks)]
    lists = []
    for tick in plain:
        msgs = [P.unpack(payload) for payload in tick]
        for m in msgs:
            m["fields"] = {k: P.decode_native(v).tolist() for k, v in m["fields"].items()}
        lists.append([P.pack(m) for m in msgs])
    keys = [f"s{e}" for e in range(envs)]
    model = load_model("hri_disassembly")
    sessions = {name: Session(Supervisor(model, backend=backend), skip_events=("update",))
                for name in ("p", "l")}  # fmt: skip
    times: dict[str, list[float]] = {"p": [], "l": []}
    for k in range(ticks):
        for name, payloads in (("p", plain[k]), ("l", lists[k])):
            t0 = time.perf_counter()
            columns = decode_states(list(zip(keys, payloads, strict=True)))
            for result in sessions[name].admit(columns).results:
                P.pack(result.feedback)
            times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(ts[ticks // 5 :])) / envs * 1e6 for name, ts in times.items()}


def percentiles(xs) -> tuple[float, float]:
    a = np.array(xs) * 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def session_to(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    return zenoh.open(conf)


def lock_step(client: SupervisorClient, echo_port: int, n: int) -> dict:
    """p50/p99 (ms) of the bare echo and of `evaluate` with the same states in two forms: the
    fields as lists (what a hand-written client sends, the full check's form) and in the
    binary array form (`protocol.state_message`, what the simulation's agent sends). The
    three are interleaved, so that all see the same machine."""
    z = session_to(echo_port)
    time.sleep(0.5)
    lists = [m for m, _ in zip(states("lock"), range(n), strict=False)]
    binary = [
        dict(
            m,
            fields={
                k: P.encode_array(np.asarray(v, dtype=np.float64)) for k, v in m["fields"].items()
            },
        )  # fmt: skip
        for m in (dict(m, env="lock-binary") for m in lists)
    ]
    echo, sup, sup_binary = [], [], []
    for m, b in zip(lists, binary, strict=True):
        payload = P.pack(m)
        t0 = time.perf_counter()
        for r in z.get("echo/0/evaluate", payload=payload, timeout=2.0):
            assert r.ok is not None
        t1 = time.perf_counter()
        client.evaluate(m, timeout=2.0)
        t2 = time.perf_counter()
        client.evaluate(b, timeout=2.0)
        t3 = time.perf_counter()
        echo.append(t1 - t0)
        sup.append(t2 - t1)
        sup_binary.append(t3 - t2)
    z.close()
    return {
        "echo": percentiles(echo[50:]),
        "evaluate": percentiles(sup[50:]),
        "evaluate_binary": percentiles(sup_binary[50:]),
    }


def streaming(
    z: zenoh.Session, prefix: str, names: list[str], rate_hz: float, seconds: float,
    decode: bool = True,
) -> dict:  # fmt: skip
    """Offer the environments' states at `rate_hz` each on `<prefix>/<name>/state` (blocking
    when the receiver holds back), and check the answers on `<prefix>/<name>/feedback` (decode:
    each one's env and seq, as an agent would read them; else only count them, by key)."""
    seen: dict[str, list[int]] = {name: [] for name in names}
    counted = {f"{prefix}/{name}/feedback": [0] for name in names}
    last = [0.0]  # when the latest feedback arrived

    def on_feedback(sample):  # as lean as it can be: the sender's own process runs it
        msg = msgpack.unpackb(sample.payload.to_bytes())
        seen[msg["env"]].append(msg["seq"])
        last[0] = time.perf_counter()

    def count(sample):
        sample.payload.to_bytes()
        counted[str(sample.key_expr)][0] += 1
        last[0] = time.perf_counter()

    # one subscriber for all: 64 of them cost the receiving process about a third of its rate
    sub = z.declare_subscriber(f"{prefix}/*/feedback", on_feedback if decode else count)
    time.sleep(0.5)
    streams = [Restamped(name, e) for e, name in enumerate(names)]
    keys = [f"{prefix}/{name}/state" for name in names]
    sent = 0
    start = time.perf_counter()
    tick = 0
    while time.perf_counter() - start < seconds:
        target = start + tick / rate_hz
        now = time.perf_counter()
        if target > now:
            time.sleep(target - now)
        for key, s in zip(keys, streams, strict=True):
            z.put(key, s.next_payload(), congestion_control=zenoh.CongestionControl.BLOCK)
            sent += 1
        tick += 1
    elapsed = time.perf_counter() - start
    deadline = time.monotonic() + 30

    def received() -> int:
        return sum(map(len, seen.values())) + sum(c[0] for c in counted.values())

    while received() < sent and time.monotonic() < deadline:
        time.sleep(0.1)
    sub.undeclare()
    got = received()
    reordered = sum(int(np.any(np.diff(v) <= 0)) for v in seen.values()) if decode else None
    return {
        "sent": sent,
        "received": got,
        "lost": sent - got,
        "reordered_envs": reordered,
        "offered_hz": sent / elapsed,
        "answered_hz": got / (last[0] - start) if got else 0.0,
        "seconds": elapsed,
    }


def batch_payloads(n: int, batches: int, detail: bool, first_env: int = 0) -> list[bytes]:
    """`batches` packed batch states of environments first_env.. first_env + n - 1 (scripted
    episodes, binary arrays)."""
    eps = [hri_episode(list(SCENARIOS)[i % len(SCENARIOS)], wait=10 + i % 17) for i in range(32)]
    arrays = {
        k: [np.array([m["fields"][k] for m in e], dtype="<f8") for e in eps]
        for k in eps[0][0]["fields"]
    }
    which = np.arange(n) % len(eps)
    lengths = np.array([len(eps[i]) for i in which])
    msgs = []
    for k in range(batches):
        step = k % lengths
        fields = {}
        for name, per_ep in arrays.items():
            col = np.stack([per_ep[which[i]][step[i]] for i in range(n)])
            fields[name] = {"dtype": "<f8", "shape": list(col.shape), "data": col.tobytes()}
        msg = {"v": 1, "env": list(range(first_env, first_env + n)),
               "episode": P.encode_array(k // lengths), "step": P.encode_array(step),
               "seq": P.encode_array(np.full(n, k)), "fields": fields}  # fmt: skip
        if not detail:
            msg["detail"] = False
        msgs.append(P.pack(msg))
    return msgs


def batched(z: zenoh.Session, state_key: str, feedback_key: str, payloads: list[bytes]) -> dict:
    """Env-samples per second with at most 4 batches in flight; the client decodes each
    answer, as an agent would, one that froze its heap after start-up as `serve` does
    (`gc.freeze()`, docs/performance.md): a detailed answer is some 16,000 lists and maps,
    whose decoding sets off the collector's full passes, which would otherwise walk all
    that this process holds from the rows before (the engine of the in-process row)."""
    gc.collect()
    gc.freeze()
    done = []
    cv = threading.Condition()

    def on_feedback(sample):
        msg = P.unpack(sample.payload.to_bytes())
        with cv:
            done.append(len(msg["env"]))
            cv.notify()

    sub = z.declare_subscriber(feedback_key, on_feedback)
    time.sleep(0.5)
    start = time.perf_counter()
    for k, payload in enumerate(payloads):
        with cv:
            cv.wait_for(lambda k=k: len(done) >= k - 4, timeout=30)
        z.put(state_key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
    with cv:
        cv.wait_for(lambda: len(done) >= len(payloads), timeout=60)
    elapsed = time.perf_counter() - start
    sub.undeclare()
    return {"env_samples_per_s": sum(done) / elapsed, "batches": len(done)}


def lean_from(backend: str, count: int, *options: str) -> dict:
    """Lean batches (`"detail": false`, N = 4096) from a daemon of its own started with
    `options`."""
    port = free_port()
    daemon = start_daemon(port, *options, "--backend", backend)
    try:
        client = SupervisorClient(connect=[f"tcp/127.0.0.1:{port}"])
        client.wait_for_supervisor(timeout=120)
        out = batched(client.z, "cep/batch/lean/state", "cep/batch/lean/feedback",
                      batch_payloads(4096, count, detail=False))  # fmt: skip
        client.close()
    finally:
        stop(daemon)
    return out


def with_daemon(backend: str, args, echo_port: int, seconds: float) -> dict:
    """Every daemon row, with the daemon's engine on `backend`."""
    port = free_port()
    daemon = start_daemon(port, "--backend", backend)
    out: dict = {}
    try:
        client = SupervisorClient(connect=[f"tcp/127.0.0.1:{port}"])
        client.wait_for_supervisor(timeout=120)  # (a first start may compile the model)
        out["lock_step"] = lock_step(client, echo_port, 500 if args.quick else 3000)
        out["in_process"] = in_process(64, 100 if args.quick else 400, backend)
        names = [f"s{e}" for e in range(64)]
        out["streaming"] = streaming(client.z, "cep", names, 1000.0, seconds)
        if args.daemons > 1:
            out["router"] = behind_a_router(args.daemons, seconds)
        n, count = 4096, 20 if args.quick else 60
        for k, (detail, group) in enumerate(((True, "full"), (False, "lean"))):
            out[f"batched_{group}"] = batched(
                client.z, f"cep/batch/{group}/state", f"cep/batch/{group}/feedback",
                batch_payloads(n, count, detail, first_env=k * n),
            )  # fmt: skip
        client.close()
    finally:
        stop(daemon)
    out["batched_quiet"] = lean_from(backend, count, "--events", "none")
    out["batched_kept"] = lean_from(backend, count, "--keep-freed-memory")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="streaming duration")
    parser.add_argument("--quick", action="store_true", help="5 s of streaming, fewer queries")
    parser.add_argument("--daemons", type=int, default=1,
                        help="also stream through this many daemons behind a router")  # fmt: skip
    parser.add_argument("--backends", nargs="+", default=["compiled", "numpy"],
                        choices=["compiled", "numpy"], help="the daemons' executors")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the rows as one JSON object")
    args = parser.parse_args()
    seconds = 5.0 if args.quick else args.seconds
    echo_port = free_port()
    echo = start_python(ECHO, f"tcp/127.0.0.1:{echo_port}", "4096")
    results: dict = {"bare": {}, "daemon": {}}
    try:
        z = session_to(echo_port)
        names = [f"s{e}" for e in range(64)]
        results["bare"]["streaming_counted"] = streaming(
            z, "echo/stream", names, 1000.0, seconds, decode=False
        )
        results["bare"]["streaming"] = streaming(z, "echo/stream", names, 1000.0, seconds)
        results["bare"]["batched"] = batched(
            z, "echo/batch/state", "echo/batch/feedback",
            batch_payloads(4096, 20 if args.quick else 60, detail=True),
        )  # fmt: skip
        z.close()
        for backend in args.backends:
            results["daemon"][backend] = with_daemon(backend, args, echo_port, seconds)
    finally:
        end_python(echo)
    if args.json:
        print(json.dumps(results, indent=1))
        return
    print_tables(results, seconds)


BATCH_ROWS = (
    ("batched_full", "cep-supervisor"),
    ("batched_lean", 'cep-supervisor, "detail": false'),
    ("batched_quiet", 'cep-supervisor --events none, "detail": false'),
    ("batched_kept", 'cep-supervisor --keep-freed-memory, "detail": false'),
)


def print_tables(results: dict, seconds: float) -> None:
    console = Console(width=max(Console().width, 120))  # the tables, untruncated in a log
    bare, daemons = results["bare"], results["daemon"]
    table = Table(title="lock-step evaluate, one environment (ms)")
    for col in ("", "p50", "p99", "p50 / echo's", "p99 / echo's"):
        table.add_column(col, justify="right")
    echo = next(iter(daemons.values()))["lock_step"]["echo"] if daemons else None
    if echo:
        table.add_row("bare Zenoh echo", f"{echo[0]:.3f}", f"{echo[1]:.3f}", "1.00x", "1.00x")
    for backend, r in daemons.items():
        ec = r["lock_step"]["echo"]
        for form, label in (("evaluate", "fields as lists"), ("evaluate_binary", "binary fields")):
            ev = r["lock_step"][form]
            table.add_row(f"cep-supervisor ({backend}), {label}", f"{ev[0]:.3f}", f"{ev[1]:.3f}",
                          f"{ev[0] / ec[0]:.2f}x", f"{ev[1] / ec[1]:.2f}x")  # fmt: skip
    console.print(table)
    table = Table(title="the daemon's work per streamed sample, in process, 64 environments")
    for col in ("", "us per sample"):
        table.add_column(col, justify="right")
    for backend, r in daemons.items():
        work = r["in_process"]
        table.add_row(f"full check, fields as lists ({backend})", f"{work['l']:.1f}")
        table.add_row(f"plain, binary fields ({backend})", f"{work['p']:.1f}")
    console.print(table)
    table = Table(title=f"streaming: 64 environments at 1 kHz each for {seconds:.0f} s")
    columns = ("", "sent", "received", "lost", "envs reordered", "offered samples/s",
               "answered samples/s", "/ relay's decoded")  # fmt: skip
    for col in columns:
        table.add_column(col, justify="right")
    relay = bare["streaming"]["answered_hz"]
    rows = [("bare Zenoh relay, answers counted", bare["streaming_counted"]),
            ("bare Zenoh relay", bare["streaming"])]  # fmt: skip
    for backend, r in daemons.items():
        rows.append((f"cep-supervisor ({backend})", r["streaming"]))
        if "router" in r:
            rows.append((f"cep-supervisor ({backend}), daemons behind a router", r["router"]))
    for name, st in rows:
        table.add_row(
            name,
            f"{st['sent']:,}",
            f"{st['received']:,}",
            f"{st['lost']:,}",
            "-" if st["reordered_envs"] is None else str(st["reordered_envs"]),
            f"{st['offered_hz']:,.0f}",
            f"{st['answered_hz']:,.0f}",
            f"{st['answered_hz'] / relay:.2f}x",
        )
    console.print(table)
    table = Table(title="batched: N = 4096 environments per message")
    for col in ("", "env-samples/s end to end", "batches"):
        table.add_column(col, justify="right")
    b = bare["batched"]
    table.add_row("bare Zenoh relay", f"{b['env_samples_per_s']:,.0f}", str(b["batches"]))
    for backend, r in daemons.items():
        for key, name in BATCH_ROWS:
            b = r[key]
            table.add_row(
                f"{name} ({backend})", f"{b['env_samples_per_s']:,.0f}", str(b["batches"])
            )
    console.print(table)


if __name__ == "__main__":
    main()
