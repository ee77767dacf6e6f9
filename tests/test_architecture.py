"""The wings import only downwards (docs/architecture.md): lang <- engine <- service, and the
adapters and policies on top; the core imports none of the extras at module level."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {  # source folder -> its installed package
    ROOT / "cep_supervisor": "cep_supervisor",
    ROOT / "adapters": "cep_supervisor.adapters",
    ROOT / "policies": "cep_supervisor.policies",
}
ALLOWED = {
    "cep_supervisor.lang": {"cep_supervisor.lang"},
    "cep_supervisor.engine": {"cep_supervisor.lang", "cep_supervisor.engine"},
    "cep_supervisor.service": {
        "cep_supervisor.lang",
        "cep_supervisor.engine",
        "cep_supervisor.service",
    },
}
EXTRAS = {"mujoco", "gymnasium", "torch", "rerun", "can", "cryptography", "rclpy", "rosbags"}


def modules():
    for folder, package in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            yield path, ".".join((package, *parts)), path.name == "__init__.py"


def imports(path: Path, name: str, is_package: bool, top_level_only: bool):
    """(imported module, line) of every import; relative ones resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    here = name if is_package else name.rpartition(".")[0]
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            yield target, node.lineno
            for alias in node.names:  # `from . import protocol`: a module too
                yield f"{target}.{alias.name}", node.lineno


def wing(module: str) -> str | None:
    for key in ALLOWED:
        if module == key or module.startswith(key + "."):
            return key
    return None


@pytest.mark.parametrize("path, name, is_package", list(modules()), ids=lambda v: str(v))
def test_each_wing_imports_only_the_wings_below_it(path, name, is_package):
    mine = wing(name)
    if mine is None:
        return
    for target, line in imports(path, name, is_package, top_level_only=False):
        if not target.startswith("cep_supervisor"):
            continue
        theirs = wing(target) or target  # the top package, the adapters, the policies: no
        assert theirs in ALLOWED[mine], f"{path.relative_to(ROOT)}:{line} imports {target}"


@pytest.mark.parametrize("path, name, is_package", list(modules()), ids=lambda v: str(v))
def test_the_core_imports_no_extra_at_module_level(path, name, is_package):
    if wing(name) is None and name not in ("cep_supervisor", "cep_supervisor.cli"):
        return
    if name in ("cep_supervisor.service.timeline", "cep_supervisor.service.secure"):
        return  # the viz and the secure extras; the core imports them only when asked for
    for target, line in imports(path, name, is_package, top_level_only=True):
        assert target.split(".")[0] not in EXTRAS, f"{path.relative_to(ROOT)}:{line}: {target}"


def test_every_package_is_installed():
    """A package missing from pyproject's list is left out of a wheel (a non-editable
    install), though an editable one and the tests here would still find it."""
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    homes = {"cep_supervisor": ROOT / "cep_supervisor"}
    homes.update({name: ROOT / path for name, path in config["package-dir"].items()})
    found = set()
    for top, home in homes.items():
        for init in home.rglob("__init__.py"):
            if "__pycache__" not in init.parts:
                relative = init.parent.relative_to(home).parts
                found.add(".".join((top, *relative)))
    assert found - listed == set(), "packages missing from pyproject.toml's [tool.setuptools]"


@pytest.mark.parametrize("path, name, is_package", list(modules()), ids=lambda v: str(v))
def test_nothing_imports_a_private_module_of_numpy(path, name, is_package):
    """numpy's private modules (numpy._core, ...) change between releases without notice."""
    for target, line in imports(path, name, is_package, top_level_only=False):
        parts = (target or "").split(".")
        private = parts[0] == "numpy" and any(p.startswith("_") for p in parts[1:2])
        assert not private, f"{path.relative_to(ROOT)}:{line} imports {target}"


# The CLI with none of the extras importable, as on a core install (`pip install
# cep-supervisor`): each command's parser is built, the core commands run, and a command that
# needs an extra says which one instead of a traceback. One process runs every command line
# (the imports once), each one's exit status and stderr printed as JSON.
WITHOUT_EXTRAS = """
import contextlib, io, json, sys
for name in {extras!r}:
    sys.modules[name] = None  # `import name` fails; importlib.util.find_spec(name) is None
from cep_supervisor.cli import main
done = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exit:
            code = exit.code
    done.append((code, err.getvalue()))
print(json.dumps(done))
"""


def run_without_extras(*argvs: list[str]) -> list[tuple[int, str]]:
    import json
    import subprocess
    import sys

    script = WITHOUT_EXTRAS.format(extras=sorted(EXTRAS))
    done = subprocess.run([sys.executable, "-c", script, json.dumps(argvs)],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_the_cli_runs_without_the_extras(tmp_path):
    from cep_supervisor.cli import COMMANDS

    names = [c.__name__.removesuffix("_command") for c in COMMANDS]
    out = tmp_path / "fb.jsonl"
    recording = str(ROOT / "recordings" / "switch-side.mcap")
    *helps, check, replay, train = run_without_extras(
        *([name, "--help"] for name in names),
        ["check", "hri_disassembly"],
        ["replay", "--quiet", "--out", str(out), recording],
        ["train", "--steps", "10"],
    )
    for name, (code, err) in zip(names, helps, strict=True):
        assert code == 0, f"`{name} --help` without the extras:\n{err}"
    assert check[0] == 0, check[1]
    assert replay[0] == 0 and out.stat().st_size > 0, replay[1]
    assert train[0] == 2 and "needs the train,sim extra" in train[1], train[1]
