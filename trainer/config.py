"""Training hyperparameters, without torch: ``chorus train`` reads its options from here (§5.1).

A trainer's config is a frozen dataclass with a docstring under every field (CleanRL's style). The
CLI takes each field's name, type and default from :func:`dataclasses.fields` and its help text
from :func:`field_docs`; :func:`config_from_dict` rebuilds a config from ``dataclasses.asdict``
output (a checkpoint, a protocol run's JSON). Nothing here imports torch, so ``chorus train --help``
works with only the ``serve`` extra installed; a new trainer adds its config class beside
:class:`SACConfig` and reuses both helpers.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import textwrap
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

from bundles.aggregation import GATING_HEADS
from clients.sim.splits import FOLDS

ConfigT = TypeVar("ConfigT")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of dataclass ``cls``, whitespace collapsed, by field name.

    Python keeps no attribute docstrings at run time, so they are read from the source of the class
    and of its dataclass bases (a field documented only in a base keeps that base's docstring); a
    field without one maps to ``""``.
    """
    docs = {f.name: "" for f in dataclasses.fields(cls)}
    # Base classes first, so a subclass's docstring wins for a field it redefines.
    for klass in reversed([k for k in cls.__mro__ if dataclasses.is_dataclass(k)]):
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = next(n for n in tree.body if isinstance(n, ast.ClassDef)).body
        for node, following in zip(body, [*body[1:], None], strict=True):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and node.target.id in docs
                and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
            ):
                docs[node.target.id] = " ".join(str(following.value.value).split())
    return docs


def config_from_dict(cls: type[ConfigT], values: dict[str, Any]) -> ConfigT:
    """Rebuild a ``cls`` config from ``dataclasses.asdict`` output.

    Lists become tuples (JSON has no tuples); a field missing from ``values`` takes its default,
    which is how a run written before the field existed was trained.

    Raises:
        ValueError: ``values`` names a field ``cls`` does not have, or a value is invalid.
    """
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {unknown}")
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    # Types first, each bad field named: the checks of __post_init__ would otherwise fail on
    # a string where a number goes with a TypeError that names nothing. pydantic is imported
    # here, not at the top: `chorus --help` and the client commands read this module with only
    # the `client` extra installed.
    from pydantic import TypeAdapter, ValidationError

    from trainer.validation import describe

    hints = typing.get_type_hints(cls)
    problems = []
    for name, value in given.items():
        try:
            TypeAdapter(hints[name]).validate_python(value, strict=True)
        except ValidationError as exc:
            problems.append(describe(exc, name))
    if problems:
        raise ValueError(f"{cls.__name__}: {'; '.join(problems)}")
    return cls(**given)


class _PassBudget:
    """The episode budget of a trainer whose every pass runs all N members (SAC, PPO).

    Its first ``exploration_episodes // N`` passes take uniform random actions; the rest learn.
    """

    members: int
    episodes: int
    exploration_episodes: int

    def _check_episode_budget(self) -> None:
        if self.exploration_episodes < self.members:
            raise ValueError("exploration_episodes must be >= members (at least one random pass)")
        if self.episodes <= self.exploration_episodes:
            raise ValueError("episodes must exceed exploration_episodes")

    @property
    def exploration_passes(self) -> int:
        """Passes of uniform random actions: 8 exploration episodes are 8/N passes of N members."""
        return self.exploration_episodes // self.members

    @property
    def total_passes(self) -> int:
        """Passes until the episode budget is reached (exploration included)."""
        learning_episodes = self.episodes - self.exploration_passes * self.members
        return self.exploration_passes + math.ceil(learning_episodes / self.members)


