"""Finished protocol runs, read back from their ``history.json`` for the report and the figures."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exporter.evaluation import EVALUATION_STRATEGIES
from exporter.protocol.runs import HISTORY_NAME

STRATEGY_LABELS = {"sigma_weighted": "σ-weighted", "mean": "Simple-averaging", "min_sigma": "Min-σ"}
"""The paper's names of the aggregations, for tables and legends."""


@dataclass(frozen=True)
class RunResult:
    """The evaluated passes of one finished run."""

    method: str
    fold: int
    trial: int
    members: int
    episodes: np.ndarray
    """Episodes completed at each evaluation (exploration end first)."""
    test_cost: dict[str, np.ndarray]
    """Normalised test cost per strategy at each evaluation."""
    train_cost: np.ndarray
    action_std: np.ndarray
    sigma_cv: np.ndarray


def load_results(runs_dir: Path) -> list[RunResult]:
    """Every finished run under ``runs_dir``."""
    results = []
    for path in sorted(runs_dir.glob(f"*/fold*/trial*/{HISTORY_NAME}")):
        payload = json.loads(path.read_text())
        config = payload["config"]
        evaluated = [r for r in payload["history"] if "charts/test_cost/sigma_weighted" in r]
        results.append(
            RunResult(
                method=payload["method"],
                fold=int(config["fold"]),
                trial=int(config["seed"]),
                members=int(config["members"]),
                episodes=np.array([r["episodes"] for r in evaluated]),
                test_cost={
                    s: np.array([r[f"charts/test_cost/{s}"] for r in evaluated])
                    for s in EVALUATION_STRATEGIES
                },
                train_cost=np.array([r["charts/train_cost"] for r in evaluated]),
                action_std=np.array([r["charts/action_std"] for r in evaluated]),
                sigma_cv=np.array([r["charts/sigma_cv"] for r in evaluated]),
            )
        )
    return results


def cost_at(run: RunResult, episode: int, strategy: str) -> float:
    """Test cost after the last evaluation at or before ``episode`` (NaN if none)."""
    mask = run.episodes <= episode
    return float(run.test_cost[strategy][mask][-1]) if mask.any() else float("nan")


def best_diverse(results: Sequence[RunResult]) -> str | None:
    """The diverse method (λ) with the lowest mean final σ-weighted test cost (paper's choice)."""
    finals: dict[str, list[float]] = {}
    for run in results:
        if run.method.startswith("diverse_"):
            finals.setdefault(run.method, []).append(float(run.test_cost["sigma_weighted"][-1]))
    return min(finals, key=lambda m: float(np.mean(finals[m]))) if finals else None


def by_method(results: Iterable[RunResult]) -> dict[str, list[RunResult]]:
    """Group runs by method name."""
    groups: dict[str, list[RunResult]] = {}
    for run in results:
        groups.setdefault(run.method, []).append(run)
    return groups
