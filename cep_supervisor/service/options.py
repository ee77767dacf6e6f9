"""Command-line options declared once, on the dataclass fields that hold them: a field made
with `option(default, help, ...)` is a field with its default, and `add_options` makes it an
argparse option of a command (`--max-queue` for `max_queue`), its help ending with that
default, so that a default is written in one place and the help says it. `from_args` makes
the dataclass of a command's parsed options.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import MISSING, Field, field, fields


def option(default=MISSING, help: str = "", *, default_factory=MISSING, **argparse_kw):  # noqa: A002
    """A dataclass field that is also a command-line option. `argparse_kw`: what
    `add_argument` takes (type, choices, metavar, action, ...), and `flags` (default: the
    field's name as `--name-with-dashes`) and `dest` (default: the field's name)."""
    meta = {"option": {"help": help, **argparse_kw}}
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


def add(parser, *flags: str, help: str = "", **kw) -> None:  # noqa: A002
    """`parser.add_argument`, the help of an option ending with the default it has, unless
    the help says it already (or there is none to show: None, False, 0, a list)."""
    default = kw.get("default")
    shown = (
        flags[0].startswith("-")
        and "default" not in help
        and default not in (None, False, argparse.SUPPRESS)
        and not isinstance(default, list)
    )
    if shown:
        help = f"{help} (default: {default})"
    parser.add_argument(*flags, help=help, **kw)


def _options(cls) -> list[tuple[Field, dict]]:
    return [(f, f.metadata["option"]) for f in fields(cls) if "option" in f.metadata]


def add_options(parser, cls, *, only=None, title: str | None = None) -> None:
    """The options of `cls`'s option fields (those named in `only`, in that order: else
    all, in the order of the fields), in an argument group `title` if given."""
    target = parser.add_argument_group(title) if title else parser
    chosen = _options(cls)
    if only is not None:
        by_name = {f.name: (f, spec) for f, spec in chosen}
        chosen = [by_name[name] for name in only]
    for f, spec in chosen:
        spec = dict(spec)
        flags = spec.pop("flags", None) or (f"--{f.name.replace('_', '-')}",)
        default = f.default_factory() if f.default_factory is not MISSING else f.default
        add(target, *flags, dest=spec.pop("dest", f.name), default=default, **spec)


def from_args(cls, args, **given):
    """A `cls` of the parsed options that it declares (and `given` fields)."""
    values = {}
    for f, spec in _options(cls):
        dest = spec.get("dest", f.name)
        if hasattr(args, dest) and f.name not in given:
            values[f.name] = getattr(args, dest)
    return cls(**values, **given)


# --------------------------------------------------------------------------- argparse types
def at_least_one(text: str) -> int:
    """An argparse type: a whole number >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An argparse type: a whole number >= 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def seconds(text: str) -> float:
    """An argparse type: a finite number of seconds >= 0."""
    value = float(text)
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be finite seconds, 0 or more, got {text}")
    return value


# what argparse names in "invalid int value: 'abc'"
at_least_one.__name__ = non_negative_int.__name__ = "int"
seconds.__name__ = "float"

BACKEND_HELP = (
    "the engine's executor: compiled (numba, a native loop per model), numpy, or auto: "
    "compiled where it can be, else numpy (default: $CEP_SUPERVISOR_BACKEND, else auto)"
)
BACKENDS = ["auto", "numpy", "compiled"]


def backend_option():
    """The `--backend` of a dataclass (the engine's executor; None: the environment's)."""
    return option(None, BACKEND_HELP, choices=BACKENDS)


def add_backend(parser) -> None:
    """The `--backend` option of a command whose Supervisors it is given to."""
    add(parser, "--backend", choices=BACKENDS, help=BACKEND_HELP)
