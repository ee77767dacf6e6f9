"""The daemon over real Zenoh sessions on loopback, in separate processes (docs/protocol.md)."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import admit, admit_batch
from test_plain_states import binary
from zenoh_helpers import client, daemon, free_port, serve_command

from cep_supervisor.adapters.sim.scripted import SCENARIOS, hri_episode
from cep_supervisor.service import protocol as P
from cep_supervisor.service.client import SupervisorClient, SupervisorError, SupervisorTimeout
from cep_supervisor.service.documents import batch_rows
from cep_supervisor.service.intake import decode_batch, decode_states
from cep_supervisor.service.recording import decoded
from cep_supervisor.service.transport import ZenohOptions, make_config


def expected_feedback(messages):
    """What the conformance interface (replay) answers for these states, per (env, seq)."""
    from cep_supervisor import Supervisor, load_model
    from cep_supervisor.service.session import Session

    session = Session(Supervisor(load_model("hri_disassembly")))
    results = admit(session, messages)
    return {(r.sample.env, r.sample.seq): r.feedback for r in results}


def test_stream_episodes_and_lock_step_evaluate(tmp_path):
    episodes = [
        hri_episode(name, env=i)
        for i, name in enumerate(["cooperative-left", "collaborative-right", "switch-side"])
    ]
    want = expected_feedback([m for e in episodes for m in e])
    with daemon(record=tmp_path / "rec.mcap") as (proc, port), client(port) as c:
        for env in range(3):
            c.watch(env)
        time.sleep(0.3)
        # envs 0 and 1 stream, interleaved; env 2 goes lock-step
        for a, b in zip(episodes[0], episodes[1], strict=False):
            c.publish(a)
            c.publish(b)
        for m in episodes[0][len(episodes[1]) :]:
            c.publish(m)
        for m in episodes[2]:
            assert c.evaluate(m, timeout=5) == want[(2, m["seq"])]
        for env in (0, 1):
            for m in episodes[env]:
                assert c.feedback(env, m["seq"], timeout=5) == want[(env, m["seq"])]
        (status,) = c.status()
        assert status["samples_in"] == status["feedback_out"] == sum(map(len, episodes))
        assert status["environments"] == 3 and status["model"] == "hri-disassembly"
        assert status["latency_ms"]["p50"] is not None
    # the recording replays to exactly the feedback that was sent
    out = tmp_path / "replayed.jsonl"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "cep_supervisor.cli",
            "replay",
            "-q",
            "--model",
            "hri_disassembly",
            str(tmp_path / "rec.mcap"),
            "--out",
            str(out),
        ],
        check=True,
    )
    replayed = [json.loads(line) for line in out.read_text().splitlines()]
    recorded = [m for _, m in decoded(tmp_path / "rec.mcap", "feedback")]
    key = lambda m: (m["env"], m["seq"])  # noqa: E731
    assert sorted(replayed, key=key) == sorted(recorded, key=key)
    assert len(recorded) == sum(map(len, episodes))


def batch_message(messages, env_ids):
    """One batch map from one state per environment."""
    names = messages[0]["fields"].keys()
    return {
        "v": 1,
        "env": env_ids,
        "episode": [m["episode"] for m in messages],
        "step": [m["step"] for m in messages],
        "seq": [m["seq"] for m in messages],
        "t": [m["t"] for m in messages],
        "reset": [m["reset"] for m in messages],
        "fields": {
            n: {
                "dtype": "<f8",
                "shape": [len(messages), *np.shape(messages[0]["fields"][n])],
                "data": np.array([m["fields"][n] for m in messages], dtype="<f8").tobytes(),
            }
            for n in names
        },
    }


def test_batched_form(tmp_path):
    n = 8
    scenarios = ["cooperative-left", "collaborative-left", "cooperative-right", "wrong-way"]
    episodes = [hri_episode(scenarios[i % 4], env=100 + i, wait=10 + i) for i in range(n)]
    ticks = min(map(len, episodes))
    want = expected_feedback([e[k] for k in range(ticks) for e in episodes])
    got, events = [], []
    with daemon(record=tmp_path / "b.mcap") as (proc, port), client(port) as c:
        sub = c.z.declare_subscriber(
            "cep/batch/g1/feedback", lambda s: got.append(P.unpack(s.payload.to_bytes()))
        )
        evsub = c.z.declare_subscriber(
            "cep/batch/g1/events", lambda s: events.append(P.unpack(s.payload.to_bytes()))
        )
        time.sleep(0.3)
        for k in range(ticks):
            c.publish_batch(
                "g1", batch_message([e[k] for e in episodes], [100 + i for i in range(n)])
            )
        deadline = time.monotonic() + 10
        while len(got) < ticks and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        evsub.undeclare()
    assert len(got) == ticks
    # the events of a batch come as one message on the group's key
    starts = {(e["env"], e["name"]) for m in events for e in m["events"] if e["kind"] == "start"}
    assert (100, "HumanBehindRobot") in starts and (101, "CollaborativeHumanLeft") in starts
    for msg in got:
        for row in batch_rows(msg):
            assert row == want[(row["env"], row["seq"])]


def test_a_full_queue_holds_the_publishers_back_and_loses_nothing():
    """With room for 16 inputs, a flood of states from blocking publishers waits for the daemon
    (back-pressure through Zenoh) instead of piling up: every state gets its feedback, in
    order, and the daemon never held more than 16."""
    envs = [hri_episode("cooperative-left", env=f"f{i}", wait=5 + i) for i in range(6)]
    feedback = {f"f{i}": [] for i in range(6)}
    with daemon("--max-queue", "16") as (proc, port), client(port) as c:
        for env, got in feedback.items():
            c.z.declare_subscriber(
                f"cep/{env}/feedback",
                lambda s, got=got: got.append(P.unpack(s.payload.to_bytes())["seq"]),
            )
        time.sleep(0.3)
        for k in range(max(map(len, envs))):
            for episode in envs:
                if k < len(episode):
                    c.put(f"cep/{episode[k]['env']}/state", P.pack(episode[k]))
        deadline = time.monotonic() + 60
        while sum(map(len, feedback.values())) < sum(map(len, envs)):
            assert time.monotonic() < deadline, "feedback missing"
            time.sleep(0.05)
        (status,) = c.status()
    for episode in envs:
        assert feedback[episode[0]["env"]] == [m["seq"] for m in episode]
    assert 0 < status["queue_peak"] <= 16


def test_batch_events_reach_a_subscriber_that_comes_later():
    """A batch's events are made only while someone subscribes to them (or for a recording or
    the timeline): a subscriber that comes after the first batches gets the events of the
    batches after it, and every batch its feedback."""
    episodes = [hri_episode("cooperative-left", env=300 + i, wait=12) for i in range(4)]
    ids = [300 + i for i in range(4)]
    feedback, events = [], []
    with daemon() as (proc, port), client(port) as c:
        c.z.declare_subscriber(
            "cep/batch/e/feedback", lambda s: feedback.append(P.unpack(s.payload.to_bytes()))
        )
        time.sleep(0.3)
        c.publish_batch("e", batch_message([e[0] for e in episodes], ids))  # nobody listens
        deadline = time.monotonic() + 10
        while len(feedback) < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        c.z.declare_subscriber(
            "cep/batch/e/events", lambda s: events.append(P.unpack(s.payload.to_bytes()))
        )
        time.sleep(0.5)  # the subscriber is known to the daemon
        for k in range(1, 15):
            c.publish_batch("e", batch_message([e[k] for e in episodes], ids))
        while len(feedback) < 15 and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.2)
    assert len(feedback) == 15
    seen = {(e["env"], e["kind"], e["name"], e["step"]) for m in events for e in m["events"]}
    assert not any(step == 0 for *_, step in seen)  # before it subscribed
    assert any(kind == "start" and step > 0 for _, kind, _, step in seen)  # after


def test_events_are_made_only_for_a_subscriber_or_a_recording(tmp_path):
    """The daemon (in this process, on a real loopback session) makes a group's events while
    a subscriber of its events key is known (Zenoh's matching status), and the states' events
    while one of any environment's events is; always when it records. The session makes none
    when told not to."""
    from cep_supervisor import Supervisor, load_model
    from cep_supervisor.service.daemon import Daemon, DaemonOptions
    from cep_supervisor.service.session import Session

    def until(check):
        deadline = time.monotonic() + 10
        while not check():
            assert time.monotonic() < deadline
            time.sleep(0.05)

    model, key = load_model("hri_disassembly"), "cep/batch/g/events"
    port = free_port()
    d = Daemon(model, ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]), DaemonOptions())
    d.start()
    try:
        assert not d._events_wanted(key)
        assert not d._env_events_wanted()
        with client(port) as c:
            sub = c.z.declare_subscriber(key, lambda s: None)
            until(lambda: d._events_wanted(key))
            assert not d._env_events_wanted()  # (a batch group's events are not an env's)
            sub.undeclare()
            until(lambda: not d._events_wanted(key))
            sub = c.z.declare_subscriber("cep/7/events", lambda s: None)
            until(d._env_events_wanted)
            sub.undeclare()
            until(lambda: not d._env_events_wanted())
    finally:
        d.stop()
    recording = Daemon(
        model,
        ZenohOptions(listen=[f"tcp/127.0.0.1:{free_port()}"]),
        DaemonOptions(record=str(tmp_path / "r.mcap")),
    )
    recording.start()
    try:
        assert recording._events_wanted(key) and recording._env_events_wanted()
    finally:
        recording.stop()
    states = [hri_episode("cooperative-left", env=i)[0] for i in range(3)]
    batch = P.pack(batch_message(states, [0, 1, 2]))
    assert admit_batch(Session(Supervisor(model)), batch)[2]  # the first tick's starts
    told, made = (
        Session(Supervisor(model)).admit(decode_states([(None, m)])) for m in states[:1] * 2
    )
    told.events = False  # (the daemon's, where nobody listens)
    assert told.results[0].events == [] and made.results[0].events
    assert told.results[0].feedback == made.results[0].feedback


def expected_events(messages):
    """The events replay's session makes of these states, per (env, seq), in their order."""
    from cep_supervisor import Supervisor, load_model
    from cep_supervisor.service.session import Session

    session = Session(Supervisor(load_model("hri_disassembly")), skip_events=("update",))
    return {(r.sample.env, r.sample.seq): r.events for r in admit(session, messages)}


def test_an_environment_s_events_reach_a_subscriber_that_comes_later():
    """A state's events go out on `<env>/events` once someone subscribes to some
    environment's events (Zenoh's matching status): those of the states after it, equal to
    what the session makes of the same states."""
    episode = hri_episode("cooperative-left", env="ev", wait=12)
    half = 10  # its first events on its first state, the next ones from its 12th on
    events = []
    with daemon() as (proc, port), client(port) as c:
        for m in episode[:half]:
            assert c.evaluate(m, timeout=10)["seq"] == m["seq"]  # nobody listens
        c.z.declare_subscriber(
            "cep/*/events", lambda s: events.append(P.unpack(s.payload.to_bytes()))
        )
        time.sleep(0.5)  # the subscriber is known to the daemon
        for m in episode[half:]:
            assert c.evaluate(m, timeout=10)["seq"] == m["seq"]
        time.sleep(0.3)
    expected = expected_events(episode)
    wanted = [e for m in episode[half:] for e in expected[("ev", m["seq"])]]
    assert wanted and events == wanted
    assert all(e["step"] >= episode[half]["step"] for e in events)


def test_the_intake_outlives_a_failure_of_its_own():
    """A fault in the thread that takes streamed states in (injected here: its first
    hand-over to the queue raises) is logged and counted, and the states after it are
    answered: without the guard the thread ended and no streamed state was answered again."""
    from cep_supervisor import load_model
    from cep_supervisor.service.daemon import Daemon, DaemonOptions

    port = free_port()
    d = Daemon(load_model("hri_disassembly"), ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]),
               DaemonOptions())  # fmt: skip
    enqueue, failed = d._enqueue, []

    def failing_once(items, size, query=False):
        if not failed and not query:
            failed.append(len(items))
            raise RuntimeError("injected")
        return enqueue(items, size, query)

    d._enqueue = failing_once
    d.start()
    try:
        with client(port) as c:
            episode = hri_episode("cooperative-left", env="in")
            c.watch("in")
            time.sleep(0.3)
            c.publish(episode[0])  # taken in by the burst that fails: never answered
            deadline = time.monotonic() + 10
            while not failed:
                assert time.monotonic() < deadline
                time.sleep(0.02)
            for m in episode[1:4]:
                c.publish(m)
            assert [c.feedback("in", m["seq"], timeout=10)["seq"] for m in episode[1:4]] == [
                m["seq"] for m in episode[1:4]
            ]
            assert c.status()[0]["internal_errors"] == 1
    finally:
        d.stop()