@dataclass(frozen=True)
class _TrainingEnvironment:
    """How every member trainer's environments differ from the recorded data: per-pass load and
    PV factors (domain randomisation) and the discharge guard as part of the battery."""

    load_scale_range: tuple[float, float] = (1.0, 1.0)
    """Domain randomisation: at every pass, each training environment's non-shiftable load is
    multiplied by its own factor, drawn log-uniformly from [low, high] (a home of another size);
    (1, 1), the default, trains on the data as recorded."""
    pv_scale_range: tuple[float, float] = (1.0, 1.0)
    """The same for its PV generation (another array size), drawn independently of the load's."""
    discharge_guard: float | None = None
    """Train (and test) behind the controller's discharge guard: every action the members send to
    the battery is first bounded by ``clients.guard.discharge_guard`` with this share of the
    observed hour's shortfall max(load − PV, 0), as ``chorus drive --discharge-guard`` serves it,
    so the policies learn with the guard they will be served behind; None: no guard."""

    @property
    def randomizes_domain(self) -> bool:
        """Whether any factor range is wider than the single value 1."""
        return (self.load_scale_range, self.pv_scale_range) != ((1.0, 1.0), (1.0, 1.0))

    def _check_environment(self) -> None:
        guard = self.discharge_guard
        if guard is not None and not (math.isfinite(guard) and guard >= 0.0):
            raise ValueError(f"discharge_guard must be a finite share >= 0 or None, got {guard}")
        for name in ("load_scale_range", "pv_scale_range"):
            value = getattr(self, name)
            if (
                len(value) != 2
                or not all(math.isfinite(v) and v > 0 for v in value)
                or value[0] > value[1]
            ):
                raise ValueError(f"{name} must be (low, high) with 0 < low <= high, got {value}")


@dataclass(frozen=True)
class SACConfig(_TrainingEnvironment, _PassBudget):
    """Hyperparameters of one SAC + DvD ensemble training run (``trainer.sac``)."""

    algorithm: ClassVar[str] = "sac"

    seed: int = 0
    """Seed of every random number generator (torch, numpy); members differ by initialisation."""
    fold: int = 1
    """Cross-validation fold, 1–3: trains on FOLDS[fold-1] and tests on the other 10 buildings."""
    members: int = 4
    """Ensemble size N (1 = the paper's Single Policy)."""
    diversity_lambda: float = 0.4
    """λ, weight of the DvD diversity loss in the actors' objective (0 = non-diverse ensemble)."""
    episodes: int = 120
    """Budget in the paper's episodes (a pass of N members = N episodes), exploration included."""
    exploration_episodes: int = 8
    """Episodes of uniform random actions before learning starts (the same for every N)."""
    hidden_sizes: tuple[int, ...] = (128, 128)
    """Widths of each actor's hidden ReLU layers (why 2×128: research/training/README.md)."""
    critic_hidden_sizes: tuple[int, ...] = (256, 256)
    """Widths of each Q network's hidden ReLU+LayerNorm layers (2×256 rather than 2×128: lower
    training cost on fold 1, 86.05 % vs 87.46 % at 40 episodes; research/training/README.md)."""
    action_scale: float = 0.5
    """c_a: actions are c_a·tanh(·), in [−c_a, c_a] of the battery's capacity per hour."""
    gamma: float = 0.986
    """Discount factor γ."""
    tau: float = 0.005
    """Polyak factor τ of the target critic's soft update."""
    alpha: float = 0.2
    """Fixed entropy temperature α (not tuned automatically, as in the paper's code)."""
    learning_rate: float = 3e-4
    """Initial Adam learning rate of actors and critic."""
    final_learning_rate: float = 3e-5
    """Learning rate reached at the last update by the cosine decay."""
    batch_size: int = 256
    """Transitions sampled per member per update; the critic sees N·batch_size."""
    buffer_size: int = 4_194_304
    """Replay buffer capacity in transitions (one transition per building per member per hour).
    2^22 holds every transition of a 120-episode run (2.2 M), so the exploration data is never
    evicted; with 2^18 the training cost rose again once it was (research/training/README.md).
    Memory is taken as the buffer fills: about 520 MB at the end of such a run."""
    updates_per_step: float = 0.5
    """Gradient updates per environment step (fractions accumulate: 0.5 = one every 2 hours)."""
    reward_scale: float = 10.0
    """c_r: each z-scored reward component is multiplied by this."""
    dvd_states: int = 20
    """Number of shared buffer observations on which actors are embedded for the DvD kernel."""
    dvd_jitter: float = 1e-4
    """ε added to the DvD kernel's diagonal: keeps log det finite while actors are alike."""
    dvd_feasible_only: bool = False
    """Clip the DvD embeddings to the actions the battery can carry out at each state's SoC, so
    that members are not pushed apart where their actions have the same effect (a full battery
    cannot charge more), as the paper's code does. Off by default: on fold 1 at 40 episodes it
    raised the training cost from 87.46 % to 91.86 % (research/training/README.md)."""
    ignored_observations: tuple[str, ...] = ("month", "day_type")
    """Observations the networks do not see: the training months (Aug–Dec) never overlap the test
    months, so a z-scored month is pure extrapolation at test time; day_type is dropped as in the
    paper's code."""
    max_pass_steps: int = 0
    """If positive, cut every training pass and evaluation to this many hours (for tests)."""
    torch_threads: int = 1
    """Threads torch may use; 1 because the training machines are shared."""

    def __post_init__(self) -> None:
        if self.fold not in range(1, len(FOLDS) + 1):
            raise ValueError(f"fold must be 1..{len(FOLDS)}, got {self.fold}")
        if self.members < 1:
            raise ValueError(f"members must be >= 1, got {self.members}")
        self._check_episode_budget()
        self._check_environment()
        if self.diversity_lambda < 0.0 or self.updates_per_step <= 0.0:
            raise ValueError("diversity_lambda must be >= 0 and updates_per_step > 0")
        if self.diversity_lambda > 0.0 and self.members < 2:
            raise ValueError("DvD needs at least 2 members; use diversity_lambda=0 for N=1")


