"""The reference HRI model on scripted episodes: the exact sequence of what fires."""

import pytest
from conftest import admit

from cep_supervisor import Supervisor, load_model
from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.service.session import Session

pytestmark = pytest.mark.usefixtures("backend")  # on both executors

BEHIND = "HumanBehindRobot/Wait:Static:+1"


def run(scenario):
    session = Session(Supervisor(load_model("hri_disassembly")))
    return admit(session, hri_episode(scenario))


def segments(results):
    """Run-length encoding: (first step, last step, fired, reward, terminate, hint)."""
    segs = []
    for r in results:
        fb = r.feedback
        key = (
            tuple(f"{f['solution']}:{f['condition']}:{f['value']:+g}" for f in fb["fired"]),
            fb["reward"],
            fb["terminate"],
            tuple(fb["hint"]),
        )
        if segs and segs[-1][2:] == key and segs[-1][1] == fb["step"] - 1:
            segs[-1] = (segs[-1][0], fb["step"]) + key
        else:
            segs.append((fb["step"], fb["step"]) + key)
    return segs


def cooperative(side, mirror):
    sol = f"Cooperative{side}/Extract"
    place = f"DisassembledCooperative{mirror}/Place"
    return [
        (0, 19, (BEHIND,), 1.0, None, (0, 0)),
        # the worker appears: Wait closes (+1), Extract opens with a still TCP (-2); -2 wins
        (20, 20, (BEHIND, f"{sol}:TCP direction:-2"), -2.0, None, (0, 0)),
        (21, 41, (f"{sol}:TCP direction:+1",), 1.0, None, (0, 0)),
        # the extraction ends past 0.11 while Place (from 0.1) is on: e [overlaps] p; the path
        # of Place is still straight, so the Approach's Arc(< -50 deg) does not hold yet
        (
            42,
            42,
            (f"{sol}:TCP direction:+1", f"{sol}:Correct disassembly:+20", f"{place}:Approach:-2"),
            20.0,
            None,
            (0, 0),
        ),
        (43, 48, (f"{place}:Approach:-2",), -2.0, None, (0, 0)),
        # 10 ticks without progress towards -x (the arc first bulges out): the hint is -x
        (49, 58, (f"{place}:Approach:-2",), -2.0, None, (-1, 0)),
        (59, 79, (f"{place}:Approach:-2",), -2.0, None, (0, 0)),
        # the curve has formed and the path heads for the cube: the Approach holds
        (80, 82, (f"{place}:Approach:+1",), 1.0, None, (0, 0)),
        (83, 84, (f"{place}:Approach:+1", f"{place}:Reached:+20"), 20.0, "success", (0, 0)),
    ]


def collaborative(side):
    sol = f"Collaborative{side}/Extract"
    return [
        (0, 19, (BEHIND,), 1.0, None, (0, 0)),
        (20, 20, (BEHIND, f"{sol}:TCP direction:-2"), -2.0, None, (0, 0)),
        (21, 39, (f"{sol}:TCP direction:+1",), 1.0, None, (0, 0)),
        (
            40,
            40,
            (f"{sol}:TCP direction:+1", f"{sol}:Correct disassembly:+20"),
            20.0,
            "success",
            (0, 0),
        ),
    ]


@pytest.mark.parametrize(
    "scenario,expected",
    [
        ("cooperative-left", cooperative("HumanLeft", "HumanLeft")),
        ("cooperative-right", cooperative("HumanRight", "HumanRight")),
        ("collaborative-left", collaborative("HumanLeft")),
        ("collaborative-right", collaborative("HumanRight")),
    ],
)
def test_scripted_scenarios(scenario, expected):
    assert segments(run(scenario)) == expected


def test_side_switch_during_extraction():
    left, right = "CooperativeHumanLeft/Extract", "CooperativeHumanRight/Extract"
    place = "DisassembledCooperativeHumanRight/Place"
    results = run("switch-side")
    assert segments(results) == [
        (0, 19, (BEHIND,), 1.0, None, (0, 0)),
        (20, 20, (BEHIND, f"{left}:TCP direction:-2"), -2.0, None, (0, 0)),
        (21, 30, (f"{left}:TCP direction:+1",), 1.0, None, (0, 0)),
        # the worker moves to the right and the robot turns: the left solution closes with a
        # wrong direction (-2), the right one opens with a right one (+1)
        (31, 31, (f"{left}:TCP direction:-2", f"{right}:TCP direction:+1"), -2.0, None, (0, 0)),
        (32, 61, (f"{right}:TCP direction:+1",), 1.0, None, (0, 0)),
        (
            62,
            62,
            (
                f"{right}:TCP direction:+1",
                f"{right}:Correct disassembly:+20",
                f"{place}:Approach:-2",
            ),
            20.0,
            None,
            (0, 0),
        ),
        (63, 68, (f"{place}:Approach:-2",), -2.0, None, (0, 0)),
        (69, 78, (f"{place}:Approach:-2",), -2.0, None, (-1, 0)),
        (79, 99, (f"{place}:Approach:-2",), -2.0, None, (0, 0)),
        (100, 102, (f"{place}:Approach:+1",), 1.0, None, (0, 0)),
        (103, 104, (f"{place}:Approach:+1", f"{place}:Reached:+20"), 20.0, "success", (0, 0)),
    ]
    # the situation switches on one tick while the Extract interval goes on
    at = {r.feedback["step"]: r.feedback["active"] for r in results}
    assert at[30] == {"situations": ["CooperativeHumanLeft"], "steps": ["Extract"]}
    assert at[31] == {"situations": ["CooperativeHumanRight"], "steps": ["Extract"]}
    switch = [(e["kind"], e["name"]) for e in results[31].events if e["element"] != "observation"]
    assert switch == [("end", "CooperativeHumanLeft"), ("start", "CooperativeHumanRight")]


def test_extraction_towards_the_worker_fails_with_corrections():
    sol = "CooperativeHumanLeft/Extract"
    assert segments(run("wrong-way")) == [
        (0, 19, (BEHIND,), 1.0, None, (0, 0)),
        (20, 20, (BEHIND, f"{sol}:TCP direction:-2"), -2.0, None, (0, 0)),
        (21, 28, (f"{sol}:TCP direction:-2",), -2.0, None, (0, 0)),
        # TrendY >= 0 for 10 evaluated ticks (20..29): hint dy -1, away from the worker
        (29, 39, (f"{sol}:TCP direction:-2",), -2.0, None, (0, -1)),
        (
            40,
            40,
            (f"{sol}:TCP direction:-2", f"{sol}:Incorrect disassembly:-50"),
            -50.0,
            "failure",
            (0, -1),
        ),
    ]


def test_correction_magnitude_is_the_papers():
    results = run("wrong-way")
    assert results[-1].feedback["correction"] == [0.0, -0.015]
