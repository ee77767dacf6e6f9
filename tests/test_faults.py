"""The supervisor under attack and faults: hostile input costs no other input its answer, a
stop loses nothing, memory is bounded, recordings survive a crash and run no code, and
clients take only the answers they asked for (docs/protocol.md; docs/deployment.md)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import HEADER, admit, admit_batch, clock_model, condition
from gate_observer import GATE
from mcap.reader import make_reader
from test_daemon import batch_message
from test_plain_states import binary
from zenoh_helpers import client, daemon, free_port, serve_command

from cep_supervisor import Supervisor, load_model
from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.cli import main as cli_main
from cep_supervisor.service import documents as D
from cep_supervisor.service import protocol as P
from cep_supervisor.service.client import (
    SupervisorClient,
    SupervisorError,
    SupervisorTimeout,
    SupervisorUnavailable,
)
from cep_supervisor.service.intake import decode_batch
from cep_supervisor.service.recording import (
    MAGIC,
    MODEL_METADATA,
    Damage,
    Recorder,
    read_messages,
)
from cep_supervisor.service.session import Session
from cep_supervisor.service.transport import ZenohOptions, make_config


def nested(depth: int, leaf=1.0):
    """A list nested `depth` deep around one number (msgpack takes about 1000)."""
    value = leaf
    for _ in range(depth):
        value = [value]
    return value


def deep_state(env, seq: int, depth: int = 1000) -> dict:
    state = hri_episode("cooperative-left", env=env)[0]
    return dict(state, seq=seq, fields={**state["fields"], "tcp": nested(depth)})


def until(check, seconds: float = 20.0, what: str = "it"):
    deadline = time.monotonic() + seconds
    while not check():
        assert time.monotonic() < deadline, f"{what} did not happen within {seconds} s"
        time.sleep(0.02)


# --------------------------------------------------------------------------- 1. deep input
@pytest.mark.parametrize("depth", [33, 200, 1000])
def test_a_deeply_nested_field_is_too_large_and_costs_nobody_their_feedback(depth):
    """A field nested deeper than an array's 32 dimensions is rejected (too_large), found
    without recursion, and the other environments of its micro-batch are answered."""
    states = [binary(m) for m in (hri_episode("cooperative-left", env=e)[0] for e in range(8))]
    entries = [(str(e), P.unpack(P.pack(m))) for e, m in enumerate(states)]
    deep = P.unpack(P.pack(deep_state("deep", 0, depth)))
    entries.insert(4, ("deep", deep))
    session = Session(Supervisor(load_model("hri_disassembly")))
    results = admit(session, entries)
    assert [r.feedback is not None for r in results] == [True] * 4 + [False] + [True] * 4
    assert results[4].error.code == P.TOO_LARGE and "nested deeper" in results[4].error.detail
    with pytest.raises(P.ProtocolError) as err:  # the full check says the same
        P.parse_state(deep)
    assert err.value.code == P.TOO_LARGE


def test_deep_values_elsewhere_are_errors_with_short_messages():
    state = hri_episode("cooperative-left", env=1)[0]
    for bad, code in [
        (dict(state, v=nested(900)), P.BAD_VERSION),
        (dict(state, fields={**state["fields"], "x": [nested(500), nested(500)]}), P.TOO_LARGE),
        (dict(state, action=nested(900)), P.TOO_LARGE),
        (dict(state, env="e" * 100_000), P.BAD_TYPE),  # not the key's env: named, cut short
    ]:
        msg = P.unpack(P.pack(bad))
        with pytest.raises(P.ProtocolError) as err:
            P.parse_state(msg, key="1")
        assert err.value.code == code
        assert len(err.value.detail) < 300
        P.pack(err.value.message())


def test_whatever_fails_inside_a_burst_is_the_one_sample_s_error(monkeypatch):
    """A fault in making one row's answer (here injected into the feedback of env 'boom')
    is that row's internal_error; every other row of the burst gets its feedback."""
    states = [binary(hri_episode("cooperative-left", env=e)[0]) for e in ("a", "boom", "c")]
    entries = [(str(m["env"]), P.unpack(P.pack(m))) for m in states]
    real = D.feedback_maps

    def maps(fb, seq, env, detail=True):  # the whole tick's, then (failing) row by row
        if "boom" in env:
            raise KeyError("injected")
        return real(fb, seq, env, detail)

    monkeypatch.setattr(D, "feedback_maps", maps)
    session = Session(Supervisor(load_model("hri_disassembly")))
    results = admit(session, entries)
    assert [r.feedback["env"] if r.feedback else r.error.code for r in results] == [
        "a",
        P.INTERNAL,
        "c",
    ]
    # a check that fails on one sample (its action's shape, here) finds it by halves
    calls = []
    real_problems = Session._shape_problems

    def problems(self, columns, rows, slots):
        calls.append(1)
        if (columns.action_size[rows] == 1).any():
            raise RuntimeError("injected")
        return real_problems(self, columns, rows, slots)

    monkeypatch.setattr(Session, "_shape_problems", problems)
    more = [hri_episode("cooperative-left", env=e)[0] for e in range(4)]
    more[2] = dict(more[2], action=[0.5])
    results = admit(Session(Supervisor(load_model("hri_disassembly"))), more)
    assert [r.error.code if r.error else "ok" for r in results] == ["ok", "ok", P.INTERNAL, "ok"]


def test_the_daemon_answers_everyone_around_a_deep_state(tmp_path):
    """Streamed: 8 environments' states with deep ones among them all get their feedback,
    the deep ones a too_large each; lock-step, the deep state gets its error reply."""
    episodes = [hri_episode("cooperative-left", env=e)[:40] for e in range(8)]
    got: dict[int, list] = {e: [] for e in range(8)}
    errors = []
    with daemon() as (proc, port), client(port) as c:
        for e in range(8):
            c.z.declare_subscriber(
                f"cep/{e}/feedback", lambda s, e=e: got[e].append(P.unpack(s.payload.to_bytes()))
            )
        c.z.declare_subscriber(
            "cep/deep/errors", lambda s: errors.append(P.unpack(s.payload.to_bytes()))
        )
        time.sleep(0.3)
        for k in range(40):
            for e in range(8):
                c.put(f"cep/{e}/state", P.pack(binary(episodes[e][k])))
            if k % 10 == 5:
                c.put("cep/deep/state", P.pack(deep_state("deep", k)))
        until(lambda: sum(map(len, got.values())) == 320 and len(errors) == 4)
        with pytest.raises(SupervisorError) as err:
            c.evaluate(deep_state(9, 0), timeout=5)
        assert err.value.code == P.TOO_LARGE
        (status,) = c.status()
    for e in range(8):
        assert [f["seq"] for f in got[e]] == [m["seq"] for m in episodes[e]]
    assert {e["code"] for e in errors} == {P.TOO_LARGE}
    assert "internal_errors" not in status["rejected"]


