"""Every command line option says what it does and what it defaults to, and none is lost:
tests/data/cli_help.json holds every command's options as the command line had them before
its options were declared once, in the dataclasses that hold them (their flags, help text as
shown with its default, choices, defaults, types, groups). A command or an option may be
added; none may go or change what it says. Remake the file (`python tests/test_cli_help.py`)
only for a change that means to change the command line, and say so."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pytest

from cep_supervisor.cli import build_parser

SNAPSHOT = Path(__file__).resolve().parent / "data" / "cli_help.json"


def commands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def described(parser: argparse.ArgumentParser) -> dict:
    """A parser's options as the command line shows and takes them."""
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    helps = {a.dest: a.help for a in sub._choices_actions}
    out = {}
    for name, command in commands(parser).items():
        groups = {id(a): g.title for g in command._action_groups for a in g._group_actions}
        formatter = command._get_formatter()
        options = {}
        for action in command._actions:
            if action.dest == "help":
                continue
            key = " ".join(action.option_strings) or action.dest
            type_name = getattr(action.type, "__name__", None) if action.type else None
            default = action.default
            if default is argparse.SUPPRESS:
                default = "==SUPPRESS=="
            options[key] = {
                "dest": action.dest,
                "help": formatter._get_help_string(action) if action.help else None,
                "default": default,
                "choices": None if action.choices is None else list(action.choices),
                "type": type_name,
                "nargs": action.nargs,
                "action": type(action).__name__,
                "required": action.required,
                "metavar": action.metavar,
                "group": groups.get(id(action)),
            }
        out[name] = {"help": helps.get(name), "options": options}
    return out


def test_every_option_has_help_and_shows_its_default():
    parser = build_parser()
    assert "supervisor" in parser.description and "model file" in parser.description
    for name, sub in commands(parser).items():
        text = sub.format_help()
        for action in sub._actions:
            if action.dest == "help":
                continue
            assert action.help, f"{name} {action.option_strings or action.dest} has no help"
            shown = action.default not in (None, False, argparse.SUPPRESS) and not isinstance(
                action.default, list
            )
            if shown and action.option_strings:
                helped = sub._get_formatter()._get_help_string(action)
                assert "default" in helped, f"{name} {action.option_strings} hides its default"
        assert "--help" in text


SAVED = json.loads(SNAPSHOT.read_text()) if SNAPSHOT.exists() else {}


@pytest.mark.parametrize("command", sorted(SAVED))
def test_no_option_and_no_help_text_is_lost(command):
    now = described(build_parser())
    assert command in now, f"the command {command} is gone"
    assert now[command]["help"] == SAVED[command]["help"]
    for option, was in SAVED[command]["options"].items():
        assert option in now[command]["options"], f"{command} {option} is gone"
        assert now[command]["options"][option] == was, f"{command} {option} changed"


def test_the_snapshot_holds_every_command():
    assert len(SAVED) >= 11


if __name__ == "__main__":
    SNAPSHOT.write_text(json.dumps(described(build_parser()), indent=1, sort_keys=True) + "\n")
    print(f"wrote {SNAPSHOT}", file=sys.stderr)
