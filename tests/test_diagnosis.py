"""Level III: every/once/terminate, consolidation, corrections; level II gating; episodes."""

import numpy as np
import pytest
from conftest import GATED, clock_model, condition

from cep_supervisor.engine import EvaluationError

SIT = GATED


def solution(conditions="", corrections=""):
    return (
        SIT
        + """
[[solutions]]
situation = "Go"
step = "S"
instances = { o = "O", s = "STEPS::S" }
"""
        + conditions
        + corrections
    )


cond = condition


def test_every_fires_each_evaluated_tick(driver):
    d = driver(solution(cond("pos", "o.P > 1", reward=1, penalty=-2)))
    rewards = [d.tick(p=p, g=1).reward[0] for p in (2, 0, 2, 3)]
    assert rewards == [1, -2, 1, 1]


def test_once_fires_at_most_once_per_solution_interval(driver):
    d = driver(solution(cond("pos", "o.P > 1", reward=5, penalty=-3, mode="once")))
    seq = [(2, 1), (2, 1), (0, 1), (0, 1), (2, 1), (2, 0), (2, 1), (0, 1)]
    fired = [(fb.reward[0], bool(fb.has_reward[0])) for fb in (d.tick(p=p, g=g) for p, g in seq)]
    # interval 1 (ticks 0-4): reward once at 0, penalty once at 2; tick 5 closes it (evaluated,
    # both already given); interval 2 from tick 6: both may fire again
    assert fired == [
        (5, True),
        (0, False),
        (-3, True),
        (0, False),
        (0, False),
        (0, False),
        (5, True),
        (-3, True),
    ]


def test_terminate_whichever_fires(driver):
    d = driver(
        solution(
            cond("goal", "o.P > 10", reward=20, terminate="success")
            + cond("crash", "o.P > 5", penalty=-50, terminate="failure")
        )
    )
    terms = [d.tick(p=p, g=1).terminate_name(0) for p in (7, 11, 3)]
    assert terms == [None, "success", "failure"]
    # samples after a terminate in the same episode are diagnosed as usual
    assert d.tick(p=11, g=1).terminate_name(0) == "success"


def test_terminate_failure_beats_success(driver):
    d = driver(
        solution(
            cond("goal", "o.P > 1", reward=1, terminate="success")
            + cond("crash", "o.P > 2", reward=1, terminate="failure")
        )
    )
    assert d.tick(p=3, g=1).terminate_name(0) == "failure"


@pytest.mark.parametrize(
    "values,expected",
    [
        ((1, 1), 1),  # all equal: that value
        ((1, -2), -2),  # the largest absolute value
        ((20, -2), 20),
        ((5, -5), -5),  # a tie between +x and -x gives -x
        ((-5, 5), -5),
        ((3, -3, 1), -3),
    ],
)
def test_consolidation(driver, values, expected):
    # rewards are given when "o.P >= 0" holds, penalties when "o.P < 0" is violated
    conds = "".join(
        cond(f"c{i}", "o.P >= 0", reward=v) if v > 0 else cond(f"c{i}", "o.P < 0", penalty=v)
        for i, v in enumerate(values)
    )
    d = driver(solution(conds))
    fb = d.tick(p=1, g=1)  # positives satisfied, negatives violated: all fire
    assert len(fb.fired(0)) == len(values)
    assert fb.reward[0] == expected and fb.has_reward[0]


def test_nothing_fired_is_zero_without_reward(driver):
    d = driver(solution(cond("c", "o.P > 0", reward=1)))
    fb = d.tick(p=-1, g=1)
    assert fb.reward[0] == 0 and not fb.has_reward[0] and fb.fired(0) == []


def test_conditions_run_once_more_on_the_closing_tick(driver):
    d = driver(solution(cond("seen", "o.P >= 0", reward=1)))
    out = [bool(d.tick(p=1, g=g).has_reward[0]) for g in (1, 1, 0, 0, 1)]
    # the tick on which the situation ends is evaluated; the one after is not
    assert out == [True, True, True, False, True]


CORR = """
  [[solutions.corrections]]
  name = "push"
  when = "o.P > 0"
  for = 3
  hint = { w = -1 }
  magnitude = { w = 0.5 }
"""


def test_correction_needs_for_consecutive_ticks(driver):
    d = driver(solution(corrections=CORR))
    hints = [int(d.tick(p=p, g=1).hint[0, 1]) for p in (1, 1, 1, 1, -1, 1, 1, None, 1, 1, 1)]
    # count 1,2,3(hint),4(hint), reset, 1,2, unknown resets, 1,2,3(hint)
    assert hints == [0, 0, -1, -1, 0, 0, 0, 0, 0, 0, -1]