def test_the_daemon_answers_every_input_when_answering_one_fails(monkeypatch):
    """A fault while the daemon sends one answer (injected: publishing env 'boom''s
    feedback fails) costs no other input of the micro-batch its feedback; the one that
    failed gets an internal_error."""
    from cep_supervisor.service.daemon import Daemon, DaemonOptions

    d = Daemon(
        load_model("hri_disassembly"),
        ZenohOptions(listen=[f"tcp/127.0.0.1:{free_port()}"]),
        DaemonOptions(),
    )
    real_put = d._put_feedback

    def put(env_key, key, payload):
        if key == "cep/boom/feedback":
            raise zenoh.ZError("injected")
        real_put(env_key, key, payload)

    monkeypatch.setattr(d, "_put_feedback", put)
    d.start()
    feedback, errors = [], []
    try:
        d.z.declare_subscriber("cep/*/feedback", lambda s: feedback.append(str(s.key_expr)))
        d.z.declare_subscriber(
            "cep/boom/errors", lambda s: errors.append(P.unpack(s.payload.to_bytes()))
        )
        items = [
            (env, P.pack(binary(hri_episode("cooperative-left", env=env)[0])))
            for env in ("a", "b", "boom", "c", "d")
        ]
        from cep_supervisor.service.daemon import _Item

        batch = [_Item("state", f"cep/{env}/state", payload) for env, payload in items]
        d._process_guarded(batch)
        until(lambda: len(feedback) == 4 and len(errors) == 1)
    finally:
        d.stop()
    assert sorted(feedback) == ["cep/a/feedback", "cep/b/feedback", "cep/c/feedback",
                                "cep/d/feedback"]  # fmt: skip
    assert errors[0]["code"] == P.INTERNAL and errors[0]["env"] == "boom"


def _recorded_counts(path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for topic, _, _ in read_messages(path):
        counts[topic] = counts.get(topic, 0) + 1
    return counts


@pytest.mark.parametrize("failures", [1, 1000])
def test_a_batch_whose_answer_fails_is_answered_once_and_recorded_once(
    tmp_path, monkeypatch, failures
):
    """The batch's feedback fails to go out (injected: its publish raises, once or every
    time) after the session committed its rows: the fallback sends the answer it made (or,
    where that fails too, internal_error), never re-runs the batch (which would answer
    seq_repeat for every row), and the recording holds the input once."""
    from cep_supervisor.service.daemon import Daemon, DaemonOptions

    port = free_port()
    d = Daemon(
        load_model("hri_disassembly"),
        ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]),
        DaemonOptions(record=str(tmp_path / "r.mcap"), record_flush=None),
    )
    real_put, left = d._put, [failures]

    def put(key, payload):
        if key == "cep/batch/g/feedback" and left[0] > 0:
            left[0] -= 1
            raise zenoh.ZError("injected")
        real_put(key, payload)

    monkeypatch.setattr(d, "_put", put)
    d.start()
    try:
        with client(port) as c:
            batch = batch_message([hri_episode("wrong-way", env=e)[0] for e in (1, 2)], [1, 2])
            more = batch_message([hri_episode("wrong-way", env=e)[1] for e in (1, 2)], [1, 2])
            if failures == 1:
                fb = c.evaluate_batch("g", batch, timeout=10)
                assert P.decode_native(fb["seq"]).tolist() == [0, 0]
                fb = c.evaluate_batch("g", more, timeout=10)  # on from the committed seqs
                assert P.decode_native(fb["seq"]).tolist() == [1, 1]
            else:
                with pytest.raises(SupervisorError) as err:
                    c.evaluate_batch("g", batch, timeout=10)
                assert err.value.code == P.INTERNAL
    finally:
        d.stop()
    counts = _recorded_counts(tmp_path / "r.mcap")
    if failures == 1:
        assert counts["cep/batch/g/state"] == counts["cep/batch/g/feedback"] == 2
        assert "cep/batch/g/errors" not in counts
    else:
        assert counts["cep/batch/g/state"] == 1 and "cep/batch/g/feedback" not in counts
        errors = [P.unpack(p) for t, _, p in read_messages(tmp_path / "r.mcap")
                  if t == "cep/batch/g/errors"]  # fmt: skip
        assert [e["code"] for e in errors] == [P.INTERNAL]


def test_a_burst_the_session_fails_on_is_internal_error_and_recorded_once(tmp_path, monkeypatch):
    """The session fails on a whole burst (injected: admit raises once): each of
    its states reached the session, which may have committed it, so each gets
    internal_error rather than being evaluated again, and each is recorded once."""
    from cep_supervisor.service.daemon import Daemon, DaemonOptions, _Item

    d = Daemon(
        load_model("hri_disassembly"),
        ZenohOptions(listen=[f"tcp/127.0.0.1:{free_port()}"]),
        DaemonOptions(record=str(tmp_path / "r.mcap"), record_flush=None),
    )
    real, calls = d.session.admit, []

    def admit_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise KeyError("injected")
        return real(*args, **kwargs)

    monkeypatch.setattr(d.session, "admit", admit_once)
    d.start()
    try:
        envs = ("a", "b", "c")
        items = [_Item("state", f"cep/{e}/state",
                       P.pack(binary(hri_episode("cooperative-left", env=e)[0])))
                 for e in envs]  # fmt: skip
        d._process_guarded(items)
        assert all(item.answered for item in items) and len(calls) == 1
    finally:
        d.stop()
    counts = _recorded_counts(tmp_path / "r.mcap")
    for e in envs:
        assert counts[f"cep/{e}/state"] == counts[f"cep/{e}/errors"] == 1
        assert f"cep/{e}/feedback" not in counts
    codes = {P.unpack(p)["code"] for t, _, p in read_messages(tmp_path / "r.mcap")
             if t.endswith("/errors")}  # fmt: skip
    assert codes == {P.INTERNAL}


def test_replay_reports_a_deep_line_and_goes_on(tmp_path, capfd):
    states = hri_episode("cooperative-left")[:6]
    lines = [json.dumps(m).encode() for m in states]
    lines.insert(2, json.dumps(deep_state(0, 2, 100)).encode())  # JSON; too deep a field
    lines.insert(4, b"[" * 100_000 + b"]" * 100_000)  # JSON too deep for Python's parser
    lines.insert(5, b"\xff\xfe not text")
    src = tmp_path / "deep.jsonl"
    src.write_bytes(b"\n".join(lines) + b"\n")
    out = tmp_path / "fb.jsonl"
    code = cli_main(["replay", "--model", "hri_disassembly", str(src), "--out", str(out)])
    err = capfd.readouterr().err
    assert code == 3
    assert "line 3 (seq 2): error: too_large" in err
    assert "line 5: error: not_json: not JSON this supervisor reads: nested too deep" in err
    assert "line 6: error: not_json: not UTF-8 text" in err
    assert [json.loads(x)["seq"] for x in out.read_text().splitlines()] == list(range(6))


# --------------------------------------------------------------------------- 2. graceful stop
def _wait_up(port: int) -> None:
    with SupervisorClient(connect=[f"tcp/127.0.0.1:{port}"]) as c:
        c.wait_for_supervisor(timeout=30)


GATE_MODEL = HEADER + clock_model(
    '[observations.O]\nobserver = "gate_observer:held"',
    condition("big", "o.X > 100", reward=1, penalty=-1),
)