# Member trainers (DDPG and TD3 in trainer.deterministic, PPO in trainer.ppo).
# TD3Config subclasses DDPGConfig and changes only the defaults of its three switches.
def _check_buildings(fold: int, buildings: tuple[int, ...]) -> None:
    allowed = FOLDS[fold - 1]
    if len(set(buildings)) != len(buildings) or not set(buildings) <= set(allowed):
        raise ValueError(f"buildings must be distinct source buildings of fold {fold} {allowed}")


def _check_common(fold: int, members: int) -> None:
    if fold not in range(1, len(FOLDS) + 1):
        raise ValueError(f"fold must be 1..{len(FOLDS)}, got {fold}")
    if members < 1:
        raise ValueError(f"members must be >= 1, got {members}")


@dataclass(frozen=True)
class DDPGConfig(_TrainingEnvironment):
    """Hyperparameters of an N-member DDPG ensemble (``trainer.deterministic``), seed 001's
    Table 1.

    Departures for CityLearn are said at each field: the discount, reward and critic are the SAC
    trainer's, so that every algorithm learns the same task.
    """

    algorithm: ClassVar[str] = "ddpg"

    seed: int = 0
    """Seed of every random number generator (torch, numpy); members differ by initialisation."""
    fold: int = 1
    """Cross-validation fold, 1–3: trains on FOLDS[fold-1] and tests on the other 10 buildings."""
    buildings: tuple[int, ...] = ()
    """Source buildings to train on, some of the fold's 5 (seed 002 §4.3.3's specialised
    members: one building each, then composed with ``chorus compose``); empty: all 5."""
    members: int = 4
    """Ensemble size N: independent members (own actor, critic and transitions), one graph."""
    episodes: int = 120
    """Budget in the paper's episodes (a pass of N members = N episodes), as for SAC."""
    observation_steps: int = 1000
    """Hours of uniform random actions before learning (seed 001: 1000 observation steps); each
    hour is one transition per building per member. The observation and reward z-scores are
    fitted on these transitions."""
    hidden_sizes: tuple[int, ...] = (400, 300)
    """Widths of each actor's hidden ReLU layers (seed 001: 400, 300)."""
    critic_hidden_sizes: tuple[int, ...] = (400, 300)
    """Widths of each critic's hidden ReLU+LayerNorm layers (seed 001: 400, 300; the LayerNorm is
    the SAC trainer's critic, a departure)."""
    action_scale: float = 0.5
    """c_a: actions are c_a·tanh(·), in [−c_a, c_a] of the battery's capacity per hour."""
    gamma: float = 0.986
    """Discount factor γ (the SAC trainer's hourly discount; seed 001 used 0.98–0.99)."""
    tau: float = 0.01
    """Polyak factor τ of the target networks' soft update (seed 001: 0.01)."""
    actor_learning_rate: float = 1e-4
    """Adam learning rate of the actors (seed 001: 1e-4)."""
    critic_learning_rate: float = 1e-3
    """Adam learning rate of the critics (seed 001: 1e-3)."""
    batch_size: int = 256
    """Transitions sampled per member per update, from that member's own transitions (seed 001:
    32–512)."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions, all members together (seed 001: 10^6); rounded down to a
    multiple of the number of environments so that every member keeps its own rows."""
    updates_per_step: float = 0.5
    """Gradient updates per environment hour (fractions accumulate), the SAC trainer's rate."""
    reward_scale: float = 10.0
    """c_r: each z-scored reward component is multiplied by this (the SAC trainer's reward)."""
    ou_theta: float = 0.15
    """θ of the Ornstein–Uhlenbeck exploration noise, per hour (seed 001: 0.15)."""
    ou_sigma: float = 0.2
    """σ of the Ornstein–Uhlenbeck noise in units of c_a. Seed 001's 1.0 suits its pendulum-scale
    actions; here its stationary std 1.9·c_a would pin every action at ±c_a. 0.2 gives 0.38·c_a."""
    twin_critics: bool = False
    """Two critics per member and the minimum of their targets (TD3's clipped double Q)."""
    policy_delay: int = 1
    """Critic updates per actor and target update (TD3: 2)."""
    target_policy_noise: float = 0.0
    """Std of the Gaussian noise on the target action, in units of c_a (TD3: 0.2)."""
    target_noise_clip: float = 0.0
    """The target noise is clipped to ±this·c_a (TD3: 0.5)."""
    ignored_observations: tuple[str, ...] = ("month", "day_type")
    """Observations the networks do not see (as for SAC: test months never occur in training)."""
    max_pass_steps: int = 0
    """If positive, cut every training pass and evaluation to this many hours (for tests)."""
    torch_threads: int = 1
    """Threads torch may use; 1 because the training machines are shared."""

    def __post_init__(self) -> None:
        _check_common(self.fold, self.members)
        _check_buildings(self.fold, self.buildings)
        self._check_environment()
        if self.observation_steps < 1 or self.policy_delay < 1 or self.updates_per_step <= 0.0:
            raise ValueError("observation_steps, policy_delay must be >= 1, updates_per_step > 0")
        if self.episodes < self.members:
            raise ValueError("episodes must be >= members (at least one pass)")
        if min(self.target_policy_noise, self.target_noise_clip, self.ou_sigma) < 0.0:
            raise ValueError("noise scales must be >= 0")

    @property
    def total_passes(self) -> int:
        """Passes of all N members through the training data until the episode budget is spent."""
        return math.ceil(self.episodes / self.members)