def test_correction_vector_and_executed_action(driver):
    d = driver(solution(corrections=CORR.replace("for = 3", "for = 1")))
    fb = d.tick(p=1, g=1)
    assert fb.hint[0].tolist() == [0, -1]
    assert fb.correction[0].tolist() == [0.0, -0.5]
    executed = fb.apply(np.array([[0.3, 0.9]]), d.sup.action_low, d.sup.action_high)
    assert executed.tolist() == [[0.3, -0.5]]  # hinted component replaced, the other kept


def test_hint_without_magnitude_does_not_change_the_action(driver):
    d = driver(
        solution(
            corrections=CORR.replace("for = 3", "for = 1").replace(
                "  magnitude = { w = 0.5 }\n", ""
            )
        )
    )
    fb = d.tick(p=1, g=1)
    assert fb.hint[0].tolist() == [0, -1] and fb.correction[0].tolist() == [0.0, 0.0]
    assert fb.apply(np.array([[0.3, 0.9]]), -1, 1).tolist() == [[0.3, 0.9]]


def test_a_correction_to_zero_replaces_the_action_and_says_so(driver):
    """magnitude = 0 corrects the component to 0: `corrected` tells it from a hint without a
    magnitude (the action kept), in the engine and on the wire, and a client over the wire
    executes it the same."""
    from cep_supervisor.service import documents as D
    from cep_supervisor.service import protocol as P

    d = driver(solution(corrections=CORR.replace("for = 3", "for = 1").replace("0.5", "0")))
    fb = d.tick(p=1, g=1)
    assert fb.hint[0].tolist() == [0, -1] and fb.correction[0].tolist() == [0.0, 0.0]
    assert fb.corrected[0].tolist() == [False, True]
    assert fb.apply(np.array([[0.3, 0.9]]), -1, 1).tolist() == [[0.3, 0.0]]
    message = P.unpack(P.pack(D.feedback_map(fb, 0, seq=0)))
    assert message["corrected"] == [False, True]
    assert str(message["correction"][1]) == "0.0"  # not -0.0
    wire = D.FeedbackColumns(messages=[message])
    assert wire.corrected.tolist() == [[False, True]]
    batch = P.unpack(P.pack_map(D.batch_map([(fb, [7], [0])], "g", True, True)))
    assert D.FeedbackColumns(batch=batch).corrected.tolist() == [[False, True]]
    assert D.batch_rows(batch)[0]["corrected"] == [False, True]


def test_executed_action_is_clipped(driver):
    d = driver(solution(corrections=CORR.replace("for = 3", "for = 1").replace("0.5", "3.0")))
    fb = d.tick(p=1, g=1)
    assert fb.apply(np.array([[0.0, 0.0]]), d.sup.action_low, d.sup.action_high).tolist() == [
        [0.0, -1.0]
    ]


def test_first_listed_solution_wins_a_component(driver):
    body = (
        SIT
        + """
[situations.Also]

[[solutions]]
situation = "Go"
step = "S"
instances = { o = "O" }

  [[solutions.corrections]]
  name = "first"
  when = "o.P > 0"
  hint = { u = 1 }
  magnitude = { u = 0.1 }

[[solutions]]
situation = "Also"
step = "S"
instances = { o = "O" }

  [[solutions.corrections]]
  name = "second"
  when = "o.P > 0"
  hint = { u = -1, w = 1 }
  magnitude = { u = 0.7, w = 0.2 }
"""
    )
    d = driver(body)
    fb = d.tick(p=1, g=1)
    assert fb.hint[0].tolist() == [1, 1]
    assert fb.correction[0].tolist() == [0.1, 0.2]


def test_corrections_not_on_closing_tick(driver):
    d = driver(solution(corrections=CORR.replace("for = 3", "for = 1")))
    hints = [int(d.tick(p=1, g=g).hint[0, 1]) for g in (1, 0)]
    assert hints == [-1, 0]


