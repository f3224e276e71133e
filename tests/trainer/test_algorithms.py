"""`chorus train --algorithm` and `chorus export --checkpoint` for every trainer, end to end.

Each algorithm trains for a few hundred hours (tiny networks, 40-hour passes), exports, exports
again from its checkpoint, and the bundle loads and answers in the server's own runtime.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from chorus.cli import build_parser, main
from service.runtime import EnsembleRuntime
from trainer import algorithms, train_cli
from trainer.config import field_docs

TINY_ARGS: dict[str, list[str]] = {
    "sac": [
        *("--episodes", "6", "--exploration-episodes", "2", "--critic-hidden-sizes", "16"),
        *("--batch-size", "16", "--buffer-size", "2048"),
    ],
    "td3": [
        *("--episodes", "6", "--observation-steps", "30", "--critic-hidden-sizes", "16"),
        *("--batch-size", "16", "--buffer-size", "2048"),
    ],
    "ddpg": [
        *("--episodes", "6", "--observation-steps", "30", "--critic-hidden-sizes", "16"),
        *("--batch-size", "16", "--buffer-size", "2048"),
    ],
    "ppo": [
        *("--episodes", "6", "--exploration-episodes", "2", "--value-hidden-sizes", "16"),
        *("--rollout-hours", "20", "--epochs", "2", "--minibatch-size", "20"),
    ],
    "gail": [
        *("--episodes", "6", "--exploration-episodes", "2", "--value-hidden-sizes", "16"),
        *("--rollout-hours", "20", "--epochs", "2", "--minibatch-size", "20"),
        *("--discriminator-hidden-sizes", "16", "--discriminator-batch-size", "20"),
    ],
}
"""Per algorithm, on top of 2 members, 16-unit actors and 40-hour passes: 3 passes of 80 env-hours
(one of them exploration), i.e. 240 hours per run."""

COMMON_ARGS = ["--members", "2", "--hidden-sizes", "16", "--max-pass-steps", "40"]

STOCHASTIC = {"sac": True, "td3": False, "ddpg": False, "ppo": True, "gail": True}

# Building 6, 1 January 13:00 (README's example observation).
OBSERVATION = [1.0, 7.0, 13.0, 15.6, 14.4, 12.2, 12.8, 72.0, 84.0, 90.0, 100.0, 320.0, 0.0, 0.0]
OBSERVATION += [228.0, 197.0, 0.0, 0.0, 5.0, 0.1293, 3.8695, 0.5492, 0.0, 3.3203, 0.21, 0.5]
OBSERVATION += [0.21, 0.21]


def _train_args(algorithm: str, run_dir: Path) -> list[str]:
    return [
        *("train", "--algorithm", algorithm, *COMMON_ARGS, *TINY_ARGS[algorithm]),
        *("--run-dir", str(run_dir), "--name", algorithm, "--out", str(run_dir / algorithm)),
        *("--version", "t.1"),
    ]


@pytest.fixture(scope="module", params=sorted(algorithms.CONFIGS))
def trained(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> tuple[str, Path]:
    """A finished tiny run of one algorithm through `chorus train`: (algorithm, run directory)."""
    algorithm: str = request.param
    run_dir = tmp_path_factory.mktemp(f"run_{algorithm}")
    assert main(_train_args(algorithm, run_dir)) == 0
    return algorithm, run_dir


def test_requested_algorithm_reads_only_the_train_command() -> None:
    assert train_cli.requested_algorithm(["train", "--fold", "2", "--algorithm", "td3"]) == "td3"
    assert train_cli.requested_algorithm(["train", "--algorithm=ppo"]) == "ppo"
    assert train_cli.requested_algorithm(["train", "--fold", "2"]) == "sac"
    assert train_cli.requested_algorithm(["simulate", "--split", "train"]) == "sac"
    assert train_cli.requested_algorithm(["export", "--algorithm", "td3"]) == "sac"
    assert train_cli.requested_algorithm(["train", "--algorithm", "nope"]) == "sac"  # refused later
    assert train_cli.requested_algorithm([]) == "sac"


@pytest.mark.parametrize("algorithm", sorted(algorithms.CONFIGS))
def test_train_help_documents_every_field_of_the_algorithm(
    algorithm: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--algorithm", algorithm, "--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    config_cls = algorithms.CONFIGS[algorithm]
    docs = field_docs(config_cls)
    # TD3Config redefines 4 of its fields and inherits the rest from DDPGConfig: all documented.
    assert all(docs.values()), [name for name, doc in docs.items() if not doc]
    for field in dataclasses.fields(config_cls):
        assert f"--{field.name.replace('_', '-')}" in text
        assert docs[field.name][:40] in text, field.name
    assert f"({config_cls.__module__}.{config_cls.__name__})" in text


def test_td3_help_shows_td3_defaults_and_inherited_docs(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["train", "--algorithm", "td3", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "TD3's delayed policy updates). (default: 2)" in text
    assert "Polyak factor τ of the target networks' soft update (seed 001: 0.01)." in text


def test_another_algorithms_options_are_refused() -> None:
    argv = ["train", "--algorithm", "td3", "--diversity-lambda", "0.2"]
    with pytest.raises(SystemExit) as exit_info:
        build_parser(argv).parse_args(argv)
    assert exit_info.value.code == 2
    argv = ["train", "--algorithm", "nope"]
    with pytest.raises(SystemExit) as exit_info:
        build_parser(argv).parse_args(argv)
    assert exit_info.value.code == 2


def test_the_default_algorithm_is_sac() -> None:
    args = build_parser(["train"]).parse_args(["train", "--diversity-lambda", "0.2"])
    assert args.algorithm == "sac" and args.diversity_lambda == 0.2


def test_trained_bundle_loads_in_the_server_runtime(trained: tuple[str, Path]) -> None:
    algorithm, run_dir = trained
    runtime = EnsembleRuntime(run_dir / algorithm)
    runtime.load()
    manifest = runtime.manifest
    assert manifest.version == "t.1" and manifest.n_members == 2
    assert manifest.stochastic is STOCHASTIC[algorithm]
    training = json.loads((run_dir / algorithm / "manifest.json").read_text())["training"]
    assert training["episodes_completed"] == 6
    assert training["fold"] == 1 and training["buildings"] == [1, 2, 3, 4, 5]
    strategy = "sigma_weighted" if STOCHASTIC[algorithm] else "mean"
    assert f"charts/test_cost/{strategy}" in training
    prediction = runtime.predict(np.array([OBSERVATION], np.float32), strategy, None)
    action = prediction.aggregate.action
    assert action.shape == (1, 1) and np.isfinite(action).all()
    assert -0.5 <= float(action[0, 0]) <= 0.5  # c_a = 0.5


def test_export_from_checkpoint_reproduces_the_bundle(trained: tuple[str, Path]) -> None:
    algorithm, run_dir = trained
    out = run_dir / "again" / algorithm
    argv = ["export", "--checkpoint", str(run_dir / "checkpoint.pt"), "--out", str(out)]
    assert main([*argv, "--name", algorithm, "--version", "t.2"]) == 0
    first = json.loads((run_dir / algorithm / "manifest.json").read_text())
    again = json.loads((out / "manifest.json").read_text())
    assert again["files"] == first["files"]  # same weights → byte-identical graph
    assert again["training"] == first["training"]
    assert again["members"] == first["members"]
    EnsembleRuntime(out).load()


def test_resuming_another_algorithms_run_is_refused(
    trained: tuple[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    algorithm, run_dir = trained
    other = "ddpg" if algorithm == "td3" else "td3"  # TD3's config has DDPG's fields
    before = (run_dir / "checkpoint.pt").read_bytes()
    assert main(_train_args(other, run_dir)) == 2
    assert (
        f"is a {algorithm} run; resume it with --algorithm {algorithm}" in capsys.readouterr().err
    )
    assert (run_dir / "checkpoint.pt").read_bytes() == before


def test_rerun_of_a_finished_run_resumes_and_trains_nothing(trained: tuple[str, Path]) -> None:
    algorithm, run_dir = trained
    before = (run_dir / "checkpoint.pt").stat().st_mtime_ns
    assert main(_train_args(algorithm, run_dir)) == 0
    assert (run_dir / "checkpoint.pt").stat().st_mtime_ns == before