@dataclass(frozen=True)
class TD3Config(DDPGConfig):
    """DDPG's settings with TD3's three changes (Fujimoto et al. 2018)."""

    algorithm: ClassVar[str] = "td3"

    twin_critics: bool = True
    """Two critics per member; targets use the smaller (TD3's clipped double Q)."""
    policy_delay: int = 2
    """Critic updates per actor and target update (TD3's delayed policy updates)."""
    target_policy_noise: float = 0.2
    """Std of the target action's Gaussian smoothing noise, in units of c_a (TD3: 0.2)."""
    target_noise_clip: float = 0.5
    """The smoothing noise is clipped to ±this·c_a (TD3: 0.5)."""


@dataclass(frozen=True)
class PPOConfig(_TrainingEnvironment, _PassBudget):
    """Hyperparameters of an N-member PPO ensemble (``trainer.ppo``).

    Seed 002 trained its PPO members with RLlib and names no settings of its own, so these are
    RLlib 2.1's PPO defaults (clip 0.3, adaptive KL penalty 0.2 → target 0.01, 30 SGD epochs of
    128-sample minibatches over ~4000-sample batches, lr 5e-5, λ = 1, 256×256 networks, a policy
    head that outputs log σ), except where a field says otherwise.
    """

    algorithm: ClassVar[str] = "ppo"

    seed: int = 0
    """Seed of every random number generator (torch, numpy); members differ by initialisation."""
    fold: int = 1
    """Cross-validation fold, 1–3: trains on FOLDS[fold-1] and tests on the other 10 buildings."""
    members: int = 4
    """Ensemble size N: independent members (own policy, value net and rollouts), one graph."""
    episodes: int = 120
    """Budget in the paper's episodes (a pass of N members = N episodes), exploration included."""
    exploration_episodes: int = 8
    """Episodes of uniform random actions whose data fits the observation and reward z-scores (as
    for SAC, so every algorithm learns the same reward); PPO learns nothing from them."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Widths of each policy's hidden layers (RLlib: 256, 256 tanh; ReLU here, the only activation
    of bundle format 1)."""
    value_hidden_sizes: tuple[int, ...] = (256, 256)
    """Widths of each value network's hidden ReLU layers (separate from the policy, as RLlib)."""
    action_scale: float = 0.5
    """c_a: actions are c_a·tanh(x), x ~ N(μ, σ), in [−c_a, c_a] of the capacity per hour."""
    gamma: float = 0.986
    """Discount factor γ (the SAC trainer's hourly discount; RLlib: 0.99)."""
    gae_lambda: float = 1.0
    """λ of generalised advantage estimation (RLlib: 1.0)."""
    rollout_hours: int = 800
    """Hours collected per member between updates; with 5 buildings, 4000 transitions per member
    (RLlib's train batch). A pass's last rollout is shorter: rollouts end with the pass."""
    epochs: int = 30
    """SGD passes over each rollout (RLlib: 30)."""
    minibatch_size: int = 128
    """Transitions per member per gradient step (RLlib: 128)."""
    learning_rate: float = 5e-5
    """Adam learning rate of policies and value networks (RLlib: 5e-5)."""
    clip_ratio: float = 0.3
    """ε of the clipped surrogate: the probability ratio is clipped to [1−ε, 1+ε] (RLlib: 0.3)."""
    kl_coeff: float = 0.2
    """Initial weight of the KL(old ‖ new) penalty (RLlib: 0.2), adapted per member."""
    kl_target: float = 0.01
    """KL per rollout aimed at: the weight ×1.5 above 2× this, ×0.5 below ½× this (RLlib)."""
    value_loss_coeff: float = 1.0
    """Weight of the value MSE in the loss (RLlib: 1.0; RLlib's clip of that MSE at 10 is
    dropped: with the SAC trainer's reward scale the returns are far larger, so it would stop the
    value learning)."""
    reward_scale: float = 10.0
    """c_r: each z-scored reward component is multiplied by this (the SAC trainer's reward)."""
    normalize_advantage: bool = False
    """Standardise each member's advantages over every rollout (zero mean, unit std) before the
    SGD epochs, as RLlib's PPO does; off (the default) trains as every PPO and selection-model run
    so far was trained. Why it exists: the KL penalty β·KL is added to a surrogate that scales
    with the advantages, so with raw advantages (std ~80 at c_r = 10) the adaptive β climbs until
    β·KL matches them — the selection model's 0.2 → 40–58. Standardised, β stays near 1
    (research/seed002/README.md); on its own it did not make the gate learn."""
    ignored_observations: tuple[str, ...] = ("month", "day_type")
    """Observations the networks do not see (as for SAC: test months never occur in training)."""
    max_pass_steps: int = 0
    """If positive, cut every training pass and evaluation to this many hours (for tests)."""
    torch_threads: int = 1
    """Threads torch may use; 1 because the training machines are shared."""

    def __post_init__(self) -> None:
        _check_common(self.fold, self.members)
        self._check_episode_budget()
        self._check_environment()
        if min(self.rollout_hours, self.epochs, self.minibatch_size) < 1:
            raise ValueError("rollout_hours, epochs and minibatch_size must be >= 1")


