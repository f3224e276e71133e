"""The `chorus` command reads as one program: `--version`, and one option name per concept.

The concepts and their names are `clients.cli_options`'s table; old spellings still parse but are
not listed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from chorus.cli import build_parser
from clients.cli_options import DEFAULT_URL, server_url
from clients.sim.splits import DEFAULT_BUILDINGS
from service.version import version

RETIRED = {"--csv": "--out", "--threads": "--jobs", "--name": "--model"}
"""Old spellings → the one name for the concept."""


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    found: dict[str, argparse.ArgumentParser] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                found[name] = child
                found.update({f"{name} {k}": v for k, v in _subparsers(child).items()})
    return found


COMMANDS = _subparsers(build_parser())


def _listed(parser: argparse.ArgumentParser) -> set[str]:
    """The options ``--help`` shows."""
    return {
        option
        for action in parser._actions
        if action.help != argparse.SUPPRESS
        for option in action.option_strings
    }


def test_version_names_the_installed_distribution() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "chorus.cli", "--version"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout == f"chorus {version()} (chorus-ensembles)\n"


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_no_command_lists_a_retired_spelling(command: str) -> None:
    listed = _listed(COMMANDS[command])
    assert not listed & set(RETIRED), (command, listed & set(RETIRED))


def test_each_concept_has_one_name_where_it_appears() -> None:
    for command in ("simulate", "drive", "train", "export", "evaluate"):
        assert "--out" in _listed(COMMANDS[command]), command
    for command in ("drive", "evaluate"):
        assert "--jobs" in _listed(COMMANDS[command]), command
    for command in ("drive", "bridge mqtt", "train", "export"):
        assert "--model" in _listed(COMMANDS[command]), command
    for command in ("train", "export"):
        assert "--model-version" in _listed(COMMANDS[command]), command
    for command in ("drive", "bridge mqtt"):
        assert {"--url", "--api-key", "--deadline"} <= _listed(COMMANDS[command]), command


def test_simulate_and_drive_default_to_the_same_buildings() -> None:
    parser = build_parser()
    simulate = parser.parse_args(["simulate"])
    drive = parser.parse_args(["drive"])
    assert drive.buildings == DEFAULT_BUILDINGS == "6-11,13,14,16,17"
    assert simulate.buildings == [6, 7, 8, 9, 10, 11, 13, 14, 16, 17]


def test_retired_spellings_still_parse_as_the_new_ones() -> None:
    parser = build_parser()
    assert parser.parse_args(["drive", "--threads", "3"]).jobs == 3
    assert parser.parse_args(["drive", "--jobs", "3"]).jobs == 3
    assert parser.parse_args(["drive"]).jobs is None
    export = ["export", "--checkpoint", "c.pt", "--out", "o"]
    old = parser.parse_args([*export, "--name", "mine", "--version", "v.1"])
    new = parser.parse_args([*export, "--model", "mine", "--model-version", "v.1"])
    assert (old.name, old.version) == (new.name, new.version) == ("mine", "v.1")
    assert (parser.parse_args(export).name, parser.parse_args(export).version) == ("default", None)


def test_the_server_url_comes_from_the_option_the_environment_or_the_default(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("CHORUS_URL", raising=False)
    assert server_url(None) == DEFAULT_URL == "http://127.0.0.1:8000"
    monkeypatch.setenv("CHORUS_URL", "http://127.0.0.1:9")
    assert server_url(None) == "http://127.0.0.1:9"
    assert server_url("http://127.0.0.1:7") == "http://127.0.0.1:7"
    # The bridge reads it the same way as the drive (it had its own fixed default).
    args = build_parser().parse_args(
        ["bridge", "mqtt", "--broker", "mqtt://127.0.0.1", "--home", "h"]
    )
    assert args.url is None and server_url(args.url) == "http://127.0.0.1:9"


def test_drive_and_the_bridge_offer_the_same_blend_rules() -> None:
    from clients.sim.blend import BLEND_RULES

    parser = build_parser()
    bridge = ["bridge", "mqtt", "--home", "h", "--broker", "mqtt://127.0.0.1:1883"]
    for command in (["drive"], bridge):
        for rule in BLEND_RULES:
            assert parser.parse_args([*command, "--rule-blend", "0.5", "--blend-rule", rule])
    with pytest.raises(SystemExit):
        parser.parse_args([*bridge, "--blend-rule", "mpc"])


def test_a_blend_rule_without_a_blend_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("paho.mqtt")
    parser = build_parser()
    bridge = ["bridge", "mqtt", "--home", "h", "--broker", "mqtt://127.0.0.1:1883"]
    for command in (["drive"], bridge):
        args = parser.parse_args([*command, "--blend-rule", "sdp"])
        assert args.func(args) == 2
        assert "--blend-rule needs --rule-blend" in capsys.readouterr().err


BRIDGE = ["bridge", "mqtt", "--home", "h", "--broker", "mqtt://127.0.0.1:1883"]
CONTROLLER_OPTIONS = (
    "--model",
    "--strategy",
    "--params",
    "--deadline",
    "--max-action-std",
    "--max-sigma-cv",
    "--fallback",
    "--discharge-guard",
    "--rule-blend",
    "--blend-rule",
)


def _option(parser: argparse.ArgumentParser, option: str) -> argparse.Action:
    return next(a for a in parser._actions if option in a.option_strings)


def test_drive_and_the_bridge_declare_the_controller_options_alike() -> None:
    drive, bridge = COMMANDS["drive"], COMMANDS["bridge mqtt"]
    for option in CONTROLLER_OPTIONS:
        mine, theirs = _option(drive, option), _option(bridge, option)
        # The bridge's --model default is chosen when it runs: `home` for a --profile home
        # (tests/clients/home/test_profile.py), the controller's default otherwise.
        default = None if option == "--model" else mine.default
        assert (mine.dest, default, mine.type, mine.choices) == (
            theirs.dest,
            theirs.default,
            theirs.type,
            theirs.choices,
        ), option


def test_drive_and_the_bridge_build_the_same_controller_settings() -> None:
    from clients.cli_options import controller_config
    from clients.controller import ControllerConfig

    parser = build_parser()
    options = [
        "--model", "pooled", "--strategy", "density", "--params", '{"radius": 0.05}',
        "--deadline", "2.5", "--max-action-std", "0.3", "--max-sigma-cv", "0.4",
        "--fallback", "rbc_chorus", "--discharge-guard", "1.0", "--rule-blend", "0.9",
        "--blend-rule", "sdp",
    ]  # fmt: skip
    drive = controller_config(parser.parse_args(["drive", *options]))
    bridge = controller_config(parser.parse_args([*BRIDGE, *options]))
    assert (
        drive
        == bridge
        == ControllerConfig(
            model="pooled",
            strategy="density",
            params={"radius": 0.05},
            deadline_seconds=2.5,
            max_action_std=0.3,
            max_sigma_cv=0.4,
            fallback="rbc_chorus",
            discharge_guard=1.0,
            rule_blend=0.9,
            blend_rule="sdp",
        )
    )
    # Without options, both are the controller's own defaults.
    assert controller_config(parser.parse_args(["drive"])) == ControllerConfig()
    assert controller_config(parser.parse_args(BRIDGE)) == ControllerConfig()


@pytest.mark.parametrize("value", ["inf", "nan", "-inf", "0", "-1"])
@pytest.mark.parametrize("command", ["drive", "bridge mqtt"])
def test_a_deadline_that_is_not_a_finite_positive_time_is_refused(
    command: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["drive"] if command == "drive" else BRIDGE
    with pytest.raises(SystemExit) as exited:
        build_parser().parse_args([*argv, f"--deadline={value}"])
    assert exited.value.code == 2
    error = capsys.readouterr().err.splitlines()[-1]
    assert "--deadline" in error and "finite number of seconds > 0" in error


@pytest.mark.parametrize("option", ["--max-action-std", "--max-sigma-cv", "--discharge-guard"])
@pytest.mark.parametrize("value", ["inf", "nan"])
def test_the_bridge_refuses_non_finite_thresholds_as_drive_does(
    option: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    for argv in (["drive"], BRIDGE):
        with pytest.raises(SystemExit) as exited:
            build_parser().parse_args([*argv, option, value])
        assert exited.value.code == 2
        assert option in capsys.readouterr().err.splitlines()[-1]
