"""The paper's protocol runs (§4.1, §5): folds × trials × methods, trained in parallel, resumable.

A *run* is one training of one method on one fold with one seed (trial). Runs are independent, so
they go to separate processes (``jobs``) or, with ``engine="ray"``, to Ray tasks on a cluster
(``trainer.zeroshot.engines``); each checkpoints after every pass under
``runs_dir/<method>/fold<k>/trial<t>/`` and a rerun of the protocol resumes unfinished runs and
skips finished ones (their ``history.json`` holds every pass's record). A finished run keeps its
exported ``bundle/`` (small: the ONNX members) and drops its checkpoint (the replay buffer). A run
being trained holds its lock file (:func:`claim`), so several protocols, on one machine or on the
nodes of a cluster, can share a runs directory.

Methods (paper §5 and issues #11, #13), :data:`METHODS`:

=================  ===========================================================================
``single``         SAC, N=1
``non_diverse``    SAC, N=4, λ=0
``diverse_<λ>``    SAC + DvD, N=4, λ > 0 (the paper's λ ∈ {0.2, 0.4, 0.6, 0.8});
                   ``diverse_<λ>_n<N>`` the same with N ≥ 2 members (its Appendix A: N ∈ {2, 4, 8})
``randomised``     ``diverse_0.4`` trained with domain randomisation: every pass scales each
                   training building's load and PV by factors drawn log-uniformly from [0.5, 2]
                   (:data:`RANDOMISED_RANGES`, issue #14.3)
``td3``, ``ddpg``  N=4 independent deterministic members (``trainer.deterministic``)
``ppo``            N=4 independent stochastic PPO members (``trainer.ppo``)
``specialised``    one TD3 member per source building of the fold (seed 002 §4.3.3), composed
``heterogeneous``  the same fold and trial's ``diverse_0.4`` + ``td3`` + ``ppo`` members, composed
``gated``          a softmax selection model (``trainer.gating``) over ``diverse_0.4``'s bundle
=================  ===========================================================================

Each method declares the aggregation strategies that apply to it (:attr:`Method.strategies`):
the σ strategies only when every member is stochastic, the fixed rules that need no σ for every
fixed-member ensemble, ``gating`` for the gated one. Strategies the trainer does not test after
each pass are tested once on the finished run's bundle (a record marked ``"final"``).
``heterogeneous`` and ``gated`` are built from other runs of the same fold and trial: those are
reused when finished and trained first otherwise.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import socket
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from clients.sim.splits import sources, targets
from trainer.checkpoint import CHECKPOINT_NAME
from trainer.config import (
    DDPGConfig,
    GatingConfig,
    PPOConfig,
    SACConfig,
    TD3Config,
    config_from_dict,
)
from trainer.evaluation import TEST_COST_PREFIX
from trainer.zeroshot.engines import Submit, open_engine

LOCK_NAME = "run.lock"
"""Per-run file holding the pid and host name of the process training it."""

HISTORY_NAME = "history.json"
"""Per-run file with the config and one record per pass; its presence marks a finished run."""

BUNDLE_NAME = "bundle"
"""Per-run directory of the finished run's exported bundle (what dependent methods build on)."""

DIVERSE_LAMBDAS: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
"""The paper's search space for λ."""

SIGMA_STRATEGIES: tuple[str, ...] = ("sigma_weighted", "min_sigma")
"""Strategies that need every member's σ (``bundles.aggregation.NEEDS_SIGMA``)."""
FIXED_STRATEGIES: tuple[str, ...] = ("mean", "data_center", "density", "majority_direction")
"""Fixed rules that need no σ: every fixed-member ensemble is tested under them."""
STOCHASTIC_STRATEGIES: tuple[str, ...] = (
    "sigma_weighted",
    "mean",
    "min_sigma",
    *FIXED_STRATEGIES[1:],
)
"""σ-weighted, mean and min-σ (Tables 1–2's, tested after every pass) and the other fixed rules."""
GATED_STRATEGIES: tuple[str, ...] = ("gating",)

COMPOSED_FROM_SAC = "diverse_0.4"
"""The SAC run that ``heterogeneous`` and ``gated`` build on (the shipped default bundle's λ)."""

