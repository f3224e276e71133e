"""A learned selection model (seed 002 §4.3): PPO weighs a bundle's frozen members per observation.

The policy sees the env's observation and outputs one weight per member; the env is stepped with
the members' weighted action, exactly what the service's ``gating`` strategy answers
(``bundles.aggregation.aggregate``, through ``trainer.evaluation.Gating.combine``). Everything
else is the PPO member trainer (``trainer.ppo``): the same z-scored reward on the bundle's source
buildings and train split, clipped surrogate with adaptive KL, GAE, checkpoints after every pass.

* The members run as the service runs them: the bundle's ``ensemble.onnx`` in onnxruntime, on the
  whole batch of env observations each hour. Any bundle works (format, algorithms, σ or not).
* The policy is a tanh-squashed-Gaussian actor's body (``networks.StackedActor``, one member,
  D = N): x ~ N(μ(s), σ(s)²) over N member scores. The ``softmax`` head weighs members by
  softmax(x); the ``raw`` head, the seed's main variant, by B·tanh(x) (any sign; the service clips
  the weighted sum to the action bounds). The exported ``gating.onnx`` is the deterministic head
  of μ. The probability ratios are those of the Gaussian over x, as for PPO members.
* Both heads start at the plain mean (w = 1/N): μ's last layer starts 100× smaller than
  ``nn.Linear``'s (CleanRL's PPO initialises its policy head at 0.01 for the same reason), with a
  bias that maps to 1/N under the raw head.
* The fold is the bundle's (manifest ``training.buildings``); the policy is tested zero-shot on the
  fold's target buildings after every learning pass (``charts/test_cost/gating``).
* ``GatingConfig.worlds`` trains it in zoo worlds instead of the 2022 data (seed 002's generalised
  selection over scenarios): one env column per (world, source), each with its world's tariff and
  battery (`worlds_env`), rewarded by the bill alone as those worlds score; the train and test
  costs are then the mean over the worlds of each world's score (``charts/*_cost_worlds`` per
  world).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
import onnx
import onnxruntime as ort
import torch

from bundles.manifest import ENSEMBLE_FILE, GATING_OUTPUT, Manifest, read_manifest
from bundles.stacked import INPUT_NAME, GatingWeights, add_gating, build_gating_onnx
from clients.sim.costs import Costs, world_score
from clients.sim.rollout import run_policy
from clients.sim.splits import FOLDS, sources, targets
from clients.sim.vec_env import VecBatteryEnv, VecStep
from clients.sim.worlds import World, world
from trainer.config import GatingConfig
from trainer.evaluation import (
    EnsembleEvaluation,
    Gating,
    _EnsemblePolicy,
    bundle_members_fn,
    evaluate_ensemble,
)
from trainer.export import PARITY_ATOL, probe_observations
from trainer.members import TrainResult, run_training
from trainer.networks import StackedActor
from trainer.ppo import PPOTrainer

HEAD_INIT_SCALE = 0.01
"""Factor on μ's initial last-layer weights, so that every observation starts at w ≈ 1/N."""


def bundle_fold(manifest: Manifest) -> int:
    """The fold (1–3) whose source buildings the bundle was trained on (``training.buildings``).

    Raises:
        ValueError: The manifest names no buildings, or they are not one fold's five.
    """
    buildings = manifest.training.get("buildings")
    for fold, fold_buildings in enumerate(FOLDS, start=1):
        if isinstance(buildings, list) and tuple(buildings) == fold_buildings:
            return fold
    raise ValueError(
        f"bundle {manifest.name!r} has training.buildings {buildings!r}, which is no fold's "
        f"source buildings {list(map(list, FOLDS))}; pass --fold"
    )


def resolve_config(config: GatingConfig, bundle_dir: Path) -> GatingConfig:
    """``config`` with fold 0 replaced by the bundle's fold."""
    if config.fold != 0:
        return config
    return dataclasses.replace(config, fold=bundle_fold(read_manifest(bundle_dir)))