def test_restart_mid_stream_times_out_then_goes_on():
    port = free_port()
    msgs = hri_episode("cooperative-left", env=7)
    with daemon(port=port) as (proc, _), client(port) as c:
        assert c.evaluate(msgs[0], timeout=5)["seq"] == 0
        proc.kill()  # no goodbye
        proc.wait()
        t0 = time.monotonic()
        with pytest.raises(SupervisorTimeout):
            c.evaluate(msgs[1], timeout=1.0)
        assert time.monotonic() - t0 < 3.0  # a clear timeout, never a hang
        with daemon(port=port):
            c.wait_for_supervisor(timeout=20)
            deadline = time.monotonic() + 20
            while True:  # the client's session reconnects by itself
                try:
                    fb = c.evaluate(msgs[2], timeout=1.0)
                    break
                except SupervisorTimeout:
                    assert time.monotonic() < deadline
            assert fb["seq"] == 2 and fb["env"] == 7


def malformed(valid: dict, rng: np.random.Generator, kind: int) -> tuple[bytes, str]:
    """One bad message of each kind docs/protocol.md lists, and the code the daemon must answer
    with."""
    m = dict(valid)
    if kind == 0:
        return b"\xc1\xff not msgpack", P.NOT_MSGPACK
    if kind == 1:
        return msgpack.packb([1, 2, 3]), P.NOT_A_MAP
    if kind == 2:
        return P.pack({**m, "v": 2}), P.BAD_VERSION
    if kind == 3:
        del m["episode"]
        return P.pack(m), P.MISSING_FIELD
    if kind == 4:
        return P.pack({**m, "step": "seven"}), P.BAD_TYPE
    if kind == 5:
        return P.pack({**m, "fields": {**m["fields"], "tcp": [1.0, 2.0]}}), P.BAD_SHAPE
    if kind == 6:
        return P.pack({**m, "seq": float("nan")}), P.NON_FINITE
    if kind == 7:
        return P.pack({**m, "t": float("inf")}), P.NON_FINITE
    if kind == 8:
        return P.pack({**m, "fields": {"x": [0.5] * 3000}}), P.TOO_LARGE  # > 20000 bytes
    if kind == 10:  # past int64 in the engine's counters: once a crash of the whole tick
        return P.pack({**m, "seq": 2**63}), P.BAD_TYPE
    if kind == 11:
        return P.pack({**m, "v": True}), P.BAD_VERSION
    if kind in (12, 13):  # in the binary form: bytes short of the shape, an unknown dtype
        tcp = P.encode_array(np.asarray(m["fields"]["tcp"], dtype=np.float64))
        tcp = dict(tcp, data=tcp["data"][:-1]) if kind == 12 else dict(tcp, dtype="<c16")
        return P.pack({**binary(m), "fields": {**binary(m)["fields"], "tcp": tcp}}), (
            P.BAD_SHAPE if kind == 12 else P.BAD_TYPE
        )
    return P.pack({**m, "fields": {**m["fields"], "keypoints": [[1.0] * 3] * 16}}), P.BAD_SHAPE