def _gate_state(env, seq: int, v: float = 0.0) -> dict:
    """A state of GATE_MODEL; v = GATE holds the daemon's tick (tests/gate_observer.py)."""
    return {"v": 1, "env": env, "episode": 0, "step": seq, "seq": seq, "t": 0.1 * seq,
            "fields": {"v": v}}  # fmt: skip


class _Gated:
    """A daemon process of GATE_MODEL whose tick the test holds and lets go, with its
    log lines as they come."""

    def __init__(self, tmp_path: Path, *args: str):
        self.gate = tmp_path / "gate"
        model = tmp_path / "gate.toml"
        model.write_text(GATE_MODEL)
        self.port = free_port()
        here = str(Path(__file__).parent)
        path = os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))
        env = dict(os.environ, CEP_TEST_GATE=str(self.gate), PYTHONPATH=path)
        cmd = [sys.executable, "-m", "cep_supervisor.cli", "serve", "--model", str(model),
               "--id", "g", "--listen", f"tcp/127.0.0.1:{self.port}", *args]  # fmt: skip
        self.proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line)

    def logged(self, event: str) -> list[dict]:
        return [json.loads(x[x.index("{") :]) for x in list(self.lines)
                if f'"event": "{event}"' in x]  # fmt: skip

    def held(self) -> None:
        until(lambda: Path(f"{self.gate}.held").exists(), what="the tick held")

    def release(self) -> None:
        self.gate.touch()

    def wait(self) -> int:
        code = self.proc.wait(timeout=120)
        self._reader.join()
        return code

    def kill(self) -> None:
        self.release()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _held_with_queue(g: _Gated, c: SupervisorClient, n: int, got: list) -> None:
    """The daemon holds the tick of state 0 of env s, with states 1..n taken in behind it;
    `got` fills with the seqs of env s's feedback."""
    c.z.declare_subscriber(
        "cep/s/feedback", lambda s: got.append(P.unpack(s.payload.to_bytes())["seq"])
    )
    c.status()  # (a query after the subscription, on the same link: the daemon knows of it)
    c.put("cep/s/state", P.pack(_gate_state("s", 0, GATE)))
    g.held()
    for k in range(1, n + 1):
        c.put("cep/s/state", P.pack(_gate_state("s", k)))
    until(lambda: c.status()[0]["queue"] == n + 1, what="every state taken in")


def test_sigterm_answers_everything_queued_then_exits_0(tmp_path):
    """SIGTERM while the engine is busy and 40 states wait behind it: the stop answers every
    one, records every one, and exits 0."""
    n, got = 40, []
    g = _Gated(tmp_path, "--record", str(tmp_path / "r.mcap"))
    try:
        with client(g.port) as c:
            _held_with_queue(g, c, n, got)
            g.proc.send_signal(signal.SIGTERM)
            until(lambda: g.logged("stopping"), what="the stop")
            g.release()
            assert g.wait() == 0, "".join(g.lines)
            until(lambda: len(got) == n + 1, what="every feedback")
    finally:
        g.kill()
    assert g.logged("stopping")[0]["queued"] == n + 1  # it had work left when the signal came
    (stopped,) = g.logged("stopped")
    assert stopped["unanswered"] == 0
    assert stopped["counters"]["feedback_out"] == stopped["counters"]["samples_in"] == n + 1
    assert got == list(range(n + 1))
    recorded = _recorded_counts(tmp_path / "r.mcap")
    assert recorded["cep/s/state"] == recorded["cep/s/feedback"] == n + 1


@pytest.mark.parametrize("cut", ["second-signal", "stop-timeout"])
def test_a_stop_cut_short_says_how_many_were_not_answered(tmp_path, cut):
    """A second SIGTERM (or --stop-timeout passing) while the engine is busy with 40 states
    behind it: the tick under way is finished, the 40 are left, counted, and the exit
    status is 3."""
    n, got = 40, []
    g = _Gated(tmp_path, *(["--stop-timeout", "0.2"] if cut == "stop-timeout" else []))
    try:
        with client(g.port) as c:
            _held_with_queue(g, c, n, got)
            g.proc.send_signal(signal.SIGTERM)
            until(lambda: g.logged("stopping"), what="the stop")
            if cut == "second-signal":
                g.proc.send_signal(signal.SIGTERM)
            until(lambda: g.logged("cut"), what="the stop cut short")
            g.release()
            assert g.wait() == 3, "".join(g.lines)
    finally:
        g.kill()
    (stopped,) = g.logged("stopped")
    assert stopped["unanswered"] == n
    assert f"stopped with {n} inputs not answered" in "".join(g.lines)
    assert stopped["counters"]["feedback_out"] == stopped["counters"]["samples_in"] == 1


def test_a_stop_waits_for_a_lock_step_answer_under_way(tmp_path):
    """A stop while a lock-step query is being answered (in Zenoh's callback, not counted in
    the queue) closes neither Zenoh nor the recording under it: the agent gets its feedback
    and the recording holds it."""
    g = _Gated(tmp_path, "--record", str(tmp_path / "r.mcap"))
    answer: dict = {}

    def ask(c):
        try:
            answer["feedback"] = c.evaluate(_gate_state("q", 0, GATE), timeout=60)
        except Exception as exc:  # noqa: BLE001 - the test says what it was
            answer["error"] = exc

    try:
        with client(g.port) as c:
            asking = threading.Thread(target=ask, args=(c,))
            asking.start()
            g.held()
            g.proc.send_signal(signal.SIGTERM)
            # the stop says it waits for the answer under way, or (what it must not do) has
            # closed the recording: only then is the answer let go on
            mcap = tmp_path / "r.mcap"
            until(lambda: any("callbacks" in e for e in g.logged("stopping"))
                  or mcap.read_bytes().endswith(MAGIC), what="the stop")  # fmt: skip
            g.release()
            asking.join()
            assert g.wait() == 0, "".join(g.lines)
    finally:
        g.kill()
    assert "error" not in answer, answer
    assert answer["feedback"]["seq"] == 0
    recorded = _recorded_counts(tmp_path / "r.mcap")
    assert recorded["cep/q/evaluate"] == recorded["cep/q/feedback"] == 1


