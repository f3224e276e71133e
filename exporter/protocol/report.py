"""The protocol's report: the paper's Tables 1–2 with one-sided Mann–Whitney U p-values, baselines.

Table 1 compares the σ-weighted ensembles with the Single Policy, Table 2 σ-weighted vs mean vs
min-σ, diverse vs non-diverse, each at 8+N, 40, 80 and 120 episodes; :func:`write_report` writes
them as ``results.md`` with the per-run costs in ``results.json`` and the figures beside them.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.stats import mannwhitneyu

from clients.sim.baselines import POLICIES
from clients.sim.splits import targets
from exporter.evaluation import evaluate_policy
from exporter.protocol.figures import write_figures
from exporter.protocol.results import (
    STRATEGY_LABELS,
    RunResult,
    best_diverse,
    by_method,
    cost_at,
    load_results,
)
from exporter.protocol.runs import method

REPORT_EPISODES: tuple[int, ...] = (40, 80, 120)
"""Columns of the paper's tables after the first learning pass (8+N)."""


def columns_for(results: Sequence[RunResult]) -> list[tuple[str, int | None]]:
    """Table columns: ("8+N", None) then the report episodes the runs reached."""
    reached = min(int(r.episodes.max()) for r in results)
    return [("8+N", None)] + [(str(e), e) for e in REPORT_EPISODES if e <= reached]


def column_values(runs: Sequence[RunResult], column: int | None, strategy: str) -> np.ndarray:
    """One test cost (in %) per run for a table column (None: the first learning pass, 8+N)."""
    values = []
    for run in runs:
        episode = int(run.episodes[1]) if column is None else column
        values.append(100.0 * cost_at(run, episode, strategy))
    return np.array(values)


def p_value(better: np.ndarray, worse: np.ndarray) -> float:
    """One-sided Mann–Whitney U p-value of ``better`` having lower costs than ``worse``."""
    if len(better) == 0 or len(worse) == 0:
        return float("nan")
    return float(mannwhitneyu(better, worse, alternative="less").pvalue)


def _row(
    label: str, runs: Sequence[RunResult], columns: Sequence[tuple[str, int | None]], strategy: str
) -> str:
    cells = []
    for _, column in columns:
        values = column_values(runs, column, strategy)
        if len(values) > 1:
            cells.append(f"{values.mean():.2f} ± {values.std(ddof=1) / np.sqrt(len(values)):.2f}")
        else:
            cells.append(f"{values.mean():.2f}")
    return f"| {label} | {len(runs)} | " + " | ".join(cells) + " |"


def _p_row(
    label: str,
    better: Sequence[RunResult],
    worse: Sequence[RunResult],
    columns: Sequence[tuple[str, int | None]],
    strategy_better: str,
    strategy_worse: str,
) -> str:
    cells = [f"{_p(better, worse, c, strategy_better, strategy_worse):.3f}" for _, c in columns]
    return f"| {label} | " + " | ".join(cells) + " |"


def _p(
    better: Sequence[RunResult],
    worse: Sequence[RunResult],
    column: int | None,
    strategy_better: str,
    strategy_worse: str,
) -> float:
    return p_value(
        column_values(better, column, strategy_better), column_values(worse, column, strategy_worse)
    )


