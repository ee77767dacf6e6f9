"""The intake's plain form (msgpack bytes decoded by msgspec, a run's fields joined into batch
columns) answers every state exactly as the full check does (`parse_state` on the decoded
map, one state at a time): the same feedback bytes, errors, warnings, events and counters,
whatever the mix of forms."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from conftest import HEADER, clock_model, condition

from cep_supervisor import Supervisor, compile_model, load_model
from cep_supervisor.adapters.sim.scripted import SCENARIOS, hri_episode
from cep_supervisor.service import protocol as P
from cep_supervisor.service.answer import Result
from cep_supervisor.service.intake import decode_states
from cep_supervisor.service.session import Session


def binary(msg: dict) -> dict:
    """A state with its fields in the binary array form (as the simulation sends them)."""
    fields = {k: P.encode_array(np.asarray(v, dtype=np.float64)) for k, v in msg["fields"].items()}
    return dict(msg, fields=fields)


def session() -> Session:
    return Session(Supervisor(load_model("hri_disassembly")))


def described(result: Result) -> tuple:
    def err(e):
        return None if e is None else (e.code, e.detail, e.seq, e.env)

    feedback = None if result.feedback is None else P.pack(result.feedback)
    return feedback, err(result.error), [err(w) for w in result.warnings], P.pack(result.events)


def reference(
    entries: list[tuple[str, object]], limits: P.Limits | None = None, s: Session | None = None
) -> tuple[list[tuple], Counter]:
    """The full check of every state (its decoded map), one at a time."""
    s = s or session()
    out = []
    for key_env, msg in entries:
        (result,) = s.admit(decode_states([(key_env, msg)], limits)).results
        out.append(described(result))
    return out, s.counters


def answered(s: Session, entries, limits=None) -> list[Result]:
    """The states as the daemon takes them in: msgpack bytes, one run."""
    return s.admit(decode_states([(k, P.pack(m)) for k, m in entries], limits)).results


def variant(msg: dict, rng: np.random.Generator) -> dict:
    """The state, or one of the ways a state may leave the plain form or be wrong."""
    kind = rng.integers(0, 60)  # a variant one time in four
    fields = dict(msg["fields"])
    if kind == 0:
        return dict(msg, seq=msg["seq"] - 1)  # a repeat
    if kind == 1:
        return dict(msg, seq=msg["seq"] + 2)  # a gap (then the next one repeats)
    if kind == 2:
        return dict(msg, action=[0.0])  # an action of the wrong length
    if kind == 3:
        return dict(msg, t=int(msg["t"]))  # a whole-number t: the full check
    if kind == 4:
        fields["force"] = None  # nil: missing data
        return dict(msg, fields=fields)
    if kind == 5:
        del fields["keypoints"]  # another set of fields
        return dict(msg, fields=fields)
    if kind == 6:
        fields["tcp"] = P.encode_array(np.zeros(2))  # another shape
        return dict(msg, fields=fields)
    if kind == 7:
        fields["tcp"] = dict(fields["tcp"], data=fields["tcp"]["data"][:-8])  # short data
        return dict(msg, fields=fields)
    if kind == 8:
        return dict(msg, v=True)
    if kind == 9:
        return dict(msg, env=f"{msg['env']}x")  # not the key's environment
    if kind == 10:
        return dict(msg, seq=float(msg["seq"]))  # a whole float: accepted by the full check
    if kind == 11:
        return dict(msg, reset=True)
    if kind == 12:
        fields["progress"] = float(P.decode_native(fields["progress"]))  # a plain number
        return dict(msg, fields=fields)
    if kind == 13:
        del msg["t"]
        return msg
    if kind == 14:
        return dict(msg, fields={k: P.decode_native(v).tolist() for k, v in fields.items()})
    return msg


@pytest.mark.parametrize("seed, order", [(0, "random"), (1, "random"), (2, "round"), (3, "round")])
def test_plain_states_are_answered_as_the_full_check_answers_them(seed, order, monkeypatch):
    """order: "random" interleaves the environments at random (short runs of distinct
    environments), "round" takes them in turn (runs of all of them, as a streaming fleet)."""
    rng = np.random.default_rng(seed)
    streams = []  # one environment each, ints and strings
    for i, name in enumerate(list(SCENARIOS) * 5):
        env = i if i % 2 else f"e{i}"
        msgs = [binary(m) for m in hri_episode(name, env=env, wait=5 + i, episode=i % 3)]
        streams.append([dict(m, action=[0.0, 0.0]) if i % 3 else m for m in msgs])
    entries = []
    while any(streams):  # interleaved, each environment in its order
        live = [s for s in streams if s]
        for stream in [live[rng.integers(len(live))]] if order == "random" else live:
            for _ in range(rng.integers(1, 4) if order == "random" else 1):
                if stream:
                    m = stream.pop(0)
                    entries.append((str(m["env"]), variant(dict(m), rng)))
    expected, expected_counters = reference(entries)

    full_checks = []
    parse = P.parse_state
    monkeypatch.setattr(P, "parse_state", lambda *a: full_checks.append(1) or parse(*a))
    s, got, k = session(), [], 0
    while k < len(entries):  # in micro-batches of any size, as the daemon's queue gives them
        size = int(rng.integers(1, 80))
        got += [described(r) for r in answered(s, entries[k : k + size])]
        k += size
    assert got == expected
    assert s.counters == expected_counters
    assert len(full_checks) < len(entries) / 2  # most states took the columns
    assert sum(fb is not None for fb, *_ in got) > len(entries) / 2


def list_variant(msg: dict, rng: np.random.Generator) -> dict:
    """The state with its fields as lists (a hand-written client's form), or one of the ways
    such a state's lists may differ from the last one's, or be wrong."""
    fields = {k: P.decode_native(v).tolist() for k, v in msg["fields"].items()}
    kind = rng.integers(0, 24)
    if kind == 0:
        fields["tcp"] = [float("nan"), float("inf"), -0.0]  # any float64 is a value
    elif kind == 1:
        fields["tcp"] = [0, 0.5, 1]  # ints in a list
    elif kind == 2:
        fields["tcp"] = [0.1, None, 0.3]  # nil in a list
    elif kind == 3:
        fields["keypoints"] = fields["keypoints"][:-1] + [fields["keypoints"][-1][:2]]  # ragged
    elif kind == 4:
        fields["force"] = []  # empty
    elif kind == 5:
        fields["force"] = [[[[[[0.5]]]]]]  # nested past the dimensions allowed
    elif kind == 6:
        fields["force"] = [True, 0.5, 0.5]  # a bool is no number
    elif kind == 7:
        fields["force"] = [0.5] * 5000  # long: read by the full check's rule
    elif kind == 8:
        fields["target"] = [[0.1, 0.2]]  # another shape
    elif kind == 9:
        fields["keypoints"] = P.encode_array(np.asarray(fields["keypoints"]))  # a mix of forms
    return dict(msg, fields=fields)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_states_with_lists_are_answered_as_the_full_check_answers_them(seed):
    """States whose fields are lists, lone (as a lock-step agent sends them) and in runs: a
    layout seen before is read in place (`intake._Template`), every other one decoded; the
    answers are the full check's, one by one."""
    rng = np.random.default_rng(seed)
    streams = [
        [list_variant(m, rng) for m in hri_episode(name, env=f"l{i}", wait=5 + i)]
        for i, name in enumerate(list(SCENARIOS) * 2)
    ]
    entries = []
    while any(streams):
        live = [s for s in streams if s]
        m = live[rng.integers(len(live))].pop(0)
        entries.append((str(m["env"]), m))
    expected, expected_counters = reference(entries)
    s, got, k = session(), [], 0
    while k < len(entries):
        size = 1 if rng.random() < 0.7 else int(rng.integers(2, 20))
        got += [described(r) for r in answered(s, entries[k : k + size])]
        k += size
    assert got == expected
    assert s.counters == expected_counters
    assert sum(fb is not None for fb, *_ in got) > len(entries) / 2


def test_lists_of_a_layout_seen_before_are_read_in_place(monkeypatch):
    """Lone states (and runs of states) whose fields are lists in the layout of one seen
    before are compared with it and read in place: no list is decoded again."""
    msgs = [
        dict(m, fields={k: P.decode_native(v).tolist() for k, v in binary(m)["fields"].items()})
        for m in hri_episode("cooperative-left", env="lone")[:5]
    ]
    lists = sum(type(v) is list for v in msgs[0]["fields"].values())
    decoded = []
    decode = P.decode_array
    monkeypatch.setattr(P, "decode_array", lambda *a, **k: decoded.append(1) or decode(*a, **k))
    s = session()
    answered(s, [("lone", msgs[0])])  # (the first of its layout: decoded and checked)
    decoded.clear()
    for m in msgs[1:4]:
        (r,) = answered(s, [("lone", m)])
        assert r.feedback is not None
    assert decoded == []
    run = answered(s, [(f"r{e}", dict(msgs[4], env=f"r{e}")) for e in range(4)])
    assert all(r.feedback is not None for r in run)
    assert len(decoded) <= lists  # (at most the run's first row: not each row's)


def test_plain_states_of_one_environment_take_one_tick_each():
    """Two states of one environment in a call are two ticks, in order; the second is not a
    repeat of the first."""
    msgs = [binary(m) for m in hri_episode("cooperative-left", env=3)[:4]]
    results = answered(session(), [("3", m) for m in msgs])
    assert [r.feedback["seq"] for r in results] == [0, 1, 2, 3]
    assert all(r.error is None and not r.warnings for r in results)


def test_a_state_on_another_environment_key_is_rejected():
    msg = binary(hri_episode("cooperative-left", env=3)[0])
    (result,) = answered(session(), [("4", msg)])
    assert result.error.code == P.BAD_TYPE and "not the env '4' of the key" in result.error.detail


def in_calls(entries, sizes, limits=None, s: Session | None = None):
    """The states, as msgpack bytes, in calls of the given sizes."""
    s = s or session()
    got, k = [], 0
    for size in sizes:
        got += [described(r) for r in answered(s, entries[k : k + size], limits)]
        k += size
    return got, s.counters


def with_field(msg: dict, name: str, value, **changes) -> dict:
    return dict(msg, fields={**msg["fields"], name: value}, **changes)


def test_a_field_the_model_does_not_read_binds_no_shape_in_either_path():
    """An undeclared field the model does not read is not looked at: one environment's
    `extra` of shape (2,) (the full check) does not make another's (3,) (a plain state in
    the same call) bad_shape, nor its own later (2,)."""
    a = [binary(m) for m in hri_episode("cooperative-left", env="a")]
    b = [binary(m) for m in hri_episode("cooperative-right", env="b")]
    entries = [
        ("b", b[0]),
        ("a", with_field(a[0], "extra", [1.0, 2.0])),  # lists: the full check
        ("b", with_field(b[1], "extra", P.encode_array(np.ones(3)))),
        ("b", with_field(b[2], "extra", P.encode_array(np.ones(2)))),
    ]
    expected, counters = reference(entries)
    assert [e[1] and e[1][0] for e in expected] == [None, None, None, None]
    assert in_calls(entries, [1, 2, 1]) == (expected, counters)


@pytest.mark.parametrize(
    "shape, code",
    [([float("inf")], P.BAD_TYPE), ([1] * 65, P.TOO_LARGE), ([0, 10**18, 10**18], P.BAD_SHAPE)],
)
def test_a_malformed_binary_shape_is_an_error_that_costs_no_other_state(shape, code):
    good = [binary(m) for m in hri_episode("cooperative-left", env=1)[:6]]
    bad = binary(hri_episode("cooperative-left", env=2)[0])
    bad = with_field(bad, "tcp", {"dtype": "<f8", "shape": shape, "data": b""})
    entries = [("1", m) for m in good[:3]] + [("2", bad)] + [("1", m) for m in good[3:]]
    expected, counters = reference(entries)
    assert expected[3][1][0] == code and "fields.tcp" in expected[3][1][1]
    assert in_calls(entries, [len(entries)]) == (expected, counters)
    assert sum(fb is not None for fb, *_ in expected) == len(good)


def test_an_action_past_the_element_limit_is_too_large_on_both_paths():
    limits = P.Limits(max_array_elements=64)  # the keypoints, 17 x 3, fit
    msg = dict(binary(hri_episode("cooperative-left", env=1)[0]), action=[0.0] * 65)
    expected, counters = reference([("1", msg)], limits)
    assert expected[0][1][0] == P.TOO_LARGE
    assert in_calls([("1", msg)], [1], limits) == (expected, counters)


def test_an_observer_may_write_into_its_field_on_both_paths():
    model = compile_model(
        HEADER
        + clock_model(
            '[observations.O]\nobserver = "inplace_observer:centred"',
            condition("spread", "o.Spread > 1", reward=1, penalty=-1),
        )
    )
    states = [
        ("1", {"v": 1, "env": 1, "episode": 0, "step": 0, "seq": 0, "t": 0.0,
               "fields": {"v": P.encode_array(np.array([0.0, 1.0, 5.0]))}}),
        ("2", {"v": 1, "env": 2, "episode": 0, "step": 0, "seq": 0, "t": 0.0,
               "fields": {"v": P.encode_array(np.array([0.0, 1.0, 5.0]))}}),
    ]  # fmt: skip
    expected, counters = reference(states, s=Session(Supervisor(model)))
    assert all(fb is not None for fb, *_ in expected)
    assert in_calls(states, [2], s=Session(Supervisor(model))) == (expected, counters)


@pytest.mark.parametrize("form", ["plain", "lists"])
def test_states_of_distinct_environments_share_one_tick_in_either_form(form, monkeypatch):
    """The engine is vectorised over environments: 12 states of 12 environments in one call
    are one tick, whether they take the columns or the full check."""
    msgs = [hri_episode(name, env=i)[0] for i, name in enumerate(list(SCENARIOS) * 2)]
    if form == "plain":
        msgs = [binary(m) for m in msgs]
    s = session()
    ticks = []
    step = s.sup.step
    monkeypatch.setattr(s.sup, "step", lambda *a, **k: ticks.append(1) or step(*a, **k))
    if form == "plain":
        results = answered(s, [(str(m["env"]), m) for m in msgs])
    else:
        results = s.admit(decode_states([(str(m["env"]), m) for m in msgs])).results
    assert all(r.feedback is not None for r in results)
    assert len(ticks) == 1


def test_a_source_whose_fields_make_no_template_leaves_others_theirs(monkeypatch):
    """Lone states of one environment whose fields cannot be read in place (an int among
    float64s), of the same size as another's: that other environment's states of a layout
    seen before are still read in place, not decoded (before, the first environment's made
    every lone state of that size be decoded), and both are answered as the full check
    answers them."""
    msgs = [
        dict(m, fields={k: P.decode_native(v).tolist() for k, v in binary(m)["fields"].items()})
        for m in hri_episode("cooperative-left", env="good")[:6]
    ]
    odd = [
        dict(m, fields=g["fields"])
        for m, g in zip(hri_episode("cooperative-left", env="odd")[:6], msgs, strict=True)
    ]

    def packed(m: dict, int_first: bool) -> bytes:  # (a float64 as an int64: 9 bytes too)
        raw, fields = P.pack(m), P.pack(m["fields"])
        at, end = raw.index(fields), raw.index(fields) + len(fields)
        first = fields.index(b"\x91\xcb") + 1 if b"\x91\xcb" in fields else fields.index(b"\xcb")
        if int_first:
            fields = fields[:first] + b"\xd3" + (7).to_bytes(8, "big") + fields[first + 9 :]
        return raw[:at] + fields + raw[end:]

    s, full = session(), session()
    decoded = []
    decode = P.decode_array
    monkeypatch.setattr(P, "decode_array", lambda *a, **k: decoded.append(1) or decode(*a, **k))
    states = [(k, packed(m, k == "odd")) for g, o in zip(msgs, odd, strict=True)
              for k, m in (("good", g), ("odd", o))]  # fmt: skip
    for k, (env, raw) in enumerate(states):
        before = len(decoded)
        (got,) = s.admit(decode_states([(env, raw)])).results
        if env == "good" and k >= 2:
            assert len(decoded) == before, k  # (read in place: no list decoded)
        (want,) = full.admit(decode_states([(env, P.unpack(raw))])).results
        assert described(got) == described(want)
        assert got.feedback is not None
