"""The session (what the daemon and replay share): a bad sample is answered with its error and
costs no other environment its feedback (docs/protocol.md)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import HEADER, admit, admit_batch, clock_model, condition

from cep_supervisor import Supervisor, compile_model, load_model
from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.service import protocol as P
from cep_supervisor.service.client import SupervisorError, SupervisorTimeout, _reply_error
from cep_supervisor.service.intake import decode_batch
from cep_supervisor.service.session import Session


def hri_session() -> Session:
    return Session(Supervisor(load_model("hri_disassembly")))


def parsed(messages: list[dict]) -> list[dict]:
    """The messages as they arrive (through msgpack), each checked in full (a JSON Lines
    line's path)."""
    return [P.unpack(P.pack(m)) for m in messages]


@pytest.mark.parametrize(
    "key, value", [("seq", 2**63), ("seq", 1e300), ("episode", 2**63), ("step", -(2**62))]
)
def test_an_out_of_range_counter_is_rejected_and_the_others_answered(key, value):
    good = hri_episode("cooperative-left", env=1)[0]
    bad = dict(hri_episode("cooperative-left", env=2)[0], **{key: value})
    with pytest.raises(P.ProtocolError) as err:
        P.parse_state(P.unpack(P.pack(bad)))
    assert err.value.code == P.BAD_TYPE and key in err.value.detail
    P.pack(err.value.message())  # its error message goes on the wire
    (result,) = admit(hri_session(), parsed([good]))
    assert result.feedback is not None


def test_a_batch_row_with_an_out_of_range_seq_is_a_row_error():
    from test_daemon import batch_message

    states = [hri_episode("collaborative-left", env=i)[0] for i in range(3)]
    msg = dict(batch_message(states, [0, 1, 2]), seq=[0, 1e300, 0])
    batch = decode_batch(P.unpack(P.pack(msg)), "g")
    assert [(i, e.code, e.seq) for i, e in batch.errors.items()] == [(1, P.BAD_TYPE, None)]
    message, errors, _ = admit_batch(hri_session(), batch)
    assert message["env"] == [0, 2]
    P.pack(errors[0].message())


def test_booleans_are_not_counters_nor_versions():
    from test_daemon import batch_message

    states = [hri_episode("collaborative-left", env=i)[0] for i in range(2)]
    with pytest.raises(P.ProtocolError) as err:
        decode_batch(P.unpack(P.pack(dict(batch_message(states, [0, 1]), step=[True, 0]))), "g")
    assert err.value.code == P.BAD_TYPE
    with pytest.raises(P.ProtocolError) as err:
        P.parse_state(dict(states[0], v=True))
    assert err.value.code == P.BAD_VERSION


def undeclared_tcp_model():
    """A model without [fields], rewarding tcp[2] > 0.5: tcp's shape is fixed by its first
    successful tick."""
    return compile_model(
        HEADER
        + clock_model(
            '[observations.O.properties]\nZ = "tcp[2]"', condition("High", "o.Z > 0.5", reward=1)
        )
    )


def state(env, seq: int, tcp) -> dict:
    return {"v": 1, "env": env, "episode": 0, "step": seq, "seq": seq, "fields": {"tcp": tcp}}


def test_a_bad_first_sample_does_not_fix_a_field_shape_for_everyone():
    """A model without [fields]: a field's shape is each environment's own, so one
    environment's malformed samples, first or not, cannot get another rejected."""
    session = Session(Supervisor(undeclared_tcp_model()))
    # the malformed sample first, in the same micro-batch as a good one
    first = admit(session, parsed([state("bad", 0, [0.0, 1.0]), state(0, 0, [0.0, 0.0, 1.0])]))
    assert first[0].error is not None and first[0].feedback is None
    assert first[1].feedback is not None and first[1].feedback["reward"] == 1.0
    later = admit(session, parsed([state(0, 1, [0.0, 0.0, 1.0]), state("bad", 1, [0.0, 1.0])]))
    assert later[0].feedback is not None
    assert later[1].error.code == P.EVALUATION  # its own problem, whoever came first
    assert session.counters["feedback_out"] == 2
    # nil is missing data: in a fresh session it fits the shape the others fix in that tick
    fresh = Session(Supervisor(undeclared_tcp_model()))
    nil = admit(fresh, parsed([state("new", 0, None), state("other", 0, [0.0, 0.0, 1.0])]))
    assert [r.feedback is not None for r in nil] == [True, True]


def test_a_group_member_whose_first_row_was_bad_is_still_a_member():
    from test_daemon import batch_message

    session = hri_session()
    episodes = [hri_episode("collaborative-left", env=i) for i in range(3)]

    def batch(k, **over):
        msg = dict(batch_message([e[k] for e in episodes], [0, 1, 2]), **over)
        return decode_batch(P.unpack(P.pack(msg)), "g")

    message, errors, _ = admit_batch(session, batch(0, seq=[0, None, 0]))
    assert message["env"] == [0, 2] and [e.code for e in errors] == [P.NON_FINITE]
    message, errors, _ = admit_batch(session, batch(1))
    assert message["env"] == [0, 1, 2] and errors == []


def test_a_failed_tick_leaves_the_engine_as_it_was(monkeypatch):
    """A tick that fails (here: forced, after the paths of the trajectory constraints took
    this tick's point) leaves the engine as it was, so that its retry counts the point once;
    the session's sample-by-sample retry relies on it."""
    episode = hri_episode("cooperative-left", env=0)
    place = next(k for k, m in enumerate(episode) if m["fields"]["tcp"][1] <= -0.1) + 5

    def run(fail_at: int | None):
        sup = Supervisor(load_model("hri_disassembly"))
        out = []
        for k, m in enumerate(episode):
            fields = {n: np.asarray(v, dtype=float)[None] for n, v in m["fields"].items()}
            if k == fail_at:
                with monkeypatch.context() as patch:
                    patch.setattr(
                        sup.executor, "diagnose", lambda *a: (_ for _ in ()).throw(ValueError)
                    )
                    with pytest.raises(ValueError):
                        sup.step(fields, step=[m["step"]])
            fb = sup.step(fields, step=[m["step"]])
            out.append((float(fb.reward[0]), fb.fired(0)))
        return out, sup.executor.state.arrays

    plain, plain_state = run(None)
    assert any(f["condition"] == "Approach" for _, fired in plain[place:] for f in fired)
    retried, retried_state = run(place)
    assert retried == plain
    layout = Supervisor(load_model("hri_disassembly")).plan.layout
    for spec, value, retried_value in zip(layout.specs, plain_state, retried_state, strict=True):
        np.testing.assert_array_equal(retried_value, value, err_msg=str(spec.key))


def test_an_error_reply_that_zenoh_sent_is_a_timeout_or_a_transport_error():
    state = {"env": 3, "seq": 9}
    assert isinstance(_reply_error(b"Timeout", state), SupervisorTimeout)
    err = _reply_error(b"\x00\x01 no route", state)
    assert isinstance(err, SupervisorError) and err.code == "transport" and err.seq == 9
    daemon_said = P.ProtocolError(P.BAD_TYPE, "field 'step'", seq=9).message()
    assert _reply_error(P.pack(daemon_said), state).code == P.BAD_TYPE


def test_an_action_of_the_wrong_shape_is_bad_shape():
    from test_daemon import batch_message

    state = hri_episode("cooperative-left", env=1)[0]
    (result,) = admit(hri_session(), parsed([dict(state, action=[0.0] * 5)]))
    assert result.error.code == P.BAD_SHAPE and "dx, dy" in result.error.detail
    states = [hri_episode("collaborative-left", env=i)[0] for i in range(2)]
    with pytest.raises(P.ProtocolError) as err:
        decode_batch(dict(batch_message(states, [0, 1]), action=[0.0, 0.0]), "g")
    assert err.value.code == P.BAD_SHAPE
    wide = decode_batch(dict(batch_message(states, [0, 1]), action=[[0.0] * 3] * 2), "g")
    message, errors, _ = admit_batch(hri_session(), wide)
    assert message is None and [e.code for e in errors] == [P.BAD_SHAPE] * 2
    fine = decode_batch(dict(batch_message(states, [0, 1]), action=[[0.0] * 2] * 2), "g")
    assert admit_batch(hri_session(), fine)[0]["env"] == [0, 1]


def test_an_environment_is_its_key_whether_its_id_is_a_number_or_text():
    first, second = hri_episode("cooperative-left", env=4)[:2]
    results = admit(hri_session(), parsed([first, dict(second, env="4")]))
    assert [r.error for r in results] == [None, None]
    assert [r.warnings for r in results] == [[], []]  # one seq counter: 0 then 1, no gap
    assert results[1].feedback["env"] == "4"  # answered as it was named
    # and a batch group's members likewise
    from test_daemon import batch_message

    session = hri_session()
    episodes = [hri_episode("collaborative-left", env=i) for i in range(2)]
    for k, ids in enumerate(([0, 1], ["0", 1])):
        msg = batch_message([e[k] for e in episodes], ids)
        message, errors, _ = admit_batch(session, P.pack(msg))
        assert message["env"] == ids and errors == []


@pytest.mark.parametrize(
    "second",
    [
        {"env": 0, "seq": 1, "tcp": [0.0, 1.0]},  # the same one: the next micro-batch
        {"env": 0, "seq": 1, "tcp": 1.0},  # a number where a vector is fixed
    ],
)
def test_a_shape_fixed_within_one_call_rejects_a_later_sample_of_the_same_env(second):
    """An undeclared field's shape is fixed by its environment's first tick that evaluates
    it, which can be an earlier tick of the same call, after a later sample was admitted:
    that sample is still bad_shape, not evaluated with the field missing (or broadcast)."""
    first = state(0, 0, [0.0, 0.0, 1.0])
    results = admit(
        Session(Supervisor(undeclared_tcp_model())),
        parsed([first, state(second["env"], second["seq"], second["tcp"])]),
    )
    assert results[0].feedback is not None and results[0].feedback["reward"] == 1.0
    assert results[1].feedback is None and results[1].error.code == P.BAD_SHAPE
    assert "expected shape [3]" in results[1].error.detail


def test_each_environments_own_shapes_outlive_a_compaction_and_a_snapshot():
    """The shapes environments fixed for a field the model reads undeclared stay theirs when
    their rows are renumbered (an idle one forgotten, the rest compacted) and in a session
    restored from a snapshot's bytes: each is held to its own, not to the other's."""
    from cep_supervisor.service import snapshot as S

    def tcp(size: int) -> list[float]:
        return [0.0, 0.0, 1.0] + [0.0] * (size - 3)

    def answers(session, seq: int, a: int, b: int) -> list:
        results = admit(session, parsed([state("a", seq, tcp(a)), state("b", seq, tcp(b))]))
        return [r.error.detail if r.error else r.feedback["reward"] for r in results]

    model = undeclared_tcp_model()
    clock = [0.0]
    session = Session(Supervisor(model), idle_timeout=10.0, clock=lambda: clock[0])
    admit(session, parsed([state("gone", 0, tcp(5))]))  # row 0, forgotten below
    clock[0] = 5.0
    assert answers(session, 0, 3, 4) == [1.0, 1.0]  # a fixes [3], b fixes [4]
    clock[0] = 12.0
    assert session.forget_idle() == 1
    session.compact()  # a and b move up a row
    assert session.slots == {"a": 0, "b": 1}
    misfit = [f"field 'tcp': expected shape [{own}], got [{got}]" for own, got in ((3, 4), (4, 3))]
    assert answers(session, 1, 4, 3) == misfit
    assert answers(session, 1, 3, 4) == [1.0, 1.0]
    restored = Session(Supervisor(model))
    payload = S.encode(S.of_session(session, model))
    restored.restore(S.decode(payload, model, restored.sup.state_keys()).state)
    assert answers(restored, 2, 4, 3) == misfit
    assert answers(restored, 2, 3, 4) == [1.0, 1.0]


def test_nil_alone_does_not_fix_a_field_shape():
    """nil fits any shape: a first tick where an undeclared field is only nil leaves its shape
    open for the first real value."""
    session = Session(Supervisor(undeclared_tcp_model()))
    first, second = state(0, 0, [0.0, 0.0, 1.0]), state(0, 1, [0.0, 0.0, 1.0])
    first["fields"]["y"], second["fields"]["y"] = None, [1.0, 2.0]  # y: sent, not used
    results = [admit(session, parsed([m]))[0] for m in (first, second)]
    assert [r.error for r in results] == [None, None]
    assert results[1].feedback["reward"] == 1.0


def test_a_batch_of_the_wrong_shape_reports_no_gap_and_the_next_batch_does():
    """As for single states (`_admit`): a rejected sample's seq gap is not reported; the next
    accepted sample reports it, once."""
    from test_daemon import batch_message

    episodes = [hri_episode("collaborative-left", env=i) for i in range(2)]

    def batch(k: int, seq: int, tcp=None):
        msg = batch_message([e[k] for e in episodes], [0, 1])
        msg["seq"] = [seq, seq]
        if tcp is not None:
            msg["fields"]["tcp"] = {"dtype": "<f8", "shape": [2, 2], "data": tcp.tobytes()}
        return decode_batch(P.unpack(P.pack(msg)), "g")

    session = hri_session()
    message, errors, _ = admit_batch(session, batch(0, 0))
    assert message["env"] == [0, 1] and not errors
    message, errors, _ = admit_batch(session, batch(1, 2, tcp=np.zeros((2, 2))))
    assert message is None
    assert [(e.code, e.seq) for e in errors] == [(P.BAD_SHAPE, 2)] * 2
    assert session.counters["gaps"] == 0
    message, errors, _ = admit_batch(session, batch(1, 2))
    assert message["env"] == [0, 1]
    assert [(e.code, e.seq) for e in errors] == [(P.SEQ_GAP, 2)] * 2
    assert session.counters["gaps"] == 2
    assert session.counters[f"rejected:{P.BAD_SHAPE}"] == 2


def test_a_batch_that_fails_to_evaluate_reports_its_gap_once_as_single_states_do():
    """A property that is a vector, compared as a number: every tick is an evaluation error.
    A failed sample's seq is taken all the same (single states: at admission), so a gap in
    seq is reported once, in the batch form as in the single one."""
    model = compile_model(
        HEADER
        + clock_model(
            '[observations.O.properties]\nZ = "tcp"', condition("Z", "o.Z > 0.5", reward=1)
        )
    )
    states = [state(0, seq, [0.0, 0.0, 1.0]) for seq in (0, 2, 3)]
    single = Session(Supervisor(model))
    codes = [[r.error.code, [w.code for w in r.warnings]] for r in admit(single, parsed(states))]
    assert codes == [[P.EVALUATION, []], [P.EVALUATION, [P.SEQ_GAP]], [P.EVALUATION, []]]

    from test_daemon import batch_message

    batched = Session(Supervisor(model))
    reported = []
    for s in states:
        msg = dict(batch_message([dict(s, t=None, reset=False)], [0]))
        _, errors, _ = admit_batch(batched, P.pack(msg))
        reported.append(sorted(e.code for e in errors))
    assert reported == [[P.EVALUATION], [P.EVALUATION, P.SEQ_GAP], [P.EVALUATION]]
    assert batched.counters["gaps"] == single.counters["gaps"] == 1


NEAREST_MODEL = HEADER + clock_model(
    '[observations.O.properties]\nD = "min_distance(kp, p)"',
    condition("Near", "o.D < 0.5", reward=1),
)


def test_an_exception_of_any_kind_in_one_sample_costs_the_others_nothing():
    """A field of another rank (numpy's IndexError inside a kernel before this was checked)
    and a Python observer's KeyError on a field it lacks: each is that sample's
    evaluation_error, in every path (columns, samples, batches), and the others answered."""
    kp = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]

    def st(env, p, seq=0):
        return {"v": 1, "env": env, "episode": 0, "step": seq, "seq": seq,
                "fields": {"kp": kp, "p": p}}  # fmt: skip

    session = Session(Supervisor(compile_model(NEAREST_MODEL)))
    results = admit(session, [("1", st(1, 5.0)), ("0", st(0, [0.9, 0.9, 0.9]))])
    assert results[0].error.code == P.EVALUATION and "min_distance" in results[0].error.detail
    assert results[1].error is None and results[1].feedback["reward"] == 1.0
    (lone,) = admit(Session(Supervisor(compile_model(NEAREST_MODEL))), [("2", st(2, 5.0))])
    assert lone.error.code == P.EVALUATION and "min_distance" in lone.error.detail

    observed = compile_model(
        HEADER.replace('"test"', '"o"')
        + clock_model(
            '[observations.O]\nobserver = "inplace_observer:centred"',
            condition("Spread", "o.Spread > 0", reward=1),
        )
    )
    session = Session(Supervisor(observed))
    good = {"v": 1, "env": 0, "episode": 0, "step": 0, "seq": 0, "fields": {"v": [1.0, 2.0]}}
    bad = dict(good, env=1, fields={"w": [1.0, 2.0]})
    results = admit(session, [("1", bad), ("2", dict(bad, env=2))])  # no v at all
    assert [r.error.code for r in results] == [P.EVALUATION] * 2
    assert "KeyError" in results[0].error.detail
    (lone,) = admit(session, [("1", dict(bad, seq=1))])
    assert lone.error.code == P.EVALUATION
    (answered,) = admit(session, [("0", good)])
    assert answered.error is None and answered.feedback["reward"] == 1.0

    from test_daemon import batch_message

    session = Session(Supervisor(observed))
    msg = batch_message([dict(bad, t=None, reset=False)], [0])
    message, errors, _ = admit_batch(session, P.pack(msg))
    assert message is None and [e.code for e in errors] == [P.EVALUATION]


