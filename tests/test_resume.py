"""A daemon killed without warning (`kill -9`) and started again, over real Zenoh on loopback
in separate processes (docs/protocol.md, "Order, seq and episodes", and docs/deployment.md,
"Snapshots and --resume")."""

from __future__ import annotations

import dataclasses
import subprocess
import time

import pytest
from conftest import admit
from zenoh_helpers import client, daemon, free_port

from cep_supervisor import Supervisor, load_model
from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.service import snapshot as S
from cep_supervisor.service.client import SupervisorClient, SupervisorTimeout
from cep_supervisor.service.session import Session


def evaluated(c, state: dict, seconds: float = 30.0) -> dict:
    """The lock-step answer, asked again while the client's session reconnects."""
    deadline = time.monotonic() + seconds
    while True:
        try:
            return c.evaluate(state, timeout=1.0)
        except SupervisorTimeout:
            assert time.monotonic() < deadline, "no daemon answered"


def test_a_daemon_started_again_without_its_state_says_restarted():
    """Without --resume, the new daemon holds nothing of the episode under way: its first
    answer for the environment says `restarted` (and the status counts it); the next ones,
    and those of an environment that starts its episode afresh, do not."""
    port = free_port()
    ongoing = hri_episode("cooperative-left", env=7)
    fresh = hri_episode("cooperative-right", env=8)
    with daemon(port=port) as (proc, _), client(port) as c:
        for m in ongoing[:5]:
            assert "restarted" not in evaluated(c, m)
        proc.kill()  # no goodbye
        proc.wait()
        with daemon(port=port):
            c.wait_for_supervisor(timeout=20)
            first = evaluated(c, ongoing[5])
            assert first["restarted"] is True and first["seq"] == ongoing[5]["seq"]
            assert "restarted" not in evaluated(c, ongoing[6])
            assert "restarted" not in evaluated(c, fresh[0])
            (status,) = c.status(timeout=5)
            assert status["restarted"] == 1


