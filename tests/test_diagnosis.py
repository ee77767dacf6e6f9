"""Level III: every/once/terminate, consolidation, corrections; level II gating; episodes."""

import numpy as np
import pytest
from conftest import GATED, clock_model, condition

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