TRAINED_KINDS: tuple[str, ...] = ("sac", "td3", "ddpg", "ppo")
"""Kinds whose run is one training of one ``trainer.algorithms`` trainer."""
GATING_KEY = "gating"
"""Key of the selection model's ``GatingConfig`` in :func:`default_bases`."""


@dataclass(frozen=True)
class Method:
    """One row family of the report's tables."""

    name: str
    label: str
    members: int
    diversity_lambda: float = 0.0
    kind: str = "sac"
    """How a run is made: one trainer (:data:`TRAINED_KINDS`), ``specialised``,
    ``heterogeneous`` or ``gated``."""
    strategies: tuple[str, ...] = STOCHASTIC_STRATEGIES
    """The aggregations its runs are tested under (the report shows "—" for the others)."""
    requires: tuple[str, ...] = ()
    """Methods whose runs of the same fold and trial it is built from."""
    config: tuple[tuple[str, Any], ...] = ()
    """Its trainer's config fields beyond fold, seed, N and λ, as (field, value) pairs (a tuple,
    so a method stays hashable): what makes ``randomised`` differ from ``diverse_0.4``."""


RANDOMISED_RANGES: tuple[tuple[str, Any], ...] = (
    ("load_scale_range", (0.5, 2.0)),
    ("pv_scale_range", (0.5, 2.0)),
)
"""``randomised``'s factor ranges, "a factor of 2 either way", set before any run and never tuned
(``research/training/domain_randomization/``)."""

METHODS: dict[str, Method] = {
    "single": Method("single", "Single Policy (N=1)", 1),
    "non_diverse": Method("non_diverse", "Non-diverse (N=4)", 4),
    "randomised": Method(
        "randomised",
        "Diverse (N=4, λ=0.4), randomised load and PV",
        4,
        0.4,
        config=RANDOMISED_RANGES,
    ),
    "td3": Method("td3", "TD3 (N=4)", 4, kind="td3", strategies=FIXED_STRATEGIES),
    "ddpg": Method("ddpg", "DDPG (N=4)", 4, kind="ddpg", strategies=FIXED_STRATEGIES),
    "ppo": Method("ppo", "PPO (N=4)", 4, kind="ppo"),
    "specialised": Method(
        "specialised",
        "Specialised TD3 (one member per source building, N=5)",
        5,
        kind="specialised",
        strategies=FIXED_STRATEGIES,
    ),
    "heterogeneous": Method(
        "heterogeneous",
        "Heterogeneous (diverse SAC λ=0.4 + TD3 + PPO, N=12)",
        12,
        kind="heterogeneous",
        strategies=FIXED_STRATEGIES,
        requires=(COMPOSED_FROM_SAC, "td3", "ppo"),
    ),
    "gated": Method(
        "gated",
        "Gated (softmax selection over diverse SAC λ=0.4, N=4)",
        4,
        kind="gated",
        strategies=GATED_STRATEGIES,
        requires=(COMPOSED_FROM_SAC,),
    ),
}
"""Every method but ``diverse_<λ>`` (:func:`method` parses those)."""


def method(name: str) -> Method:
    """A name of :data:`METHODS`, ``diverse_<λ>`` (N=4) or ``diverse_<λ>_n<N>`` (N ≥ 2)."""
    if name in METHODS:
        return METHODS[name]
    match = re.fullmatch(r"diverse_(\d+(?:\.\d*)?|\.\d+)(?:_n(\d+))?", name)
    if match:
        lam, members = float(match[1]), 4 if match[2] is None else int(match[2])
        # DvD's determinant needs two members; a one-member run is ``single``.
        if lam > 0.0 and members >= 2:
            return Method(name, f"Diverse (N={members}, λ={lam:g})", members, lam)
    raise ValueError(
        f"unknown method {name!r}; use {', '.join(METHODS)}, diverse_<λ> (λ > 0) "
        "or diverse_<λ>_n<N> (N >= 2)"
    )


DEFAULT_METHODS: tuple[str, ...] = (
    "single",
    "non_diverse",
    *(f"diverse_{lam:g}" for lam in DIVERSE_LAMBDAS),
)


