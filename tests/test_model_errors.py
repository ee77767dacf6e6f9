"""Compile errors name the file, line and column (or key path) and say what is wrong
(docs/language.md, Mistakes)."""

import pytest
from conftest import condition

from cep_supervisor import ModelError, compile_model
from cep_supervisor.lang import load_model

GOOD = """[model]
name = "m"
dt = 0.1

[action]
names = ["u"]
low = [-1.0]
high = [1.0]

[observations.O]
[observations.O.properties]
P = "p"

[observations.T]
fuzzy = "pos"

[steps.S]
instances = { o = "O" }
general = "o.P > 0"

[situations.Always]

[[solutions]]
situation = "Always"
step = "S"
instances = { o = "O", s = "STEPS::S", tr = "FUZZY::T" }

  [[solutions.conditions]]
  name = "c"
  constraint = "o.P > 1"
  reward = 1
"""


def errors(text):
    with pytest.raises(ModelError) as exc:
        compile_model(text, source="m.toml")
    return exc.value.diagnostics


def one(text):
    diags = errors(text)
    assert len(diags) == 1, [str(d) for d in diags]
    return diags[0]


def test_good_model_compiles():
    assert compile_model(GOOD).summary()["conditions"] == 1


def test_toml_syntax_error_has_line_and_column():
    d = one(GOOD.replace("dt = 0.1", "dt = = 0.1"))
    assert (d.line, d.file) == (3, "m.toml") and "TOML" in d.message


@pytest.mark.parametrize(
    "old,new,line,column,words",
    [
        # a syntax error in a constraint, with the expected tokens
        (
            'constraint = "o.P > 1"',
            'constraint = "o.P > > 1"',
            30,
            23,
            ["syntax error", "unexpected '>'", "expected"],
        ),
        # unknown instance
        ('constraint = "o.P > 1"', 'constraint = "q.P > 1"', 30, 17, ["unknown instance 'q'"]),
        # unknown property, with a suggestion
        (
            'constraint = "o.P > 1"',
            'constraint = "o.PP > 1"',
            30,
            17,
            ["unknown property 'PP'", "did you mean 'P'"],
        ),
        # unknown relation
        (
            'constraint = "o.P > 1"',
            'constraint = "s [overlapz] s"',
            30,
            20,
            ["unknown Allen relation 'overlapz'"],
        ),
        # unknown function
        ('P = "p"', 'P = "nrm(p)"', 12, 6, ["unknown function 'nrm'", "did you mean 'norm'"]),
        # a trajectory constraint on a non-trajectory observation (type error)
        (
            'constraint = "o.P > 1"',
            'constraint = "o.Arc(>1, <1, <1)"',
            30,
            17,
            ["not a FUZZY:: trajectory"],
        ),
        # an interval used as a value
        ('constraint = "o.P > 1"', 'constraint = "s.P > 1"', 30, 17, ["step interval"]),
        # a value where a constraint is needed
        ('constraint = "o.P > 1"', 'constraint = "o.P + 1"', 30, 17, ["expected a constraint"]),
        # units next to something that is not a time
        ('constraint = "o.P > 1"', 'constraint = "o.P > 1 s"', 30, 23, ["needs a time"]),
        # Fuzzy with the wrong number of bounds
        ('constraint = "o.P > 1"', 'constraint = "tr.Fuzzy(>1, >2)"', 30, 17, ["exactly 26"]),
        # lag with a non-integer k
        ('P = "p"', 'P = "lag(p, 1.5)"', 12, 6, ["whole number"]),
        # a unit mix
        (
            'constraint = "o.P > 1"',
            'constraint = "Duration(s) > 1 s + 2 steps"',
            30,
            37,
            ["mixes steps and seconds"],
        ),
    ],
)
def test_constraint_errors_point_into_the_string(old, new, line, column, words):
    d = one(GOOD.replace(old, new))
    assert (d.line, d.column) == (line, column), str(d)
    for w in words:
        assert w in d.message, str(d)
    assert str(d).startswith(f"m.toml:{line}:{column}: error:")


@pytest.mark.parametrize(
    "old,new,path,words",
    [
        (
            'step = "S"',
            'step = "Missing"',
            "solutions[0].step",
            ["step 'Missing' is used in a solution but not defined"],
        ),
        (
            'situation = "Always"',
            'situation = "Alway"',
            "solutions[0].situation",
            ["unknown situation 'Alway'", "did you mean 'Always'"],
        ),
        ('s = "STEPS::S"', 's = "STEPZ::S"', "solutions[0].instances.s", ["unknown instance kind"]),
        ('o = "O", s', 'o = "Nope", s', "solutions[0].instances.o", ["unknown observation 'Nope'"]),
        (
            "reward = 1",
            "reward = true",
            "solutions[0].conditions[0].reward",
            ["must be a number or an expression (a string), got a boolean"],
        ),
        (
            "reward = 1",
            'reward = "one"',
            "solutions[0].conditions[0].reward",
            ["unknown name 'one'"],
        ),
        (
            "reward = 1",
            'reward = 1\n  mode = "twice"',
            "solutions[0].conditions[0].mode",
            ["mode must be one of every, once"],
        ),
        (
            "reward = 1",
            'reward = 1\n  terminate = "yes"',
            "solutions[0].conditions[0].terminate",
            ["terminate must be 'success' or 'failure'"],
        ),
        ("dt = 0.1", "dt = -1", "model.dt", ["positive"]),
        ("low = [-1.0]", "low = [-1.0, 2.0]", "action.low", ["1 numbers"]),
        (
            "[situations.Always]",
            '[situations.Always]\ngenral = "o.P > 0"',
            "situations.Always.genral",
            ["unknown key 'genral'", "did you mean 'general'"],
        ),
        ("  reward = 1\n", "", "solutions[0].conditions[0]", ["needs a reward, a penalty or both"]),
    ],
)
def test_structural_errors_name_the_key_path_and_line(old, new, path, words):
    d = one(GOOD.replace(old, new))
    assert d.path == path, str(d)
    assert d.line is not None and d.column is not None, str(d)
    for w in words:
        assert w in d.message, str(d)


