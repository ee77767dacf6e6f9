"""Punctual and quantitative temporal constraints, in steps and in seconds (docs/language.md,
"Time")."""

from conftest import TWO_STEPS, condition


def cond(name, constraint):
    return condition(name, constraint, reward=1)


def test_punctual_end_meets_start(driver):
    d = driver(TWO_STEPS + cond("handover", "x.End == y.Start") + cond("gap", "x.End < y.Start"))
    pattern = [(1, 0), (1, 0), (0, 1), (0, 1)]  # SA = [0, 2), SB = [2, ...)
    fired = [driver.names(d.tick(a=a, b=b)) for a, b in pattern]
    # tick 0-1: SB has no interval yet (unknown); tick 2: SA.End = 2 = SB.Start
    assert fired == [[], [], ["handover"], ["handover"]]


def test_duration_in_steps(driver):
    d = driver(
        TWO_STEPS + cond("short", "Duration(x) < 3") + cond("long", "Duration(x) >= 3 steps")
    )
    fired = [driver.names(d.tick(a=1.0, b=0.0)) for _ in range(5)]
    # Duration of an ongoing interval = now + 1 - Start: 1, 2, 3, 4, 5
    assert fired == [["short"], ["short"], ["long"], ["long"], ["long"]]


def test_duration_in_seconds_uses_timestamps(driver):
    d = driver(
        TWO_STEPS + cond("under", "Duration(x) < 0.25 s") + cond("over", "Duration(x) >= 250 ms")
    )
    # irregular timestamps: 0, 0.1, 0.3, 0.35 -> lasted 0, 0.1, 0.3, 0.35 s
    fired = [driver.names(d.tick(t=t, a=1.0, b=0.0)) for t in (0.0, 0.1, 0.3, 0.35)]
    assert fired == [["under"], ["under"], ["over"], ["over"]]


def test_seconds_default_to_step_times_dt(driver):
    # dt = 0.1 in the test header; a 1-tick-old interval has lasted 0 s
    d = driver(
        TWO_STEPS + cond("zero", "Duration(x) == 0 s") + cond("point2", "Duration(x) == 200 ms")
    )
    fired = [driver.names(d.tick(a=1.0, b=0.0)) for _ in range(3)]
    assert fired[0] == ["zero"]
    # 2 * 0.1 in floating point is 0.2 exactly here; 0.2 s after the start
    assert fired[2] == ["point2"]


def test_duration_between_two_points(driver):
    d = driver(TWO_STEPS + cond("apart", "Duration(x.Start, y.Start) == 2"))
    pattern = [(1, 0), (1, 0), (0, 1), (0, 1)]
    fired = [driver.names(d.tick(a=a, b=b)) for a, b in pattern]
    assert fired == [[], [], ["apart"], ["apart"]]


def test_finished_interval_keeps_its_end(driver):
    d = driver(TWO_STEPS + cond("was3", "Duration(x) == 3"))
    fired = [driver.names(d.tick(a=a, b=0.0)) for a in (1, 1, 1, 0, 0)]
    assert fired == [[], [], ["was3"], ["was3"], ["was3"]]


def test_time_keywords_and_units_are_case_insensitive(driver):
    """docs/language.md: keywords are case-insensitive: Duration, Start, End and the units too."""
    d = driver(
        TWO_STEPS
        + cond("short", "duration(x) < 3 STEPS")
        + cond("long", "DURATION(x) >= 250 MS")
        + cond("handover", "x.end == y.START")
    )
    ticks = [(0.0, 1, 0), (0.1, 1, 0), (0.3, 1, 0), (0.35, 0, 1)]
    fired = [driver.names(d.tick(t=t, a=a, b=b)) for t, a, b in ticks]
    assert fired == [["short"], ["short"], ["long"], ["long", "handover"]]


def test_a_property_called_start_is_no_time():
    """Only an interval's Start and End (any case) make a comparison one in seconds."""
    import pytest
    from conftest import HEADER, clock_model

    from cep_supervisor import ModelError, compile_model

    text = HEADER + clock_model(
        '[observations.O.properties]\nstart = "a"', cond("c", "o.start > 1 s")
    )
    with pytest.raises(ModelError) as err:
        compile_model(text)
    assert "a number in s needs a time" in str(err.value)


PREVIOUS_TICK = """
[observations.O.properties]
A = "a"

[steps.W]
instances = { o = "O" }
general = "o.A == 1"

[steps.Clock]

[situations.Always]

[situations.Late]
instances = { w = "STEPS::W" }
general = "{general}"

[[solutions]]
situation = "Always"
step = "W"

[[solutions]]
situation = "Always"
step = "Clock"
"""


def test_level_two_reads_an_ongoing_interval_as_of_the_previous_tick(driver):
    """In start/general/end, an interval still going on at the end of the previous tick is
    judged as of then: its End is the previous tick + 1 (its timestamp: the previous
    sample's), so Duration(w) there is w's duration as of the previous tick. W starts at tick
    4: Duration(w) > 3 holds from tick 8 (4 ticks as of tick 7), not 7."""
    for general, first in (("Duration(w) > 3", 8), ("Duration(w) > 0.35 s", 9)):
        d = driver(PREVIOUS_TICK.replace("{general}", general))
        late = ["Late" in d.tick(a=float(k >= 4)).active(0)["situations"] for k in range(12)]
        assert late.index(True) == first, general
        assert all(late[first:]), general