@pytest.mark.parametrize(
    "prop, fields",
    [
        ("min_distance(kp, p)", {"kp": None, "p": [0.0, 0.0, 0.0]}),
        ("min_distance(kp, p)", {"kp": [[0.0, 0.0, 0.0]], "p": None}),
        ("min_distance(kp, p)", {"kp": None, "p": None}),
        ("nearest(kp, p)[2]", {"kp": None, "p": None}),
        ("nearest(kp, p)[2]", {"kp": None, "p": [0.0, 0.0, 0.0]}),
        ("kp[0, 2]", {"kp": None}),  # indexing a field whose shape is not known yet
        ("min_distance(kp, p)", {"kp": P.encode_array(np.zeros((0, 3))), "p": [0.0, 0.0, 0.0]}),
    ],
)
def test_a_nil_field_before_its_shape_is_known_is_missing_not_an_error(prop, fields):
    model = compile_model(
        HEADER + clock_model(f'[observations.O.properties]\nD = "{prop}"',
                             condition("Near", "o.D < 0.5", reward=1))
    )  # fmt: skip
    msg = {"v": 1, "env": 0, "episode": 0, "step": 0, "seq": 0, "fields": fields}
    (result,) = admit(Session(Supervisor(model)), [("0", msg)])
    assert result.error is None and result.feedback["fired"] == []  # unknown: neither


