"""Property expressions: fields, indexing, vectors and the functions (docs/language.md)."""

import math

import numpy as np
import pytest
from conftest import clock_model, condition

BODY = clock_model(
    '[observations.O.properties]\nV = "{expr}"',
    condition("c", "o.V > -1e300", reward="o.V"),  # graded: the property's value, where known
)


def prop(driver, expr, **fields):
    """A property's value on a one-row tick, read back as the graded reward it gives (NaN:
    unknown, where nothing fires)."""
    d = driver(BODY.replace("{expr}", expr))
    fb = d.sup.step({k: np.array([v], dtype=float) for k, v in fields.items()}, step=[0])
    fired = fb.fired(0)
    return fired[0]["value"] if fired else math.nan


PTS = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [np.nan, np.nan, np.nan], [0.0, 2.0, 0.0]]


@pytest.mark.parametrize(
    "expr,fields,expected",
    [
        ("tcp[1]", {"tcp": [1.0, 2.0, 3.0]}, 2.0),
        ("tcp[-1]", {"tcp": [1.0, 2.0, 3.0]}, 3.0),
        ("norm(tcp[0:2])", {"tcp": [3.0, 4.0, 12.0]}, 5.0),
        ("norm(tcp)", {"tcp": [3.0, 4.0, 12.0]}, 13.0),
        ("abs(a) + sqrt(b)", {"a": -2.0, "b": 9.0}, 5.0),
        ("sqrt(a)", {"a": -1.0}, math.nan),  # not a real number: unknown
        ("min(a, b, 3)", {"a": 5.0, "b": 4.0}, 3.0),
        ("max(tcp)", {"tcp": [1.0, 7.0, 3.0]}, 7.0),
        ("clip(a, 0, 1)", {"a": 5.0}, 1.0),
        ("a / b", {"a": 1.0, "b": 0.0}, math.nan),  # division by zero: unknown, not inf
        ("a / dt", {"a": 1.0}, 10.0),  # dt = 0.1 in the test header
        ("norm([a, b])", {"a": 3.0, "b": 4.0}, 5.0),
        ("keypoints[1, 0] - keypoints[3, 1]", {"keypoints": PTS}, -1.0),
        ("nearest(keypoints, p)[1]", {"keypoints": PTS, "p": [0.1, 1.8, 0.0]}, 2.0),
        ("min_distance(keypoints, p)", {"keypoints": PTS, "p": [1.0, 0.0, 1.0]}, 1.0),
        ("min_distance(keypoints, p)", {"keypoints": [[np.nan] * 3] * 2, "p": [0, 0, 0]}, math.nan),
        ("norm(target - tcp[0:2])", {"target": [1.0, 1.0], "tcp": [1.0, 0.0, 9.0]}, 1.0),
        ("step * 2 + t", {}, 0.0),
        ("a", {"a": math.inf}, math.nan),  # an infinite field value is missing data
        ("-(a - 1) * 2", {"a": 3.0}, -4.0),
        ("min(1, 2) + abs(-3)", {}, 4.0),
        ("isfinite(a)", {"a": 2.0}, 1.0),  # a value function too (docs/language.md): 1 or 0
        ("isfinite(a)", {"a": math.nan}, 0.0),
        ("isfinite(tcp) * 2 + 1", {"tcp": [1.0, math.nan, 3.0]}, 1.0),  # all components
        ("max(isfinite(a), 0.5)", {"a": 1.0}, 1.0),
        ("ABS(a) + Sqrt(b) + IsFinite(a)", {"a": -2.0, "b": 9.0}, 6.0),  # names: any case
    ],
)
def test_property_values(driver, expr, fields, expected):
    got = prop(driver, expr, **fields)
    if math.isnan(expected):
        assert math.isnan(got)
    else:
        assert got == pytest.approx(expected)


def test_lag_and_first_over_an_episode(driver):
    d = driver(
        clock_model(
            '[observations.O.properties]\nTrend = "x - lag(x, 2)"\nMoved = "x - first(x)"',
            condition("trend up", "o.Trend > 0", reward=1, penalty=-1),
            condition("moved far", "o.Moved >= 3", reward=5),
        )
    )
    fired = [d.names(d.tick(x=x)) for x in (0.0, 1.0, 2.0, 1.0, 0.0, 3.0)]
    # lag unknown for 2 ticks; then x - x[-2] = 2, 0 (penalty), -2 (penalty), 2
    assert fired == [[], [], ["trend up"], ["trend up"], ["trend up"], ["trend up", "moved far"]]
    assert [fb.reward[0] for fb in d.log] == [0, 0, 1, -1, -1, 5]


def test_constant_expressions_broadcast_over_the_batch(driver):
    d = driver(
        BODY.replace("{expr}", "min(1, 2) + abs(-3)").replace(
            "o.V > -1e300", "o.V == 4 AND min(1, 3) < 2"
        ),
        n_envs=3,
    )
    fb = d.sup.step({}, step=[0, 0, 0])
    assert fb.reward.tolist() == [4, 4, 4]  # the graded reward o.V, in every row
