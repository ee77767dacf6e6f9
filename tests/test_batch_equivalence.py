"""Evaluating N environments in one batch gives the feedback of N single-environment runs."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cep_supervisor import Supervisor, load_model
from cep_supervisor.adapters.sim.scripted import TARGET_LEFT_WORKER, TCP_START, skeleton
from cep_supervisor.service import documents as D

pytestmark = pytest.mark.usefixtures("backend")  # on both executors

MODEL = load_model("hri_disassembly")


def random_streams(seed: int, n: int, ticks: int):
    """Random but plausible HRI samples: walks of the TCP, the worker moving between spots,
    tracking lost now and then, mode switches and episode resets."""
    rng = np.random.default_rng(seed)
    streams = []
    for _ in range(n):
        tcp = TCP_START.copy()
        side = "behind"
        mode = float(rng.integers(2))
        episode, step = 0, 0
        stream = []
        for _ in range(ticks):
            if rng.random() < 0.03:
                episode, step, tcp = episode + 1, 0, TCP_START.copy()
            if rng.random() < 0.08:
                side = str(rng.choice(["behind", "left", "right"]))
            if rng.random() < 0.02:
                mode = 1.0 - mode
            prev = tcp.copy()
            tcp = tcp + np.array([*rng.normal(0, 0.006, 2), 0.0]) * (rng.random() < 0.8)
            kp = skeleton(side, rng, 0.02)
            if rng.random() < 0.1:
                kp[:] = np.nan  # tracking lost
            fields = {
                "tcp": tcp,
                "tcp_prev": prev,
                "force": rng.normal(0, 1, 3),
                "keypoints": kp,
                "target": TARGET_LEFT_WORKER,
                "hri_mode": mode,
                "progress": 0.0,
                "t_ep": step / 1000,
            }
            stream.append((fields, step, episode))
            step += 1
        streams.append(stream)
    return streams


def digest(fb, i):
    msg = D.feedback_map(fb, i)
    del msg["env"]
    return msg


def events_of(fb, row):
    return [(e.kind, e.element, e.name, e.episode, e.step) for e in fb.events() if e.env == row]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31), n=st.integers(1, 6), ticks=st.integers(1, 80))
def test_batch_equals_single_runs(seed, n, ticks):
    streams = random_streams(seed, n, ticks)
    batch = Supervisor(MODEL, n_envs=n)
    singles = [Supervisor(MODEL, n_envs=1) for _ in range(n)]
    for k in range(ticks):
        rows = [s[k] for s in streams]
        fields = {name: np.stack([r[0][name] for r in rows]) for name in rows[0][0]}
        fb = batch.step(fields, step=[r[1] for r in rows], episode=[r[2] for r in rows])
        for i, (f, step, episode) in enumerate(rows):
            one = singles[i].step(
                {k2: np.asarray(v)[None] for k2, v in f.items()}, step=[step], episode=[episode]
            )
            assert digest(fb, i) == digest(one, 0), (k, i)
            assert events_of(fb, i) == events_of(one, 0), (k, i)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31),
    n=st.integers(2, 6),
    ticks=st.integers(1, 50),
    order=st.randoms(use_true_random=False),
)
def test_subsets_in_any_order_equal_single_runs(seed, n, ticks, order):
    """Environments arriving in varying subsets (as the daemon sees them) change nothing: in
    any order (rows by index), as ascending runs (rows by slice) or all of them."""
    streams = random_streams(seed, n, ticks)
    shared = Supervisor(MODEL, n_envs=1)  # grows as environments appear
    singles = [Supervisor(MODEL, n_envs=1) for _ in range(n)]
    for k in range(ticks):
        envs = list(range(n))
        order.shuffle(envs)
        start = 0
        while start < n:  # this tick's samples in random-sized groups of distinct environments
            size = order.randint(1, n - start)
            part, start = envs[start : start + size], start + size
            rows = [streams[e][k] for e in part]
            fields = {name: np.stack([r[0][name] for r in rows]) for name in rows[0][0]}
            fb = shared.step(
                fields, step=[r[1] for r in rows], episode=[r[2] for r in rows], env=part
            )
            for j, e in enumerate(part):
                f, step, episode = streams[e][k]
                one = singles[e].step(
                    {k2: np.asarray(v)[None] for k2, v in f.items()}, step=[step], episode=[episode]
                )
                assert digest(fb, j) == digest(one, 0), (k, e)
                assert events_of(fb, j) == events_of(one, 0), (k, e)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31), n=st.integers(2, 5))
def test_scripted_episodes_batched_equal_single_runs(seed, n):
    """Whole scripted episodes (trajectory constraints included), staggered in one batch."""
    from cep_supervisor.adapters.sim.scripted import SCENARIOS, hri_episode

    rng = np.random.default_rng(seed)
    names = list(SCENARIOS)
    episodes = [
        hri_episode(
            names[int(rng.integers(len(names)))],
            seed=int(rng.integers(99)),
            noise=0.01,
            wait=int(rng.integers(5, 30)),
        )
        for _ in range(n)
    ]
    ticks = max(len(e) for e in episodes)
    batch = Supervisor(MODEL, n_envs=n)
    singles = [Supervisor(MODEL, n_envs=1) for _ in range(n)]
    for k in range(ticks):
        rows = [e[min(k, len(e) - 1)] for e in episodes]  # finished episodes repeat their end
        fields = {
            name: np.stack([np.asarray(r["fields"][name], dtype=float) for r in rows])
            for name in rows[0]["fields"]
        }
        fb = batch.step(fields, step=[k for _ in rows], episode=[0] * n)
        for i, r in enumerate(rows):
            one = singles[i].step(
                {k2: np.asarray(v, dtype=float)[None] for k2, v in r["fields"].items()},
                step=[k],
                episode=[0],
            )
            assert digest(fb, i) == digest(one, 0), (k, i)


def test_full_batches_and_partial_batches_mixed():
    """Ticks of all environments and ticks of some of them, alternating, change nothing."""
    from cep_supervisor.adapters.sim.scripted import hri_episode

    names = ["cooperative-left", "collaborative-right", "switch-side", "wrong-way"]
    streams = [
        [(m["fields"], m["step"], m["episode"]) for m in hri_episode(name, wait=5 + 7 * i)]
        for i, name in enumerate(names)
    ]
    mixed = Supervisor(MODEL, n_envs=4)
    singles = [Supervisor(MODEL, n_envs=1) for _ in range(4)]
    for k in range(120):
        envs = [0, 1, 2, 3] if k % 3 == 0 else [(k + 1) % 4, (k + 3) % 4]
        rows = [streams[e][min(k, len(streams[e]) - 1)] for e in envs]
        fields = {
            name: np.stack([np.asarray(r[0][name], dtype=float) for r in rows])
            for name in rows[0][0]
        }
        kwargs = {} if len(envs) == 4 else {"env": envs}
        fb = mixed.step(fields, step=[k] * len(envs), episode=[0] * len(envs), **kwargs)
        for j, (e, r) in enumerate(zip(envs, rows, strict=True)):
            one = singles[e].step(
                {k2: np.asarray(v, dtype=float)[None] for k2, v in r[0].items()},
                step=[k],
                episode=[0],
            )
            assert digest(fb, j) == digest(one, 0), (k, e)


def test_partial_batch_after_a_full_one_keeps_each_interval():
    """A situation that starts before its step (regression: state arrays once shared)."""
    from conftest import GATED, HEADER

    from cep_supervisor import compile_model

    model = compile_model(
        HEADER
        + GATED
        + """