def test_bad_input_never_hurts_good_input():
    """Valid states of env 1 (fields as lists) and env 2 (the binary form, which the daemon
    evaluates as batch columns) among 10,000 malformed ones of every kind."""
    rng = np.random.default_rng(0)
    valid = hri_episode("collaborative-left", env=1)
    plain_states = hri_episode("cooperative-right", env=2)
    plain = [binary(m) for m in plain_states]
    n_plain_sent = 0
    n_bad = 10_000
    kinds = rng.integers(0, 14, size=n_bad)
    feedback, plain_feedback, errors = [], [], []
    with daemon("--max-message-bytes", "20000") as (proc, port), client(port) as c:
        c.z.declare_subscriber(
            "cep/1/feedback", lambda s: feedback.append(P.unpack(s.payload.to_bytes()))
        )
        c.z.declare_subscriber(
            "cep/2/feedback", lambda s: plain_feedback.append(P.unpack(s.payload.to_bytes()))
        )
        c.z.declare_subscriber(
            "cep/2/errors", lambda s: errors.append(P.unpack(s.payload.to_bytes()))
        )
        c.z.declare_subscriber(
            "cep/bad/errors", lambda s: errors.append(P.unpack(s.payload.to_bytes()))
        )
        c.z.declare_subscriber(
            "cep/1/errors", lambda s: errors.append(P.unpack(s.payload.to_bytes()))
        )
        time.sleep(0.3)
        per_good = n_bad // len(valid)
        sent_codes = []
        for i, good in enumerate(valid):
            for kind in kinds[i * per_good : (i + 1) * per_good]:
                template = dict(good, env="bad")
                payload, code = malformed(template, rng, int(kind))
                c.put("cep/bad/state", payload)
                sent_codes.append(code)
                if rng.random() < 0.01 and plain:
                    c.put("cep/2/state", P.pack(plain.pop(0)))
                    n_plain_sent += 1
            c.put("cep/1/state", P.pack(good))
        for kind in kinds[len(valid) * per_good :]:
            payload, code = malformed(dict(valid[0], env="bad"), rng, int(kind))
            c.put("cep/bad/state", payload)
            sent_codes.append(code)
        n_plain = n_plain_sent + len(plain)
        for m in plain:
            c.put("cep/2/state", P.pack(m))
        deadline = time.monotonic() + 60
        while (
            len(feedback) < len(valid) or len(plain_feedback) < n_plain or len(errors) < n_bad
        ) and time.monotonic() < deadline:
            time.sleep(0.1)
        (status,) = c.status()
        assert proc.poll() is None  # still up
    assert [f["seq"] for f in feedback] == [m["seq"] for m in valid]  # all, in order
    assert [f["seq"] for f in plain_feedback] == list(range(n_plain))
    assert plain_feedback == list(expected_feedback(plain_states).values())
    assert len(errors) == n_bad
    got = sorted(e["code"] for e in errors)
    assert got == sorted(sent_codes)
    assert status["samples_in"] == n_bad + len(valid) + n_plain
    assert status["feedback_out"] == len(valid) + n_plain
    assert sum(status["rejected"].values()) == n_bad


