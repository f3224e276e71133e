"""The `chorus` console script: every subcommand explains itself, and none of that needs torch."""

from __future__ import annotations

import subprocess
import sys

import pytest

from exporter.cli import build_parser

SUBCOMMANDS = ("serve", "train", "export", "evaluate", "simulate", "drive")


def test_every_design_subcommand_is_registered() -> None:
    parser = build_parser()
    sub_actions = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    assert len(sub_actions) == 1
    choices = set(sub_actions[0].choices)  # type: ignore[arg-type]
    assert set(SUBCOMMANDS) <= choices


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_subcommand_help_describes_every_option(command: str) -> None:
    parser = build_parser()
    sub_actions = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    subparser = sub_actions[0].choices[command]  # type: ignore[index]
    for action in subparser._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, f"`chorus {command} {action.option_strings[0]}` has no help text"
    text = subparser.format_help()
    assert command in text


def test_cli_help_runs_without_importing_torch() -> None:
    # The serving install has no torch: building the parser and printing help must not import it.
    code = (
        "import sys\n"
        "from exporter.cli import main\n"
        "try:\n"
        "    main(['--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "assert 'torch' not in sys.modules, 'building the CLI imported torch'\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode == 0, result.stderr
    assert "serve" in result.stdout and "simulate" in result.stdout
