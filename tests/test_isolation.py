"""One environment cannot change another's answers or the engine's memory through the fields
it sends (docs/architecture.md, "Field shapes"): a field's shape is the model's where it
declares it, each environment's own where it reads it undeclared, and nobody's where the
model does not read it. Each test runs on both executors."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import HEADER, admit, clock_model, condition
from test_session import parsed, state, undeclared_tcp_model

from cep_supervisor import Supervisor, compile_model, load_model
from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.service import protocol as P
from cep_supervisor.service.session import Session

pytestmark = pytest.mark.usefixtures("backend")


def answers(results) -> list:
    return [r.feedback if r.error is None else r.error.code for r in results]


def test_new_field_names_leave_no_trace_in_the_engine():
    """Fields the model does not read, under names never seen before, are not remembered:
    the engine's memory of names is the model's, however many a sender invents."""
    session = Session(Supervisor(load_model("hri_disassembly")))
    episode = hri_episode("cooperative-left", env=0)[:20]
    sent = []
    for k, msg in enumerate(episode):
        names = {f"junk{k}_{i}": [float(i)] * 8 for i in range(50)}
        sent += names
        (result,) = admit(session, parsed([dict(msg, fields={**msg["fields"], **names})]))
        assert result.error is None
    assert all(session.sup.field_shape(name) is None for name in sent)
    assert session.sup.field_shape("tcp") is not None  # (declared: the model's)


def test_an_unread_field_of_one_environment_binds_no_shape_for_another():
    """An extra field `dbg2` of shape [7] from one environment, then a scalar `dbg2` from
    another: the second is answered as if the first had never sent it."""
    a = hri_episode("cooperative-left", env=3)[:6]
    b = hri_episode("cooperative-right", env=13)[:6]
    lone = [dict(m, fields={**m["fields"], "dbg2": 1.0}) for m in b]
    alone = answers(admit(Session(Supervisor(load_model("hri_disassembly"))), parsed(lone)))
    session = Session(Supervisor(load_model("hri_disassembly")))
    mixed = []
    for ma, mb in zip(a, b, strict=True):
        ma = dict(ma, fields={**ma["fields"], "dbg2": [0.5] * 7})
        mb = dict(mb, fields={**mb["fields"], "dbg2": 1.0})
        mixed.append(answers(admit(session, parsed([ma, mb])))[1])
    assert mixed == alone
    assert all(isinstance(m, dict) for m in mixed)


def test_an_undeclared_field_s_shape_is_each_environment_s_own():
    """A model without [fields]: one environment's `tcp` of shape [1] or [4] gets nobody
    else bad_shape; each environment keeps the shape its first evaluated sample showed (a
    change is its own bad_shape), and a forgotten environment's shape goes with it."""
    clock = [0.0]
    session = Session(Supervisor(undeclared_tcp_model()), idle_timeout=10,
                      clock=lambda: clock[0])  # fmt: skip
    first = answers(admit(session, parsed([state("short", 0, [0.7]),
                                           state("long", 0, [0.0, 0.0, 0.7, 9.0]),
                                           state(0, 0, [0.0, 0.0, 1.0])])))  # fmt: skip
    assert first[0] == P.EVALUATION  # (tcp[2] of a [1]-vector: its own problem)
    assert first[1]["reward"] == 1.0 and first[2]["reward"] == 1.0
    later = answers(admit(session, parsed([state(1, 0, [0.0, 0.0, 1.0]),
                                           state("long", 1, [0.0, 0.0, 1.0]),
                                           state("short", 1, [0.0, 0.0, 1.0])])))  # fmt: skip
    assert later[0]["reward"] == 1.0
    assert later[1] == P.BAD_SHAPE  # "long" fixed [4] for itself
    assert later[2]["reward"] == 1.0  # "short" never had a sample evaluated
    clock[0] = 100.0
    assert session.forget_idle() == 4
    again = answers(admit(session, parsed([state("long", 0, [0.0, 0.0, 1.0])])))
    assert again[0]["reward"] == 1.0  # forgotten: its shape with it


HISTORY_MODEL = HEADER + clock_model(
    '[observations.O.properties]\nZ = "tcp[0] - first(tcp)[0]"',
    condition("Moved", "o.Z >= 0", reward=1),
)


def test_a_history_of_an_undeclared_field_is_not_reshaped_by_another_environment():
    """`first(tcp)` holds environment 0's [3]-vectors: environment 1's [2]-vector is its own
    evaluation_error, and environment 0's history (and answers) are untouched."""
    model = compile_model(HISTORY_MODEL)
    stream = [state(0, k, [0.1 * k, 0.0, 1.0]) for k in range(6)]
    alone = answers(admit(Session(Supervisor(model)), parsed(stream)))
    session = Session(Supervisor(model))
    mixed = []
    for k, msg in enumerate(stream):
        mixed.append(answers(admit(session, parsed([msg, state(1, k, [0.0, 1.0])]))))
    assert [m[0] for m in mixed] == alone
    assert {m[1] for m in mixed} == {P.EVALUATION}
    assert np.isfinite([a["reward"] for a in alone]).all()


GRADED_MODEL = HEADER + clock_model(
    '[observations.O.properties]\nZ = "tcp[0]"',
    condition("Graded", "o.Z > 0", reward="o.Z * 1e300"),
    condition("Always", "o.Z == o.Z", reward=1),
)


def test_a_graded_value_that_overflows_is_the_sample_s_evaluation_error():
    """A graded reward that overflows to inf is that sample's evaluation_error (not a
    sample silently unrewarded by that condition while the rest still fires), and the
    other environments of its tick are answered as they would be alone."""
    model = compile_model(GRADED_MODEL)
    big, fine = state(0, 0, [1e10, 0.0, 0.0]), state(1, 0, [2.0, 0.0, 0.0])
    (alone,) = answers(admit(Session(Supervisor(model)), parsed([fine])))
    got = answers(admit(Session(Supervisor(model)), parsed([big, fine])))
    assert got == [P.EVALUATION, alone]
    assert alone["reward"] == 2e300
    session = Session(Supervisor(model))
    (result,) = admit(session, parsed([big]))
    assert "overflows" in result.error.detail and "'Graded'" in result.error.detail
    (after,) = admit(session, parsed([state(0, 1, [2.0, 0.0, 0.0])]))
    assert after.feedback["reward"] == 2e300  # (the failed tick changed no state)