def default_bases(base: SACConfig, keys: Iterable[str] = ()) -> dict[str, Any]:
    """The base config of ``sac`` and of each of ``keys`` (:data:`CONFIG_CLASSES`' names).

    SAC's is ``base``; the others are their trainers' defaults with ``base``'s budget:
    ``episodes``, ``max_pass_steps`` and ``torch_threads`` apply to the TD3, DDPG and PPO members
    too (and PPO's ``exploration_episodes``); the selection model keeps its own episode budget
    (passes over its frozen members) and takes the other two. Only the configs asked for are
    built, so that a budget too small for one trainer does not stop the others' runs.
    """
    steps, threads = base.max_pass_steps, base.torch_threads
    make: dict[str, Callable[[], Any]] = {
        "td3": lambda: TD3Config(
            episodes=base.episodes, max_pass_steps=steps, torch_threads=threads
        ),
        "ddpg": lambda: DDPGConfig(
            episodes=base.episodes, max_pass_steps=steps, torch_threads=threads
        ),
        "ppo": lambda: PPOConfig(
            episodes=base.episodes,
            exploration_episodes=base.exploration_episodes,
            max_pass_steps=steps,
            torch_threads=threads,
        ),
        GATING_KEY: lambda: GatingConfig(max_pass_steps=steps, torch_threads=threads),
    }
    return {"sac": base} | {key: make[key]() for key in keys if key in make}


def config_keys(specs: Iterable[RunSpec]) -> set[str]:
    """The :func:`default_bases` keys that ``specs`` and the runs they need are built with."""
    keys = {"sac"}
    for spec in specs:
        for m in (spec.method, *(r.method for r in spec.requirements())):
            keys |= set(KIND_CONFIGS.get(m.kind, (m.kind,)))
    return keys


KIND_CONFIGS: dict[str, tuple[str, ...]] = {
    "specialised": ("td3",),
    "heterogeneous": ("sac",),
    "gated": (GATING_KEY,),
}
"""The base configs a composed kind's runs read (a trained kind reads its own)."""


CONFIG_CLASSES: dict[str, type] = {
    "sac": SACConfig,
    "td3": TD3Config,
    "ddpg": DDPGConfig,
    "ppo": PPOConfig,
    GATING_KEY: GatingConfig,
}
"""The config class of each :func:`default_bases` key (to rebuild them in a worker)."""


@dataclass(frozen=True)
class RunSpec:
    """One training run of the protocol."""

    method: Method
    fold: int
    trial: int

    def config(self, base: Any) -> Any:
        """``base`` with this run's fold and seed (seed = trial), ensemble size and λ (SAC), and
        its method's own fields (:attr:`Method.config`)."""
        changes: dict[str, Any] = {"fold": self.fold, "seed": self.trial}
        if isinstance(base, SACConfig):
            changes["diversity_lambda"] = self.method.diversity_lambda
        if not isinstance(base, GatingConfig):
            changes["members"] = self.method.members
            changes.update(self.method.config)
        return dataclasses.replace(base, **changes)

    def directory(self, runs_dir: Path) -> Path:
        """Where this run keeps its checkpoint and history."""
        return runs_dir / self.method.name / f"fold{self.fold}" / f"trial{self.trial}"

    def requirements(self) -> list[RunSpec]:
        """The runs (same fold and trial) this one is built from."""
        return [RunSpec(method(m), self.fold, self.trial) for m in self.method.requires]


def run_specs(methods: Sequence[str], folds: Sequence[int], trials: int) -> list[RunSpec]:
    """Every (method, fold, trial) combination, trials numbered from 0."""
    return [RunSpec(method(m), f, t) for f in folds for t in range(trials) for m in methods]


def claim(directory: Path) -> bool:
    """Take the run's lock file, so that several ``chorus evaluate`` processes can share a runs dir.

    A lock whose process is gone (a killed session) is taken over; the run then resumes from its
    checkpoint. A lock taken on another host (a cluster node) is respected while it exists: this
    host cannot tell whether that process lives, so a dead node's locks are removed by hand.
    """
    directory.mkdir(parents=True, exist_ok=True)
    lock = directory / LOCK_NAME
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if _alive(lock):
                return False
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as handle:
            handle.write(f"{os.getpid()} {socket.gethostname()}")
        return True
    return False