[[solutions]]
situation = "Go"
step = "S"
"""
    )
    sup = Supervisor(model, n_envs=2)
    sup.step({"p": [-1.0, -1.0], "g": [0.0, 0.0]}, step=[0, 0])  # both rows, nothing active
    fb = sup.step({"p": [-1.0], "g": [1.0]}, step=[1], env=[0])  # Go starts, S cannot
    assert fb.active(0) == {"situations": ["Go"], "steps": []}
    fb = sup.step({"p": [-1.0], "g": [1.0]}, step=[2], env=[0])
    assert fb.active(0) == {"situations": ["Go"], "steps": []}
    assert [e.kind for e in fb.events() if e.element == "situation"] == []  # no second start


def test_a_feedback_keeps_what_it_says_after_later_ticks():
    """A tick of all rows works on the engine's own state arrays; a later tick of some rows
    writes into them in place: the first tick's Feedback still says what it said (intervals,
    messages, events), and the caller's step and episode arrays are left alone."""
    streams = random_streams(1, 2, 120)
    sup = Supervisor(MODEL, n_envs=2)

    def fields(rows):
        return {name: np.stack([r[0][name] for r in rows]) for name in rows[0][0]}

    def said(fb):
        return (
            fb.active_lists(),
            [D.feedback_map(fb, i) for i in (0, 1)],
            [events_of(fb, i) for i in (0, 1)],
        )

    for k in range(0, 118, 2):
        rows = [streams[0][k], streams[1][k]]
        step = np.array([r[1] for r in rows], dtype=np.float64)
        episode = np.array([r[2] for r in rows], dtype=np.int64)
        fb = sup.step(fields(rows), step=step, episode=episode)
        before, given = said(fb), (step.copy(), episode.copy())
        later = streams[1][k + 1]
        sup.step(fields([later]), step=[later[1] + 1000], episode=[later[2] + 7], env=[1])
        sup.reset([1])  # the next full tick starts env 1 afresh: a new episode for it
        assert said(fb) == before, k
        assert np.array_equal(step, given[0]) and np.array_equal(episode, given[1]), k


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31), n=st.integers(1, 6))
def test_batch_event_messages_are_the_events_as_messages(seed, n):
    """What the daemon publishes for a batch (built from columns) is `events()` as docs/protocol.md
    maps, in the same order: grouped by row, in level order within a row."""
    streams = random_streams(seed, n, 60)
    sup = Supervisor(MODEL, n_envs=n)
    ids = [f"e{i}" for i in range(n)]
    for k in range(60):
        rows = [s[k] for s in streams]
        fields = {name: np.stack([r[0][name] for r in rows]) for name in rows[0][0]}
        fb = sup.step(fields, step=[r[1] for r in rows], episode=[r[2] for r in rows])
        for skip in ((), ("update",)):
            want = [D.event_map(e, ids[e.env]) for e in fb.events(skip)]
            assert [e for row in D.event_maps(fb, ids, skip) for e in row] == want, (k, skip)