@pytest.mark.parametrize(
    "value, code",
    [
        (["0.65", "0", "0.1"], P.BAD_TYPE),  # numpy would read these strings as numbers
        ([0.65, "0", 0.1], P.BAD_TYPE),
        ([True, False, True], P.BAD_TYPE),
        ([0.65, True, 0.1], P.BAD_TYPE),  # numpy would read true as 1.0
        ({"dtype": "<f8", "shape": "3", "data": bytes(24)}, P.BAD_TYPE),
        ({"dtype": "<f8", "shape": [3.0], "data": bytes(24)}, P.BAD_TYPE),
        ({"dtype": "<f8", "shape": [True], "data": bytes(8)}, P.BAD_TYPE),
        (["a", 0.0, 0.1], P.BAD_TYPE),  # strings numpy cannot read: the same code
        ([[1.0, "x"], [0.0, 0.0]], P.BAD_TYPE),
        ([10**400, 0.0, 0.0], P.BAD_TYPE),  # beyond float64 (JSON has such integers)
        ([[1.0, 2.0], [3.0]], P.BAD_SHAPE),  # numbers, but not an array
    ],
)
def test_an_array_of_anything_but_numbers_is_rejected(value, code):
    msg = state(0, 0, value)
    with pytest.raises(P.ProtocolError) as err:
        P.parse_state(msg)
    assert err.value.code == code and "fields.tcp" in err.value.detail
    # and the same through the session, which answers it on errors
    (result,) = admit(hri_session(), [("0", msg)])
    assert result.error.code == code
    P.parse_state(state(0, 0, [0.65, None, 1]))  # ints and nil (missing) are numbers


