"""Every example of docs/language.md, docs/protocol.md and docs/ros2.md, and every console block
of docs/ and README.md, run as a user would run it.

The markup (an info string after the fence's language, in the `key="value"` form that GitHub
ignores and MkDocs reads as a title):

    ```toml title="reach.toml"                a model: `cep-supervisor check` must accept it
    ```toml title="broken.toml" expect="error"  a model that `check` must reject (exit 1)
    ```toml title="m.topics.toml" map="m.toml" a ROS 2 topic map: `cep-supervisor check m.toml
                                              --topics m.topics.toml` must accept it
    ```toml excerpt="PATH"                    lines that appear, contiguous and verbatim, in
                                              PATH (relative to the repository root)
    ```jsonl title="reach.jsonl" model="reach.toml"
                                              a stream of states, replayed through that model
                                              with `cep-supervisor replay --out --events`
    ```jsonl feedback="reach.jsonl"           the feedback of replaying that stream
    ```jsonl events="reach.jsonl"             its events (skip="update" leaves those out, as
                                              the daemon's default `--events changes` does)
    ```python title="client.py"               a program, run in a folder holding the page's
                                              titled files; daemon="slider.toml" runs it
                                              against `cep-supervisor serve --model
                                              slider.toml` on a free loopback port, whose
                                              endpoint it gets as its first argument
    ```jsonl output="client.py"               what that program prints (a ```text block: the
                                              lines as they are)
    ```python title="gripper.py"              without an output block: a module that a model
                                              of the page names as its `observer`
    ```console                                `$ cep-supervisor ...` commands, run in that
                                              folder, each followed by what it prints (on
                                              every page: the other pages' commands may also
                                              be `$ python ...`, a file of the repository's by
                                              its path in it, and start with NAME=VALUE
                                              settings of the environment; a line ending in
                                              a backslash goes on in the next)
    ```json file="fb.jsonl"                   the first values in a file that the console
                                              block above it wrote
    ```text                                   anything else: not an example, not run

Expected JSON (feedback, events, output) is a sequence of JSON values, one a line or spread
over lines, compared with what was produced value by value, in order and as many: a map
compares only the keys it shows (so a page may show only `step` and `reward` of each
feedback), recursively, and where it shows every key their order too; a list compares item
by item and must have the same length; numbers compare to 1e-9. Expected text compares line
by line, where `...` in a line stands for any text (e.g. a rate in samples/s).

A fenced block of any other language, or a toml/jsonl/json/python/console block without one
of these roles, fails `test_markup`: every example on the two pages is run. Models and
streams go through `cep_supervisor.cli.main` in process; console commands and programs run in
a subprocess, as a user runs them (`cep-supervisor` as its console script runs: without the
working directory on the import path). On the other pages only the console blocks (and the
files they write) are examples: a block of commands whose output is not shown is ```sh.

`CEP_DOCS_REWRITE=1 pytest tests/test_docs_examples.py -k console` writes what each command
printed into the console blocks that differ (keeping every line that still fits, `...` and
all, and `...` for the checkout's and the folder's paths) and fails them, for a review of the
diff; without it a block that differs fails.

XFAIL lists the examples (by page and title) that document behaviour which is being built:
strict, so that each one turns into a failure the day its feature lands and its entry must go.
"""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from zenoh_helpers import client, daemon

from cep_supervisor.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = ("language.md", "protocol.md", "ros2.md")  # every example on them is run
#: every page whose console blocks are run (names relative to docs/)
CONSOLE_PAGES = (
    PAGES
    + tuple(sorted(p.name for p in DOCS.glob("*.md") if p.name not in PAGES))
    + ("../README.md",)
)
REWRITE = os.environ.get("CEP_DOCS_REWRITE") == "1"
#: `cep-supervisor` as its console script runs it: the working directory not on the import path
CEP_SUPERVISOR = [sys.executable, "-P", "-m", "cep_supervisor.cli"]

#: Examples of behaviour that is being built, by "page:title", and why they fail today.
XFAIL: dict[str, str] = {}

CHECKED = ("toml", "jsonl", "json", "python", "console")
_FENCE = re.compile(r"^```(\S*)\s*(.*)$")
_ATTR = re.compile(r'(\w+)="([^"]*)"')


@dataclass
class Block:
    page: str
    line: int  # of the opening fence
    lang: str
    attrs: dict
    text: str

    @property
    def key(self) -> str:
        return f"{self.page}:{self.attrs.get('title')}"

    def where(self) -> str:
        return f"{os.path.normpath('docs/' + self.page)}:{self.line}"