def test_two_daemons_behind_a_router_share_the_environments():
    port = free_port()
    conf = make_config(ZenohOptions(mode="router", listen=[f"tcp/127.0.0.1:{port}"]))
    router = zenoh.open(conf)
    try:
        endpoint = f"tcp/127.0.0.1:{port}"
        with (
            daemon("--mode", "client", "--connect", endpoint, "--envs", "a$*", sid="left"),
            daemon("--mode", "client", "--connect", endpoint, "--envs", "b$*", sid="right"),
        ):
            c = SupervisorClient(options=ZenohOptions(mode="client", connect=[endpoint]))
            deadline = time.monotonic() + 20
            while len(c.supervisors()) < 2:
                assert time.monotonic() < deadline
                time.sleep(0.2)
            for env in ("a1", "a2", "b1", "b2"):
                fb = c.evaluate(hri_episode("wrong-way", env=env)[0], timeout=5)
                assert fb["env"] == env
            served = {s["id"]: s["environments"] for s in c.status()}
            assert served == {"left": 2, "right": 2}
            c.close()
    finally:
        router.close()


def test_a_peer_linked_to_a_router_only_is_told_to_be_a_client():
    """With scouting off a router does not forward between two peers, so a daemon in peer
    mode that only connects to a router is out of reach of the agents behind it: its start
    says so (a warning naming --mode client); in client mode it is reached, and says nothing."""
    port = free_port()
    router = zenoh.open(make_config(ZenohOptions(mode="router", listen=[f"tcp/127.0.0.1:{port}"])))
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        with daemon("--connect", endpoint) as (proc, _):
            deadline, said = time.monotonic() + 60, b""
            while b"peer_behind_router" not in said:
                assert time.monotonic() < deadline and proc.poll() is None, said
                if select.select([proc.stderr], [], [], 1.0)[0]:  # (a line, or wait on)
                    said += proc.stderr.readline()
            assert b"--mode client" in said
        with daemon("--mode", "client", "--connect", endpoint, sid="reached") as (proc, _):
            c = SupervisorClient(options=ZenohOptions(mode="client", connect=[endpoint]))
            c.wait_for_supervisor(timeout=20)
            c.close()
        assert b"peer_behind_router" not in proc.stderr.read()
    finally:
        router.close()


