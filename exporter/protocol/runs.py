"""The paper's protocol (§4.1, §5): folds × trials × methods, tables, p-values and figures.

A *run* is one training of one method on one fold with one seed (trial). Runs are independent, so
they go to separate processes (``jobs``); each checkpoints after every pass under
``runs_dir/<method>/fold<k>/trial<t>/`` and a rerun of the protocol resumes unfinished runs and
skips finished ones (their ``history.json`` holds every pass's record).

Methods (paper §5): ``single`` (N=1), ``non_diverse`` (N=4, λ=0) and ``diverse_<λ>`` (N=4) for
λ ∈ {0.2, 0.4, 0.6, 0.8}. The report holds the paper's Table 1 (σ-weighted ensembles vs Single
Policy) and Table 2 (σ-weighted vs mean vs min-σ, diverse vs non-diverse), each at 8+N, 40, 80 and
120 episodes, with one-sided Mann–Whitney U p-values, and PNG figures shaped like Figures 3–6.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import mannwhitneyu
from tqdm import tqdm

from clients.sim.baselines import POLICIES
from clients.sim.splits import targets
from exporter.checkpoint import CHECKPOINT_NAME
from exporter.config import SACConfig, config_from_dict
from exporter.evaluation import EVALUATION_STRATEGIES, evaluate_policy
from exporter.sac import train

LOCK_NAME = "run.lock"
"""Per-run file holding the pid of the process training it."""

HISTORY_NAME = "history.json"
"""Per-run file with the config and one record per pass; its presence marks a finished run."""

REPORT_EPISODES: tuple[int, ...] = (40, 80, 120)
"""Columns of the paper's tables after the first learning pass (8+N)."""

DIVERSE_LAMBDAS: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
"""The paper's search space for λ."""

STRATEGY_LABELS = {"sigma_weighted": "σ-weighted", "mean": "Simple-averaging", "min_sigma": "Min-σ"}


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


# ---------------------------------------------------------------------------------------------
# Collecting results
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# Figures (shaped like the paper's Figures 3–6)
# ---------------------------------------------------------------------------------------------
def _curve(
    runs: Sequence[RunResult], strategy: str, key: str = "test"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episodes, mean and standard error (in %) over runs, from the first learning pass on."""
    length = min(len(r.episodes) for r in runs)
    episodes = runs[0].episodes[1:length]
    values = np.array(
        [(r.test_cost[strategy] if key == "test" else r.train_cost)[1:length] for r in runs]
    )
    sem = values.std(0, ddof=1) / np.sqrt(len(runs)) if len(runs) > 1 else np.zeros(values.shape[1])
    return episodes, 100.0 * values.mean(0), 100.0 * sem


def write_figures(results: Sequence[RunResult], out_dir: Path) -> list[Path]:
    """Figures 3 (test cost), 4 (train cost), 5 (diversity D^a, D^σ), 6 (aggregations)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = by_method(results)
    diverse = best_diverse(results)
    lines = [m for m in ("single", "non_diverse", diverse) if m and m in groups]
    written = []
    for key, name, title in (
        ("test", "fig3_test_cost.png", "Zero-shot test cost on target buildings"),
        ("train", "fig4_train_cost.png", "Training cost on source buildings"),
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
    return written


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    fig.clf()
    return path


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