@dataclass
class Page:
    name: str
    text: str
    blocks: list[Block] = field(default_factory=list)

    def titled(self) -> dict[str, Block]:
        return {b.attrs["title"]: b for b in self.blocks if "title" in b.attrs}

    def about(self, role: str, title: str) -> list[Block]:
        return [b for b in self.blocks if b.attrs.get(role) == title]


def read_page(name: str) -> Page:
    text = (DOCS / name).read_text(encoding="utf-8")
    page = Page(name, text)
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start = i
        i += 1
        body = []
        while i < len(lines) and lines[i].rstrip() != "```":
            body.append(lines[i])
            i += 1
        if i == len(lines):
            raise AssertionError(f"docs/{name}:{start + 1}: a fence that is never closed")
        attrs = dict(_ATTR.findall(m[2]))
        page.blocks.append(Block(name, start + 1, m[1], attrs, "\n".join(body) + "\n"))
        i += 1
    return page


_PAGES = {name: read_page(name) for name in CONSOLE_PAGES if (DOCS / name).exists()}


def blocks(predicate, pages=PAGES) -> list:
    """pytest params of the blocks of `pages` for which predicate holds, xfail where XFAIL
    says."""
    out = []
    for page in (_PAGES[name] for name in pages if name in _PAGES):
        for b in page.blocks:
            if predicate(b):
                marks = []
                if b.key in XFAIL:
                    marks = [pytest.mark.xfail(strict=True, reason=XFAIL[b.key])]
                label = f"{b.page}:{b.attrs.get('title', b.line)}"
                out.append(pytest.param(b, id=label, marks=marks))
    return out


def is_program(page: Page, b: Block) -> bool:
    """A python block whose output the page shows (else: a module, e.g. an observer's)."""
    return b.lang == "python" and bool(page.about("output", b.attrs.get("title")))


def write_files(page: Page, folder: Path) -> None:
    for title, b in page.titled().items():
        (folder / title).write_text(b.text, encoding="utf-8")


# ----------------------------------------------------------------------------- comparisons
def json_values(text: str, where: str) -> list:
    decoder, out, i = json.JSONDecoder(), [], 0
    while True:
        while i < len(text) and text[i].isspace():
            i += 1
        if i == len(text):
            return out
        try:
            value, i = decoder.raw_decode(text, i)
        except json.JSONDecodeError as exc:
            raise AssertionError(f"{where}: not JSON: {exc}") from None
        out.append(value)


def mismatches(expected, actual, path: str) -> list[str]:
    """Where `actual` differs from `expected` (as the module docstring says they compare)."""
    if isinstance(expected, dict):
        if not isinstance(actual, dict):
            return [f"{path}: expected a map, got {actual!r}"]
        out = []
        for key, value in expected.items():
            if key not in actual:
                out.append(f"{path}: no key {key!r} (keys: {', '.join(actual)})")
            else:
                out += mismatches(value, actual[key], f"{path}.{key}")
        if not out and set(expected) == set(actual) and list(expected) != list(actual):
            out.append(f"{path}: keys in the order {list(actual)}, not {list(expected)}")
        return out
    if isinstance(expected, list):
        if not isinstance(actual, list) or len(actual) != len(expected):
            return [f"{path}: expected {expected!r}, got {actual!r}"]
        return pairwise_mismatches(expected, actual, path)
    if isinstance(expected, bool) or isinstance(actual, bool):
        return [] if expected is actual else [f"{path}: expected {expected!r}, got {actual!r}"]
    number = (int, float)
    if isinstance(expected, number):
        if isinstance(actual, number) and math.isclose(
            expected, actual, rel_tol=1e-9, abs_tol=1e-9
        ):
            return []
        return [f"{path}: expected {expected!r}, got {actual!r}"]
    return [] if expected == actual else [f"{path}: expected {expected!r}, got {actual!r}"]


def pairwise_mismatches(expected: list, actual: list, path: str) -> list[str]:
    """`mismatches` of the items two lists have in common, each by its index."""
    out = []
    for i, (e, a) in enumerate(zip(expected, actual, strict=False)):
        out += mismatches(e, a, f"{path}[{i}]")
    return out


def assert_json_matches(expected_block: Block, actual: list, what: str) -> None:
    expected = json_values(expected_block.text, expected_block.where())
    problems = pairwise_mismatches(expected, actual, what)
    if len(expected) != len(actual):
        problems.insert(0, f"{what}: {len(actual)} values, the page shows {len(expected)}")
    assert not problems, f"{expected_block.where()}:\n" + "\n".join(problems[:20])