def bill_worlds(names: tuple[str, ...]) -> tuple[World, ...]:
    """The zoo's worlds called ``names``, each scored by its bill alone.

    Raises:
        ValueError: an unknown name, a repeated one, or a world where emissions count
            (``citylearn2022``: train on the data as recorded, ``worlds`` empty).
    """
    chosen = tuple(world(name) for name in names)
    if len(set(names)) != len(names):
        raise ValueError(f"worlds must not repeat, got {list(names)}")
    counted = [w.name for w in chosen if w.emissions]
    if counted:
        raise ValueError(
            f"worlds {counted} count emissions; a gate trains in bill-scored worlds only "
            "(leave worlds empty for the CityLearn 2022 data)"
        )
    return chosen


def worlds_env(worlds: tuple[World, ...], buildings: tuple[int, ...], split: str) -> VecBatteryEnv:
    """One env column per (world, building), world-major: column ``w·B + b`` is ``buildings[b]``
    under ``worlds[w]``'s tariff and battery over ``split``."""
    columns = [(w, b) for w in worlds for b in buildings]
    return VecBatteryEnv(
        [b for _, b in columns],
        split,
        import_per_kwh=np.stack([w.import_per_kwh() for w, _ in columns], axis=1),
        export_per_kwh=np.stack([w.export_per_kwh() for w, _ in columns], axis=1),
        batteries=[w.battery.spec() for w, _ in columns],
    )


def per_world_scores(costs: Costs, worlds: tuple[World, ...], buildings: int) -> dict[str, float]:
    """Each world's bill score over its ``buildings`` columns of a `worlds_env`'s costs."""
    return {
        the_world.name: world_score(
            costs.subset(np.arange(i * buildings, (i + 1) * buildings)), emissions=False
        )
        for i, the_world in enumerate(worlds)
    }


def head_weights(x: torch.Tensor, config: GatingConfig) -> torch.Tensor:
    """Member weights ``[..., N]`` from member scores x ``[..., N]`` (the config's head)."""
    if config.head == "raw":
        return config.raw_weight_bound * torch.tanh(x)
    return torch.softmax(x, dim=-1)


