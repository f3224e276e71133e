"""The `chorus` console script: every subcommand explains itself, and none of that needs torch."""

from __future__ import annotations

import subprocess
import sys

import pytest

from chorus.cli import build_parser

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
        "from chorus.cli import main\n"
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


# What a client-only install (`pip install '.[client]'`: httpx and numpy) lacks: the serving and
# training stacks. It has Chorus's own packages, so numpy-only service modules (aggregation) import;
# service modules that need the serving stack (app, settings, runtime) fail on these.
CLIENT_INSTALL_LACKS = (
    "fastapi",
    "pydantic",
    "pydantic_settings",
    "onnxruntime",
    "uvicorn",
    "prometheus_client",
    "torch",
    "scipy",
    "onnx",
    "matplotlib",
)

BLOCKER = f"""
import importlib.abc, sys
LACKS = {CLIENT_INSTALL_LACKS!r}
class Missing(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in LACKS:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked)", name=name)
        return None
sys.meta_path.insert(0, Missing())
from chorus.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _chorus_without_serving_stack(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", BLOCKER, *argv],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.mark.parametrize("argv", [["--help"], ["drive", "--help"], ["simulate", "--help"]])
def test_client_commands_need_no_serving_or_training_stack(argv: list[str]) -> None:
    result = _chorus_without_serving_stack(*argv)
    assert result.returncode == 0, result.stderr
    assert "usage: chorus" in result.stdout


def test_serve_without_the_serving_extra_names_it() -> None:
    result = _chorus_without_serving_stack("serve", "--port", "1")
    assert result.returncode == 1, result.stderr
    assert "pip install 'chorus-ensembles[serve]'" in result.stderr
    assert "uvicorn is missing" in result.stderr
