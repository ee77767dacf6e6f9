"""Fair service (docs/architecture.md, "Fair service"): a source that floods the daemon
does not make another wait behind its backlog, past its share it is answered `overloaded`,
and a burst decodes only what fits its budget. What is checked is order and accounting,
never time."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

import pytest
import zenoh
from zenoh_helpers import client, daemon

from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.service import protocol as P


class Item:  # (what take_burst reads of a daemon's input)
    def __init__(self, source: str, k: int, size: int = 100):
        self.key, self.payload, self.received = f"cep/{source}/state", b"x" * size, k


def test_streams_are_answered_in_smaller_chunks_while_queries_go_ahead(monkeypatch):
    """A burst of 64 environments' states is one chunk (one tick) while no lock-step query
    went ahead lately, and chunks of QUERY_CHUNK, the waiting queries looked at between
    them, while some did: what a query waits for in a flood is a chunk of 16."""
    from cep_supervisor import load_model
    from cep_supervisor.service import daemon as service

    d = service.Daemon(load_model("hri_disassembly"))  # (not started: no Zenoh needed)
    chunks, looked = [], []
    monkeypatch.setattr(d, "_states", lambda run: chunks.append(len(run)) if run else None)
    monkeypatch.setattr(d, "_serve_ahead", lambda: looked.append(sum(chunks)))
    burst = [service._Item("state", f"cep/{e}/state", b"") for e in range(64)]
    for item in burst:
        item.recorded = True  # (no recording here)
    d._process(burst)
    assert chunks == [64] and looked == [64]
    chunks.clear(), looked.clear()
    d._ahead_at = time.monotonic()  # a query just went ahead
    d._process(burst)
    assert chunks == [service.QUERY_CHUNK] * (64 // service.QUERY_CHUNK)
    assert looked == list(range(service.QUERY_CHUNK, 65, service.QUERY_CHUNK))


def test_a_burst_takes_each_source_in_turn_and_only_what_it_may_decode():
    from cep_supervisor.service.daemon import DECODE_FACTOR, FAIR_SHARE, take_burst

    pending = {"cep/flood": deque(Item("flood", k) for k in range(10_000))}
    pending["cep/calm"] = deque([Item("calm", 10_000)])
    burst = take_burst(pending, budget=1 << 30)
    assert len(burst) == FAIR_SHARE + 1 and burst[-1].key == "cep/calm/state"  # at once
    assert list(pending) == ["cep/flood"] and len(pending["cep/flood"]) == 10_000 - len(burst) + 1
    # never more than fits the decoding budget
    big = {"cep/big": deque(Item("big", k, size=1 << 20) for k in range(64))}
    burst = take_burst(big, budget=16 << 20)
    assert len(burst) == (16 << 20) // (DECODE_FACTOR << 20) == 2
    assert [i.received for i in burst] == [0, 1] and len(big["cep/big"]) == 62
    one = {"cep/huge": deque([Item("huge", 0, size=64 << 20)])}
    assert len(take_burst(one, budget=16 << 20)) == 1  # (one always: it was admitted)


def flood(port: int, envs: list[int], n: int, stop: threading.Event, mode=None) -> int:
    """Stream n states round-robin over `envs` as fast as Zenoh takes them (BLOCK)."""
    z = zenoh.open(client_config(port, mode))
    msgs = {e: hri_episode("cooperative-left", env=e) for e in envs}
    sent = 0
    try:
        for k in range(n):
            if stop.is_set():
                break
            env = envs[k % len(envs)]
            m = dict(msgs[env][(k // len(envs)) % len(msgs[env])], seq=k // len(envs))
            z.put(f"cep/{env}/state", P.pack(m), congestion_control=zenoh.CongestionControl.BLOCK)
            sent += 1
    finally:
        z.close()
    return sent


def client_config(port: int, mode=None):
    """A session that connects to `port`; one whose put waits for room (BLOCK) waits for as
    long as the daemon's own (HOLD_ON), not Zenoh's 5 s: past those, Zenoh closes the link
    and what it held is lost (a loaded machine can stall a flood's sender that long)."""
    from cep_supervisor.service.transport import ZenohOptions, make_config

    opts = ZenohOptions(mode=mode, connect=[f"tcp/127.0.0.1:{port}"], overrides=[HOLD_ON])
    return make_config(opts, default_listen=False)


def test_a_lock_step_client_is_not_held_behind_another_s_backlog():
    """While another client's backlog fills the queue, a lock-step query of another
    environment is answered before that backlog is: the flood's answers between the query
    and its reply are far fewer than the backlog it found. Beside another stream the flood
    past its share is answered overloaded, and every state gets exactly one answer."""
    with daemon("--max-queue", "4096") as (proc, port), client(port) as c:
        answers: dict[str, int] = {"feedback": 0, "errors": 0, "overloaded": 0}
        lock = threading.Lock()

        def count(kind):
            def on(sample):
                with lock:
                    answers[kind] += 1
                    if kind == "errors" and P.unpack(sample.payload.to_bytes())["code"] == (
                        P.OVERLOADED
                    ):
                        answers["overloaded"] += 1

            return on

        c.z.declare_subscriber("cep/*/feedback", count("feedback"))
        c.z.declare_subscriber("cep/*/errors", count("errors"))
        time.sleep(0.3)
        stop, total = threading.Event(), 60_000
        sent = []
        thread = threading.Thread(target=lambda: sent.append(flood(port, [1], total, stop)))
        thread.start()
        try:
            deadline = time.monotonic() + 60
            while c.status()[0]["queue"] < 3000:  # the backlog is there
                assert time.monotonic() < deadline, "the flood never filled the queue"
                time.sleep(0.01)
            backlog = c.status()[0]["queue"]
            with lock:
                before = answers["feedback"]
            calm = hri_episode("cooperative-right", env=7)
            for m in calm[:5]:
                assert c.evaluate(m, timeout=30)["seq"] == m["seq"]
                with lock:
                    during = answers["feedback"] - before  # the flood's, evaluated meanwhile
                assert during < backlog / 2, (during, backlog)
                before += during
            for m in hri_episode("cooperative-right", env=8)[:100]:  # a stream beside it
                c.publish(m)
        finally:
            stop.set()
            thread.join()
        deadline = time.monotonic() + 120
        while True:  # (what the flood's session got out before it closed: samples_in)
            (status,) = c.status()
            with lock:
                # (the calm ones: replies; seq_gap warnings, after what was shed: no answers)
                done = answers["feedback"] + answers["overloaded"]
            if done == status["samples_in"] - 5 and not status["queue"]:
                break
            assert time.monotonic() < deadline, (
                done,
                status["samples_in"],
                status["queue"],
                status["feedback_out"],
                status["rejected"],
            )
            time.sleep(0.2)
    assert 0 < done <= sent[0] + 100  # one answer each (the flood's, the stream's)
    assert answers["errors"] - answers["overloaded"] == status["seq_gaps"]
    assert answers["overloaded"] > 0
    assert status["rejected"].get(P.OVERLOADED) == answers["overloaded"]


def test_a_lock_step_query_goes_ahead_of_a_fleet_s_backlog():
    """A fleet of 64 environments fills every burst with its backlog (FAIR_SHARE of each):
    a lock-step query of another environment, with nothing of its own queued, is answered
    between two chunks of the burst under way, not after the next burst. Fewer of the
    fleet's answers come between the query and its reply than half a burst (in line, it
    would wait for the rest of this burst and all of the next)."""
    from cep_supervisor.service.daemon import BURST

    with daemon("--max-queue", "8192") as (proc, port), client(port) as c:
        answered = [0]
        lock = threading.Lock()

        def on_feedback(sample):
            with lock:
                answered[0] += 1

        c.z.declare_subscriber("cep/*/feedback", on_feedback)
        time.sleep(0.3)
        stop = threading.Event()
        thread = threading.Thread(target=flood, args=(port, list(range(64)), 10**7, stop))
        thread.start()
        try:
            deadline = time.monotonic() + 60
            while c.status()[0]["queue"] < 6000:  # a backlog of more than a burst
                assert time.monotonic() < deadline, "the flood never filled the queue"
                time.sleep(0.01)
            for m in hri_episode("cooperative-right", env=1000)[:5]:
                with lock:
                    before = answered[0]
                assert c.evaluate(m, timeout=30)["seq"] == m["seq"]
                with lock:
                    during = answered[0] - before
                assert during < BURST // 2, (during, c.status()[0]["queue"])
        finally:
            stop.set()
            thread.join()


# a put that meets a full link waits this long (60 s) before Zenoh closes that link: far past
# every deadline below, so that a daemon whose answers wait for a link is seen to wait
HOLD_ON = "transport/link/tx/queue/congestion_control/block/wait_before_close:60000000"


def router(port: int) -> subprocess.Popen:
    """A Zenoh router in a process of its own (tests/zenoh_router.py): the daemon and the
    agents connect to it as clients. It stops when its input closes."""
    script = str(Path(__file__).with_name("zenoh_router.py"))
    cmd = [sys.executable, script, f"tcp/127.0.0.1:{port}", HOLD_ON]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def end(proc: subprocess.Popen) -> None:
    """Close a helper process's input and wait for it to go."""
    proc.stdin.close()
    proc.wait(timeout=20)


class Reader:
    """A feedback subscriber in a process of its own (tests/feedback_reader.py)."""

    def __init__(self, port: int, mode, key: str, stuck=False):
        script = str(Path(__file__).with_name("feedback_reader.py"))
        cmd = [sys.executable, script, str(port), mode or "peer", key, *(["--stuck"] * stuck)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "ready"

    def count(self, key=None) -> int:
        self.proc.stdin.write("count\n")
        self.proc.stdin.flush()
        got = json.loads(self.proc.stdout.readline())
        return sum(got.values()) if key is None else got.get(key, 0)

    def ask(self, env: int) -> None:
        self.proc.stdin.write(f"ask {env}\n")
        self.proc.stdin.flush()
        assert self.proc.stdout.readline().strip() == "asked"

    def go(self) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        end(self.proc)


@pytest.mark.parametrize("topology", ["peer", "router"])
def test_a_subscriber_that_takes_nothing_costs_only_itself(topology):
    """A subscriber to every environment's feedback whose callback never returns (its link
    fills and stays full) holds up no one else's answers: another agent's stream is answered
    in full to a reader that keeps up, a lock-step query is answered meanwhile (also after the
    stuck subscriber's own query, whose reply waits for its full link: a query's reply takes
    the query's congestion control), and the stuck subscriber, once it reads again, gets the
    answers that came after. The same with the daemon and the agents behind a router. Each
    reader, and the router, is a process of its own, as another program would be."""
    from zenoh_helpers import free_port

    from cep_supervisor.service.client import SupervisorClient
    from cep_supervisor.service.transport import ZenohOptions

    n, hub_port = 30_000, free_port()
    hub = router(hub_port) if topology == "router" else None
    mode = "client" if hub is not None else None
    behind = ("--mode", "client", "--connect", f"tcp/127.0.0.1:{hub_port}") if hub else ()
    readers = []
    try:
        with daemon("--cfg", HOLD_ON, *behind, port=hub_port) as (proc, port):
            c = SupervisorClient(options=ZenohOptions(mode=mode, connect=[f"tcp/127.0.0.1:{port}"]))
            c.wait_for_supervisor(timeout=20)
            keeps_up = Reader(port, mode, "cep/1/feedback")
            stuck = Reader(port, mode, "cep/*/feedback", stuck=True)
            readers += [keeps_up, stuck]
            time.sleep(0.5)
            sent = flood(port, [1], n, threading.Event(), mode)
            calm = hri_episode("cooperative-right", env=7)
            try:
                stuck.ask(8)
                assert c.evaluate(calm[0], timeout=30)["seq"] == calm[0]["seq"]
                deadline = time.monotonic() + 60
                while (got := keeps_up.count()) < sent:  # every answer reaches the reader
                    status = c.status()[0]
                    said = {k: status[k] for k in ("samples_in", "feedback_out", "rejected")}
                    assert time.monotonic() < deadline, (got, sent, said)
                    time.sleep(0.05)
            finally:
                stuck.go()
            # still connected: once it has read its backlog, it gets what comes after (what
            # came while its link was still full was dropped for it: so on, a state at a time)
            later = iter(calm[1:])
            while stuck.count("cep/7/feedback") == 0:
                m = next(later, None)
                assert m is not None, "the stuck subscriber got nothing more"
                c.publish(m)
                assert c.feedback(7, m["seq"], timeout=30)["seq"] == m["seq"]
                time.sleep(0.25)  # (84 states: 20 s at the most)
            c.close()
    finally:
        for r in readers:
            r.close()
        if hub is not None:
            end(hub)
