"""Finished protocol runs, read back from their ``history.json`` for the report and the figures."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainer.evaluation import EVALUATION_STRATEGIES, SOURCE_COST_PREFIX, TEST_COST_PREFIX
from trainer.zeroshot.runs import HISTORY_NAME, method

STRATEGY_LABELS = {
    "sigma_weighted": "σ-weighted",
    "mean": "Simple-averaging",
    "min_sigma": "Min-σ",
    "data_center": "Data center",
    "density": "Density",
    "majority_direction": "Majority direction",
    "gating": "Gating",
}
"""The papers' names of the aggregations, for tables and legends."""


@dataclass(frozen=True)
class RunResult:
    """The evaluated passes of one finished run."""

    method: str
    fold: int
    trial: int
    members: int
    episodes: np.ndarray
    """Episodes completed at each evaluation after a training pass (exploration end first)."""
    test_cost: dict[str, np.ndarray]
    """Normalised test cost per strategy at each evaluation (NaN where it was not tested)."""
    train_cost: np.ndarray
    action_std: np.ndarray
    sigma_cv: np.ndarray
    final_cost: Mapping[str, float] | None = None
    """Each of the method's strategies' last test cost, the finished bundle's test included
    (None: the method's strategies are those of ``test_cost``)."""
    source_cost: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)
    """Noise-free cost per strategy on the run's own training buildings' training split at each
    evaluation (paper 000's Figure 4; NaN for passes of runs logged before it was)."""

    def final(self, strategy: str) -> float:
        """The run's last test cost under ``strategy`` (NaN if it never was tested)."""
        if self.final_cost is not None:
            return float(self.final_cost.get(strategy, float("nan")))
        return last_finite(self.test_cost.get(strategy))


def last_finite(values: np.ndarray | None) -> float:
    """The last finite entry of ``values`` (NaN if there is none, or no series at all)."""
    finite = np.array([]) if values is None else values[np.isfinite(values)]
    return float(finite[-1]) if finite.size else float("nan")


def is_lambda_method(name: str) -> bool:
    """Whether ``name`` is a diverse N=4 method, one λ of Tables 1–2 and Figure 7 (the N sweep's
    other sizes are not)."""
    return name.startswith("diverse_") and method(name).members == 4


def _series(records: Sequence[Mapping[str, Any]], key: str) -> np.ndarray:
    """One float per record, NaN where a record lacks ``key`` or holds null."""
    return np.array([np.nan if r.get(key) is None else float(r[key]) for r in records])


def run_result(payload: Mapping[str, Any]) -> RunResult:
    """One ``history.json`` payload (runs written before the multi-method protocol too)."""
    config = payload["config"]
    strategies = list(payload.get("strategies", EVALUATION_STRATEGIES))
    tested = [r for r in payload["history"] if any(k.startswith(TEST_COST_PREFIX) for k in r)]
    passes = [r for r in tested if not r.get("final")]
    final = {}
    for strategy in strategies:
        final[strategy] = last_finite(_series(tested, TEST_COST_PREFIX + strategy))
    return RunResult(
        method=payload["method"],
        fold=int(payload.get("fold", config.get("fold", 0))),
        trial=int(payload.get("trial", config.get("seed", 0))),
        members=int(payload.get("members", config.get("members", 0))),
        episodes=np.array([r["episodes"] for r in passes]),
        test_cost={s: _series(passes, TEST_COST_PREFIX + s) for s in strategies},
        train_cost=_series(passes, "charts/train_cost"),
        action_std=_series(passes, "charts/action_std"),
        sigma_cv=_series(passes, "charts/sigma_cv"),
        final_cost=final,
        source_cost={s: _series(passes, SOURCE_COST_PREFIX + s) for s in strategies},
    )


def run_from_report(entry: Mapping[str, Any]) -> RunResult:
    """One run of a report's ``results.json`` (``report.write_results``), null read as NaN.

    Reports written before ``final_cost`` or ``source_cost`` were recorded read as runs whose
    last pass is their final test and that have no source evaluation.
    """
    test_cost = {s: _floats(v) for s, v in entry["test_cost"].items()}
    final = entry.get("final_cost")
    return RunResult(
        method=entry["method"],
        fold=int(entry["fold"]),
        trial=int(entry["trial"]),
        members=method(entry["method"]).members,
        episodes=np.array(entry["episodes"]),
        test_cost=test_cost,
        train_cost=_floats(entry["train_cost"]),
        action_std=_floats(entry["action_std"]),
        sigma_cv=_floats(entry["sigma_cv"]),
        final_cost=None if final is None else {s: _float(v) for s, v in final.items()},
        source_cost={s: _floats(v) for s, v in entry.get("source_cost", {}).items()},
    )


def _float(value: float | None) -> float:
    return float("nan") if value is None else float(value)


def _floats(values: Sequence[float | None]) -> np.ndarray:
    return np.array([_float(v) for v in values], dtype=np.float64)


def load_results(runs_dir: Path) -> list[RunResult]:
    """Every finished run under ``runs_dir``."""
    paths = sorted(runs_dir.glob(f"*/fold*/trial*/{HISTORY_NAME}"))
    return [run_result(json.loads(p.read_text())) for p in paths]


def cost_at(run: RunResult, episode: int, strategy: str) -> float:
    """Test cost after the last evaluation at or before ``episode`` (NaN if none)."""
    mask = run.episodes <= episode
    return float(run.test_cost[strategy][mask][-1]) if mask.any() else float("nan")


def best_diverse(results: Sequence[RunResult]) -> str | None:
    """The diverse method (λ, N=4) with the lowest mean final σ-weighted test cost (paper's choice).

    Other sizes (``diverse_<λ>_n<N>``, the N sweep) are not candidates: Tables 1–2 compare N=4.
    """
    finals: dict[str, list[float]] = {}
    for run in results:
        if is_lambda_method(run.method):
            finals.setdefault(run.method, []).append(float(run.test_cost["sigma_weighted"][-1]))
    return min(finals, key=lambda m: float(np.mean(finals[m]))) if finals else None


def by_method(results: Iterable[RunResult]) -> dict[str, list[RunResult]]:
    """Group runs by method name."""
    groups: dict[str, list[RunResult]] = {}
    for run in results:
        groups.setdefault(run.method, []).append(run)
    return groups
