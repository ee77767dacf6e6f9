"""The 13 Allen relations on half-open tick intervals, boundary ticks included
(docs/language.md, Allen relations)."""

import pytest
from conftest import TWO_STEPS

from cep_supervisor.lang.syntax import RELATIONS

BODY = TWO_STEPS + "".join(
    f"""
  [[solutions.conditions]]
  name = "{rel}"
  constraint = "x [{rel}] y"
  reward = 1
"""
    for rel in RELATIONS
)

# (interval of SA, interval of SB, the one relation that holds); [s, e) in ticks
CASES = [
    ((1, 3), (4, 6), "before"),  # one tick of gap: e1 = 3 < s2 = 4
    ((4, 6), (1, 3), "after"),
    ((1, 3), (3, 6), "meets"),  # boundary: e1 == s2
    ((3, 6), (1, 3), "met-by"),
    ((1, 4), (3, 6), "overlaps"),  # one tick of overlap
    ((3, 6), (1, 4), "overlapped-by"),
    ((2, 4), (2, 6), "starts"),
    ((2, 6), (2, 4), "started-by"),
    ((3, 4), (2, 6), "during"),
    ((2, 6), (3, 4), "contains"),
    ((4, 6), (2, 6), "finishes"),
    ((2, 6), (4, 6), "finished-by"),
    ((2, 5), (2, 5), "equals"),
]


def run(driver, a_iv, b_iv, until):
    d = driver(BODY)
    fb = None
    for tick in range(until):
        fb = d.tick(
            a=1.0 if a_iv[0] <= tick < a_iv[1] else 0.0, b=1.0 if b_iv[0] <= tick < b_iv[1] else 0.0
        )
    return d, fb


@pytest.mark.parametrize("a_iv,b_iv,relation", CASES, ids=[c[2] for c in CASES])
def test_exactly_one_relation_holds(driver, a_iv, b_iv, relation):
    _, fb = run(driver, a_iv, b_iv, until=8)
    assert driver.names(fb) == [relation]


def test_every_pair_is_classified_once(driver):
    # all small interval pairs: exactly one of the 13 relations holds, never two
    seen = set()
    for s1 in range(1, 4):
        for e1 in range(s1 + 1, 5):
            for s2 in range(1, 4):
                for e2 in range(s2 + 1, 5):
                    _, fb = run(driver, (s1, e1), (s2, e2), until=6)
                    names = driver.names(fb)
                    assert len(names) == 1, ((s1, e1), (s2, e2), names)
                    seen.add(names[0])
    assert seen == set(RELATIONS)


def test_ongoing_interval_is_judged_as_of_now(driver):
    # SA = [1, 3) finished; SB started at 2 and is still going: End = now + 1
    d = driver(BODY)
    for tick in range(6):
        fb = d.tick(a=1.0 if 1 <= tick < 3 else 0.0, b=1.0 if tick >= 2 else 0.0)
    assert driver.names(fb) == ["overlaps"]
    # both going since the same tick: equal as of now
    d = driver(BODY)
    for _ in range(4):
        fb = d.tick(a=1.0, b=1.0)
    assert driver.names(fb) == ["equals"]
    # SA goes on past a finished SB that started with it: started-by
    fb = d.tick(a=1.0, b=0.0)
    assert driver.names(fb) == ["started-by"]


def test_interval_not_yet_happened_is_unknown(driver):
    d = driver(BODY.replace("reward = 1", "reward = 1\n  penalty = -1"))
    fb = d.tick(a=1.0, b=0.0)
    assert fb.fired(0) == []  # SB has no interval yet: every relation unknown, nothing fires
    assert not fb.has_reward[0]