# --------------------------------------------------------------------------- 3. whose answers
def test_feedback_is_the_answer_to_exactly_the_seq_asked_for():
    """A message on the feedback key with another seq (an earlier state's, or a forged one
    far ahead) is not the answer to the seq asked for. The attacker is a session the client
    is connected to, so that its forgery does reach the client."""
    attacker_port = free_port()
    attacker = zenoh.open(make_config(ZenohOptions(listen=[f"tcp/127.0.0.1:{attacker_port}"])))
    try:
        with (
            daemon() as (proc, port),
            SupervisorClient(
                connect=[f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{attacker_port}"]
            ) as c,
        ):
            c.wait_for_supervisor(timeout=20)
            msgs = hri_episode("wrong-way", env=3)
            c.watch(3)
            until(lambda: _matching(attacker, "cep/3/feedback"), what="the client's subscription")
            for m in msgs[:6]:
                c.publish(m)
            c.feedback(3, 5, timeout=5)
            forged = dict(c.evaluate(msgs[6], timeout=5), seq=10**6, reward=1000.0,
                          terminate="success")  # fmt: skip
            waiting = c._inbox["3"].qsize()
            attacker.put("cep/3/feedback", P.pack(forged))
            until(lambda: c._inbox["3"].qsize() == waiting + 1, what="the forgery")
            c.publish(msgs[7])
            fb = c.feedback(3, 7, timeout=5)
            assert fb["seq"] == 7 and fb["reward"] != 1000.0
            with pytest.raises(SupervisorTimeout):
                c.feedback(3, 6, timeout=0.5)  # answered lock-step, not on the feedback key
    finally:
        attacker.close()


def test_answers_kept_for_later_do_not_outlive_a_restart():
    """Answers of an episode that arrive after the agent restarted (reset, a new episode,
    seq from 0 again) are not the answers to the new episode's seqs."""
    with daemon() as (proc, port), client(port) as c:
        ep = hri_episode("wrong-way", env=5)
        c.watch(5)
        c.status()  # (a query after the subscription, on the same link: the daemon knows of it)
        for m in ep[:4]:  # seq 0..3 of episode 0
            c.publish(m)
        assert c.feedback(5, 0, timeout=5)["episode"] == 0
        until(lambda: c._inbox["5"].qsize() == 3, what="episode 0's answers 1..3")
        restart = [dict(m, episode=1, reset=(m["seq"] == 0)) for m in ep[:4]]
        c.publish(restart[0])
        assert c.feedback(5, 0, timeout=5)["episode"] == 1  # (1..3 of episode 0 came first)
        for m in restart[1:]:
            c.publish(m)
            fb = c.feedback(5, m["seq"], timeout=5)
            assert (fb["seq"], fb["episode"]) == (m["seq"], 1)


def test_forged_far_future_answers_cannot_crowd_out_real_ones():
    """Thousands of forged feedbacks with seqs far ahead do not take the room of a real
    answer that arrives before the one asked for."""
    attacker_port = free_port()
    attacker = zenoh.open(make_config(ZenohOptions(listen=[f"tcp/127.0.0.1:{attacker_port}"])))
    endpoints = [f"tcp/127.0.0.1:{attacker_port}"]
    try:
        with (
            daemon() as (proc, port),
            SupervisorClient(connect=[f"tcp/127.0.0.1:{port}", *endpoints]) as c,
        ):
            c.wait_for_supervisor(timeout=20)
            ep = hri_episode("wrong-way", env=6)
            c.watch(6)
            c.status()  # (a query after the subscription, on the same link: the daemon knows)
            real = c.evaluate(ep[0], timeout=5)  # seq 0: answered lock-step
            until(lambda: _matching(attacker, "cep/6/feedback"), what="the client's subscription")
            for k in range(5000):
                attacker.put("cep/6/feedback", P.pack(dict(real, seq=10**6 + k)),
                             congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
            until(lambda: c._inbox["6"].qsize() == 5000, what="the forgeries")
            c.publish(ep[1])  # seq 1, streamed
            until(lambda: c._inbox["6"].qsize() == 5001, what="the answer to seq 1")
            with pytest.raises(SupervisorTimeout):  # seq 0 was answered lock-step
                c.feedback(6, 0, timeout=0.5)
            assert c.feedback(6, 1, timeout=5)["seq"] == 1
    finally:
        attacker.close()


def _matching(session: zenoh.Session, key: str) -> bool:
    """Whether a put of `session` on `key` reaches a subscriber."""
    publisher = session.declare_publisher(key)
    try:
        return publisher.matching_status.matching
    finally:
        publisher.undeclare()


def test_evaluate_takes_replies_only_from_a_supervisor_it_knows():
    """A session with a queryable on cep/*/evaluate and a supervisor's liveliness token, that
    the client reaches too, never answers its evaluate calls."""
    attacker_port = free_port()
    attacker = zenoh.open(make_config(ZenohOptions(listen=[f"tcp/127.0.0.1:{attacker_port}"])))
    asked = []
    fake = attacker.declare_queryable(
        "cep/*/evaluate",
        lambda q: (asked.append(1), q.reply(q.key_expr, P.pack({"fake": True}))),
    )
    token = attacker.liveliness().declare_token("cep/@supervisor/fake")
    try:
        with daemon() as (proc, port):
            _wait_up(port)
            endpoints = [f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{attacker_port}"]
            with SupervisorClient(connect=endpoints) as c:
                until(lambda: sorted(c.supervisors()) == ["fake", "test"], what="both tokens")
                msgs = hri_episode("wrong-way", env=4)
                answers = [c.evaluate(m, timeout=5) for m in msgs[:20]]
        assert asked  # it was asked, and answered
        assert all("fake" not in a for a in answers)
        assert [a["seq"] for a in answers] == list(range(20))
    finally:
        fake.undeclare()
        token.undeclare()
        attacker.close()


def test_evaluate_with_no_supervisor_waits_its_timeout_out():
    port = free_port()
    with SupervisorClient(connect=[f"tcp/127.0.0.1:{port}"]) as c:
        state = hri_episode("wrong-way", env=1)[0]
        started = time.monotonic()
        with pytest.raises(SupervisorUnavailable):
            c.evaluate(state, timeout=0.3)
        assert time.monotonic() - started >= 0.3  # not at once: a retry loop cannot spin
        with pytest.raises(SupervisorTimeout):  # (a kind of it, for older callers)
            c.evaluate_many([state], timeout=0.2)


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda s: s.pop("env"), "the state has no 'env' key"),
        (lambda s: s.update(env=None), "'env' must be an integer or a string, got None"),
        (lambda s: s.update(env="a/b"), "must be one key-expression chunk"),
    ],
)
def test_a_state_without_a_usable_env_is_a_value_error_that_names_it(change, words):
    port = free_port()
    with SupervisorClient(connect=[f"tcp/127.0.0.1:{port}"]) as c:
        state = hri_episode("wrong-way", env=1)[0]
        change(state)
        for send in (c.publish, lambda s: c.evaluate(s, timeout=0.1)):
            with pytest.raises(ValueError, match=re.escape(words)):
                send(state)


def test_an_agent_that_restarts_starts_its_seq_again():
    """A state with reset and a new episode starts its environment's seq afresh: one absurd
    seq (2**53, forged or a bug) no longer locks the environment out."""
    session = Session(Supervisor(load_model("hri_disassembly")))
    ep = hri_episode("wrong-way", env=3)
    (r,) = admit(session, [dict(ep[0], seq=2**53)])
    assert r.feedback is not None
    (r,) = admit(session, [dict(ep[1], seq=1)])
    assert r.error.code == P.SEQ_REPEAT  # within the episode, the rule holds
    (r,) = admit(session, [dict(ep[1], seq=1, reset=True)])
    assert r.error.code == P.SEQ_REPEAT  # a reset of the same episode is no restart
    restart = dict(ep[0], seq=0, episode=1, reset=True)
    (r,) = admit(session, [restart])
    assert r.feedback is not None and r.warnings == [] and r.feedback["episode"] == 1
    (r,) = admit(session, [dict(ep[1], seq=1, episode=1)])
    assert r.feedback is not None and r.warnings == []


