"""Every command line option says what it does and what it defaults to."""

from __future__ import annotations

import argparse

from cep_supervisor.cli import build_parser


def test_every_option_has_help_and_shows_its_default():
    parser = build_parser()
    assert "supervisor" in parser.description and "model file" in parser.description
    commands = parser._subparsers._group_actions[0].choices
    for name, sub in commands.items():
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
