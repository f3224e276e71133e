"""`chorus train/export/evaluate`: options from SACConfig, no torch at import, end to end."""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from trainer import train_cli
from trainer.config import SACConfig, field_docs


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="chorus")
    train_cli.register(parser.add_subparsers(dest="command", required=True))
    return parser


def test_register_and_help_do_not_import_torch() -> None:
    code = (
        "import sys, argparse\n"
        "from trainer import train_cli\n"
        "p = argparse.ArgumentParser(); train_cli.register(p.add_subparsers())\n"
        "p.parse_args(['train', '--members', '2'])\n"
        "heavy = ('torch', 'scipy', 'matplotlib', 'trainer.sac')\n"
        "heavy = [m for m in heavy if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_every_config_field_has_a_docstring() -> None:
    docs = field_docs(SACConfig)
    assert list(docs) == [f.name for f in dataclasses.fields(SACConfig)]
    assert all(docs.values()), [name for name, doc in docs.items() if not doc]
    assert (
        docs["alpha"]
        == "Fixed entropy temperature α (not tuned automatically, as in the paper's code)."
    )


def test_train_help_documents_every_hyperparameter(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        _parser().parse_args(["train", "--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for field in dataclasses.fields(SACConfig):
        assert f"--{field.name.replace('_', '-')}" in text
        assert field_docs(SACConfig)[field.name][:40] in text
    assert "Fixed entropy temperature α" in text


def test_options_become_config_values() -> None:
    args = _parser().parse_args(
        [
            "train",
            "--hidden-sizes",
            "64",
            "32",
            "--diversity-lambda",
            "0.2",
            "--ignored-observations",
        ]
    )
    kwargs = train_cli.config_kwargs(args)
    assert kwargs["hidden_sizes"] == (64, 32)
    assert kwargs["diversity_lambda"] == 0.2
    assert kwargs["ignored_observations"] == ()
    assert SACConfig(**kwargs) == SACConfig(
        hidden_sizes=(64, 32), diversity_lambda=0.2, ignored_observations=()
    )


def test_missing_training_extra_names_the_install_command(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(train_cli, "_training_imports_missing", lambda: "torch")
    args = _parser().parse_args(["train"])
    assert args.func(args) == 2
    assert "pip install 'chorus-ensembles[train]'" in capsys.readouterr().err


def test_train_then_export_end_to_end(tmp_path: Path) -> None:
    tiny = [
        "--members",
        "2",
        "--episodes",
        "8",
        "--exploration-episodes",
        "4",
        "--hidden-sizes",
        "16",
        "--critic-hidden-sizes",
        "16",
        "--batch-size",
        "16",
        "--buffer-size",
        "2048",
        "--max-pass-steps",
        "30",
    ]
    run_dir = tmp_path / "run"
    args = _parser().parse_args(["train", *tiny, "--run-dir", str(run_dir), "--version", "x.1"])
    assert args.func(args) == 0
    manifest = json.loads((run_dir / "bundle" / "manifest.json").read_text())
    assert manifest["version"] == "x.1" and len(manifest["members"]) == 2
    assert manifest["training"]["episodes_completed"] == 8
    assert "charts/test_cost/sigma_weighted" in manifest["training"]
    history = json.loads((run_dir / "history.json").read_text())
    assert history[-1]["episodes"] == 8

    out = tmp_path / "exported"
    args = _parser().parse_args(
        [
            "export",
            "--checkpoint",
            str(run_dir / "checkpoint.pt"),
            "--out",
            str(out),
            "--name",
            "again",
            "--version",
            "x.2",
        ]
    )
    assert args.func(args) == 0
    again = json.loads((out / "manifest.json").read_text())
    assert again["name"] == "again"
    assert again["files"] == manifest["files"]  # same weights → byte-identical graph


def test_bad_values_are_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = _parser().parse_args(["train", "--fold", "7", "--run-dir", str(tmp_path)])
    assert args.func(args) == 2
    assert "fold must be 1..3" in capsys.readouterr().err
    args = _parser().parse_args(
        ["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path)]
    )
    assert args.func(args) == 2
    args = _parser().parse_args(["evaluate", "--methods", "diverse_x", "--report-only"])
    assert args.func(args) == 2
    assert "unknown method" in capsys.readouterr().err
    args = _parser().parse_args(
        ["evaluate", "--report-only", "--runs-dir", str(tmp_path / "empty")]
    )
    assert args.func(args) == 2
    assert "no finished runs" in capsys.readouterr().err