def make_certs(folder: Path) -> tuple[Path, Path, Path]:
    ca_key, ca, key, csr, cert = (
        folder / n for n in ("ca.key", "ca.pem", "srv.key", "srv.csr", "srv.pem")
    )
    ext = folder / "ext.cnf"
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run = lambda *a: subprocess.run(["openssl", *a], check=True, capture_output=True)  # noqa: E731
    run(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        str(ca_key),
        "-out",
        str(ca),
        "-days",
        "2",
        "-subj",
        "/CN=cep-test-ca",
    )
    run(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        str(key),
        "-out",
        str(csr),
        "-subj",
        "/CN=localhost",
    )
    run(
        "x509",
        "-req",
        "-in",
        str(csr),
        "-CA",
        str(ca),
        "-CAkey",
        str(ca_key),
        "-CAcreateserial",
        "-out",
        str(cert),
        "-days",
        "2",
        "-extfile",
        str(ext),
    )
    return ca, cert, key


@pytest.mark.skipif(
    not any(
        os.access(os.path.join(p, "openssl"), os.X_OK)
        for p in os.environ.get("PATH", "").split(os.pathsep)
    ),
    reason="openssl is needed to make the test certificates",
)
def test_tls_on_loopback(tmp_path):
    ca, cert, key = make_certs(tmp_path)
    port = free_port()
    server = tmp_path / "server.json5"
    server.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [f"tls/localhost:{port}"]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                "transport": {
                    "link": {
                        "tls": {
                            "listen_private_key": str(key),
                            "listen_certificate": str(cert),
                            "root_ca_certificate": str(ca),
                        }
                    }
                },
            }
        )
    )
    with daemon("--zenoh-config", str(server)):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
        with SupervisorClient(session=zenoh.open(conf)) as c:
            c.wait_for_supervisor(timeout=20)
            fb = c.evaluate(hri_episode("wrong-way", env=5)[0], timeout=5)
            assert fb["env"] == 5 and fb["seq"] == 0
            c.z.close()