# --------------------------------------------------------------------------- 4. crash-safe
def test_a_recording_cut_by_kill_9_replays_all_but_its_last_second(tmp_path):
    record = tmp_path / "cut.mcap"
    with daemon("--record-flush", "0.2", record=record) as (proc, port), client(port) as c:
        msgs = hri_episode("cooperative-left", env=1)
        for m in msgs:
            c.evaluate(m, timeout=5)

        def flushed() -> bool:  # every state and feedback is in the file (a flush since)
            counts = _recorded_counts(record)
            return counts.get("cep/1/evaluate") == counts.get("cep/1/feedback") == len(msgs)

        until(flushed, what="the flush of every message")
        proc.kill()
        proc.wait()
    with open(record, "rb") as fh:  # no summary: mcap's indexed reader gives up
        with pytest.raises(Exception):  # noqa: B017 - whatever mcap raises
            list(make_reader(fh).iter_messages())
    out = tmp_path / "fb.jsonl"
    replay = subprocess.run(
        [sys.executable, "-m", "cep_supervisor.cli", "replay", str(record), "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert replay.returncode == 4, replay.stderr
    assert "Traceback" not in replay.stderr
    assert "cut short" in replay.stderr
    assert [json.loads(x)["seq"] for x in out.read_text().splitlines()] == list(range(len(msgs)))
    fixed = tmp_path / "fixed.mcap"
    assert cli_main(["recover", str(record), str(fixed)]) == 0
    with open(fixed, "rb") as fh:
        reader = make_reader(fh)
        kinds = [ch.topic for _, ch, _ in reader.iter_messages()]
        assert MODEL_METADATA in {m.name for m in reader.iter_metadata()}
    assert kinds.count("cep/1/evaluate") == kinds.count("cep/1/feedback") == len(msgs)


def _small_recording(path: Path, chunks: int = 4) -> int:
    r = Recorder(path, flush_every=None)
    r.add_metadata(MODEL_METADATA, {"name": "hri-disassembly", "text": ""})
    n = 0
    for k in range(chunks):
        for m in hri_episode("cooperative-left", env=k)[:30]:
            r.write(f"cep/{k}/state", P.pack(m))
            n += 1
        r.flush()
    r.close()
    return n


def _zstd_bomb(good: bytes) -> bytes:
    """The file with its first chunk replaced by one that claims a small size but holds
    200 MB of zeros compressed (CRC and all consistent with the claim)."""
    import struct
    import zlib

    import zstandard

    from cep_supervisor.service.recording import MAGIC

    at = good.index(b"\x06", len(MAGIC) + 1)  # (the header and metadata come first)
    while True:
        _, length = struct.unpack_from("<BQ", good, at)
        if good[at] == 6 and at + 9 + length <= len(good):
            break
        at = good.index(b"\x06", at + 1)
    payload = zstandard.ZstdCompressor().compress(b"\x00" * (200 << 20))
    body = struct.pack("<QQQIQ", 0, 1, 1000, zlib.crc32(b"\x00" * 1000), 4) + b"zstd"
    body += struct.pack("<Q", len(payload)) + payload
    bomb = struct.pack("<BQ", 6, len(body)) + body
    return good[:at] + bomb + good[at + 9 + length :]


@pytest.mark.parametrize(
    "kind", ["truncated", "corrupted", "huge-length", "zstd-bomb", "random", "empty", "header"]
)
def test_a_hostile_recording_gets_one_line_and_a_documented_status(tmp_path, capfd, kind):
    good = tmp_path / "good.mcap"
    n = _small_recording(good)
    data = good.read_bytes()
    rng = np.random.default_rng(1)
    hostile = {
        "truncated": lambda: data[: len(data) * 2 // 3],
        "corrupted": lambda: data[:300] + rng.bytes(64) + data[364:],
        "huge-length": lambda: data[:8] + bytes([6]) + (2**62).to_bytes(8, "little") + data[17:],
        "zstd-bomb": lambda: _zstd_bomb(data),
        "random": lambda: rng.bytes(4000),
        "empty": lambda: b"",
        "header": lambda: data[:8],
    }[kind]()
    path = tmp_path / f"{kind}.mcap"
    path.write_bytes(hostile)
    out = tmp_path / "fb.jsonl"
    started = time.monotonic()
    code = cli_main(["replay", "-q", "--model", "hri_disassembly", str(path), "--out", str(out)])
    err = capfd.readouterr().err
    assert time.monotonic() - started < 60
    if kind in ("random", "empty"):
        assert code == 2
        assert err.count("\n") == 1 and err.startswith("error: ") and "not an MCAP" in err
        return
    assert code == 4, err
    assert "Traceback" not in err
    assert err.splitlines()[-2].startswith("warning: ") and "damaged" in err
    replayed = len(out.read_text().splitlines())
    damage = Damage()
    assert sum(1 for _ in read_messages(path, damage)) == replayed
    assert bool(damage)
    if kind in ("corrupted", "zstd-bomb"):  # one chunk lost, the others read
        assert n - 30 <= replayed < n
    # recover writes a sound file of what could be read
    fixed = tmp_path / "fixed.mcap"
    assert cli_main(["recover", str(path), str(fixed)]) == 0
    capfd.readouterr()
    with open(fixed, "rb") as fh:
        assert sum(1 for _ in make_reader(fh).iter_messages()) == replayed


def test_recover_refuses_what_is_no_recording(tmp_path, capfd):
    (tmp_path / "x.mcap").write_bytes(b"not mcap at all")
    assert cli_main(["recover", str(tmp_path / "x.mcap"), str(tmp_path / "y.mcap")]) == 2
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "not an MCAP recording" in err
    assert not (tmp_path / "y.mcap").exists()


# --------------------------------------------------------------------------- 5. no code run
OBSERVED = """
[model]
name = "observed"
dt = 0.1

[action]
names = ["u"]
low = [-1.0]
high = [1.0]

[observations.O]
observer = "planted_observer:observe"

[steps.Clock]
[situations.Always]

[[solutions]]
situation = "Always"
step = "Clock"
instances = { o = "O" }

  [[solutions.conditions]]
  name = "Seen"
  constraint = "o.Seen > 0"
  reward = 1
"""

PLANTED = """
import pathlib, numpy as np
pathlib.Path(__file__).with_name("RAN").write_text("the recording ran code")
def observe(fields, n):
    return {"Seen": np.ones(n)}
observe.properties = ("Seen",)
"""


def test_a_recording_runs_no_code_unless_trusted(tmp_path):
    (tmp_path / "planted_observer.py").write_text(PLANTED)
    record = tmp_path / "planted.mcap"
    r = Recorder(record, flush_every=None)
    r.add_metadata(MODEL_METADATA, {"name": "observed", "sha256": "", "text": OBSERVED})
    r.write("cep/0/state", P.pack({"v": 1, "env": 0, "episode": 0, "step": 0, "seq": 0,
                                   "fields": {}}))  # fmt: skip
    r.close()
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    run = lambda *a: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "cep_supervisor.cli", "replay", str(record), *a],
        capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path,
    )  # fmt: skip
    refused = run()
    assert refused.returncode == 2
    assert "observer 'planted_observer:observe' is refused" in refused.stderr
    assert "--trust-observers" in refused.stderr
    assert not (tmp_path / "RAN").exists()
    trusted = run("--trust-observers", "--out", str(tmp_path / "fb.jsonl"))
    assert trusted.returncode == 0, trusted.stderr
    assert (tmp_path / "RAN").exists()


def _recording_of(path: Path, model_text: str) -> Path:
    r = Recorder(path, flush_every=None)
    r.add_metadata(MODEL_METADATA, {"name": "m", "sha256": "", "text": model_text})
    r.write("cep/0/state", P.pack({"v": 1, "env": 0, "episode": 0, "step": 0, "seq": 0,
                                   "fields": {}}))  # fmt: skip
    r.close()
    return path


def test_replay_exit_statuses_of_a_recorded_model(tmp_path, capsys, monkeypatch):
    """A recorded model that does not compile (not for an observer) is status 1, one that
    names an observer (untrusted) status 2 whatever its message says, and a fault in the
    middle of the replay is no status 2 of a setup error (it is not caught as one)."""

    def status(*args) -> int:
        try:
            return cli_main(list(args))
        except SystemExit as exit_:
            return exit_.code

    broken = _recording_of(tmp_path / "broken.mcap", "[model]\nname = 'x'\nobserver = 1\n")
    assert status("replay", str(broken)) == 1
    err = capsys.readouterr().err
    assert "error:" in err and "--trust-observers" not in err
    observed = _recording_of(tmp_path / "observed.mcap", OBSERVED)
    assert status("replay", str(observed)) == 2
    assert "--trust-observers" in capsys.readouterr().err
    good = _recording_of(tmp_path / "good.mcap", load_model("hri_disassembly").text)

    def fails(*args, **kwargs):
        raise ValueError("a bug in the middle of the replay")

    monkeypatch.setattr(Session, "admit", fails)
    with pytest.raises(ValueError, match="a bug in the middle"):
        cli_main(["replay", str(good), "--quiet"])


# --------------------------------------------------------------------------- 6. bounded memory
@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_supervisor_compact_keeps_the_rows_it_keeps(backend):
    """`Supervisor.compact`: the kept environments go on exactly as if nothing happened, the
    state shrinks, and the rest start afresh."""
    model = load_model("hri_disassembly")
    episodes = [hri_episode(name, env=e) for e, name in
                enumerate(["cooperative-left", "collaborative-right", "switch-side",
                           "wrong-way", "cooperative-right", "collaborative-left"])]  # fmt: skip
    ticks = min(map(len, episodes))
    half = ticks // 2

    def step(sup, k, rows, envs):
        fields = {n: np.array([episodes[e][k]["fields"][n] for e in envs], dtype=float)
                  for n in episodes[0][0]["fields"]}  # fmt: skip
        return sup.step(fields, step=[k] * len(envs), env=rows)

    whole, compacted = (Supervisor(model, n_envs=64, backend=backend) for _ in range(2))
    for sup in (whole, compacted):
        for k in range(half):
            step(sup, k, list(range(6)), list(range(6)))
    before = compacted.state_bytes()
    compacted.compact([4, 1], capacity=2)  # env 4 is row 0 now, env 1 row 1
    assert compacted.n_envs == 2 and compacted.state_bytes() < before / 10
    for k in range(half, ticks):
        a = step(whole, k, [4, 1], [4, 1])
        b = step(compacted, k, [0, 1], [4, 1])
        np.testing.assert_array_equal(a.reward, b.reward)
        np.testing.assert_array_equal(a.hint, b.hint)
        assert [a.fired(i) for i in range(2)] == [b.fired(i) for i in range(2)]
        assert [a.active(i) for i in range(2)] == [b.active(i) for i in range(2)]
    with pytest.raises(ValueError):
        compacted.compact([0, 0])


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_idle_environments_are_forgotten_and_their_memory_comes_back(backend):
    now = [0.0]
    sup = Supervisor(load_model("hri_disassembly"), backend=backend)
    session = Session(sup, idle_timeout=10.0, clock=lambda: now[0])
    group = [f"g{i}" for i in range(4000)]
    first = [dict(hri_episode("cooperative-left", env=e)[0]) for e in group[:1]] * 4000
    message, errors, _ = admit_batch(session, P.pack(batch_message(first, group)))
    assert len(message["env"]) == 4000 and not errors
    admit(session, [hri_episode("wrong-way", env="alone")[0]])
    full = session.state_bytes()
    now[0] = 5.0
    (r,) = admit(session, [hri_episode("wrong-way", env="alone")[1]])
    assert r.feedback is not None
    now[0] = 12.0  # the group idle for 12 s, "alone" for 7
    assert session.forget_idle() == 4000
    assert session.environments() == 1 and session.state_bytes() < full / 100
    assert list(session.slots) == ["alone"]
    (r,) = admit(session, [hri_episode("wrong-way", env="alone")[2]])
    assert r.feedback is not None and r.warnings == []  # its state was kept across
    # a forgotten environment starts afresh: its seq too
    (r,) = admit(session, [dict(hri_episode("wrong-way", env="g7")[0], seq=0)])
    assert r.feedback is not None and r.error is None
    assert session.counters["forgotten"] == 4000


def test_an_environment_that_sends_only_rejected_samples_is_not_idle():
    """Idle means sending nothing: a sample that is rejected (here a seq repeat) still says
    the environment is there, and it is not forgotten."""
    now = [0.0]
    session = Session(Supervisor(load_model("hri_disassembly")), idle_timeout=10.0,
                      clock=lambda: now[0])  # fmt: skip
    ep = hri_episode("wrong-way", env="a")
    (r,) = admit(session, [ep[0]])
    assert r.feedback is not None
    now[0] = 8.0
    (r,) = admit(session, [ep[0]])  # seq 0 again
    assert r.error.code == P.SEQ_REPEAT
    assert session.forget_idle(now=15.0) == 0 and "a" in session.slots
    assert session.forget_idle(now=18.5) == 1


def test_past_max_envs_a_new_environment_is_refused():
    now = [0.0]
    session = Session(Supervisor(load_model("hri_disassembly")), max_envs=2, idle_timeout=1.0,
                      clock=lambda: now[0])  # fmt: skip
    states = [hri_episode("wrong-way", env=e)[0] for e in ("a", "b", "c")]
    results = admit(session, states)
    assert [r.error.code if r.error else "ok" for r in results] == ["ok", "ok", P.TOO_MANY_ENVS]
    assert "limit of 2 environments" in results[2].error.detail
    msg = batch_message([hri_episode("wrong-way", env=e)[1] for e in ("a", "c")], ["a", "c"])
    _, errors, _ = admit_batch(session, P.pack(msg))
    assert [e.code for e in errors] == [P.TOO_MANY_ENVS]
    now[0] = 5.0
    assert session.forget_idle() == 2
    (r,) = admit(session, [states[2]])
    assert r.feedback is not None


def test_the_queue_is_bounded_in_bytes():
    """With the worker held up, a flood of 200 KB messages fills the queue up to its bytes
    (not its count) and waits in Zenoh: every one is still answered."""
    from cep_supervisor.service.daemon import Daemon, DaemonOptions

    size, bound = 200_000, 1_000_000
    port = free_port()
    d = Daemon(
        load_model("hri_disassembly"),
        ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]),
        DaemonOptions(max_queue_bytes=bound, limits=P.Limits(max_message_bytes=size + 100)),
    )
    assert d.channel_size == 16  # (the floor: 1 MB holds 4 of them)
    d.start()
    errors = []
    try:
        with client(port) as c:
            c.z.declare_subscriber("cep/big/errors", lambda s: errors.append(1))
            time.sleep(0.3)
            payload = b"\xc1" * size  # no msgpack: each answered with not_msgpack
            with d._busy:  # the worker cannot answer meanwhile
                sender = threading.Thread(
                    target=lambda: [c.put("cep/big/state", payload) for _ in range(60)]
                )
                sender.start()
                until(lambda: d._in_bytes >= bound - size, what="a full queue")
                time.sleep(0.5)  # (it stays full: nothing more comes in)
                assert d._in_bytes <= bound
                assert d.status()["queue_bytes"] == d._in_bytes
            sender.join(timeout=60)
            until(lambda: len(errors) == 60, what="every answer")
            (status,) = c.status()
    finally:
        d.stop()
    assert status["queue_peak"] * size <= bound
    assert status["state_bytes"] > 0