def results_markdown(results: Sequence[RunResult], baselines: dict[str, float]) -> str:
    """The report: Tables 1 and 2 (mean ± s.e. over runs, in %), p-values and the baselines."""
    groups = by_method(results)
    columns = columns_for(results)
    header = "| Method | runs | " + " | ".join(c for c, _ in columns) + " |"
    rule = "|" + "---|" * (len(columns) + 2)
    p_header = (
        "| Comparison (one-sided Mann–Whitney U) | " + " | ".join(c for c, _ in columns) + " |"
    )
    p_rule = "|" + "---|" * (len(columns) + 1)
    diverse = best_diverse(results)
    lines = [
        "## Table 1 — σ-weighted ensembles vs Single Policy (zero-shot test cost, %)",
        "",
        header,
        rule,
    ]
    if "single" in groups:
        lines.append(_row("Single Policy (N=1)", groups["single"], columns, "sigma_weighted"))
    ensembles = [m for m in ("non_diverse", diverse) if m and m in groups]
    for name in ensembles:
        lines.append(
            _row(f"{method(name).label} σ-weighted", groups[name], columns, "sigma_weighted")
        )
    if "single" in groups and ensembles:
        lines += ["", p_header, p_rule]
        for name in ensembles:
            lines.append(
                _p_row(
                    f"{method(name).label} < Single",
                    groups[name],
                    groups["single"],
                    columns,
                    "sigma_weighted",
                    "sigma_weighted",
                )
            )
    lines += [
        "",
        "## Table 2 — aggregation methods, with and without diversity (test cost, %)",
        "",
        header,
        rule,
    ]
    for name in ensembles:
        for strategy in ("mean", "min_sigma", "sigma_weighted"):
            lines.append(
                _row(
                    f"{method(name).label} {STRATEGY_LABELS[strategy]}",
                    groups[name],
                    columns,
                    strategy,
                )
            )
    if "non_diverse" in groups and diverse in groups:
        lines += ["", p_header, p_rule]
        for strategy in ("mean", "min_sigma", "sigma_weighted"):
            lines.append(
                _p_row(
                    f"Diverse < Non-diverse, {STRATEGY_LABELS[strategy]}",
                    groups[diverse],
                    groups["non_diverse"],
                    columns,
                    strategy,
                    strategy,
                )
            )
    if len([m for m in groups if m.startswith("diverse_")]) > 1:
        lines += ["", "## Every λ (σ-weighted)", "", header, rule]
        for name in sorted(m for m in groups if m.startswith("diverse_")):
            lines.append(_row(method(name).label, groups[name], columns, "sigma_weighted"))
    lines += [
        "",
        "## Baselines on the same target buildings (test cost, %)",
        "",
        "| Policy | cost |",
        "|---|---|",
    ]
    lines += [f"| {name} | {100.0 * value:.2f} |" for name, value in baselines.items()]
    return "\n".join(lines) + "\n"


def baseline_costs(
    folds: Sequence[int], names: Sequence[str] = ("rbc_tou", "rbc_chorus")
) -> dict[str, float]:
    """Each baseline's test cost averaged over the folds' target sets (as the runs are)."""
    return {
        name: float(np.mean([evaluate_policy(POLICIES[name], targets(f))[0] for f in folds]))
        for name in names
    }


def write_report(runs_dir: Path, out_dir: Path, folds: Sequence[int]) -> Path:
    """Write ``results.md`` (tables), ``results.json`` (per-run costs) and the figures.

    Returns:
        The path of ``results.md``.
    """
    results = load_results(runs_dir)
    if not results:
        raise ValueError(f"no finished runs under {runs_dir}")
    out_dir.mkdir(parents=True, exist_ok=True)
    baselines = baseline_costs(sorted({r.fold for r in results} | set(folds)))
    markdown = results_markdown(results, baselines)
    figures = write_figures(results, out_dir)
    markdown += "\n" + "\n".join(f"![{p.stem}]({p.name})" for p in figures) + "\n"
    report = out_dir / "results.md"
    report.write_text(markdown, encoding="utf-8")
    raw = [
        {
            "method": r.method,
            "fold": r.fold,
            "trial": r.trial,
            "episodes": r.episodes.tolist(),
            "test_cost": {s: v.tolist() for s, v in r.test_cost.items()},
            "train_cost": r.train_cost.tolist(),
            "action_std": r.action_std.tolist(),
            "sigma_cv": r.sigma_cv.tolist(),
        }
        for r in results
    ]
    (out_dir / "results.json").write_text(
        json.dumps({"runs": raw, "baselines": baselines}, indent=1) + "\n"
    )
    return report
