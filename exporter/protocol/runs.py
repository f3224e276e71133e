"""The paper's protocol runs (§4.1, §5): folds × trials × methods, trained in parallel, resumable.

A *run* is one training of one method on one fold with one seed (trial). Runs are independent, so
they go to separate processes (``jobs``); each checkpoints after every pass under
``runs_dir/<method>/fold<k>/trial<t>/`` and a rerun of the protocol resumes unfinished runs and
skips finished ones (their ``history.json`` holds every pass's record).

Methods (paper §5): ``single`` (N=1), ``non_diverse`` (N=4, λ=0) and ``diverse_<λ>`` (N=4) for
λ ∈ {0.2, 0.4, 0.6, 0.8}.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from exporter.checkpoint import CHECKPOINT_NAME
from exporter.config import SACConfig, config_from_dict
from exporter.sac import train

LOCK_NAME = "run.lock"
"""Per-run file holding the pid of the process training it."""

HISTORY_NAME = "history.json"
"""Per-run file with the config and one record per pass; its presence marks a finished run."""

DIVERSE_LAMBDAS: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
"""The paper's search space for λ."""


@dataclass(frozen=True)
class Method:
    """One row family of the paper's tables."""

    name: str
    label: str
    members: int
    diversity_lambda: float


def method(name: str) -> Method:
    """Parse ``single``, ``non_diverse`` or ``diverse_<λ>``."""
    if name == "single":
        return Method(name, "Single Policy (N=1)", 1, 0.0)
    if name == "non_diverse":
        return Method(name, "Non-diverse (N=4)", 4, 0.0)
    prefix = "diverse_"
    if name.startswith(prefix):
        try:
            lam = float(name.removeprefix(prefix))
        except ValueError:
            lam = -1.0
        if lam > 0.0:
            return Method(name, f"Diverse (N=4, λ={lam:g})", 4, lam)
    raise ValueError(f"unknown method {name!r}; use single, non_diverse or diverse_<λ> (λ > 0)")


DEFAULT_METHODS: tuple[str, ...] = (
    "single",
    "non_diverse",
    *(f"diverse_{lam:g}" for lam in DIVERSE_LAMBDAS),
)


@dataclass(frozen=True)
class RunSpec:
    """One training run of the protocol."""

    method: Method
    fold: int
    trial: int

    def config(self, base: SACConfig) -> SACConfig:
        """``base`` with this run's ensemble size, λ, fold and seed (seed = trial)."""
        return dataclasses.replace(
            base,
            members=self.method.members,
            fold=self.fold,
            seed=self.trial,
            diversity_lambda=self.method.diversity_lambda,
        )

    def directory(self, runs_dir: Path) -> Path:
        """Where this run keeps its checkpoint and history."""
        return runs_dir / self.method.name / f"fold{self.fold}" / f"trial{self.trial}"


def run_specs(methods: Sequence[str], folds: Sequence[int], trials: int) -> list[RunSpec]:
    """Every (method, fold, trial) combination, trials numbered from 0."""
    return [RunSpec(method(m), f, t) for f in folds for t in range(trials) for m in methods]


def claim(directory: Path) -> bool:
    """Take the run's lock file, so that several ``chorus evaluate`` processes can share a runs dir.

    A lock whose process is gone (a killed session) is taken over; the run then resumes from its
    checkpoint.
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
            handle.write(str(os.getpid()))
        return True
    return False


def _alive(lock: Path) -> bool:
    try:
        pid = int(lock.read_text() or "0")
        os.kill(pid, 0)
    except (ValueError, ProcessLookupError, FileNotFoundError):
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def run_one(spec: RunSpec, base: dict[str, Any], runs_dir: str, position: int = 0) -> str | None:
    """Train one run to completion (resuming from its checkpoint).

    Runs in a worker process: arguments are plain data so they pickle under ``spawn``.

    Returns:
        Its history path, or None when another process is training it right now.
    """
    config = spec.config(config_from_dict(SACConfig, base))
    directory = spec.directory(Path(runs_dir))
    history_path = directory / HISTORY_NAME
    if history_path.exists():
        return str(history_path)
    if not claim(directory):
        return None
    try:
        label = f"{spec.method.name} f{spec.fold} t{spec.trial}"
        with tqdm(total=config.total_passes, desc=label, position=position, leave=False) as bar:
            result = train(config, directory, on_pass=lambda r: bar.update(r["pass"] - bar.n))
        payload = {
            "config": dataclasses.asdict(config),
            "method": spec.method.name,
            "history": result.history,
        }
        tmp = history_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(payload) + "\n")
        tmp.replace(history_path)
        # The checkpoint's buffer is tens of MB and only needed to resume; the history suffices.
        (directory / CHECKPOINT_NAME).unlink(missing_ok=True)
    finally:
        (directory / LOCK_NAME).unlink(missing_ok=True)
    return str(history_path)


def run_protocol(
    specs: Sequence[RunSpec], base: SACConfig, runs_dir: Path, jobs: int = 1
) -> list[Path]:
    """Run every spec (``jobs`` at a time in separate processes).

    Returns:
        The history paths of the runs that are finished (runs that another process holds are
        skipped; rerun to collect them).
    """
    base_dict = dataclasses.asdict(base)
    if jobs <= 1:
        done = [run_one(s, base_dict, str(runs_dir), 1) for s in tqdm(specs, desc="runs")]
        return [Path(p) for p in done if p is not None]
    context = multiprocessing.get_context("spawn")
    paths: list[Path] = []
    with ProcessPoolExecutor(
        jobs, mp_context=context, initializer=tqdm.set_lock, initargs=(context.RLock(),)
    ) as pool:
        futures = [
            pool.submit(run_one, s, base_dict, str(runs_dir), 1 + i % jobs)
            for i, s in enumerate(specs)
        ]
        for future in tqdm(as_completed(futures), total=len(futures), desc="runs"):
            path = future.result()
            if path is not None:
                paths.append(Path(path))
    return paths
