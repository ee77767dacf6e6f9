"""Finding a user's own code: the module of a Gymnasium id in Gymnasium's `module:Id` form
(`waypoints_env:Waypoints-v0` imports `waypoints_env`, which registers `Waypoints-v0`), and the
fields function, `MODULE:FUNCTION` or `path/to/file.py:FUNCTION`.

Modules are imported from the working directory, then from the directory the run was trained
in (a checkpoint keeps it, `Run.workdir`), then from the installed packages; a file is found
by its path, which a checkpoint keeps absolute. So `eval` finds a run's code again from any
directory (docs/your-own-task.md). A failure to import either is a `UserCodeError`: one line
that says what to do.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from types import ModuleType

import gymnasium as gym

FieldsFunction = Callable[[gym.Env, object, dict], Mapping]


class UserCodeError(ValueError):
    """A user's module or fields function that cannot be imported; the message is one line
    that says what to do."""


def search_dirs(workdir: str | None = None) -> list[str]:
    """The directories a user's modules are looked for in, before the installed packages: the
    working directory, then `workdir` (the one a run was trained in)."""
    dirs = [os.getcwd()]
    if workdir and os.path.abspath(workdir) not in dirs:
        dirs.append(os.path.abspath(workdir))
    return dirs


def import_user_module(name: str, workdir: str | None, what: str, instead: str) -> ModuleType:
    """Module `name` from `search_dirs(workdir)` or the installed packages. `what` says whose
    module it is (the start of the message), `instead` what else the user may do."""
    dirs = search_dirs(workdir)
    for folder in reversed(dirs):
        if folder not in sys.path:
            sys.path.insert(0, folder)
    importlib.invalidate_caches()  # a module written since the last import is found
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        missing = exc.name or ""
        if name == missing or name.startswith(missing + "."):
            where = " or ".join(dirs)
            file = name.replace(".", "/") + ".py"
            raise UserCodeError(
                f"{what}: no module {name!r} in {where} nor among the installed packages: run "
                f"from the directory that holds {file}, {instead}"
            ) from None
        raise UserCodeError(
            f"{what}: module {name!r} imports {missing!r}, which is not installed: install the "
            "package that provides it"
        ) from None
    except Exception as exc:  # the module itself raised: the user's to fix
        raise UserCodeError(f"{what}: importing {name} failed: {exc!r}") from None


def import_env_module(env_id: str, workdir: str | None = None) -> None:
    """Import the module of an id in the `module:Id` form (nothing for a plain id), so that
    `gymnasium.make(env_id)` finds what it registers."""
    module, sep, _ = env_id.partition(":")
    if sep and module:
        import_user_module(
            module,
            workdir,
            f"environment {env_id!r}",
            "or install the package that has it",
        )


def is_file_ref(module_ref: str) -> bool:
    """Whether the MODULE of `--fields MODULE:FUNCTION` is a path to a .py file."""
    return module_ref.endswith(".py") or "/" in module_ref or "\\" in module_ref


def absolute_fields_ref(ref: str | None) -> str | None:
    """A fields reference with a file's path made absolute (a module form stays as given)."""
    if not ref:
        return ref
    module_ref, sep, name = ref.rpartition(":")
    if sep and module_ref and is_file_ref(module_ref):
        return f"{Path(module_ref).resolve()}:{name}"
    return ref


def load_fields_function(ref: str, workdir: str | None = None) -> FieldsFunction:
    """`MODULE:FUNCTION`: MODULE importable from the working directory, from `workdir`, or
    installed, or a path to a `.py` file; FUNCTION is called as `FUNCTION(env, obs, info)`."""
    module_ref, sep, name = ref.rpartition(":")
    if not sep or not module_ref or not name:
        raise UserCodeError(
            f"--fields {ref!r}: expected MODULE:FUNCTION, e.g. my_fields:fields or "
            "path/to/my_fields.py:fields"
        )
    if is_file_ref(module_ref):
        path = Path(module_ref).resolve()
        if not path.is_file():
            raise UserCodeError(
                f"--fields {ref!r}: no such file {path}: give the path of the file that "
                "defines the fields function (--fields path/to/file.py:FUNCTION)"
            )
        spec = importlib.util.spec_from_file_location(f"_cep_fields_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(module)
        except Exception as exc:
            raise UserCodeError(f"--fields {ref!r}: {path} failed to import: {exc!r}") from None
    else:
        module = import_user_module(
            module_ref,
            workdir,
            f"--fields {ref!r}",
            f"or give its file (--fields path/to/{module_ref.replace('.', '/')}.py:{name})",
        )
    function = getattr(module, name, None)
    if not callable(function):
        raise UserCodeError(f"--fields {ref!r}: {module_ref} has no function {name!r}")
    return function