@pytest.mark.parametrize("detail", [True, False])
def test_a_large_batch_answers_as_its_lists_whatever_its_rows(detail):
    """A batch of 700 environments (past the 512 rows of msgpack's smallest array16 answers
    and the rows gathered by numpy), some of its rows rejected (a repeated seq, a step that is
    no number) and a field missing in some: its packed answer is byte for byte the packing of
    the per-row lists, and a batch without `reset` answers as one whose `reset` is all false."""
    from conftest import admit_batch

    from cep_supervisor.service import protocol as P
    from cep_supervisor.service.session import Session

    n, ticks = 700, 12
    streams = random_streams(7, n, ticks)
    rng = np.random.default_rng(7)
    sessions = [Session(Supervisor(MODEL)) for _ in range(3)]  # packed, lists, reset given
    for k in range(ticks):
        rows = [s[k] for s in streams]
        fields = {name: np.stack([r[0][name] for r in rows]) for name in rows[0][0]}
        fields["force"][rng.random(n) < 0.1] = np.nan  # missing in some rows
        seq = np.full(n, k)
        seq[rng.random(n) < 0.05] = max(k - 1, 0)  # repeats (none on the first tick)
        step = np.array([r[1] for r in rows], dtype=np.float64)
        step[rng.random(n) < 0.02] = np.nan  # rejected: not finite
        msg = P.batch_state_message(list(range(n)), [r[2] for r in rows], np.zeros(n), seq,
                                    fields, detail=detail)  # fmt: skip
        msg["step"] = P.encode_array(step)
        given = dict(msg, reset=[False] * n)
        del msg["reset"]
        packed, errors, _ = admit_batch(sessions[0], P.pack(msg), packed=True)
        lists, list_errors, _ = admit_batch(sessions[1], P.pack(msg))
        assert ("fired" in lists) == detail
        assert P.pack_map(packed) == P.pack(lists), k
        assert [e.message() for e in errors] == [e.message() for e in list_errors]
        again, again_errors, _ = admit_batch(sessions[2], P.pack(given))
        assert P.pack(again) == P.pack(lists), k
        assert [e.message() for e in again_errors] == [e.message() for e in errors]
    assert any(errors) and len(lists["env"]) < n  # rows were rejected, the rest answered
