"""The protocol's figures, shaped like the paper's Figures 3–6 (PNG, matplotlib's Agg backend)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from trainer.zeroshot.results import (
    STRATEGY_LABELS,
    RunResult,
    best_diverse,
    by_method,
    is_lambda_method,
)
from trainer.zeroshot.runs import method


def _curve(
    runs: Sequence[RunResult], strategy: str, key: str = "test"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episodes, mean and standard error (in %) over runs, from the first learning pass on.

    ``key``: ``test`` (zero-shot test cost), ``source`` (noise-free cost on the source buildings'
    training data) or ``train`` (the training passes' own cost, exploration noise included).
    """
    length = min(len(r.episodes) for r in runs)
    episodes = runs[0].episodes[1:length]
    series = {
        "test": lambda r: r.test_cost[strategy],
        "source": lambda r: r.source_cost[strategy],
        "train": lambda r: r.train_cost,
    }[key]
    values = np.array([series(r)[1:length] for r in runs])
    sem = values.std(0, ddof=1) / np.sqrt(len(runs)) if len(runs) > 1 else np.zeros(values.shape[1])
    return episodes, 100.0 * values.mean(0), 100.0 * sem


def _evaluated_on_sources(run: RunResult) -> bool:
    """Whether every learning pass of ``run`` logged its noise-free cost on the training data."""
    values = run.source_cost.get("sigma_weighted")
    return values is not None and len(values) > 1 and bool(np.isfinite(values[1:]).all())


def write_figures(results: Sequence[RunResult], out_dir: Path) -> list[Path]:
    """Figures 3 (test cost), 4 (train cost), 5 (diversity D^a, D^σ), 6 (aggregations) and, with
    two or more λ at N=4, 7 (σ-weighted vs Min-σ under each λ)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = by_method(results)
    diverse = best_diverse(results)
    lines = [m for m in ("single", "non_diverse", diverse) if m and m in groups]
    written = []
    # Figure 4 evaluates the ensembles on their training data, noise-free, as the paper does;
    # runs logged before that evaluation existed only have their training passes' cost.
    evaluated = all(_evaluated_on_sources(r) for m in lines for r in groups[m])
    fig4 = (
        ("source", "Training cost on source buildings (evaluated on the training data)")
        if evaluated
        else ("train", "Cost of the training passes on source buildings (with exploration)")
    )
    for key, name, title in (
        ("test", "fig3_test_cost.png", "Zero-shot test cost on target buildings"),
        (fig4[0], "fig4_train_cost.png", fig4[1]),
    ):
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        for m in lines:
            x, mean, sem = _curve(groups[m], "sigma_weighted", key)
            label = method(m).label + ("" if m == "single" else " σ-weighted")
            ax.plot(x, mean, label=label)
            ax.fill_between(x, mean - sem, mean + sem, alpha=0.25)
        ax.set(xlabel="training episodes", ylabel="normalised cost (%)", title=title)
        ax.legend()
        written.append(_save(fig, out_dir / name))
    if "non_diverse" in groups and diverse in groups:
        fig, axes = plt.subplots(1, 2, figsize=(7.0, 3.4))
        for ax, attr, title in (
            (axes[0], "action_std", "(a) diversity in actions $D^a$"),
            (axes[1], "sigma_cv", "(b) diversity in uncertainties $D^σ$"),
        ):
            names = ["non_diverse", diverse]
            finals = [np.array([getattr(r, attr)[-1] for r in groups[m]]) for m in names]
            sems = [v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0 for v in finals]
            ax.bar(["Non-diverse", "Diverse"], [v.mean() for v in finals], yerr=sems, capsize=4)
            ax.set_title(title)
        fig.tight_layout()
        written.append(_save(fig, out_dir / "fig5_diversity.png"))
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        for m, style in (("non_diverse", "--"), (diverse, "-")):
            for strategy in ("sigma_weighted", "mean", "min_sigma"):
                x, mean, _ = _curve(groups[m], strategy)
                ax.plot(
                    x,
                    mean,
                    style,
                    label=f"{'Diverse' if m == diverse else 'Non-diverse'} "
                    f"{STRATEGY_LABELS[strategy]}",
                )
        ax.set(
            xlabel="training episodes",
            ylabel="normalised test cost (%)",
            title="σ-weighted vs Simple-averaging vs Min-σ",
        )
        ax.legend(fontsize=8)
        written.append(_save(fig, out_dir / "fig6_aggregation.png"))
    lambdas = sorted((method(m).diversity_lambda, m) for m in groups if is_lambda_method(m))
    if len(lambdas) >= 2:  # Figure 7: σ-weighted vs Min-σ under each λ
        fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6), sharey=True)
        for ax, strategy in zip(axes, ("sigma_weighted", "min_sigma"), strict=True):
            for lam, m in lambdas:
                x, mean, sem = _curve(groups[m], strategy)
                ax.plot(x, mean, label=f"λ={lam:g} (n={len(groups[m])})")
                ax.fill_between(x, mean - sem, mean + sem, alpha=0.2)
            ax.set(xlabel="training episodes", title=STRATEGY_LABELS[strategy])
            ax.legend(fontsize=8)
        axes[0].set_ylabel("normalised test cost (%)")
        fig.suptitle("Diverse ensembles (N=4) under each diversity weight λ")
        fig.tight_layout()
        written.append(_save(fig, out_dir / "fig7_lambda.png"))
    return written


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    fig.clf()
    return path