@pytest.mark.parametrize("env", [0.0, True, [0]])
def test_an_env_of_the_wrong_type_is_bad_type_not_missing(env):
    with pytest.raises(P.ProtocolError) as err:
        P.parse_state(state(env, 0, [0.0, 0.0, 0.0]))
    assert err.value.code == P.BAD_TYPE and "'env'" in err.value.detail
    with pytest.raises(P.ProtocolError) as err:
        P.parse_state({k: v for k, v in state(0, 0, [0.0]).items() if k != "env"})
    assert err.value.code == P.MISSING_FIELD


def test_a_batch_row_whose_field_is_nil_is_missing_there_not_a_bad_batch():
    """Nil is missing data (docs/protocol.md), not an error, in a batch's row as in a single
    state."""
    from test_daemon import batch_message

    episodes = [hri_episode("collaborative-left", env=i) for i in range(3)]
    rows = [e[5] for e in episodes]
    msg = batch_message(rows, [0, 1, 2])
    msg["fields"]["keypoints"] = [rows[0]["fields"]["keypoints"], None, None]
    batch = decode_batch(P.unpack(P.pack(msg)), "g")
    assert np.isnan(batch.fields["keypoints"][1:]).all()
    assert not np.isnan(batch.fields["keypoints"][0]).all()
    message, errors, _ = admit_batch(hri_session(), batch)
    assert errors == [] and message["env"] == [0, 1, 2]
    # the same rows as single states with keypoints nil answer the same
    singles = admit(
        hri_session(),
        parsed([rows[0]] + [dict(r, fields=dict(r["fields"], keypoints=None)) for r in rows[1:]]),
    )
    assert [r.feedback["reward"] for r in singles] == P.decode_native(message["reward"]).tolist()
    # a whole column of nil, after a batch fixed the field's shape: missing in every row
    msg = batch_message([e[6] for e in episodes], [0, 1, 2])
    msg["fields"]["keypoints"] = [None, None, None]
    session = hri_session()
    admit_batch(session, P.pack(batch_message(rows, [0, 1, 2])))
    message, errors, _ = admit_batch(session, P.pack(msg))
    assert errors == [] and message["env"] == [0, 1, 2]
    msg["fields"]["keypoints"] = [[[0.0, 1.0]], None, [1.0]]  # ragged: still not an array
    with pytest.raises(P.ProtocolError) as err:
        decode_batch(P.unpack(P.pack(msg)), "g")
    assert err.value.code == P.BAD_SHAPE