def lines_fit(expected: list[str], actual: list[str]) -> bool:
    """As many lines, each as expected, where `...` in a line stands for any text."""

    def fits(want: str, got: str) -> bool:
        pattern = ".*".join(re.escape(part) for part in want.split("..."))
        return re.fullmatch(pattern, got) is not None

    return len(expected) == len(actual) and all(map(fits, expected, actual))


def assert_text_matches(expected: list[str], actual: list[str], where: str) -> None:
    ok = lines_fit(expected, actual)
    assert ok, f"{where}: expected\n" + "\n".join(expected) + "\ngot\n" + "\n".join(actual)


def jsonl(path: Path) -> list:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# ----------------------------------------------------------------------------- the markup
def _slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = re.sub(r"[`*]|\[([^\]]*)\]\([^)]*\)", r"\1", heading).strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(text: str) -> set[str]:
    return {_slug(m[1]) for m in re.finditer(r"^#+\s+(.*)$", text, flags=re.M)}


@pytest.mark.parametrize("name", PAGES)
def test_markup(name):
    """Each page exists, every example on it has a role the tests run, the roles refer to
    examples that exist, and its links lead somewhere."""
    assert name in _PAGES, f"docs/{name} is missing"
    page = _PAGES[name]
    titles = [b.attrs["title"] for b in page.blocks if "title" in b.attrs]
    assert len(titles) == len(set(titles)), f"{name}: a title used twice: {sorted(titles)}"
    titled = page.titled()
    problems = []
    for b in page.blocks:
        roles = set(b.attrs) & {"title", "excerpt", "feedback", "events", "output", "file"}
        if b.lang == "text" and not roles:
            continue
        if b.lang not in CHECKED and b.lang != "text":
            problems.append(f"{b.where()}: a ```{b.lang} block (use text, or a checked role)")
        elif b.lang == "console":
            if not b.text.lstrip().startswith("$ cep-supervisor "):
                problems.append(f"{b.where()}: a console block starts with $ cep-supervisor")
        elif len(roles) != 1:
            problems.append(f"{b.where()}: a {b.lang} block needs exactly one role, has {roles}")
        for role in ("feedback", "events"):
            if role in b.attrs and "model" not in titled.get(b.attrs[role], b).attrs:
                problems.append(f"{b.where()}: {role} of {b.attrs[role]!r}, no such stream")
        if "output" in b.attrs and titled.get(b.attrs["output"], b).lang != "python":
            problems.append(f"{b.where()}: output of {b.attrs['output']!r}, no such program")
        for ref in ("model", "daemon", "map"):
            if ref in b.attrs and titled.get(b.attrs[ref], b).lang != "toml":
                problems.append(f"{b.where()}: {ref} {b.attrs[ref]!r} is no model on the page")
        if (
            b.lang == "jsonl"
            and "model" in b.attrs
            and not (
                page.about("feedback", b.attrs["title"]) or page.about("events", b.attrs["title"])
            )
        ):
            problems.append(f"{b.where()}: a stream without the feedback or events it gives")
        if b.lang == "python" and "title" in b.attrs and not is_program(page, b):
            stem = b.attrs["title"].removesuffix(".py")
            if f'observer = "{stem}:' not in page.text:
                problems.append(f"{b.where()}: a program without the output it prints")
        if name == "protocol.md" and b.lang == "python" and "cep_supervisor" in b.text:
            problems.append(f"{b.where()}: the protocol's programs use zenoh and msgpack only")
    for key in XFAIL:
        page_name, _, title = key.partition(":")
        if page_name == name and title not in titled:
            problems.append(f"XFAIL names {key!r}, which is no example on the page")
    for target in re.findall(r"\]\(([^)\s]+)\)", page.text):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        file = (DOCS / path).resolve() if path else DOCS / name
        if not file.exists():
            problems.append(f"{name}: a link to {target}, no such file")
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file.read_text()):
            problems.append(f"{name}: a link to {target}, no such heading")
    assert not problems, "\n".join(problems)


# ----------------------------------------------------------------------------- the examples
@pytest.mark.parametrize("block", blocks(lambda b: b.lang == "toml" and "title" in b.attrs))
def test_model_checks(block, tmp_path, capsys, monkeypatch):
    """`cep-supervisor check` accepts each model (and rejects those shown as errors)."""
    write_files(_PAGES[block.page], tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))  # the page's observer modules
    path = str(tmp_path / block.attrs["title"])
    if "map" in block.attrs:  # a topic map, checked against its model
        try:
            rc = cli_main(["check", str(tmp_path / block.attrs["map"]), "--topics", path])
        except SystemExit:
            pytest.fail(f"{block.where()}: check rejects the map:\n{capsys.readouterr().err}")
        assert rc == 0
        return
    if block.attrs.get("expect") == "error":
        with pytest.raises(SystemExit) as exc:
            cli_main(["check", path])
        assert exc.value.code == 1
        return
    try:
        rc = cli_main(["check", path])
    except SystemExit:
        pytest.fail(f"{block.where()}: check rejects the model:\n{capsys.readouterr().err}")
    assert rc == 0


