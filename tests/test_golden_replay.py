"""`cep-supervisor replay` answers the shipped recordings and two seeded random streams
(tests/golden_streams.py: every input form and every kind of bad input the protocol names)
with the feedback and events of the golden files, byte for byte, on both executors.

The golden files were made by the code before the intake was rebuilt as one columnar path
(docs/architecture.md): a change that alters one byte of an answer fails here. Remake them
(`python tests/golden_streams.py`) only for a change that means to change answers, and say
so. The error lines are compared as they are but for the detail of `not_msgpack`, which said
nothing after its colon in the golden files' time and now says what was wrong.
"""

from __future__ import annotations

import gzip
import json
import re

import pytest
from golden_streams import GOLDEN, golden_file, inputs, replay, sha256

MANIFEST = json.loads((GOLDEN / "manifest.json").read_text())


@pytest.fixture(scope="module")
def streams(tmp_path_factory):
    return inputs(tmp_path_factory.mktemp("golden"))


def _errors(data: bytes) -> str:
    return re.sub(r"(: not_msgpack: ).*", r"\1...", data.decode())


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_replay_answers_as_the_golden_files(name, backend, streams, tmp_path):
    model, source = streams[name]
    assert sha256(source) == MANIFEST[name]["input_sha256"], "the generator's stream changed"
    assert sha256(model) == MANIFEST[name]["model_sha256"], "the generator's model changed"
    got = replay(model, source, tmp_path, backend)
    for part in ("feedback", "events"):
        want = gzip.decompress(golden_file(name, part).read_bytes())
        assert got[part] == want, f"{name}: the {part} differ from the golden file"
    want = gzip.decompress(golden_file(name, "errors").read_bytes())
    assert _errors(got["errors"]) == _errors(want)