def test_states_an_adapter_formed_are_admitted_as_their_packed_form_is():
    """`intake.sample_columns` (an adapter's own StateSamples, without msgpack) answers what
    `decode_states` of the same states packed answers: every row's feedback, error and
    warning, on runs of one and of several states, with fields missing, nil, an action, a
    reset, and states past the limits (which go the wire's way, for its error)."""
    from cep_supervisor.service.intake import decode_states, sample_columns

    states = [P.parse_state(m) for m in hri_episode("cooperative-left", env=3)[:40]]
    spoiled = list(states)
    first = states[5]
    spoiled[5] = P.StateSample(first.env, first.episode, first.step, first.seq, None,
                               {k: v for k, v in list(first.fields.items())[1:]})  # fmt: skip
    nil = dict(states[6].fields, **{next(iter(states[6].fields)): np.array(np.nan)})
    spoiled[6] = P.StateSample(3, states[6].episode, states[6].step, states[6].seq, 1.5, nil,
                               np.array([0.1, -0.2, 0.0]), True)  # fmt: skip
    spoiled[9] = P.StateSample(3, 0, 9, states[9].seq, float("inf"), states[9].fields)
    big = np.zeros((P.Limits().max_array_elements + 1,))
    spoiled[12] = P.StateSample(3, 0, 12, states[12].seq, None, {"tcp": big})
    spoiled[13] = P.StateSample(3, 0, 13, states[12].seq, None, states[13].fields)  # a repeat

    def answers(session, columns):
        results = session.admit(columns).results
        return [(r.feedback, r.events, r.error and r.error.message(),
                 [w.message() for w in r.warnings]) for r in results]  # fmt: skip

    for runs in ([[s] for s in spoiled], [spoiled[:20], spoiled[20:]]):
        direct, packed = hri_session(), hri_session()
        for run in runs:
            wire = [(None, P.pack(P.state_message(s.env, s.episode, s.step, s.seq, s.fields,
                                                  t=s.t, action=s.action, reset=s.reset)))
                    for s in run]  # fmt: skip
            assert answers(direct, sample_columns(run)) == answers(packed, decode_states(wire))
    assert sum(r[2] is not None for r in answers(hri_session(), sample_columns(spoiled))) >= 3