def test_correction_errors():
    text = (
        GOOD
        + """
  [[solutions.corrections]]
  when = "o.P > 1"
  hint = { v = 1, u = 2 }
  magnitude = { u = -1 }
"""
    )
    diags = errors(text)
    messages = [d.message for d in diags]
    assert any("unknown action component 'v'" in m for m in messages)
    assert any("a hint is -1, 0 or +1" in m for m in messages)
    assert any("a magnitude is a finite number >= 0" in m for m in messages)
    assert all(d.line is not None for d in diags)
    # a zero magnitude is a correction to 0 (the feedback's `corrected` tells it from none);
    # a boolean is no magnitude
    fixed = text.replace("hint = { v = 1, u = 2 }", "hint = { u = 1 }")
    compile_model(fixed.replace("-1 }", "0 }"))
    d = one(fixed.replace("-1 }", "true }"))
    assert "a magnitude is a finite number >= 0, got True" in d.message


def test_all_errors_are_reported_at_once():
    text = GOOD.replace('constraint = "o.P > 1"', 'constraint = "q.P > 1"').replace(
        'P = "p"', 'P = "nrm(p)"'
    )
    assert len(errors(text)) == 2


def test_errors_on_later_lines_of_a_multiline_table():
    text = GOOD.replace(
        'instances = { o = "O" }\ngeneral = "o.P > 0"',
        'instances = { o = "O" }\ngeneral = "o.P > 0 AND o.Q > 0"',
    )
    d = one(text)
    assert (d.line, d.column) == (19, 24) and "unknown property 'Q'" in d.message


def test_unknown_builtin_model_lists_the_known_ones():
    with pytest.raises(FileNotFoundError, match="hri_disassembly"):
        load_model("no_such_model")


def test_the_reference_model_compiles_cleanly():
    model = load_model("hri_disassembly")
    assert model.warnings == []
    assert model.summary() == {
        "observations": 3,
        "steps": 3,
        "situations": 7,
        "solutions": 7,
        "conditions": 25,
        "corrections": 8,
    }


def test_an_error_in_a_later_array_element_points_at_that_element():
    """[[solutions]] and [[solutions.conditions]] past the first: the line of the element
    itself, not of the first one."""
    second = (
        """
[steps.S2]
instances = { o = "O" }
general = "o.P > 0"

[[solutions]]
situation = "Always"
step = "S2"
instances = { o = "O" }
"""
        + condition("fine", "o.P > 1", reward=1)
        + condition("broken", "o.P >", reward=1)
    )
    text = GOOD + second
    d = one(text)
    line = text.splitlines().index('  constraint = "o.P >"') + 1
    assert d.line == line and "solutions[1].conditions[1]" in str(d), str(d)
    d = one(
        GOOD + second.replace('step = "S2"', 'step = "Nowhere"').replace('"o.P >"', '"o.P > 2"')
    )
    assert d.line == text.splitlines().index('step = "S2"') + 1, str(d)


@pytest.mark.parametrize(
    "value, line, col",
    [
        ('"o.P >> 1"', 30, 22),
        ('"""o.P >> 1"""', 30, 24),
        ('"""\no.P >> 1"""', 31, 6),  # TOML drops a newline right after the opening quotes
        ('"""\n  o.P > 0 AND\n  o.P >> 1"""', 32, 8),
        ('"""o.P > 0 AND\n  o.P >> 1"""', 31, 8),
        ("'''\no.P >> 1'''", 31, 6),
        ('"""  \no.P >> 1"""', 31, 6),  # spaces before the newline: the string keeps both
    ],
)
def test_an_error_in_a_constraint_string_is_placed_in_the_file(value, line, col):
    text = GOOD.replace('constraint = "o.P > 1"', f"constraint = {value}")
    d = one(text)
    assert (d.line, d.column) == (line, col), str(d)
    assert text.splitlines()[d.line - 1][d.column - 2 : d.column] == ">>"  # at the second


def test_a_whole_number_is_asked_for_by_that_name():
    d = one(GOOD.replace('fuzzy = "pos"', 'fuzzy = "pos"\npending = 2.5'))
    assert "'pending' must be a whole number, got a number" in d.message


@pytest.mark.parametrize("text", ["-" * 20_000 + "p", "abs(" * 2_000 + "p" + ")" * 2_000])
def test_an_expression_nested_past_the_limit_is_an_error_with_its_place(text):
    """20,000 nested minus signs (or 2,000 calls): an error at the place the nesting goes
    past the limit, not a RecursionError."""
    d = one(GOOD.replace('P = "p"', f'P = "{text}"'))
    assert "nests deeper than 100 levels" in d.message, str(d)
    assert d.line == 12 and 6 < d.column < 6 + len(text), str(d)
    assert str(d).startswith(f"m.toml:12:{d.column}: error:")