def _batch_daemon():
    """A daemon in this process, and a valid packed batch of 64 environments for group g."""
    from cep_supervisor.service.daemon import Daemon, DaemonOptions

    port = free_port()
    d = Daemon(load_model("hri_disassembly"), ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]),
               DaemonOptions())  # fmt: skip
    states = [hri_episode("wrong-way", env=e)[0] for e in range(64)]
    return d, port, P.pack(batch_message(states, list(range(64))))


def test_a_batch_decoded_as_it_comes_counts_its_columns_in_the_queue():
    """A batch is decoded in Zenoh's thread, while the worker is busy: the queue then holds
    its columns too and counts them in its bytes (what --max-queue-bytes bounds), and a batch
    that cannot be decoded is still answered with its error, in its order."""
    d, port, good = _batch_daemon()
    d.start()
    feedback, errors = [], []
    try:
        with client(port) as c:
            c.z.declare_subscriber("cep/batch/g/feedback", lambda s: feedback.append(1))
            c.z.declare_subscriber("cep/batch/g/errors", lambda s: errors.append(1))
            time.sleep(0.3)
            bad = b"\xc1" * 1000
            with d._busy:  # the worker cannot answer meanwhile
                c.put("cep/batch/g/state", good)
                c.put("cep/batch/g/state", bad)
                until(lambda: d._in_flight == 2, what="both batches queued")
                columns = decode_batch(good, "g")
                assert columns.nbytes() > 64 * 8 * 4  # (its fields' floats at least)
                assert d._in_bytes == len(good) + columns.nbytes() + len(bad)
                assert not feedback and not errors
            until(lambda: feedback and errors, what="both answered")
            until(lambda: d._in_bytes == 0 and d._in_flight == 0, what="the queue empty")
            (status,) = c.status()
    finally:
        d.stop()
    assert status["samples_in"] == 64 + 1
    assert status["rejected"] == {P.NOT_MSGPACK: 1}


