"""Random model text only ever yields compile errors, never another exception."""

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cep_supervisor import ModelError, compile_model
from cep_supervisor.lang import resolve_model_path

REFERENCE = resolve_model_path("hri_disassembly").read_text()
TOKENS = [
    "r.",
    "h.",
    "e",
    "p",
    "rtcp",
    "(",
    ")",
    "[",
    "]",
    "[overlaps]",
    "[met-by]",
    "AND",
    "OR",
    "NOT",
    "<",
    "<=",
    "==",
    "!=",
    ">",
    "≥",
    "−",
    "-",
    "+",
    "*",
    "/",
    "0.1",
    "1e3",
    "500",
    "5 s",
    "10 ms",
    "3 steps",
    "Duration(",
    "e.Start",
    "p.End",
    ".Arc(",
    ".Fuzzy(",
    ",",
    "abs(",
    "norm(",
    "lag(",
    "first(",
    "nearest(",
    "min(",
    "tcp",
    "keypoints",
    "[0]",
    "[:, 0:2]",
    "Displacement",
    "TCPPositionY",
    "Velocity",
    "dt",
    "isfinite(",
    '"',
    "\\",
    "\n",
    "{",
    "}",
    "=",
    "#",
    "inf",
    "nan",
]


def compiles_or_model_error(text: str) -> None:
    try:
        compile_model(text, source="fuzz.toml")
    except ModelError as exc:
        assert exc.diagnostics and all(d.message for d in exc.diagnostics)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(max_size=400))
def test_random_text(text):
    compiles_or_model_error(text)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(
            st.integers(0, len(REFERENCE)),
            st.integers(0, 12),
            st.sampled_from(TOKENS) | st.text(max_size=4),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_mutated_reference_model(edits):
    text = REFERENCE
    for pos, cut, insert in edits:
        pos = min(pos, len(text))
        text = text[:pos] + insert + text[pos + cut :]
    compiles_or_model_error(text)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from(TOKENS), min_size=1, max_size=14))
def test_random_constraints_in_a_valid_model(tokens):
    constraint = " ".join(tokens).replace('"', "'").replace("\\", "").replace("\n", " ")
    text = REFERENCE.replace('constraint = "r.Velocity == 0.0"', f'constraint = "{constraint}"')
    compiles_or_model_error(text)
    prop = REFERENCE.replace('TCPPositionX = "tcp[0]"', f'TCPPositionX = "{constraint}"')
    compiles_or_model_error(prop)