def _alive(lock: Path) -> bool:
    try:
        pid, *host = lock.read_text().split() or ["0"]
        if host and host[0] != socket.gethostname():
            return True
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError, FileNotFoundError):
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


@dataclass(frozen=True)
class Built:
    """What building one run produced: its config, evaluated records and bundle."""

    config: dict[str, Any]
    history: list[dict[str, Any]]
    max_steps: int
    """Hours of each test rollout (the config's ``max_pass_steps``; 0 = the whole split)."""
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Further payload entries (a composed run's member runs)."""


Builder = Callable[[RunSpec, Mapping[str, Any], Path, list[Path], int], Built]
"""``(spec, bases, run directory, required runs' bundles, bar position) → Built``."""


def run_one(
    spec: RunSpec, bases: Mapping[str, dict[str, Any]], runs_dir: str, position: int = 0
) -> str | None:
    """Train one run to completion (resuming from its checkpoint), its requirements first.

    Runs in a worker process: arguments are plain data so they pickle under ``spawn``.

    Args:
        spec: the run.
        bases: :func:`default_bases` as ``dataclasses.asdict`` dictionaries.
        runs_dir: the protocol's run directories.
        position: the progress bar's line.

    Returns:
        Its history path, or None when another process is training it (or a run it needs).
    """
    directory = spec.directory(Path(runs_dir))
    history_path = directory / HISTORY_NAME
    if history_path.exists():
        return str(history_path)
    bundles = []
    for required in spec.requirements():
        if run_one(required, bases, runs_dir, position) is None:
            return None
        bundles.append(required.directory(Path(runs_dir)) / BUNDLE_NAME)
    if not claim(directory):
        return None
    try:
        configs: dict[str, Any] = {
            k: config_from_dict(CONFIG_CLASSES[k], v) for k, v in bases.items()
        }
        built = BUILDERS[spec.method.kind](spec, configs, directory, bundles, position)
        history = built.history + _final_record(spec, built, directory / BUNDLE_NAME)
        payload = {
            "method": spec.method.name,
            "fold": spec.fold,
            "trial": spec.trial,
            "members": spec.method.members,
            "strategies": list(spec.method.strategies),
            "config": built.config,
            "history": history,
            **built.extra,
        }
        _write_json(history_path, payload)
        # The checkpoint's buffer is tens of MB and only needed to resume; the history suffices.
        (directory / CHECKPOINT_NAME).unlink(missing_ok=True)
    finally:
        (directory / LOCK_NAME).unlink(missing_ok=True)
    return str(history_path)


def _write_json(path: Path, payload: Mapping[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload) + "\n")
    tmp.replace(path)


def _bar(label: str, total: int, position: int) -> tqdm:
    return tqdm(total=total, desc=label, position=position, leave=False)


def _train_and_export(config: Any, directory: Path, label: str, position: int) -> Any:
    """One trainer run (resumed from ``directory``), exported to ``directory/bundle``."""
    from trainer import algorithms

    with _bar(label, config.total_passes, position) as bar:
        result = algorithms.train(
            config, directory, on_pass=lambda r: bar.update(r["pass"] - bar.n)
        )
    _fresh(directory / BUNDLE_NAME)
    algorithms.export(
        result, directory / BUNDLE_NAME, name=label.split()[0], version=_version(label)
    )
    return result


def _fresh(path: Path) -> None:
    """Remove a bundle left half-written by a killed run (it is rewritten from the checkpoint)."""
    if path.exists():
        shutil.rmtree(path)


def _version(label: str) -> str:
    return label.replace(" ", "-")


def _label(spec: RunSpec) -> str:
    return f"{spec.method.name} f{spec.fold} t{spec.trial}"


def _build_trained(
    spec: RunSpec, bases: Mapping[str, Any], directory: Path, _: list[Path], position: int
) -> Built:
    config = spec.config(bases[spec.method.kind])
    result = _train_and_export(config, directory, _label(spec), position)
    return Built(dataclasses.asdict(config), list(result.history), config.max_pass_steps)


def _build_specialised(
    spec: RunSpec, bases: Mapping[str, Any], directory: Path, _: list[Path], position: int
) -> Built:
    """One single-member TD3 run per source building (each resumable), then composed."""
    base = bases["td3"]
    members = []
    for building in sources(spec.fold):
        config = dataclasses.replace(
            base, fold=spec.fold, seed=spec.trial, members=1, buildings=(building,)
        )
        sub = directory / f"building{building}"
        history_path = sub / HISTORY_NAME
        if not history_path.exists():
            label = f"specialised f{spec.fold} t{spec.trial} b{building}"
            result = _train_and_export(config, sub, label, position)
            _write_json(
                history_path, {"config": dataclasses.asdict(config), "history": result.history}
            )
            (sub / CHECKPOINT_NAME).unlink(missing_ok=True)
        members.append({"building": building, **json.loads(history_path.read_text())})
    bundles = [directory / f"building{m['building']}" / BUNDLE_NAME for m in members]
    episodes = max(m["history"][-1]["episodes"] for m in members)
    record = _compose_and_test(spec, bundles, directory, episodes, base.max_pass_steps)
    config = {"td3": dataclasses.asdict(base), "buildings": list(sources(spec.fold))}
    return Built(config, [record], base.max_pass_steps, {"member_runs": members})


def _build_heterogeneous(
    spec: RunSpec, bases: Mapping[str, Any], directory: Path, bundles: list[Path], _: int
) -> Built:
    """The required runs' bundles composed into one format 2 bundle and tested."""
    runs = [b.parent / HISTORY_NAME for b in bundles]
    episodes = max(json.loads(p.read_text())["history"][-1]["episodes"] for p in runs)
    max_steps = bases["sac"].max_pass_steps
    record = _compose_and_test(spec, bundles, directory, episodes, max_steps)
    config = {"composed_from": [str(p.parent.relative_to(directory.parents[2])) for p in runs]}
    return Built(config, [record], max_steps)


def _compose_and_test(
    spec: RunSpec, bundles: list[Path], directory: Path, episodes: int, max_steps: int
) -> dict[str, Any]:
    """Compose ``bundles`` into ``directory/bundle`` and test it under the method's strategies."""
    from trainer.compose import compose_spec
    from trainer.evaluation import bundle_members_fn, evaluate_ensemble

    out = directory / BUNDLE_NAME
    _fresh(out)
    compose_spec(
        {
            "name": spec.method.name,
            "version": _version(_label(spec)),
            "default_strategy": "mean",
            "sources": [{"bundle": str(b)} for b in bundles],
        },
        out,
        base_dir=directory,
    )
    evaluation = evaluate_ensemble(
        bundle_members_fn(out),
        targets(spec.fold),
        split="test",
        strategies=spec.method.strategies,
        max_steps=max_steps,
    )
    return {"episodes": episodes, **evaluation.as_record()}


def _build_gated(
    spec: RunSpec, bases: Mapping[str, Any], directory: Path, bundles: list[Path], position: int
) -> Built:
    """A selection model trained over the required SAC run's frozen bundle, then exported."""
    from trainer import gating

    config = spec.config(bases[GATING_KEY])
    (members,) = bundles
    with _bar(_label(spec), config.total_passes, position) as bar:
        result = gating.train(config, members, directory, lambda r: bar.update(r["pass"] - bar.n))
    out = directory / BUNDLE_NAME
    _fresh(out)
    gating.export(result, members, out, name=spec.method.name, version=_version(_label(spec)))
    return Built(dataclasses.asdict(config), list(result.history), config.max_pass_steps)


BUILDERS: dict[str, Builder] = {
    **{kind: _build_trained for kind in TRAINED_KINDS},
    "specialised": _build_specialised,
    "heterogeneous": _build_heterogeneous,
    "gated": _build_gated,
}
"""How each :attr:`Method.kind` makes a run."""


def _final_record(spec: RunSpec, built: Built, bundle: Path) -> list[dict[str, Any]]:
    """The method's strategies the last test left out, tested once on the run's bundle (behind
    the discharge guard its members trained behind, as the trainer's own tests ran)."""
    from trainer.evaluation import bundle_members_fn, evaluate_ensemble

    tested = [r for r in built.history if any(k.startswith(TEST_COST_PREFIX) for k in r)]
    last = tested[-1] if tested else {}
    missing = [s for s in spec.method.strategies if TEST_COST_PREFIX + s not in last]
    if not missing:
        return []
    evaluation = evaluate_ensemble(
        bundle_members_fn(bundle),
        targets(spec.fold),
        split="test",
        strategies=missing,
        max_steps=built.max_steps,
        discharge_guard=built.config.get("discharge_guard"),
    )
    return [{"episodes": last.get("episodes", 0), "final": True, **evaluation.as_record()}]


def with_requirements(specs: Sequence[RunSpec]) -> tuple[list[RunSpec], list[RunSpec]]:
    """``specs`` as two waves: runs built from nothing (the requirements added), then the rest."""
    first: list[RunSpec] = []
    for spec in [*specs, *(r for s in specs for r in s.requirements())]:
        if not spec.method.requires and spec not in first:
            first.append(spec)
    return first, [s for s in specs if s.method.requires]


def run_protocol(
    specs: Sequence[RunSpec],
    base: SACConfig,
    runs_dir: Path,
    jobs: int = 1,
    bases: Mapping[str, Any] | None = None,
    engine: str = "local",
    ray_address: str | None = None,
) -> list[Path]:
    """Run every spec on ``engine`` (``jobs`` processes at a time by default), needed runs first.

    Args:
        specs: the runs.
        base: the SAC runs' config (its budget sets the other trainers', :func:`default_bases`).
        runs_dir: where the runs live (with ``ray``: a path every node sees).
        jobs: runs trained at the same time (with ``ray``: a new local instance's CPUs).
        bases: configs to use instead of :func:`default_bases`' (by its keys; tests shrink them).
        engine: ``local`` (processes on this machine) or ``ray`` (one Ray task per run),
            ``trainer.zeroshot.engines``.
        ray_address: ``ray`` only: None starts a local Ray instance, ``"auto"`` or
            ``"ray://<head>:10001"`` connects to a cluster.

    Returns:
        The history paths of the runs that are finished, required runs included (runs that another
        process holds are skipped; rerun to collect them).

    Raises:
        trainer.zeroshot.engines.EngineError: ``ray`` chosen and not installed.
    """
    configs = default_bases(base, config_keys(specs)) | dict(bases or {})
    plain = {k: dataclasses.asdict(v) for k, v in configs.items()}
    if engine == "ray":  # a Ray worker's working directory is not ours
        runs_dir = runs_dir.resolve()
    cpus = max(c.get("torch_threads", 1) for c in plain.values())
    paths: list[Path] = []
    with open_engine(engine, jobs, ray_address, cpus) as submit:
        for wave in with_requirements(specs):
            paths += _run_wave(wave, plain, runs_dir, jobs, submit)
    return paths


def _run_wave(
    specs: Sequence[RunSpec],
    bases: dict[str, dict[str, Any]],
    runs_dir: Path,
    jobs: int,
    submit: Submit,
) -> list[Path]:
    if not specs:
        return []
    with tqdm(total=len(specs), desc="runs") as bar:
        futures = []
        for i, spec in enumerate(specs):
            future = submit(
                _cpus(spec, bases), run_one, spec, bases, str(runs_dir), 1 + i % max(jobs, 1)
            )
            future.add_done_callback(lambda _: bar.update())
            futures.append(future)
        for future in as_completed(futures):
            future.result()  # the first failure stops the protocol
    done = [future.result() for future in futures]
    return [Path(p) for p in done if p is not None]


def _cpus(spec: RunSpec, bases: Mapping[str, Mapping[str, Any]]) -> int:
    """The CPUs one run asks of its engine: its configs' ``torch_threads``."""
    keys = KIND_CONFIGS.get(spec.method.kind, (spec.method.kind,))
    return max((int(bases[k].get("torch_threads", 1)) for k in keys if k in bases), default=1)