class GatingTrainer(PPOTrainer):
    """A PPO run whose action weighs the frozen members of one bundle."""

    config: GatingConfig

    def __init__(self, config: GatingConfig, bundle_dir: Path) -> None:
        if config.fold == 0:
            raise ValueError("resolve the fold first (resolve_config)")
        self.manifest = read_manifest(bundle_dir)
        self.members_fn = bundle_members_fn(bundle_dir)
        self.worlds = bill_worlds(config.worlds)
        self.world_scores: dict[str, dict[str, float]] = {}
        super().__init__(config)
        if self.worlds:  # the 2022 env MemberTrainer built is replaced by the worlds' columns
            self.env = worlds_env(self.worlds, sources(config.fold), "train")
        bounds = (tuple(self.manifest.action.low), tuple(self.manifest.action.high))
        self.gating = Gating(policy_weights_fn(self.learner.actor, config), config.head, bounds)
        if tuple(self.manifest.observation.names) != tuple(self.env.observation_names):
            raise ValueError(
                f"bundle {self.manifest.name!r} reads other observations than the CityLearn env"
            )
        if self.manifest.action_dim != 1:
            raise ValueError(
                f"bundle {self.manifest.name!r} has {self.manifest.action_dim} "
                "actions; the battery env takes 1"
            )
        self._start_at_the_mean()

    def _start_at_the_mean(self) -> None:
        n, cfg = self.manifest.n_members, self.config
        head = self.learner.actor.fc_mean
        with torch.no_grad():
            head.weight.mul_(HEAD_INIT_SCALE)
            start = (
                0.0
                if cfg.head == "softmax"
                else math.atanh(min(1.0 / (n * cfg.raw_weight_bound), 0.9))
            )
            head.bias.fill_(start)

    def policy_action_dim(self) -> int:
        """One score per member."""
        return self.manifest.n_members

    def env_action(self, obs: np.ndarray, x: torch.Tensor) -> np.ndarray:
        """The members' action weighed by the head of the sampled scores ``x [1, E, N]``."""
        weights = self.env_major(head_weights(x, self.config))
        actions, sigma = self.members_fn(obs)
        return self.gating.combine(weights, actions, sigma)

    def step_env(self, obs: np.ndarray, action: np.ndarray) -> VecStep:
        """PPO's step; in bill-scored worlds the reward's emission part is the bill's too, so the
        normalised reward ½(r̂ + r̂) is the z-scored bill alone, what those worlds score."""
        step = super().step_env(obs, action)
        if not self.worlds:
            return step
        return dataclasses.replace(step, reward_emission=step.reward_price)

    def finish_pass(self, losses: dict[str, list[float]], start_s: float) -> dict[str, Any]:
        """PPO's record; in worlds the train cost is the mean of the worlds' bill scores."""
        record = super().finish_pass(losses, start_s)
        if self.worlds:  # the record is the one just appended to the history
            scores = per_world_scores(self.env.costs(), self.worlds, len(sources(self.config.fold)))
            record["charts/train_cost"] = float(np.mean(list(scores.values())))
            record["charts/train_cost_members"] = [record["charts/train_cost"]]
            record["charts/train_cost_worlds"] = scores
            for split, key in (
                ("test", "charts/test_cost_worlds"),
                ("train", "charts/source_cost_worlds"),
            ):
                if split in self.world_scores:
                    record[key] = self.world_scores.pop(split)
        return record

    def evaluate(self, split: str = "test") -> EnsembleEvaluation:
        """The gated ensemble on the fold's target buildings (``"test"``) or on its sources'
        training data (``"train"``); in worlds, the mean of their bill scores."""
        if self.worlds:
            return self._evaluate_in_worlds(split)
        return evaluate_ensemble(
            self.members_fn,
            self.evaluation_buildings(split),
            split=split,
            strategies=("gating",),
            max_steps=self.config.max_pass_steps,
            gating=self.gating,
        )

    def _evaluate_in_worlds(self, split: str) -> EnsembleEvaluation:
        buildings = self.evaluation_buildings(split)
        env = worlds_env(self.worlds, buildings, split)
        policy = _EnsemblePolicy(self.members_fn, ("gating",), self.gating)
        hours = self.config.max_pass_steps if self.config.max_pass_steps > 0 else None
        costs = run_policy(env, policy, hours=hours)
        scores = per_world_scores(costs, self.worlds, len(buildings))
        self.world_scores[split] = scores  # finish_pass logs them per world
        bills = costs.price_cost / costs.noop_price_cost
        return EnsembleEvaluation(
            tuple(buildings),
            {"gating": float(np.mean(list(scores.values())))},
            {"gating": [float(v) for v in bills]},
            policy.action_std_sum / max(policy.hours, 1),
            None,
        )

    def extra_state(self) -> dict[str, Any]:
        """PPO's, plus the frozen members' hash: a run resumes only over the same members."""
        return super().extra_state() | {"members_sha256": self.manifest.files[ENSEMBLE_FILE]}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore PPO's state after checking the members are the checkpoint's."""
        if state.get("members_sha256") != self.manifest.files[ENSEMBLE_FILE]:
            raise ValueError(
                f"the checkpoint was trained over other members (ensemble.onnx sha256 "
                f"{state.get('members_sha256')}), not bundle {self.manifest.name!r}'s"
            )
        super().load_extra_state(state)


def policy_weights_fn(
    actor: StackedActor, config: GatingConfig
) -> Callable[[np.ndarray], np.ndarray]:
    """``obs [B, F] → weights [B, N]``: the head of μ, the policy's deterministic output."""

    def weights(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            mean, _ = actor(torch.as_tensor(obs, dtype=torch.float32))
        return head_weights(mean[0], config).numpy()

    return weights


def train(
    config: GatingConfig,
    bundle_dir: Path,
    checkpoint_dir: Path | None = None,
    on_pass: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train a selection model over ``bundle_dir``'s members, resuming from ``checkpoint_dir``.

    Args:
        config: hyperparameters (fold 0: the bundle's fold).
        bundle_dir: the bundle whose members are weighed (frozen).
        checkpoint_dir: where the checkpoint is written after every pass (None: no checkpoints).
        on_pass: called with each pass's record.

    Returns:
        The policy (``networks.StackedActor``, one member, N outputs) and one record per pass.
    """
    trainer = GatingTrainer(resolve_config(config, bundle_dir), bundle_dir)
    return run_training(trainer, checkpoint_dir, on_pass)


def gating_weights(actor: StackedActor, config: GatingConfig) -> GatingWeights:
    """The policy's μ network as the bundle builder's gating layers (ignored inputs folded in)."""

    def numpy(t: torch.Tensor) -> np.ndarray:
        return t.detach().cpu().numpy().astype(np.float32)

    hidden = [(numpy(layer.weight[0]), numpy(layer.bias[0])) for layer in actor.hidden_layers()]
    mask = numpy(actor.normalize.obs_mask)
    hidden[0] = (hidden[0][0] * mask[:, None], hidden[0][1])
    return GatingWeights(
        obs_mean=numpy(actor.normalize.obs_mean),
        obs_std=numpy(actor.normalize.obs_std),
        hidden=hidden,
        logits=(numpy(actor.fc_mean.weight[0]), numpy(actor.fc_mean.bias[0])),
        head=config.head,
        raw_bound=config.raw_weight_bound,
    )


def gating_parity_error(
    model: onnx.ModelProto, actor: StackedActor, config: GatingConfig, obs: np.ndarray
) -> float:
    """Max |onnxruntime − torch| of the weights on ``obs``."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(
        model.SerializeToString(), options, providers=["CPUExecutionProvider"]
    )
    (got,) = session.run([GATING_OUTPUT], {INPUT_NAME: obs.astype(np.float32)})
    return float(np.abs(got - policy_weights_fn(actor, config)(obs)).max())


def export(
    result: TrainResult, bundle_dir: Path, out_dir: Path, *, name: str, version: str
) -> Path:
    """Write ``bundle_dir`` with the trained policy as its ``gating.onnx``, as a new bundle.

    The graph passes ``onnx.checker`` and onnxruntime must reproduce the torch weights to
    ``PARITY_ATOL`` on observations within ±3 standard deviations of the training data before
    anything is written (``bundles.stacked.add_gating`` then checks it against numpy too).

    Raises:
        ValueError: onnxruntime and torch differ by more than ``PARITY_ATOL``; nothing written.
    """
    actor = cast(StackedActor, result.actor)
    config = cast(GatingConfig, result.config)
    weights = gating_weights(actor, config)
    model = build_gating_onnx(weights)
    onnx.checker.check_model(model, full_check=True)
    error = gating_parity_error(model, actor, config, probe_observations(weights))
    if not error <= PARITY_ATOL:
        raise ValueError(
            f"onnxruntime differs from torch by {error:.3g} > {PARITY_ATOL}; nothing written"
        )
    source = read_manifest(bundle_dir)
    last = result.history[-1] if result.history else {}
    training = {
        "algorithm": config.algorithm,
        **dataclasses.asdict(config),
        "members_of": {"name": source.name, "version": source.version},
        "buildings": list(sources(config.fold)),
        "test_buildings": list(targets(config.fold)),
        "parity_max_abs_error": error,
        "episodes_completed": len(result.history),
        "env_steps": last.get("env_steps"),
        "charts/train_cost": last.get("charts/train_cost"),
        "charts/test_cost/gating": last.get("charts/test_cost/gating"),
        "wall_seconds": sum(r.get("charts/pass_seconds", 0.0) for r in result.history),
    }
    return add_gating(
        bundle_dir, out_dir, weights, name=name, version=version, training=training, graph=model
    )