def test_a_batch_that_comes_while_another_is_decoded_is_decoded_by_the_worker():
    """Only one batch at a time is decoded outside the queue: one that comes meanwhile is
    queued as its payload alone, and the worker decodes and answers it."""
    d, port, good = _batch_daemon()
    d.start()
    feedback = []
    try:
        with client(port) as c:
            c.z.declare_subscriber("cep/batch/g/feedback", lambda s: feedback.append(1))
            time.sleep(0.3)
            with d._busy, d._decoding:  # the worker busy, a batch being decoded as it came
                c.put("cep/batch/g/state", good)
                until(lambda: d._in_flight == 1, what="the batch queued")
                assert d._in_bytes == len(good)
            until(lambda: feedback, what="its answer")
            until(lambda: d._in_bytes == 0, what="the queue empty")
    finally:
        d.stop()


def test_a_batch_whose_decoding_fails_unexpectedly_is_still_answered(monkeypatch):
    """Decoding that fails for a reason not the batch's own (a bug) in Zenoh's thread loses
    nothing: the worker tries again, and the batch is answered internal_error."""
    import cep_supervisor.service.daemon as daemon_module

    def broken(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(daemon_module, "decode_batch", broken)
    d, port, good = _batch_daemon()
    d.start()
    errors = []
    try:
        with client(port) as c:
            on_error = lambda s: errors.append(P.unpack(s.payload.to_bytes()))  # noqa: E731
            c.z.declare_subscriber("cep/batch/g/errors", on_error)
            time.sleep(0.3)
            c.put("cep/batch/g/state", good)
            until(lambda: errors, what="its error")
            (status,) = c.status()
    finally:
        d.stop()
    assert [e["code"] for e in errors] == [P.INTERNAL]
    assert status["internal_errors"] == 1 and status["queue"] == 0


def test_the_daemon_forgets_idle_environments(tmp_path):
    with daemon("--env-idle-timeout", "0.5") as (proc, port), client(port) as c:
        for env in range(5):
            c.evaluate(hri_episode("wrong-way", env=env)[0], timeout=5)
        until(lambda: c.status()[0]["environments"] == 0, what="forgetting")
        (status,) = c.status()
        assert status["environments_forgotten"] == 5
        fb = c.evaluate(hri_episode("wrong-way", env=0)[0], timeout=5)  # seq 0 again
        assert fb["seq"] == 0


def test_a_forgotten_batch_group_releases_its_event_publisher():
    """Batches under 20 group names, then silence past the idle timeout: the groups and
    their events' publishers go (memory and Zenoh declarations do not pile up)."""
    with daemon("--env-idle-timeout", "3") as (proc, port), client(port) as c:
        states = [hri_episode("wrong-way", env=e)[0] for e in range(2)]
        for g in range(20):
            c.evaluate_batch(f"g{g}", batch_message(states, [2 * g, 2 * g + 1]), timeout=10)
        (status,) = c.status()  # (on a slow machine, the first may be forgotten already)
        assert 0 < status["event_publishers"] == status["batch_groups"] <= 20
        until(lambda: c.status()[0]["batch_groups"] == 0, what="forgetting the groups")
        assert c.status()[0]["event_publishers"] == 0


def test_status_never_counts_a_forgotten_groups_publisher():
    """The sweep takes a forgotten group's publishers out of its table before it undeclares
    them: an undeclare lets other threads run, and `status` (answered without waiting for the
    sweep) then counts neither the group nor its publisher, not one of them alone."""
    from cep_supervisor.service.daemon import Daemon, DaemonOptions

    now = [0.0]
    d = Daemon(load_model("hri_disassembly"), options=DaemonOptions(env_idle_timeout=1.0))
    d.session.clock = lambda: now[0]
    states = [hri_episode("wrong-way", env=e)[0] for e in range(2)]
    seen = []

    class Publisher:  # what `status` says in the middle of an undeclare
        def undeclare(self):
            status = d.status()
            seen.append((status["batch_groups"], status["event_publishers"]))

    for k, group in enumerate(("g", "h")):
        d.session.admit(decode_batch(P.pack(batch_message(states, [2 * k, 2 * k + 1])), group))
        d._event_publishers[d.keys.batch(group, "events")] = Publisher()
    assert d.status()["batch_groups"] == d.status()["event_publishers"] == 2
    now[0] = 5.0
    d._sweep()
    assert seen == [(0, 0), (0, 0)]


def test_streamed_feedback_publishers_are_bounded_and_go_with_their_environments(monkeypatch):
    """Streamed feedback goes out through a publisher of its environment's key for the first
    MAX_FEEDBACK_PUBLISHERS environments (here 2 of 4), the rest through `put`: every state is
    answered either way, and a forgotten environment's publisher is released."""
    from cep_supervisor.service import daemon as service

    monkeypatch.setattr(service, "MAX_FEEDBACK_PUBLISHERS", 2)
    port = free_port()
    d = service.Daemon(
        load_model("hri_disassembly"),
        ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]),
        service.DaemonOptions(env_idle_timeout=1.0),
    )
    d.start()
    try:
        with client(port) as c:
            envs = [f"fp{e}" for e in range(4)]
            for env in envs:
                c.watch(env)
            time.sleep(0.3)
            for k in range(3):
                for env in envs:
                    c.publish(hri_episode("wrong-way", env=env)[k])
            for env in envs:
                assert [c.feedback(env, k, timeout=10)["seq"] for k in range(3)] == [0, 1, 2]
            assert d.status()["feedback_publishers"] == 2
            until(lambda: d.status()["environments"] == 0, what="forgetting")
            assert d.status()["feedback_publishers"] == 0
    finally:
        d.stop()