def test_evaluate_of_a_bad_state_raises_with_the_code():
    with daemon() as (proc, port), client(port) as c:
        bad = dict(hri_episode("wrong-way", env=3)[0], step="x")
        with pytest.raises(SupervisorError) as exc:
            c.evaluate(bad, timeout=5)
        assert exc.value.code == P.BAD_TYPE and "step" in exc.value.detail


def test_bad_batches_are_answered_row_by_row():
    episodes = [hri_episode("collaborative-left", env=200 + i) for i in range(4)]
    good = [batch_message([e[k] for e in episodes], [200, 201, 202, 203]) for k in range(3)]
    feedback, errors = [], []
    with daemon() as (proc, port), client(port) as c:
        c.z.declare_subscriber(
            "cep/batch/g/feedback", lambda s: feedback.append(P.unpack(s.payload.to_bytes()))
        )
        c.z.declare_subscriber(
            "cep/batch/g/errors", lambda s: errors.append(P.unpack(s.payload.to_bytes()))
        )
        time.sleep(0.3)
        c.publish_batch("g", good[0])
        stranger = dict(good[1], env=[200, 201, 202, 999])  # 999 is not in group g
        c.publish_batch("g", stranger)
        c.publish_batch("g", dict(good[2], step=[2, 2, None, 2]))  # one row without a step
        c.put("cep/batch/g/state", b"\x00 not msgpack")
        deadline = time.monotonic() + 10
        while (len(feedback) < 3 or len(errors) < 4) and time.monotonic() < deadline:
            time.sleep(0.05)
    assert [len(f["env"]) for f in feedback] == [4, 3, 3]
    # env 203 sat out the second batch: its third sample is a reported (accepted) seq gap
    assert sorted(e["code"] for e in errors) == [
        P.NON_FINITE,
        P.NOT_MSGPACK,
        P.SEQ_GAP,
        P.UNKNOWN_ENV,
    ]
    assert next(e for e in errors if e["code"] == P.SEQ_GAP)["env"] == 203
    assert next(e for e in errors if e["code"] == P.UNKNOWN_ENV)["env"] == 999


