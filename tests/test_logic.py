"""Three-valued (Kleene) logic with missing data (docs/language.md)."""

import itertools
import math

import pytest
from conftest import clock_model

BODY = clock_model('[observations.O.properties]\nP = "p"\nQ = "q"')

VALUES = {"T": 1.0, "F": 0.0, "U": None}  # field value -> o.P > 0.5 is true / false / unknown


def kleene_and(a, b):
    if "F" in (a, b):
        return "F"
    return "U" if "U" in (a, b) else "T"


def kleene_or(a, b):
    if "T" in (a, b):
        return "T"
    return "U" if "U" in (a, b) else "F"


def kleene_not(a):
    return {"T": "F", "F": "T", "U": "U"}[a]


def verdict(driver, constraint, **fields):
    d = driver(
        BODY
        + f"""
  [[solutions.conditions]]
  name = "c"
  constraint = "{constraint}"
  reward = 1
  penalty = -1
"""
    )
    fb = d.tick(**fields)
    if not fb.has_reward[0]:
        return "U"
    return "T" if fb.reward[0] == 1 else "F"


@pytest.mark.parametrize("a,b", list(itertools.product("TFU", repeat=2)))
def test_and_or_truth_tables(driver, a, b):
    fields = {"p": VALUES[a], "q": VALUES[b]}
    assert verdict(driver, "o.P > 0.5 AND o.Q > 0.5", **fields) == kleene_and(a, b)
    assert verdict(driver, "o.P > 0.5 OR o.Q > 0.5", **fields) == kleene_or(a, b)
    assert verdict(driver, "NOT (o.P > 0.5 AND NOT o.Q > 0.5)", **fields) == kleene_not(
        kleene_and(a, kleene_not(b))
    )


@pytest.mark.parametrize("op", ["<", "<=", ">", ">=", "==", "!="])
def test_comparisons_with_unknown_are_unknown(driver, op):
    assert verdict(driver, f"o.P {op} 0.5", p=None) == "U"
    assert verdict(driver, f"o.P {op} o.Q", p=1.0, q=None) == "U"
    assert verdict(driver, f"o.P {op} 0.5", p=math.inf) == "U"  # not finite: unknown


@pytest.mark.parametrize(
    "op,value,expected",
    [
        ("==", 0.5, "T"),
        ("==", 0.4, "F"),
        ("!=", 0.5, "F"),
        ("!=", 0.4, "T"),
        ("<", 0.4, "T"),
        ("<=", 0.5, "T"),
        (">", 0.5, "F"),
        (">=", 0.4, "F"),
    ],
)
def test_comparisons_known(driver, op, value, expected):
    assert verdict(driver, f"o.P {op} 0.5", p=value) == expected


def test_missing_field_is_unknown(driver):
    # q is never sent at all: its property is unknown, not an error
    assert verdict(driver, "o.Q > 0.5", p=1.0) == "U"
    assert verdict(driver, "o.Q > 0.5 OR o.P > 0.5", p=1.0) == "T"