def test_step_is_gated_by_its_situations(driver):
    body = (
        SIT
        + """
[steps.Orphan]

[[solutions]]
situation = "Go"
step = "S"
instances = { o = "O" }

  [[solutions.conditions]]
  name = "c"
  constraint = "o.P >= 0"
  reward = 1
"""
    )
    d = driver(body)
    seq = [d.tick(p=1, g=g) for g in (0, 1, 1, 0, 1)]
    steps = [fb.active(0)["steps"] for fb in seq]
    assert steps == [[], ["S"], ["S"], [], ["S"]]  # S ends with its only situation
    assert d.model.warnings == ["step 'Orphan' is in no solution, so it is never interpreted"]
    kinds = [(e.kind, e.element, e.name) for e in seq[3].events() if e.element != "observation"]
    assert kinds == [("end", "situation", "Go"), ("end", "step", "S")]


def test_level_two_sees_previous_tick_intervals(driver):
    body = """
[observations.O.properties]
P = "p"

[steps.First]
instances = { o = "O" }
general = "o.P > 0"

[steps.Second]
instances = { f = "STEPS::First" }
start = "Duration(f) >= 1"

[situations.Always]

[[solutions]]
situation = "Always"
step = "First"

[[solutions]]
situation = "Always"
step = "Second"
"""
    d = driver(body)
    steps = [d.tick(p=1).active(0)["steps"] for _ in range(3)]
    # tick 0: First starts, but Second sees no First interval until the next tick
    assert steps == [["First"], ["First", "Second"], ["First", "Second"]]


def test_episode_reset_closes_everything(driver):
    d = driver(solution(cond("c", "o.P >= 0", reward=1, mode="once")))
    d.tick(p=1, g=1)
    assert not d.tick(p=1, g=1).has_reward[0]  # once: already given
    fb = d.tick(p=1, g=1, reset=True)
    ends = [(e.kind, e.element, e.name, e.step) for e in fb.events() if e.kind == "end"]
    assert ("end", "situation", "Go", 2) in ends and ("end", "step", "S", 2) in ends
    starts = [(e.kind, e.name) for e in fb.events() if e.kind in ("start", "new")]
    assert ("start", "Go") in starts and ("new", "O") in starts
    assert fb.has_reward[0]  # a fresh solution interval in the new episode


def test_new_episode_number_resets_histories(driver):
    body = clock_model(
        '[observations.O.properties]\nD = "x - first(x)"\nL = "lag(x, 2)"',
        condition("moved", "o.D > 0", reward=1, penalty=-1),
        condition("lagged", "o.L >= 0", reward=2),
    )
    d = driver(body)
    out = [d.names(d.tick(x=x)) for x in (1, 2, 3)]
    assert out == [["moved"], ["moved"], ["moved", "lagged"]]
    out = [d.names(d.tick(x=x, episode=1)) for x in (10, 11)]
    # first(x) is 10 again; lag(x, 2) unknown for two ticks of the new episode
    assert out == [["moved"], ["moved"]]
    assert [f["value"] for f in d.log[-2].fired(0)] == [-1]


HUMAN = clock_model(
    '[observations.H]\npresent = "isfinite(x)"\npending = 2\n[observations.H.properties]\nX = "x"',
    condition("near", "h.X < 1", reward=1, penalty=-1),
    instances='{ h = "H" }',
)


def lifecycle(d, xs):
    out = []
    for x in xs:
        fb = d.tick(x=x)
        out.append(([e.kind for e in fb.events() if e.element == "observation"], d.names(fb)))
    return out


def test_lifecycle_under_a_pending_observation(driver):
    d = driver(HUMAN)
    nan = None
    got = lifecycle(d, [0.5, 0.5, nan, nan, 0.5, nan, nan, nan, 0.5])
    assert got == [
        (["new"], ["near"]),
        (["update"], ["near"]),
        (["pending"], []),  # missing: pending, and nothing fires on unknown data
        ([], []),
        (["continue"], ["near"]),  # back within the pending limit of 2
        (["pending"], []),
        ([], []),
        (["end"], []),  # missing past the limit: ended
        (["new"], ["near"]),  # a new observation
    ]


def test_cancel_when_pending_right_after_new(driver):
    d = driver(HUMAN)
    got = lifecycle(d, [None, 0.5, None, 0.5, 0.5])
    assert got == [
        ([], []),
        (["new"], ["near"]),
        (["cancel"], []),
        (["new"], ["near"]),
        (["update"], ["near"]),
    ]


def test_pending_zero_ends_at_once(driver):
    d = driver(HUMAN.replace("pending = 2", "pending = 0"))
    got = lifecycle(d, [0.5, 0.5, None, 0.5])
    assert [g[0] for g in got] == [["new"], ["update"], ["end"], ["new"]]