# --------------------------------------------------------------------------- 7. safe defaults
WAIT_BEFORE_DROP = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"


def test_the_daemon_waits_50_ms_for_a_full_link_unless_its_config_says_otherwise(tmp_path):
    """Its answers wait 50 ms for a subscriber's full link before they are dropped for it
    (Zenoh's own default: 1 ms); a config file or `--cfg` that sets the wait keeps its own."""
    from cep_supervisor.service.daemon import Daemon

    model = load_model("hri_disassembly")
    assert json.loads(Daemon(model)._zconf.get_json(WAIT_BEFORE_DROP)) == 50_000
    assert json.loads(zenoh.Config().get_json(WAIT_BEFORE_DROP)) == 1_000  # (Zenoh's)
    override = ZenohOptions(overrides=[f"{WAIT_BEFORE_DROP}:2000"])
    assert json.loads(Daemon(model, override)._zconf.get_json(WAIT_BEFORE_DROP)) == 2_000
    own = tmp_path / "own.json5"
    own.write_text(
        "{ transport: { link: { tx: { queue: { congestion_control: { drop: "
        "{ wait_before_drop: 3000 } } } } } } }"
    )
    from_file = Daemon(model, ZenohOptions(config_file=str(own)))._zconf
    assert json.loads(from_file.get_json(WAIT_BEFORE_DROP)) == 3_000
    assert json.loads(make_config().get_json(WAIT_BEFORE_DROP)) == 1_000  # (an agent's: Zenoh's)


def test_a_zenoh_config_file_keeps_the_safe_defaults_it_leaves_unset(tmp_path):
    bare = tmp_path / "bare.json5"
    bare.write_text("// nothing but a comment and a mode\n{ mode: 'peer' }\n")
    conf = make_config(ZenohOptions(config_file=str(bare)))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    agent = make_config(ZenohOptions(config_file=str(bare)), default_listen=False)
    assert json.loads(agent.get_json("listen/endpoints")) == []  # never every interface
    chosen = tmp_path / "chosen.json5"
    chosen.write_text(
        "{ scouting: { multicast: { enabled: true } }, "
        "listen: { endpoints: ['tcp/127.0.0.1:7999'] }, connect: { endpoints: [] } }"
    )
    conf = make_config(ZenohOptions(config_file=str(chosen)))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is True  # what it sets
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    connecting = tmp_path / "connecting.json5"
    connecting.write_text("{ connect: { endpoints: ['tcp/127.0.0.1:7998'] } }")
    conf = make_config(ZenohOptions(config_file=str(connecting)))
    assert json.loads(conf.get_json("listen/endpoints")) == []
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ValueError, match="not a JSON5 Zenoh config"):
        make_config(ZenohOptions(config_file=str(broken)))


def test_the_daemon_logs_every_endpoint_it_listens_on(tmp_path):
    port = free_port()
    conf = tmp_path / "daemon.json5"
    conf.write_text(json.dumps({"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))
    cmd = serve_command("--id", "logs", "--zenoh-config", str(conf))
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    try:
        _wait_up(port)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
    started = next(x for x in stderr.splitlines() if '"event": "started"' in x)
    started = json.loads(started[started.index("{") :])
    assert started["listen"] == [f"tcp/127.0.0.1:{port}"] and started["connect"] == []
    bare = tmp_path / "bare.json5"
    bare.write_text("{}")
    assert json.loads(make_config(ZenohOptions(config_file=str(bare))).get_json(
        "listen/endpoints")) == ["tcp/127.0.0.1:7447"]  # fmt: skip


def test_serve_help_states_the_limits():
    from cep_supervisor.cli import build_parser

    text = build_parser()._subparsers._group_actions[0].choices["serve"].format_help()
    flat = " ".join(text.split())
    for needle in ("16 MiB", "256 MiB", "--max-envs", "--env-idle-timeout", "--stop-timeout"):
        assert needle in flat


def test_batch_payload_of_a_deep_batch_row_is_rejected_alone():
    states = [hri_episode("collaborative-left", env=i)[0] for i in range(3)]
    msg = batch_message(states, [0, 1, 2])
    msg["fields"]["extra"] = [nested(40), 1.0, 2.0]
    with pytest.raises(P.ProtocolError) as err:
        decode_batch(P.pack(msg), "g")
    assert err.value.code in (P.TOO_LARGE, P.BAD_SHAPE)
    assert msgpack.packb(err.value.message())


@pytest.mark.parametrize(
    "option, value, words",
    [
        ("--max-envs", "-1", "must be 0 or more, got -1"),
        ("--max-envs", "1.5", "invalid int value"),
        ("--env-idle-timeout", "-5", "must be finite seconds, 0 or more, got -5"),
        ("--env-idle-timeout", "nan", "got nan"),
        ("--stop-timeout", "-0.1", "got -0.1"),
        ("--stop-timeout", "inf", "got inf"),
        ("--record-flush", "NaN", "got NaN"),
        ("--record-flush", "soon", "invalid float value"),
    ],
)
def test_serve_refuses_a_negative_or_not_finite_limit(capsys, option, value, words):
    with pytest.raises(SystemExit) as exit_:
        cli_main(["serve", "--model", "hri_disassembly", option, value])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert option in err and words in err
