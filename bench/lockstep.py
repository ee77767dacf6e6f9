"""Where a lock-step `evaluate` answer's time goes, beside a bare Zenoh echo in the same run.

`bench/daemon.py` measures the round trip; this script takes it apart:

- a bare queryable that does a fixed amount of numpy work on 1-element arrays in its callback
  (calibrated once at its start to the median of the daemon's answer to a state; the table
  shows what it took), against one that only echoes: what a long callback costs the round
  trip beyond its own work, and whether the same work takes longer inside the callback than
  in a loop;
- the daemon itself in this process, with timers around the parts of its answer (the whole
  callback, its answer to the state (`_states`: decoded, admitted, sent), the engine's tick,
  the reply and its `drop`), a lock-step client in another process;
- the same states through the intake and the session in one loop, back to back and after a
  pause of 0.5 ms before each (about what the daemon waits between queries), sleeping or
  busy.

    python bench/lockstep.py [--queries 2000] [--json]
"""

from __future__ import annotations

import argparse
import gc
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).parent))
from daemon import ECHO, end_python, free_port, session_to, start_python, states  # noqa: E402

import cep_supervisor  # noqa: E402
from cep_supervisor.service import protocol as P  # noqa: E402
from cep_supervisor.service.daemon import Daemon, DaemonOptions  # noqa: E402
from cep_supervisor.service.intake import decode_states  # noqa: E402
from cep_supervisor.service.session import Session  # noqa: E402
from cep_supervisor.service.transport import ZenohOptions  # noqa: E402

WORK = """
import json, sys, time, zenoh, numpy as np
port, work_us = sys.argv[1], float(sys.argv[2])
c = zenoh.Config()
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
s = zenoh.open(c)
x = np.ones(1)
def spin(k):
    for _ in range(k):
        np.less(x, 0.5); np.where(x > 0, x, 0.0)
t0 = time.perf_counter(); spin(2000); K = int(work_us * 1e-6 / ((time.perf_counter() - t0) / 2000))
took = []
def answer(q):
    t = time.perf_counter_ns(); spin(K); took.append(time.perf_counter_ns() - t)
    q.reply(q.key_expr, q.payload.to_bytes()); q.drop()
qa = s.declare_queryable("work/evaluate", answer)
print("ready", flush=True)
sys.stdin.readline()
loop = []
for _ in range(200):
    t = time.perf_counter_ns(); spin(K); loop.append(time.perf_counter_ns() - t)
print(json.dumps([float(np.median(took[100:])) / 1e3, float(np.median(loop)) / 1e3]), flush=True)
sys.stdin.read()
"""

CLIENT = """
import json, sys, time
sys.path.insert(0, sys.argv[3])
from daemon import states
from cep_supervisor.service.client import SupervisorClient
c = SupervisorClient(connect=[f"tcp/127.0.0.1:{sys.argv[1]}"])
c.wait_for_supervisor(timeout=30)
stream = states("lock")
msgs = [next(stream) for _ in range(int(sys.argv[2]))]
took = []
for m in msgs:
    t = time.perf_counter_ns(); c.evaluate(m, timeout=2.0); took.append(time.perf_counter_ns() - t)
print(json.dumps(took))
"""


def round_trips(targets: list[tuple[zenoh.Session, str]], n: int) -> list[float]:
    """The median round trip (us) of each (session, key), their queries alternating so that
    all see the same machine."""
    payload = b"x" * 600
    took: list[list[int]] = [[] for _ in targets]
    for _ in range(n):
        for (z, key), into in zip(targets, took, strict=True):
            t = time.perf_counter_ns()
            replies = [r.ok for r in z.get(key, payload=payload, timeout=2.0)]
            into.append(time.perf_counter_ns() - t)
            assert replies and replies[0] is not None, f"no answer from {key}"
    return [float(np.median(v[100:])) / 1e3 for v in took]


def synthetic(n: int, work_us: float) -> dict:
    """Round trips of the bare echo and of the queryable with `work_us` of numpy work, and
    that work's median inside the callback and in a loop (us)."""
    echo_port, work_port = free_port(), free_port()
    echo = start_python(ECHO, f"tcp/127.0.0.1:{echo_port}", "1")
    try:
        work = start_python(WORK, str(work_port), str(work_us))
    except BaseException:
        end_python(echo)
        raise
    try:
        to_echo, to_work = session_to(echo_port), session_to(work_port)
        time.sleep(0.5)
        rt_echo, rt_work = round_trips(
            [(to_echo, "echo/0/evaluate"), (to_work, "work/evaluate")], n
        )
        to_echo.close()
        to_work.close()
        work.stdin.write("\n")
        work.stdin.flush()
        in_callback, in_loop = json.loads(work.stdout.readline())
    finally:
        end_python(work)
        end_python(echo)
    return {"echo": rt_echo, "work": rt_work, "in_callback": in_callback, "in_loop": in_loop}