# ------------------------------------------------------------------------------ graded feedback
def test_a_graded_reward_and_penalty_give_their_value_where_they_fire(driver):
    """reward/penalty as expressions over the instances' properties, evaluated on the ticks
    they fire: a reward of 10 * P where P > 1 holds, a penalty of -P where it does not; a
    value that overflows to infinity is the tick's EvaluationError (a service answers that
    sample with evaluation_error)."""
    d = driver(solution(cond("graded", "o.P > 1", reward="10 * o.P", penalty="-o.P / o.G")))
    out = []
    for p, g in ((2, 1), (3, 1), (0.5, 1)):
        fb = d.tick(p=p, g=g)
        out.append((float(fb.reward[0]), bool(fb.has_reward[0]), fb.fired(0)))
    assert out[0] == (20.0, True, [{"solution": "Go/S", "condition": "graded", "value": 20.0}])
    assert out[1][:2] == (30.0, True)
    assert out[2][:2] == (-0.5, True)  # the penalty, -P / G
    with np.errstate(over="ignore"), pytest.raises(EvaluationError, match="overflows"):
        d.tick(p=1e308, g=1)  # 10 * 1e308 is infinite


def test_graded_values_are_consolidated_like_numbers(driver):
    """The largest |v| wins whatever its form, a tie between +x and -x gives -x, and a
    constant expression is its number."""
    d = driver(
        solution(
            cond("graded", "o.P >= 0", reward="o.P")
            + cond("fixed", "o.P >= 0", penalty=-3, reward="2 + 1")
            + cond("neg", "o.P < 100", penalty="-o.P")  # fires from P = 100 on
        )
    )
    rewards = [float(d.tick(p=p, g=1).reward[0]) for p in (1, 5, 3)]
    assert rewards == [3.0, 5.0, 3.0]
    tie = driver(solution(cond("a", "o.P >= 0", reward="o.P") + cond("b", "o.P >= 0", reward=-4)))
    assert float(tie.tick(p=4, g=1).reward[0]) == -4.0
    assert d.model.solutions[0].conditions[1].reward == 3.0  # "2 + 1": a number


def test_a_graded_once_and_terminate_count_only_where_it_fired(driver):
    """mode once: given on the first tick its value is known, not the first tick the
    constraint held; terminate likewise."""
    d = driver(
        solution(
            cond("goal", "o.P > 1", reward="o.P - 5 + o.G * 0", mode="once", terminate="success")
        )  # fmt: skip
    )
    seen = []
    for p, g in ((2, None), (2, 1), (2, 1)):
        fb = d.tick(p=p, g=g)
        seen.append((float(fb.reward[0]), fb.terminate_name(0)))
    # tick 0: G unknown (the situation does not start either); tick 1 fires; tick 2: once
    assert seen == [(0.0, None), (-3.0, "success"), (0.0, None)]


def test_graded_values_reach_the_wire_row_by_row():
    from conftest import Driver

    from cep_supervisor.service import documents as D
    from cep_supervisor.service import protocol as P

    d = Driver(solution(cond("graded", "o.P > 1", reward="10 * o.P")), n_envs=20)
    fb = d.sup.step({"p": np.arange(20.0), "g": np.ones(20)}, step=np.zeros(20))
    messages = D.feedback_maps(fb, list(range(20)), list(range(20)))
    assert [m["reward"] for m in messages] == [0.0, 0.0] + [10.0 * p for p in range(2, 20)]
    assert messages[5]["fired"][0]["value"] == 50.0
    batch = P.unpack(P.pack_map(D.batch_map([(fb, list(range(20)), range(20))], "g", True, True)))
    assert [row["fired"] for row in D.batch_rows(batch)] == [m["fired"] for m in messages]


@pytest.mark.parametrize(
    "value, message",
    [
        ('"10 * o.Q"', "unknown property 'Q'"),
        ('"o.P > 1"', "expected a value, got a constraint"),
        ('"step"', "unknown name 'step'"),
    ],
)
def test_a_graded_value_that_means_nothing_is_a_model_error(value, message):
    from conftest import HEADER

    from cep_supervisor import ModelError, compile_model

    text = HEADER + solution(cond("c", "o.P > 1", penalty=-1)).replace(
        "penalty = -1", f"reward = {value}\n  penalty = -1"
    )
    with pytest.raises(ModelError) as err:
        compile_model(text)
    (diag,) = err.value.diagnostics
    assert message in diag.message and diag.line is not None and "reward" in diag.path