# ------------------------------------------------------------------ restarted: state it lacks
def test_a_first_contact_in_the_middle_of_an_episode_says_restarted():
    """The session holds nothing of an environment it first hears from at step 5: that one
    answer says so (and is counted); an episode's start (step 0, or a reset) and every later
    answer are as they always were, without the key."""
    episode = hri_episode("cooperative-left", env=1)
    session = hri_session()
    results = admit(session, parsed(episode[5:9]))
    assert [r.feedback.get("restarted") for r in results] == [True, None, None, None]
    assert list(results[0].feedback)[-1] == "restarted"  # after every key of the schema
    assert session.counters["restarted"] == 1
    for start in (episode[0], dict(episode[7], env=2, reset=True)):
        fresh = hri_session()
        (result,) = admit(fresh, parsed([start]))
        assert "restarted" not in result.feedback and fresh.counters["restarted"] == 0
    # what is left unsaid is byte for byte the answer of a session that heard it all
    whole = hri_session()
    want = admit(whole, parsed(episode[:9]))[6].feedback
    got = admit(hri_session(), parsed([episode[6]]))[0].feedback
    assert got.pop("restarted") is True and set(got) == set(want)


def test_a_rejected_first_sample_is_contact_and_a_forgotten_environment_is_none():
    """A first sample the checks reject reached the session (it saw the episode begin), so
    the next is no restart; one forgotten for its silence is a stranger again."""
    now = [0.0]
    session = Session(Supervisor(load_model("hri_disassembly")), idle_timeout=10,
                      clock=lambda: now[0])  # fmt: skip
    episode = parsed(hri_episode("cooperative-left", env=4))
    bad = dict(episode[0], fields={**episode[0]["fields"], "tcp": [1.0, 2.0]})
    first, second = admit(session, [bad, episode[1]])
    assert first.error.code == P.BAD_SHAPE and "restarted" not in second.feedback
    now[0] = 11.0
    assert session.forget_idle() == 1
    (again,) = admit(session, [episode[2]])
    assert again.feedback["restarted"] is True and session.counters["restarted"] == 1


def test_a_batch_lists_its_restarted_environments():
    from test_daemon import batch_message

    from cep_supervisor.service.documents import batch_rows

    states = [hri_episode("collaborative-left", env=i)[k] for i, k in ((0, 0), (1, 3), (2, 0))]
    session = hri_session()
    message, errors, _ = admit_batch(session, batch_message(states, [0, 1, 2]))
    assert message["restarted"] == [1] and not errors
    assert [r.get("restarted") for r in batch_rows(message)] == [None, True, None]
    nexts = [hri_episode("collaborative-left", env=i)[k + 1] for i, k in ((0, 0), (1, 3), (2, 0))]
    message, _, _ = admit_batch(session, batch_message(nexts, [0, 1, 2]))
    assert "restarted" not in message and session.counters["restarted"] == 1