def timed(obj, name: str, into: list) -> None:
    """Wrap obj.name (an instance attribute from now on) with a timer."""
    inner = getattr(obj, name)

    def wrapper(*args, **kwargs):
        t = time.perf_counter_ns()
        try:
            return inner(*args, **kwargs)
        finally:
            into.append(time.perf_counter_ns() - t)

    setattr(obj, name, wrapper)


def daemon_parts(n: int) -> dict[str, float]:
    """Medians (us) of the parts of the daemon's answer to `n` lock-step queries."""
    model = cep_supervisor.load_model("hri_disassembly")
    port = free_port()
    d = Daemon(model, ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]),
               DaemonOptions(supervisor_id="lockstep"))  # fmt: skip
    parts: dict[str, list] = {k: [] for k in ("callback", "answer", "engine tick", "reply")}
    timed(d, "_on_evaluate", parts["callback"])  # before start(), which declares it
    timed(d, "_states", parts["answer"])  # decoding, admitting and sending the answer
    timed(d.session.sup, "step", parts["engine tick"])
    timed(d, "_reply", parts["reply"])
    d.start()
    gc.collect()
    gc.freeze()  # as `serve` does
    try:
        out = subprocess.run(
            [sys.executable, "-c", CLIENT, str(port), str(n), str(Path(__file__).parent)],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
    finally:
        d.stop()
    client = np.array(json.loads(out.stdout)[100:]) / 1e3
    medians = {k: float(np.median(np.array(v[100:]) / 1e3)) for k, v in parts.items()}
    medians["client round trip"] = float(np.median(client))
    return medians


def in_a_loop(n: int, pause_s: float = 0.0, busy: bool = False) -> float:
    """The median time (us) of the session's answer to the lock-step states (decoded and
    admitted) in one loop, each
    after a pause of `pause_s` (sleeping, or a busy wait): the rhythm a lock-step daemon
    sees, without Zenoh or threads."""
    model = cep_supervisor.load_model("hri_disassembly")
    session = Session(cep_supervisor.Supervisor(model, n_envs=1), skip_events=("update",))
    stream = states("lock")
    payloads = [P.pack(next(stream)) for _ in range(n)]
    took = []
    for payload in payloads:
        if busy:
            end = time.perf_counter() + pause_s
            while time.perf_counter() < end:
                pass
        elif pause_s:
            time.sleep(pause_s)
        t = time.perf_counter_ns()
        for result in session.admit(decode_states([("lock", payload)])).results:
            P.pack(result.feedback)
        took.append(time.perf_counter_ns() - t)
    return float(np.median(np.array(took[100:]) / 1e3))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=2000,
                        help="per measurement; the first 100 are left out as warm-up")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the rows as one JSON object")
    args = parser.parse_args()
    if args.queries <= 100:
        parser.error("--queries must be more than 100 (the first 100 are warm-up)")
    console = Console(width=max(Console().width, 100))
    parts = daemon_parts(args.queries)
    loops = {  # interleaved, so that each kind of loop sees the machine's moods
        name: [] for name in ("back to back", "after a 0.5 ms sleep", "after a 0.5 ms busy wait")
    }
    for _ in range(2):
        loops["back to back"].append(in_a_loop(args.queries))
        loops["after a 0.5 ms sleep"].append(in_a_loop(args.queries, 0.0005))
        loops["after a 0.5 ms busy wait"].append(in_a_loop(args.queries, 0.0005, busy=True))
    syn = synthetic(args.queries, work_us=parts["answer"])
    if args.json:
        print(json.dumps({"bare queryable": syn, "daemon parts": parts, "loops": loops}))
        return
    table = Table(
        title="a bare queryable with fixed numpy work in its callback, calibrated to "
        f"{parts['answer']:.0f} us (medians, us)"
    )
    for col in ("", "round trip", "beyond the echo", "the work in the callback", "in a loop"):
        table.add_column(col, justify="right")
    table.add_row("bare echo", f"{syn['echo']:.0f}", "", "", "")
    table.add_row(
        "echo after the work",
        f"{syn['work']:.0f}",
        f"{syn['work'] - syn['echo']:.0f}",
        f"{syn['in_callback']:.0f}",
        f"{syn['in_loop']:.0f}",
    )
    console.print(table)
    table = Table(title=f"the daemon's lock-step answer, {args.queries} queries (medians, us)")
    for col in ("part", "inside the Zenoh callback"):
        table.add_column(col, justify="right")
    for name in ("client round trip", "callback", "answer", "engine tick", "reply"):
        table.add_row(name, f"{parts[name]:.0f}")
    console.print(table)
    table = Table(title="the answer to the same states in one loop, no Zenoh (medians, us)")
    for col in ("", "loop 1", "loop 2"):
        table.add_column(col, justify="right")
    base = loops["back to back"]
    for name, values in loops.items():  # each beside the back-to-back loop of its pair
        table.add_row(
            name, *(f"{v:.0f} ({v / v0:.2f}x)" for v, v0 in zip(values, base, strict=True))
        )
    console.print(table)


if __name__ == "__main__":
    main()