def successor(c, dead: str, seconds: float = 60.0) -> dict:
    """The status of the daemon that took the place of the one whose Zenoh id was `dead`
    (whose liveliness token the client may still see until its link times out): its
    subscriptions are declared by then."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        found = [s for s in c.status(timeout=0.5) if s["zid"] != dead]
        if found:
            return found[0]
        time.sleep(0.05)
    raise AssertionError("no daemon took the place of the one killed")


def expected_feedback(messages):
    """What an uninterrupted session answers for these states, per (env, seq)."""
    from test_daemon import expected_feedback as uninterrupted

    return uninterrupted(messages)


SCENARIOS = ["cooperative-left", "switch-side", "collaborative-right", "wrong-way"]


def stream(c, episodes, ticks: range) -> dict:
    """Publish the episodes' states of these ticks, interleaved, and take each one's
    feedback: (env, seq) -> feedback."""
    sent = [e[k] for k in ticks for e in episodes if k < len(e)]
    for m in sent:
        c.publish(m)
    return {(m["env"], m["seq"]): c.feedback(m["env"], m["seq"], timeout=30) for m in sent}


@pytest.mark.parametrize("backend, every", [("numpy", "0.5"), ("numpy", "0"), ("compiled", "0.5")])
def test_kill_9_and_resume_answers_as_an_uninterrupted_run(tmp_path, backend, every):
    """A daemon that snapshots (every half second, or only at its start: then the whole
    recording is the tail) and records is killed mid-episode; started again with --resume,
    it answers the rest of every episode as a daemon that never died, to the byte: no
    answer differs, none says restarted, no seq gap. The recording it found is set aside."""
    episodes = [hri_episode(name, env=i) for i, name in enumerate(SCENARIOS)]
    want = expected_feedback([m for e in episodes for m in e])
    longest = max(map(len, episodes))
    snap, record = tmp_path / "state.snapshot", tmp_path / "run.mcap"
    args = ["--backend", backend, "--snapshot", str(snap), "--snapshot-every", every,
            "--record-flush", "0.1"]  # fmt: skip
    port = free_port()
    got = {}
    with daemon(*args, port=port, record=record) as (proc, _), client(port) as c:
        for env in range(len(episodes)):
            c.watch(env)
        time.sleep(0.3)
        got.update(stream(c, episodes, range(0, 25)))
        time.sleep(1.0)  # (a snapshot in between, where they are periodic)
        got.update(stream(c, episodes, range(25, 40)))
        time.sleep(0.5)  # the recording flushed to the file (--record-flush)
        (dead,) = c.status(timeout=5)
        proc.kill()  # mid-episode, no goodbye
        proc.wait()
        with daemon(*args, "--resume", port=port, record=record) as (again, _):
            successor(c, dead["zid"])
            after = stream(c, episodes, range(40, longest))
            (status,) = c.status(timeout=5)
    differing = [key for key, fb in after.items() if fb != want[key]]
    assert not differing, f"{len(differing)} answers differ after --resume: {differing[:5]}"
    assert len(after) == sum(len(e) - 40 for e in episodes)
    assert not any("restarted" in fb for fb in after.values())
    assert status["seq_gaps"] == 0 and status["restarted"] == 0
    assert all(got[key] == want[key] for key in got)  # (and before the kill, as always)
    assert (tmp_path / "run.1.mcap").exists() and record.exists()


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
@pytest.mark.parametrize("other", ["numpy", "compiled"])
def test_a_session_restored_from_its_snapshot_answers_as_if_it_went_on(backend, other):
    """A session's snapshot, through the file's bytes, restored into another session (of
    either executor): the rest of every episode is answered as the first session answers it,
    events and all; a session without it answers otherwise (and says restarted)."""
    model = load_model("hri_disassembly")
    episodes = [hri_episode(name, env=i) for i, name in enumerate(SCENARIOS)]
    ticks = [[e[k] for e in episodes if k < len(e)] for k in range(max(map(len, episodes)))]
    first = Session(Supervisor(model, backend=backend))
    for states in ticks[:30]:
        admit(first, states)
    payload = S.encode(S.of_session(first, model))
    restored, fresh = (Session(Supervisor(model, backend=other)) for _ in range(2))
    restored.restore(S.decode(payload, model, restored.sup.state_keys()).state)
    assert restored.sup.backend == other and restored.environments() == len(episodes)
    same = lost = 0
    for states in ticks[30:]:
        want = [(r.feedback, r.events) for r in admit(first, states)]
        same += want == [(r.feedback, r.events) for r in admit(restored, states)]
        unknown = [({k: v for k, v in r.feedback.items() if k != "restarted"}, r.events)
                   for r in admit(fresh, states)]  # fmt: skip
        lost += want != unknown  # (not only for the key)
    assert same == len(ticks) - 30 and lost > 0
    assert fresh.counters["restarted"] == len(episodes) and not restored.counters["restarted"]


def test_serve_resume_from_a_file_that_is_no_snapshot_for_it_does_not_start(tmp_path):
    """`serve --resume` from bytes that are no snapshot, or from another model's snapshot:
    exit status 2 and one line that names the file and what is wrong (nothing listens, no
    recording is made, the file is left as it was); --resume without --snapshot likewise, and
    --standby without --id."""
    from zenoh_helpers import serve_command

    model = load_model("hri_disassembly")
    other = tmp_path / "other.snapshot"
    changed = dataclasses.replace(model, sha256="f" * 64)  # (another text's)
    S.write(other, S.of_session(Session(Supervisor(changed, backend="numpy")), changed))
    junk = tmp_path / "junk.snapshot"
    junk.write_bytes(b"\x00not a snapshot")
    listen = ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    for path, reason in ((junk, "not msgpack"), (other, "it was taken with model")):
        run = subprocess.run(serve_command("--snapshot", str(path), "--resume", "--record",
                                           str(tmp_path / "r.mcap"), *listen),
                             capture_output=True, text=True, timeout=60)  # fmt: skip
        assert run.returncode == 2, run.stderr
        (line,) = [x for x in run.stderr.splitlines() if x.startswith("error:")]
        assert str(path) in line and reason in line
        assert not (tmp_path / "r.mcap").exists()
    run = subprocess.run(serve_command("--resume", *listen), capture_output=True, text=True,
                         timeout=60)  # fmt: skip
    assert run.returncode == 2 and "--snapshot" in run.stderr
    run = subprocess.run(serve_command("--standby", "--snapshot", str(junk), *listen),
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert run.returncode == 2 and "the same --id" in run.stderr
    assert junk.read_bytes() == b"\x00not a snapshot"  # (a refused snapshot is left as it was)


def _logged(proc, event: str, seconds: float = 60.0) -> None:
    """Wait for the daemon's log line of `event` (read on a thread of its own, line by line,
    from its stderr)."""
    import queue
    import threading

    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in iter(proc.stderr.readline, b"")],
                     daemon=True).start()  # fmt: skip
    deadline = time.monotonic() + seconds
    while True:
        line = lines.get(timeout=max(0.01, deadline - time.monotonic()))
        if f'"event": "{event}"'.encode() in line:
            return


def standby_takes_over(tmp_path, agent, active: list, standby: list) -> None:
    """A daemon (Zenoh options `active`) and a standby (`standby`) of the same --id share the
    snapshot and the recording; the standby serves nothing while the active one's token is
    there. `kill -9` of the active one mid-episode: the standby resumes from the files and
    answers the rest of every episode, to the client `agent()` opens, as a daemon that never
    died."""
    episodes = [hri_episode(name, env=i) for i, name in enumerate(SCENARIOS)]
    want = expected_feedback([m for e in episodes for m in e])
    longest = max(map(len, episodes))
    snap, record = tmp_path / "state.snapshot", tmp_path / "run.mcap"
    shared = ["--snapshot", str(snap), "--snapshot-every", "0.5", "--record-flush", "0.1",
              "--record", str(record)]  # fmt: skip
    with daemon(*shared, *active, sid="duo") as (proc, _):
        c = agent()
        with c, daemon(*shared, *standby, "--standby", "--log-level", "info",
                       sid="duo") as (second, _):  # fmt: skip
            c.wait_for_supervisor(timeout=20)
            for env in range(len(episodes)):
                c.watch(env)
            time.sleep(0.3)
            stream(c, episodes, range(0, 25))
            _logged(second, "standby")
            (status,) = c.status(timeout=5)  # (the active one alone answers)
            stream(c, episodes, range(25, 40))
            time.sleep(0.5)  # the recording flushed to the file
            proc.kill()
            proc.wait()
            successor(c, status["zid"])
            after = stream(c, episodes, range(40, longest))
            assert second.poll() is None
    differing = [key for key, fb in after.items() if fb != want[key]]
    assert not differing, f"{len(differing)} answers differ after the take-over"
    assert not any("restarted" in fb for fb in after.values())


def test_a_standby_takes_over_from_a_daemon_killed_mid_episode(tmp_path):
    """The standby connects to the active daemon and listens on an endpoint of its own; the
    agent connects to both."""
    active, standby = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    standby_takes_over(
        tmp_path,
        lambda: SupervisorClient(connect=[active, standby]),
        ["--listen", active],
        ["--listen", standby, "--connect", active],
    )