def test_a_group_sending_the_same_environments_keeps_every_check():
    """The session remembers a group's env list; the checks a row needs still run."""
    from cep_supervisor import Supervisor, load_model
    from cep_supervisor.service.session import Session

    session = Session(Supervisor(load_model("hri_disassembly")))
    episodes = [hri_episode("collaborative-left", env=i) for i in range(3)]

    def batch(k, env_ids, group="g", **over):
        msg = dict(batch_message([e[k] for e in episodes], env_ids), **over)
        return decode_batch(P.unpack(P.pack(msg)), group)

    # an id that is not an int or a string is a row error, not a crash of the session
    message, errors, _ = admit_batch(session, batch(0, [[1], 1, 2]))
    assert message["env"] == [1, 2] and [e.code for e in errors] == [P.BAD_TYPE]
    message, errors, _ = admit_batch(session, batch(1, [[1], 1, 2]))
    assert message["env"] == [1, 2]
    assert [e.code for e in errors] == [P.BAD_TYPE]
    # the remembered list answers like a looked-up one, and a bad row stays a row error
    ok = admit_batch(session, batch(0, [10, 11, 12], group="h"))[0]
    assert ok["env"] == [10, 11, 12]
    message, errors, _ = admit_batch(session, batch(1, [10, 11, 12], group="h", seq=[1, None, 1]))
    assert message["env"] == [10, 12] and [e.code for e in errors] == [P.NON_FINITE]
    # an environment twice in a batch is rejected on every batch, not only the first
    for k in (2, 3):
        message, errors, _ = admit_batch(session, batch(k, [20, 20, 21], group="d"))
        assert message["env"] == [20, 21]
        assert [e.code for e in errors] == [P.BAD_SHAPE], errors


def test_a_batch_without_detail_gets_the_same_numbers_without_the_lists():
    from cep_supervisor import Supervisor, load_model
    from cep_supervisor.service.session import Session

    episodes = [hri_episode(name, env=i) for i, name in enumerate(["switch-side", "wrong-way"])]
    full, lean = (Session(Supervisor(load_model("hri_disassembly"))) for _ in range(2))
    fired = 0
    for k in range(min(map(len, episodes))):  # the whole wrong-way episode, to its failure
        msg = batch_message([e[k] for e in episodes], [0, 1])
        a = admit_batch(full, P.pack(msg))
        b = admit_batch(lean, P.pack(dict(msg, detail=False)))
        assert "fired" not in b[0] and "active" not in b[0]
        assert {k: v for k, v in a[0].items() if k not in ("fired", "active")} == b[0]
        assert a[2] == b[2]  # the events are not detail: they come either way
        fired += sum(map(len, a[0]["fired"]))
        rows = batch_rows(b[0])
        assert [r["seq"] for r in rows] == [e[k]["seq"] for e in episodes]
    assert fired > 0
    with pytest.raises(P.ProtocolError) as err:
        decode_batch(dict(batch_message([e[0] for e in episodes], [0, 1]), detail="no"), "g")
    assert err.value.code == P.BAD_TYPE and "detail" in err.value.detail


@pytest.mark.parametrize("n", [3, 20])  # a fixarray and an array16 header
def test_a_packed_batch_answer_is_the_bytes_of_the_list_answer(n):
    """The daemon packs each distinct row of `fired` and `active` once (`packed=True`); what
    goes on the wire must be exactly what packing the per-row lists gives."""
    from cep_supervisor import Supervisor, load_model
    from cep_supervisor.service.session import Session

    names = sorted(SCENARIOS)
    episodes = [hri_episode(names[i % len(names)], env=i, wait=5 + i) for i in range(n)]
    lists, packed = (Session(Supervisor(load_model("hri_disassembly"))) for _ in range(2))
    distinct = set()
    for k in range(min(map(len, episodes))):
        msg = batch_message([e[k] for e in episodes], list(range(n)))
        a = admit_batch(lists, P.pack(msg))[0]
        b = admit_batch(packed, P.pack(msg), packed=True)[0]
        assert isinstance(b["fired"], P.Packed) and isinstance(b["active"], P.Packed)
        assert P.pack_map(b) == P.pack(a)
        assert batch_rows(b) == batch_rows(a)
        distinct.update(P.pack(row) for row in a["fired"])
    assert len(distinct) > 3  # the rows fired many different conditions
    with pytest.raises(TypeError):  # a Packed value is not bytes to pack again
        P.pack(b)


