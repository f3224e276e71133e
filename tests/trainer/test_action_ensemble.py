"""trainer.action_ensemble and trainer.member_specs: seed 001's training modes on Pendulum-v1,
the shared memory, differently tuned members in the deterministic core, groups from a ranking,
and a bundle of padded members that onnxruntime and the service read back."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F

from bundles.aggregation import aggregate
from bundles.manifest import read_manifest
from chorus import cli
from research.seed001.study import interval
from trainer.action_ensemble import ActionEnsembleTrainer, export_bundle
from trainer.deterministic import DeterministicActor, StackedAdam, masked_layer_norm
from trainer.member_specs import (
    ActionEnsembleConfig,
    MemberSpec,
    last_episodes_mean,
    pendulum_grid,
    rank_specs,
    seed_groups,
)

EPISODE_STEPS = 50
"""The tests' time limit (Pendulum-v1's own is 200)."""

FROZEN = MemberSpec(actor_learning_rate=1e-12, batch_size=16, hidden_sizes=(16, 16))
"""An actor that practically does not move, so the actions it took can be recomputed."""

SPECS = [
    FROZEN,
    dataclasses.replace(FROZEN, hidden_sizes=(8, 8), gamma=0.98),
    dataclasses.replace(FROZEN, hidden_sizes=(12, 16), reward_scale=1.0, batch_size=8),
]


def tiny(mode: str, **changes: object) -> ActionEnsembleConfig:
    """One random episode, then learning episodes without exploration noise."""
    base = {
        "mode": mode,
        "episodes": 4,
        "observation_steps": EPISODE_STEPS,
        "ou_sigma": 0.0,
        "buffer_size": 4 * EPISODE_STEPS,
        "max_episode_steps": EPISODE_STEPS,
    }
    return ActionEnsembleConfig(**(base | changes))  # type: ignore[arg-type]


def episode_rows(episode: int) -> slice:
    """Replay rows of one episode (every Pendulum episode runs to its time limit)."""
    return slice(episode * EPISODE_STEPS, (episode + 1) * EPISODE_STEPS)


def test_alternately_persistent_member_k_acts_in_episode_k_mod_n_into_one_memory() -> None:
    trainer = ActionEnsembleTrainer(tiny("alternately_persistent"), SPECS)
    critic_before = [p.detach().clone() for p in trainer.learner.critic.parameters()]
    history = trainer.train()
    replay = trainer.replay
    assert replay.obs.shape[1] == 1 and replay.size[0] == 4 * EPISODE_STEPS  # one shared column
    for episode in (1, 2, 3):  # episode 0 is the observation steps
        rows = episode_rows(episode)
        proposals = trainer.proposals(replay.obs[rows, 0])
        taken = replay.action[rows, 0]
        acting = episode % len(SPECS)
        np.testing.assert_allclose(taken, proposals[:, acting], atol=1e-5)
        for other in set(range(len(SPECS))) - {acting}:
            assert np.abs(taken - proposals[:, other]).max() > 1e-3
    # Every member learned from the shared memory: each member's critic rows moved.
    for before, after in zip(critic_before, trainer.learner.critic.parameters(), strict=True):
        assert torch.all((after - before).flatten(1).abs().amax(1) > 0)
    assert set(history[-1]["test_return"]) == {"mean", "data_center", "density"}
    assert len(history) == 4 and history[-1]["updates"] == 3 * EPISODE_STEPS


@pytest.mark.parametrize("strategy", ["mean", "data_center", "density"])
def test_online_training_acts_with_the_aggregate_at_every_step(strategy: str) -> None:
    trainer = ActionEnsembleTrainer(tiny("online", strategy=strategy, episodes=2), SPECS)
    history = trainer.train()
    rows = episode_rows(1)
    proposals = trainer.proposals(trainer.replay.obs[rows, 0])
    params = {"radius_scaled": 0.025} if strategy == "density" else None
    expected = aggregate(strategy, proposals, None, params, action_bounds=([-2.0], [2.0])).action
    np.testing.assert_allclose(trainer.replay.action[rows, 0], expected, atol=1e-5)
    assert list(history[-1]["test_return"]) == [strategy]


def test_independent_members_act_in_their_own_envs_and_memories() -> None:
    trainer = ActionEnsembleTrainer(tiny("independent", episodes=2), SPECS)
    history = trainer.train()
    replay = trainer.replay
    assert replay.obs.shape[1] == len(SPECS)
    assert list(replay.size) == [2 * EPISODE_STEPS] * len(SPECS)
    rows = episode_rows(1)
    for member in range(len(SPECS)):
        proposals = trainer.proposals(replay.obs[rows, member])
        np.testing.assert_allclose(replay.action[rows, member], proposals[:, member], atol=1e-5)
    assert set(history[-1]["test_return"]) == {"member_0", "member_1", "member_2"}
    # The three envs started from different states: their episodes are different transitions.
    assert not np.allclose(replay.obs[rows, 0], replay.obs[rows, 1])


def test_groups_from_a_ranking_are_seed_001s_table_2() -> None:
    ranking = list(range(24))
    groups = seed_groups(ranking)
    assert groups["3_best"] == [0, 1, 2]
    assert groups["mostly_good"] == [*range(12), 23, 22, 21, 20]
    assert groups["mostly_bad"] == [0, 1, 2, 3, *range(23, 11, -1)]
    with pytest.raises(ValueError, match="needs 16"):
        seed_groups(list(range(10)))


def test_ranking_is_by_score_best_first_and_stable() -> None:
    assert rank_specs([-900.0, -150.0, -1500.0, -150.0]) == [1, 3, 0, 2]
    assert last_episodes_mean(list(range(20))) == pytest.approx(14.5)  # mean of 10..19
    assert len(pendulum_grid()) == 24 and len({s.label() for s in pendulum_grid()}) == 24
    assert MemberSpec.from_dict(SPECS[2].as_dict()) == SPECS[2]


def test_padded_member_computes_what_its_own_narrow_network_does() -> None:
    torch.manual_seed(0)
    wide = DeterministicActor(2, 3, 1, (16, 16), [2.0], 0.0, widths=[(16, 16), (8, 4)])
    narrow = DeterministicActor(1, 3, 1, (8, 4), [2.0])
    with torch.no_grad():
        for small, big in zip(narrow.parameters(), wide.parameters(), strict=True):
            index = tuple(slice(0, s) for s in small.shape[1:])
            small.copy_(big[(slice(1, 2), *index)])
    obs = torch.randn(5, 3)
    torch.testing.assert_close(wide(obs)[1], narrow(obs)[0])


def test_masked_layer_norm_normalises_only_a_members_own_units() -> None:
    h = torch.randn(2, 4, 6)
    mask = torch.tensor([[1.0] * 6, [1.0] * 4 + [0.0] * 2])
    out = masked_layer_norm(h, mask)
    torch.testing.assert_close(out[0], F.layer_norm(h[0], (6,)))
    torch.testing.assert_close(out[1, :, :4], F.layer_norm(h[1, :, :4], (4,)))
    assert torch.all(out[1, :, 4:] == 0)


def test_stacked_adam_is_torch_adam_per_member_rate() -> None:
    torch.manual_seed(0)
    weights = torch.nn.Parameter(torch.randn(2, 3, 4))
    reference = [torch.nn.Parameter(weights.detach()[n].clone()) for n in range(2)]
    rates = [1e-3, 1e-2]
    ours = StackedAdam([weights], torch.tensor(rates))
    theirs = [torch.optim.Adam([p], lr=lr) for p, lr in zip(reference, rates, strict=True)]
    for step in range(5):
        target = torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(step))
        ours.zero_grad()
        (weights - target).pow(3).sum().backward()
        ours.step()
        for n, (p, opt) in enumerate(zip(reference, theirs, strict=True)):
            opt.zero_grad()
            (p - target[n]).pow(3).sum().backward()
            opt.step()
    for n in range(2):
        torch.testing.assert_close(weights.detach()[n], reference[n].detach())


def test_bundle_of_differently_sized_members_reproduces_them(tmp_path: Path) -> None:
    trainer = ActionEnsembleTrainer(tiny("online", episodes=2), SPECS)
    trainer.train()
    bundle = export_bundle(trainer, tmp_path / "pendulum", name="pendulum", version="t")
    manifest = read_manifest(bundle)
    assert manifest.observation.names == ["cos_theta", "sin_theta", "angular_velocity"]
    assert (manifest.action.low, manifest.action.high) == ([-2.0], [2.0])
    assert len(manifest.members) == len(SPECS) and manifest.default_strategy == "data_center"
    assert manifest.format_version == 2
    assert [getattr(m, "hidden_sizes", None) for m in manifest.members] == [
        [16, 16],
        [8, 8],
        [12, 16],
    ]
    session = ort.InferenceSession(
        str(bundle / "ensemble.onnx"), providers=["CPUExecutionProvider"]
    )
    obs = trainer.replay.obs[:50, 0]
    (actions,) = session.run(None, {"observation": obs})
    np.testing.assert_allclose(actions, trainer.proposals(obs), atol=1e-5)
    assert manifest.training["member_specs"][1]["hidden_sizes"] == [8, 8]


def test_study_interval_is_the_student_t_95_percent_half_width() -> None:
    # mean 2, sample std 1, t(0.975, 2 df) = 4.303: 4.303 / √3 = 2.484
    mean, half = interval([1.0, 2.0, 3.0])
    assert mean == pytest.approx(2.0)
    assert half == pytest.approx(4.303 / np.sqrt(3.0))


def test_chorus_train_env_pendulum_trains_and_writes_a_bundle(tmp_path: Path) -> None:
    specs = tmp_path / "specs.json"
    specs.write_text(json.dumps({"specs": [s.as_dict() for s in SPECS[:2]]}))
    argv = [
        "train",
        "--env",
        "Pendulum-v1",
        "--mode",
        "alternately_persistent",
        "--episodes",
        "2",
        "--observation-steps",
        "20",
        "--max-episode-steps",
        "20",
        "--specs",
        str(specs),
        "--run-dir",
        str(tmp_path / "run"),
        "--model",
        "pendulum",
    ]
    assert cli.main(argv) == 0
    manifest = read_manifest(tmp_path / "run" / "bundle")
    assert manifest.name == "pendulum" and len(manifest.members) == 2
    assert manifest.training["mode"] == "alternately_persistent"
    assert len(json.loads((tmp_path / "run" / "history.json").read_text())) == 2


def test_chorus_train_env_refuses_bad_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--env", "Pendulum-v1", "--mode", "sometimes", "--run-dir", str(tmp_path)]
    assert cli.main(argv) == 2
    assert "mode must be one of" in capsys.readouterr().err
    assert cli.main(["train", "--env", "Pendulum-v1", "--algorithm", "sac"]) == 2
    assert "DDPG members only" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a CityLearn-only option does not exist for --env
        cli.main(["train", "--env", "Pendulum-v1", "--fold", "2"])