@dataclass(frozen=True)
class GatingConfig(PPOConfig):
    """Hyperparameters of a learned selection model (``trainer.gating``, seed 002 §4.3).

    PPO (``trainer.ppo``) over a bundle's frozen members: the policy's observation is the env's,
    its action is one weight per member, and the env is stepped with the weighted members' action.
    One policy (``members`` = 1) learns on the bundle's source buildings (the fold is read from the
    bundle's manifest); the PPO settings are ``PPOConfig``'s except where a field says otherwise.
    """

    algorithm: ClassVar[str] = "ppo_gating"

    head: str = "softmax"
    """How the policy's outputs x become member weights: ``softmax`` (w = softmax(x)) or ``raw``
    (w = raw_weight_bound·tanh(x), any sign, as seed 002's main variant)."""
    raw_weight_bound: float = 1.0
    """B of the raw head: each raw weight lies in [−B, B]."""
    fold: int = 0
    """Fold of the bundle's source buildings, 1–3; 0 = the fold of the manifest's
    training.buildings (resolved before the run starts)."""
    members: int = 1
    """Selection policies trained side by side; exactly 1 (one gating network per bundle)."""
    episodes: int = 40
    """Budget in episodes; an episode is one pass of the policy through the 5 source buildings."""
    exploration_episodes: int = 1
    """Passes of uniform random battery actions whose data fits the observation and reward
    z-scores (PPOConfig: 8 member episodes, i.e. 2 passes of 4 members)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Widths of the policy's hidden ReLU layers (smaller than a member's 256×256: it picks among
    N actions rather than acting)."""
    value_hidden_sizes: tuple[int, ...] = (64, 64)
    """Widths of the value network's hidden ReLU layers."""
    rollout_hours: int = 400
    """Hours collected between updates; with 5 buildings, 2000 transitions."""
    epochs: int = 10
    """SGD passes over each rollout (RLlib: 30; 10 to fit a 25-minute run on one core)."""
    learning_rate: float = 3e-4
    """Adam learning rate (RLlib: 5e-5; larger for the short budget)."""
    worlds: tuple[str, ...] = ()
    """Zoo worlds (``clients.sim.worlds``, bill-scored) to train and test in, side by side: every
    source building once per world, with that world's tariff and battery, rewarded by its bill
    alone; none = the CityLearn 2022 data as recorded."""

    def __post_init__(self) -> None:
        if self.fold == 0:  # the bundle's fold, resolved later: check the rest as for fold 1
            dataclasses.replace(self, fold=1)
        else:
            super().__post_init__()
        if self.members != 1:
            raise ValueError(
                f"a gating run trains one selection policy: members must be 1, got {self.members}"
            )
        if self.head not in GATING_HEADS:
            raise ValueError(f"head must be one of {GATING_HEADS}, got {self.head!r}")
        if self.raw_weight_bound <= 0.0:
            raise ValueError("raw_weight_bound must be > 0")