def test_an_endpoint_in_use_is_a_clear_error():
    with daemon() as (proc, port), client(port):
        second = subprocess.run(
            serve_command("--listen", f"tcp/127.0.0.1:{port}"),
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert second.returncode == 2
    assert "error: cannot start the Zenoh session" in second.stderr
    assert "Address already in use" in second.stderr


def test_a_serve_that_cannot_start_leaves_no_recording(tmp_path):
    """A daemon that fails to start (its endpoint taken) writes no recording: an empty
    run.mcap left behind would read as a recording of nothing."""
    record = tmp_path / "run.mcap"
    with daemon() as (proc, port), client(port):
        second = subprocess.run(
            serve_command("--listen", f"tcp/127.0.0.1:{port}", "--record", str(record)),
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert second.returncode == 2 and "Address already in use" in second.stderr
    assert not record.exists()


def test_a_queue_of_no_room_is_refused():
    """`--max-queue 0` would be Python's unbounded queue: refused rather than taken."""
    run = subprocess.run(
        serve_command("--max-queue", "0"), capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 2 and "--max-queue: must be at least 1" in run.stderr


def test_stop_answers_every_state_it_took_in(monkeypatch):
    """stop() closes the states' channel while the intake thread drains it: what it holds is
    still queued and answered (by feedback or, for the repeated passes, an error)."""
    import threading

    from cep_supervisor import load_model
    from cep_supervisor.service.daemon import Daemon, DaemonOptions

    crashed = []
    monkeypatch.setattr(threading, "excepthook", lambda args: crashed.append(args))
    d = Daemon(
        load_model("hri_disassembly"),
        ZenohOptions(listen=[f"tcp/127.0.0.1:{free_port()}"]),
        DaemonOptions(max_queue=64),
    )
    d.start()
    msgs = [P.pack(binary(m)) for m in hri_episode("cooperative-left", env=1)]
    for _ in range(20):
        for m in msgs:
            d.z.put("cep/1/state", m)
    d.stop()
    assert not crashed
    assert d.counters["samples_in"] == 20 * len(msgs)
    assert d.counters["feedback_out"] == len(msgs)


FAULTS_PROBE = """
import resource, sys
import numpy as np
from cep_supervisor.service.daemon import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "kept" else None
counts = []
for _ in range(20):  # what a batch's decoding does: a few MiB of columns, made and freed
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    blocks = [np.ones(1 << 18) for _ in range(6)]
    del blocks
    counts.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(kept, sorted(counts[5:])[7])
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_the_daemon_keeps_freed_memory_for_the_next_input():
    """A process that makes and frees a few MiB at a time (a batch's columns) has them faulted
    in anew each time under glibc's own rule, and not once `serve` has tuned it (each in a
    process of its own: the setting is the process's). The minor page faults are counted,
    not timed; the user's own MALLOC_*_ settings are left as they are."""

    def faults(mode, **env):
        cmd = [sys.executable, "-c", FAULTS_PROBE, mode]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True,
                             env={**os.environ, **env})  # fmt: skip
        kept, median = out.stdout.split()
        return kept, int(median)

    by_default = faults("default")
    assert by_default[1] > 1000  # (12 MiB a round: some 3,000 pages)
    assert faults("kept") == ("True", 0)
    assert faults("kept", MALLOC_TRIM_THRESHOLD_="131072")[0] == "False"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_serve_keeps_freed_memory_only_when_asked_and_says_so():
    """`serve --keep-freed-memory` tunes the allocator and its `started` line says it did;
    without the option it is left alone and the line says that."""

    def started(*options):
        port = free_port()
        cmd = serve_command("--log-level", "info", "--listen", f"tcp/127.0.0.1:{port}", *options)
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            for line in proc.stderr:
                if '"started"' in line:
                    return json.loads(line)
        finally:
            proc.terminate()
            proc.communicate(timeout=30)
        raise AssertionError("no started line")

    assert started("--keep-freed-memory")["freed_memory_kept"] is True
    assert started()["freed_memory_kept"] is False