@pytest.mark.parametrize("block", blocks(lambda b: b.lang == "toml" and "excerpt" in b.attrs))
def test_excerpt_is_verbatim(block):
    source = (ROOT / block.attrs["excerpt"]).read_text(encoding="utf-8").splitlines()
    want = [line.rstrip() for line in block.text.splitlines()]
    have = [line.rstrip() for line in source]
    found = any(have[i : i + len(want)] == want for i in range(len(have) - len(want) + 1))
    assert found, f"{block.where()}: not found as it is in {block.attrs['excerpt']}"


@pytest.mark.parametrize("block", blocks(lambda b: b.lang == "jsonl" and "model" in b.attrs))
def test_stream_replays_to_the_feedback_shown(block, tmp_path, capsys, monkeypatch):
    page = _PAGES[block.page]
    write_files(page, tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))  # the page's observer modules
    title = block.attrs["title"]
    out, events = tmp_path / "feedback.out.jsonl", tmp_path / "events.out.jsonl"
    args = ["replay", "-q", "--model", str(tmp_path / block.attrs["model"]), str(tmp_path / title)]
    try:
        rc = cli_main(args + ["--out", str(out), "--events", str(events)])
    except SystemExit as exc:
        pytest.fail(f"{block.where()}: replay stops ({exc.code}):\n{capsys.readouterr().err}")
    assert rc in (0, 3), f"{block.where()}: replay exits with {rc}"
    for expected in page.about("feedback", title):
        assert_json_matches(expected, jsonl(out), "feedback")
    for expected in page.about("events", title):
        skip = set(expected.attrs.get("skip", "").split())
        got = [e for e in jsonl(events) if e["kind"] not in skip]
        assert_json_matches(expected, got, "events")