@dataclass(frozen=True)
class GAILConfig(PPOConfig):
    """Hyperparameters of an N-member GAIL ensemble (``trainer.gail``, seed 002's GAIL members).

    The policies are PPO's (``trainer.ppo``, ``PPOConfig``'s settings except where a field says
    otherwise); their reward is −log(1 − D(s, a)) of a discriminator trained against the expert,
    the stochastic DP of ``clients.sim.sdp`` run over the same source buildings and train split.
    """

    algorithm: ClassVar[str] = "gail"

    buildings: tuple[int, ...] = ()
    """Source buildings to train on (and the expert acts on), some of the fold's 5; empty: all."""
    discriminator_hidden_sizes: tuple[int, ...] = (64, 64)
    """Widths of each discriminator's hidden ReLU layers (smaller than the policy: it only has to
    tell two action distributions apart)."""
    discriminator_learning_rate: float = 3e-4
    """Adam learning rate of the discriminators."""
    discriminator_epochs: int = 1
    """Passes of the discriminator over each rollout's pairs before PPO's update on it."""
    discriminator_batch_size: int = 256
    """Member pairs (and as many expert pairs) per discriminator step."""
    learning_rate: float = 3e-4
    """Adam learning rate of policies and value networks (PPOConfig: RLlib's 5e-5; larger for the
    short budget, as the selection model's)."""
    epochs: int = 10
    """SGD passes over each rollout (RLlib: 30; 10 for the budget, as the selection model's)."""
    normalize_advantage: bool = True
    """Standardise advantages per rollout (RLlib's PPO does): the imitation reward's scale is the
    discriminator's, not the bill's, so PPO's step should not depend on it."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_buildings(self.fold, self.buildings)
        if min(self.discriminator_epochs, self.discriminator_batch_size) < 1:
            raise ValueError("discriminator_epochs and discriminator_batch_size must be >= 1")
        if not self.discriminator_learning_rate > 0.0:
            raise ValueError("discriminator_learning_rate must be > 0")