def _run(cmd: list[str], cwd: Path, settings: dict | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, COLUMNS="200", PYTHONUNBUFFERED="1", **(settings or {}))
    return subprocess.run(
        cmd,
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize("name", [n for n in CONSOLE_PAGES if n not in PAGES])
def test_console_markup(name):
    """On the pages that are not references, each console block is commands the tests run,
    and each file it writes that the page shows follows it."""
    page = _PAGES[name]
    problems, console_seen = [], False
    for b in page.blocks:
        if b.lang == "console":
            console_seen = True
            commands = console_commands(b.text)
            if not commands or not b.text.lstrip().startswith("$ "):
                problems.append(f"{b.where()}: a console block starts with a $ command")
            for command, _, _ in commands:
                try:
                    argv_of(command, ROOT)
                except AssertionError as exc:
                    problems.append(f"{b.where()}: {exc}")
        elif "file" in b.attrs and not console_seen:
            problems.append(f"{b.where()}: the file of no console block above it")
    assert not problems, "\n".join(problems)


def console_commands(text: str) -> list[tuple[str, list[str], list[str]]]:
    """The `$ ` commands of a console block: (the command, its lines as written, the lines it
    prints); a line that ends in a backslash goes on in the next."""
    sessions: list[tuple[str, list[str], list[str]]] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("$ "):
            written = [line]
            while written[-1].endswith("\\") and i + 1 < len(lines):
                i += 1
                written.append(lines[i])
            command = " ".join(w.removesuffix("\\").strip() for w in written)[2:]
            sessions.append((command, written, []))
        elif sessions:
            sessions[-1][2].append(line.rstrip())
        i += 1
    return sessions


def argv_of(command: str, folder: Path) -> tuple[list[str], dict]:
    """The argv and environment settings a console command runs with in `folder`."""
    words = shlex.split(command, comments=True)
    settings = {}
    while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", words[0]):
        name, _, value = words.pop(0).partition("=")
        settings[name] = value
    program, args = (words[0], words[1:]) if words else ("", [])
    if program == "cep-supervisor":
        return [*CEP_SUPERVISOR, *args], settings
    if program == "python" and args:
        script = args[0]
        if not (folder / script).exists() and (ROOT / script).is_file():
            args = [str(ROOT / script), *args[1:]]  # a file of the repository's, as in a clone
        return [sys.executable, *args], settings
    raise AssertionError(f"a console command this test cannot run: {command!r}")


def rewritten(expected: list[str], got: list[str], folder: Path) -> list[str]:
    """What a command printed, as a page shows it: each expected line that still fits kept."""

    def shown(line: str) -> str:
        return line.replace(str(folder), "...").replace(str(ROOT), "...")

    out = []
    for i, line in enumerate(got):
        keep = i < len(expected) and lines_fit([expected[i]], [line])
        out.append(expected[i] if keep else shown(line))
    return out


def rewrite_block(block: Block, text: str) -> None:
    path = DOCS / block.page
    page = path.read_text(encoding="utf-8")
    assert page.count(block.text) == 1, f"{block.where()}: the block's text is not unique"
    path.write_text(page.replace(block.text, text, 1), encoding="utf-8")


@pytest.mark.parametrize("block", blocks(lambda b: b.lang == "console", CONSOLE_PAGES))
def test_console_session(block, tmp_path):
    """Each `$ ...` command prints what the page shows after it (stdout and stderr together),
    run as a user runs it, in a folder holding the page's files; then the files the page
    shows of what the commands wrote hold what they show."""
    page = _PAGES[block.page]
    write_files(page, tmp_path)
    new_text, differs = [], []
    for command, written, expected in console_commands(block.text):
        argv, settings = argv_of(command, tmp_path)
        proc = _run(argv, tmp_path, settings)
        got = [line.rstrip() for line in proc.stdout.splitlines()]
        if not lines_fit(expected, got):
            differs.append(f"$ {command}\nexpected\n" + "\n".join(expected) + "\ngot\n" +
                           "\n".join(got))  # fmt: skip
        new_text += written + rewritten(expected, got, tmp_path)
    if differs and REWRITE:
        rewrite_block(block, "\n".join(new_text) + "\n")
        pytest.fail(f"{block.where()}: rewritten with what the commands printed: review the diff")
    assert not differs, f"{block.where()}:\n" + "\n".join(differs)
    for shown in files_shown(page, block):
        values = jsonl(tmp_path / shown.attrs["file"])
        expected = json_values(shown.text, shown.where())
        assert_json_matches(shown, values[: len(expected)], shown.attrs["file"])


def files_shown(page: Page, console: Block) -> list[Block]:
    """The blocks that show a file the console block wrote: those after it, up to the next."""
    out, after = [], False
    for b in page.blocks:
        if b is console:
            after = True
        elif after and b.lang == "console":
            break
        elif after and "file" in b.attrs:
            out.append(b)
    return out


@pytest.mark.parametrize("block", blocks(lambda b: is_program(_PAGES[b.page], b)))
def test_program_prints_what_the_page_shows(block, tmp_path):
    page = _PAGES[block.page]
    write_files(page, tmp_path)
    title = block.attrs["title"]
    cmd = [sys.executable, title]
    if "daemon" in block.attrs:  # a real daemon on loopback, serving the page's model
        with daemon("--model", str(tmp_path / block.attrs["daemon"])) as (proc, port):
            client(port).close()  # it is up
            done = _run(cmd + [f"tcp/127.0.0.1:{port}"], tmp_path)
    else:
        done = _run(cmd, tmp_path)
    assert done.returncode == 0, f"{block.where()}: {title} fails:\n{done.stdout}"
    for expected in page.about("output", title):
        if expected.lang == "text":
            want = [line.rstrip() for line in expected.text.splitlines()]
            assert_text_matches(want, done.stdout.splitlines(), expected.where())
        else:
            assert_json_matches(expected, json_values(done.stdout, title), "output")


def test_the_readme_installs_what_train_and_eval_need(monkeypatch):
    """README's install line for training from a clone names every extra that `train` and
    `eval` ask for."""
    import cep_supervisor.cli as cli

    class Asked(Exception):
        pass

    def asked(command, *extras):
        raise Asked(extras)

    monkeypatch.setattr(cli, "require", asked)
    needed = set()
    for command in (["train"], ["eval", "last.pt"]):
        with pytest.raises(Asked) as exc:
            cli.main(command)
        needed |= set(exc.value.args[0])
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = [line for line in readme.splitlines() if "pip install" in line and "[train" in line]
    assert lines, "README has no install line with the train extra"
    extras = set(re.search(r"\.\[([a-z,]+)\]", lines[0])[1].split(","))
    assert needed and needed <= extras, f"README installs {extras}, train and eval need {needed}"
    assert "torch==" in lines[0]  # the pinned build first, so the extra pulls no other
