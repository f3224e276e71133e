"""The protocol's report: paper 000's Tables 1–2 with its significance marks, baselines, bounds.

Table 1 compares the σ-weighted ensembles with the Single Policy, Table 2 σ-weighted vs mean vs
min-σ, diverse vs non-diverse, each at 8+N, 40, 80 and 120 episodes. The marks follow the paper's
rules as :mod:`trainer.significance` states them (one-sided Mann–Whitney U, p ≤ 0.05): Table 1's
bold (the ensemble beats every column of the Single Policy) and star (the diverse ensemble beats
every column of every other method), Table 2's bold (diverse beats its non-diverse version in the
same column), and §5.2's σ-weighted vs Simple-averaging and Min-σ tests. Every cell carries its
trial count. With the hindsight bounds (:func:`fold_bounds`) the report adds the share of the
achievable savings, (1 − cost)/(1 − bound of the run's fold), for every method and baseline.
:func:`write_report` writes ``results.md``, the per-run costs in ``results.json`` and the figures.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from bundles.aggregation import STRATEGIES
from clients.sim import oracle
from clients.sim.baselines import POLICIES
from clients.sim.splits import targets
from trainer.evaluation import evaluate_policy
from trainer.significance import (
    ALPHA,
    mark,
    outperforms_same_column,
    p_values,
    same_column_p_values,
    significant,
    table1_marks,
)
from trainer.zeroshot.figures import write_figures
from trainer.zeroshot.results import (
    STRATEGY_LABELS,
    RunResult,
    best_diverse,
    by_method,
    cost_at,
    is_lambda_method,
    last_finite,
    load_results,
)
from trainer.zeroshot.runs import method

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
Column = tuple[str, int | None]
"""A table column: its header and the episode it reads (None: the first learning pass, 8+N)."""

REPORT_EPISODES: tuple[int, ...] = (40, 80, 120)
"""Columns of the paper's tables after the first learning pass (8+N)."""
AGGREGATIONS: tuple[str, ...] = ("mean", "min_sigma", "sigma_weighted")
"""Table 2's rows per ensemble, in the paper's order."""
PROTOCOL_SPLIT = "test"
"""Where the runs' test costs (and so the bounds they are compared with) are measured."""

BaselineCosts = Mapping[str, Mapping[int, float]]
"""Policy name → fold → test cost on that fold's targets (a fraction, 1.0 = no battery)."""


def columns_for(results: Sequence[RunResult]) -> list[Column]:
    """Table columns: ("8+N", None) then the report episodes the runs reached."""
    reached = min(int(r.episodes.max()) for r in results)
    return [("8+N", None)] + [(str(e), e) for e in REPORT_EPISODES if e <= reached]


def column_values(runs: Sequence[RunResult], column: int | None, strategy: str) -> FloatArray:
    """One test cost (in %) per run for a table column (None: the first learning pass, 8+N)."""
    values = []
    for run in runs:
        episode = int(run.episodes[1]) if column is None else column
        values.append(100.0 * cost_at(run, episode, strategy))
    return np.array(values)


def cost_matrix(runs: Sequence[RunResult], columns: Sequence[Column], strategy: str) -> FloatArray:
    """``[columns, runs]`` test costs in %: the input of :mod:`trainer.significance`."""
    return np.array([column_values(runs, c, strategy) for _, c in columns]).reshape(
        len(columns), -1
    )


def share_matrix(
    runs: Sequence[RunResult],
    columns: Sequence[Column],
    strategy: str,
    bounds: Mapping[int, float],
) -> FloatArray:
    """``[columns, runs]`` shares of the achievable savings in %, each run against its fold's."""
    fold_bound = np.array([bounds[r.fold] for r in runs])
    costs = cost_matrix(runs, columns, strategy) / 100.0
    return 100.0 * np.asarray(oracle.savings_share(costs, fold_bound[None, :]))


def cell(values: FloatArray, bold: bool = False, star: bool = False) -> str:
    """``mean ± s.e. (n=…)`` over the finite values, with the paper's marks on the mean."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return "– (n=0)"
    text = mark(f"{finite.mean():.2f}", bold, star)
    if finite.size == 1:
        return f"{text} (n=1)"
    return f"{text} ± {finite.std(ddof=1) / np.sqrt(finite.size):.2f} (n={finite.size})"


def _p_cells(p: FloatArray) -> str:
    """p-values to 3 places, bold where significant (p ≤ α)."""
    marks = significant(p)
    return " | ".join(mark(f"{v:.3f}", bool(s)) for v, s in zip(p, marks, strict=True))


def smallest_p(n: int, m: int) -> float:
    """The smallest one-sided p an exact Mann–Whitney test of n against m trials can give."""
    return 1.0 / math.comb(n + m, n) if n and m else float("nan")


def results_markdown(
    results: Sequence[RunResult],
    baselines: BaselineCosts,
    bounds: Mapping[int, float] | None = None,
) -> str:
    """The report: Tables 1–2 with marks, p-values, λ sweep, baselines and (with bounds) shares.

    Args:
        results: finished runs.
        baselines: rule-based policies' test costs per fold (:func:`baseline_costs`).
        bounds: fold → hindsight-optimal score of its targets (:func:`fold_bounds`); adds the
            share of the achievable savings.
    """
    lines = _preamble(results, by_method(results))
    sac = [r for r in results if method(r.method).kind == "sac"]
    if sac:  # Tables 1–2 are the SAC ensembles' (paper 000), pass by pass
        groups = by_method(sac)
        columns = columns_for(sac)
        diverse = best_diverse(sac)
        ensembles = [m for m in ("non_diverse", diverse) if m and m in groups]
        costs = {
            (name, s): cost_matrix(groups[name], columns, s)
            for name in groups
            for s in AGGREGATIONS
        }
        lines += _table1(groups, columns, costs, ensembles, diverse)
        lines += _table2(groups, columns, costs, ensembles, diverse)
        lines += _every_lambda(groups, columns, costs)
        lines += _every_size(groups, columns, costs)
        lines += _source_costs(groups)
        extras = [m for m in groups if _beyond_the_paper(m)]
        if diverse is not None and extras:
            lines += _beyond(groups, columns, costs, extras, diverse)
        if bounds is not None:
            lines += _shares(groups, columns, [*ensembles, *extras], bounds)
    lines += every_method_table(results)
    lines += per_fold_table(results, bounds, baselines)
    lines += _baselines(baselines, bounds)
    return "\n".join(lines) + "\n"


NOT_APPLICABLE = "—"
"""A cell whose strategy does not apply to the row's method (never a number)."""


def every_method_table(results: Sequence[RunResult]) -> list[str]:
    """Every method under each strategy that applies to it, at the end of its runs' budgets.

    A column is a strategy some method declares (:attr:`runs.Method.strategies`); a method's
    cell under a strategy it does not declare is :data:`NOT_APPLICABLE`.
    """
    groups = by_method(results)
    declared = {name: method(name).strategies for name in groups}
    strategies = [s for s in STRATEGIES if any(s in d for d in declared.values())]
    lines = [
        "## Every method, every strategy that applies (test cost at the end of the budget, %)",
        "",
        "Each run's last test under each strategy its method declares (the σ strategies only "
        f"where every member is stochastic; {NOT_APPLICABLE}: does not apply). Episodes: those "
        "of the run's last test (for gated runs, passes of the selection model).",
        "",
        "| Method | episodes | " + " | ".join(STRATEGY_LABELS[s] for s in strategies) + " |",
        "|" + "---|" * (len(strategies) + 2),
    ]
    for name, runs in groups.items():
        episodes = sorted({int(r.episodes.max()) for r in runs if r.episodes.size})
        cells = [
            cell(100.0 * np.array([r.final(s) for r in runs]))
            if s in declared[name]
            else NOT_APPLICABLE
            for s in strategies
        ]
        listed = ", ".join(str(e) for e in episodes)
        lines.append(f"| {method(name).label} | {listed} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _beyond_the_paper(name: str) -> bool:
    """A SAC ensemble of N=4 that is none of paper 000's rows (``randomised``)."""
    m = method(name)
    return (
        m.kind == "sac"
        and m.members == 4
        and name != "non_diverse"
        and not name.startswith("diverse_")
    )


def _beyond(
    groups: Mapping[str, Sequence[RunResult]],
    columns: list[Column],
    costs: Mapping[tuple[str, str], FloatArray],
    extras: list[str],
    diverse: str,
) -> list[str]:
    """Ensembles beyond the paper's rows against its diverse ensemble, same strategy and column."""
    lines = [
        "## Beyond the paper: other SAC ensembles against the diverse ensemble (test cost, %)",
        "",
        f"Bold: lower than {method(diverse).label} under the same strategy in the same column "
        "(one-sided Mann–Whitney U, p ≤ 0.05).",
        "",
        *_header(columns, "Method"),
    ]
    p_rows = []
    for name in extras:
        for strategy in AGGREGATIONS:
            ours, theirs = costs[name, strategy], costs[diverse, strategy]
            label = f"{method(name).label} {STRATEGY_LABELS[strategy]}"
            lines.append(_row(label, ours, outperforms_same_column(ours, theirs)))
            p = same_column_p_values(ours, theirs)
            p_rows.append(f"| {label} < Diverse {STRATEGY_LABELS[strategy]} | {_p_cells(p)} |")
    lines += ["", *_header(columns, "One-sided Mann–Whitney U, same column"), *p_rows]
    return [*lines, ""]


def per_fold_table(
    results: Sequence[RunResult],
    bounds: Mapping[int, float] | None = None,
    baselines: BaselineCosts | None = None,
) -> list[str]:
    """Each method's final test cost per fold under its σ-weighted (else mean) strategy and
    its min-σ where it applies, and each baseline's: the pooled tables' means weigh folds by their
    run counts, so a fold with fewer trials shows here what it contributes. Empty for one fold."""
    folds = sorted({r.fold for r in results})
    if len(folds) < 2:
        return []
    bound_note = "" if bounds is None else " (with the fold's hindsight bound in the header)"
    header = [
        f"fold {f}" + ("" if bounds is None else f" (bound {100.0 * bounds[f]:.2f})") for f in folds
    ]
    lines = [
        "## Per fold (test cost at the end of the budget, %)",
        "",
        f"Mean ± s.e. (n = trials) of each fold's runs{bound_note}; the last column weighs every "
        "fold equally (the mean of the fold means, over the folds that have runs).",
        "",
        "| Method | strategy | " + " | ".join(header) + " | mean of folds |",
        "|" + "---|" * (len(folds) + 3),
    ]
    for name, runs in by_method(results).items():
        declared = method(name).strategies
        shown: list[str] = [s for s in ("sigma_weighted", "min_sigma") if s in declared]
        shown = shown or ["mean"]
        if method(name).members == 1:  # one member: every strategy returns its action
            shown = shown[:1]
        for strategy in shown:
            by_fold = [
                100.0 * np.array([r.final(strategy) for r in runs if r.fold == f]) for f in folds
            ]
            means = [float(np.mean(v)) for v in by_fold if v.size]
            cells = [cell(v) for v in by_fold]
            label = f"| {method(name).label} | {STRATEGY_LABELS[strategy]} | "
            lines.append(label + " | ".join(cells) + f" | {np.mean(means):.2f} |")
    for name, per_fold in (baselines or {}).items():
        costs = [100.0 * per_fold[f] for f in folds if f in per_fold]
        cells = [f"{100.0 * per_fold[f]:.2f}" if f in per_fold else "" for f in folds]
        lines.append(
            f"| {name} (baseline) | — | " + " | ".join(cells) + f" | {np.mean(costs):.2f} |"
        )
    return [*lines, ""]


def _header(columns: Sequence[Column], first: str) -> list[str]:
    return [
        f"| {first} | " + " | ".join(c for c, _ in columns) + " |",
        "|" + "---|" * (len(columns) + 1),
    ]


def _preamble(results: Sequence[RunResult], groups: Mapping[str, Sequence[RunResult]]) -> list[str]:
    folds = ", ".join(str(f) for f in sorted({r.fold for r in results}))
    sizes = [len(g) for g in groups.values()]
    floor = smallest_p(min(sizes), min(sizes))
    lines = [
        f"Zero-shot test cost in % (1.0 = no battery, lower is better) on the target buildings of "
        f"fold(s) {folds}. Each cell: mean ± standard error over n runs (folds × trials), the "
        f"trial count beside it. Marks as paper 000 states them (one-sided Mann–Whitney U, "
        f"p ≤ {ALPHA}; `trainer/significance.py`).",
    ]
    if floor > ALPHA:
        lines.append(
            f"With {min(sizes)} runs per method the smallest p an exact test can give is "
            f"{floor:.3f} > {ALPHA}: no comparison can be significant, so no cell can be marked."
        )
    return [*lines, ""]


def _table1(
    groups: Mapping[str, Sequence[RunResult]],
    columns: list[Column],
    costs: Mapping[tuple[str, str], FloatArray],
    ensembles: list[str],
    diverse: str | None,
) -> list[str]:
    lines = [
        "## Table 1 — σ-weighted ensembles vs Single Policy (zero-shot test cost, %)",
        "",
        "Bold: the ensemble outperforms the Single Policy's every column (p ≤ 0.05); "
        "*: the diverse ensemble outperforms every column of every other method.",
        "",
        *_header(columns, "Method"),
    ]
    has_single = "single" in groups
    if has_single:
        lines.append(_row(method("single").label, costs["single", "sigma_weighted"]))
    if not ensembles:
        return [*lines, ""]
    weighted = {name: costs[name, "sigma_weighted"] for name in ensembles}
    if has_single and diverse in weighted:
        marks = table1_marks(costs["single", "sigma_weighted"], weighted, diverse)
        bold, star = marks.bold, marks.star
    else:  # without a Single Policy (or a diverse row) the paper's marks are undefined
        bold = {name: np.zeros(len(columns), bool) for name in ensembles}
        star = np.zeros(len(columns), bool)
    for name in ensembles:
        stars = star if name == diverse else np.zeros(len(columns), bool)
        lines.append(_row(f"{method(name).label} σ-weighted", weighted[name], bold[name], stars))
    if has_single:
        lines += ["", *_header(columns, "One-sided Mann–Whitney U (largest p of the rule)")]
        single = costs["single", "sigma_weighted"]
        for name in ensembles:
            worst = p_values(weighted[name], single).max(axis=1)
            lines.append(f"| {method(name).label} < every Single column | {_p_cells(worst)} |")
        if diverse in weighted:
            others = [single] + [weighted[n] for n in ensembles if n != diverse]
            worst = np.max([p_values(weighted[diverse], o).max(axis=1) for o in others], axis=0)
            lines.append(f"| Diverse < every column of every other | {_p_cells(worst)} |")
    return [*lines, ""]


def _table2(
    groups: Mapping[str, Sequence[RunResult]],
    columns: list[Column],
    costs: Mapping[tuple[str, str], FloatArray],
    ensembles: list[str],
    diverse: str | None,
) -> list[str]:
    lines = [
        "## Table 2 — aggregation methods, with and without diversity (test cost, %)",
        "",
        "Bold: the diverse method outperforms its non-diverse version in the same column "
        "(p ≤ 0.05).",
        "",
        *_header(columns, "Method"),
    ]
    comparable = "non_diverse" in groups and diverse is not None
    for name in ensembles:
        for strategy in AGGREGATIONS:
            bold = None
            if comparable and name == diverse:
                bold = outperforms_same_column(
                    costs[name, strategy], costs["non_diverse", strategy]
                )
            label = f"{method(name).label} {STRATEGY_LABELS[strategy]}"
            lines.append(_row(label, costs[name, strategy], bold))
    p_rows = []
    if diverse is None:
        return [*lines, ""]
    if comparable:
        for strategy in AGGREGATIONS:
            p = same_column_p_values(costs[diverse, strategy], costs["non_diverse", strategy])
            p_rows.append(f"| Diverse < Non-diverse, {STRATEGY_LABELS[strategy]} | {_p_cells(p)} |")
    for strategy in ("mean", "min_sigma"):  # §5.2: does weighting by σ beat the other two?
        p = same_column_p_values(costs[diverse, "sigma_weighted"], costs[diverse, strategy])
        label = f"§5.2: Diverse σ-weighted < Diverse {STRATEGY_LABELS[strategy]}"
        p_rows.append(f"| {label} | {_p_cells(p)} |")
    lines += ["", *_header(columns, "One-sided Mann–Whitney U, same column"), *p_rows]
    return [*lines, ""]


def _every_lambda(
    groups: Mapping[str, Sequence[RunResult]],
    columns: list[Column],
    costs: Mapping[tuple[str, str], FloatArray],
) -> list[str]:
    lambdas = sorted(m for m in groups if is_lambda_method(m))
    if len(lambdas) < 2:
        return []
    lines = ["## Every λ (σ-weighted)", "", *_header(columns, "Method")]
    lines += [_row(method(name).label, costs[name, "sigma_weighted"]) for name in lambdas]
    return [*lines, ""]


def _every_size(
    groups: Mapping[str, Sequence[RunResult]],
    columns: list[Column],
    costs: Mapping[tuple[str, str], FloatArray],
) -> list[str]:
    """Appendix A: the diverse ensemble by size N at each λ run with more than one size."""
    sizes: dict[float, list[tuple[int, str]]] = {}
    for name in groups:
        if name.startswith("diverse_"):
            m = method(name)
            sizes.setdefault(m.diversity_lambda, []).append((m.members, name))
    lines: list[str] = []
    for lam, named in sorted(sizes.items()):
        if len(named) < 2:
            continue
        rows = [(1, "single")] * ("single" in groups) + sorted(named)
        lines += [
            f"## Every N at λ = {lam:g} (σ-weighted; N = 1 is the Single Policy)",
            "",
            *_header(columns, "Method"),
            *(_row(method(name).label, costs[name, "sigma_weighted"]) for _, name in rows),
            "",
        ]
    return lines


def _source_costs(groups: Mapping[str, Sequence[RunResult]]) -> list[str]:
    """Figure 4's numbers: each method's last noise-free cost on its own training data."""
    rows = []
    for name, runs in groups.items():
        last = np.array([last_finite(r.source_cost.get("sigma_weighted")) for r in runs])
        if np.isfinite(last).any():
            rows.append(f"| {method(name).label} | {cell(100.0 * last)} |")
    if not rows:
        return []
    return [
        "## Cost on the source buildings' training data (Figure 4, σ-weighted, last evaluation)",
        "",
        "| Method | cost % |",
        "|---|---|",
        *rows,
        "",
    ]


def _shares(
    groups: Mapping[str, Sequence[RunResult]],
    columns: list[Column],
    ensembles: list[str],
    bounds: Mapping[int, float],
) -> list[str]:
    folds = sorted({r.fold for runs in groups.values() for r in runs})
    per_fold = ", ".join(f"fold {f} {100.0 * bounds[f]:.2f} %" for f in folds)
    lines = [
        "## Share of the achievable savings (%)",
        "",
        f"(1 − cost)/(1 − bound), each run against the hindsight-optimal score of its fold's "
        f"targets (`clients/sim/oracle.py`; {per_fold}). 100 % is the optimum, 0 % no battery.",
        "",
        *_header(columns, "Method"),
    ]
    if "single" in groups:
        shares = share_matrix(groups["single"], columns, "sigma_weighted", bounds)
        lines.append(_row(method("single").label, shares))
    for name in ensembles:
        for strategy in AGGREGATIONS:
            shares = share_matrix(groups[name], columns, strategy, bounds)
            lines.append(_row(f"{method(name).label} {STRATEGY_LABELS[strategy]}", shares))
    return [*lines, ""]


def _baselines(baselines: BaselineCosts, bounds: Mapping[int, float] | None) -> list[str]:
    lines = ["## Baselines on the same target buildings (test cost, %)", ""]
    if bounds is None:
        lines += ["| Policy | cost | folds |", "|---|---|---|"]
    else:
        lines += ["| Policy | cost | share of achievable savings | folds |", "|---|---|---|---|"]
    for name, per_fold in baselines.items():
        folds = sorted(per_fold)
        cost = np.array([per_fold[f] for f in folds])
        share = "" if bounds is None else f" {100.0 * _mean_share(cost, folds, bounds):.1f} |"
        listed = ", ".join(str(f) for f in folds)
        lines.append(f"| {name} | {100.0 * cost.mean():.2f} |{share} {listed} |")
    return lines


def _mean_share(cost: FloatArray, folds: Sequence[int], bounds: Mapping[int, float]) -> float:
    return float(np.mean(oracle.savings_share(cost, np.array([bounds[f] for f in folds]))))


def _row(
    label: str, values: FloatArray, bold: BoolArray | None = None, star: BoolArray | None = None
) -> str:
    k = values.shape[0]
    bold = np.zeros(k, bool) if bold is None else bold
    star = np.zeros(k, bool) if star is None else star
    cells = [cell(values[i], bool(bold[i]), bool(star[i])) for i in range(k)]
    return f"| {label} | " + " | ".join(cells) + " |"


def baseline_costs(
    folds: Sequence[int], names: Sequence[str] = ("rbc_tou", "rbc_chorus")
) -> dict[str, dict[int, float]]:
    """Each baseline's test cost on every fold's target set (the table averages over folds)."""
    return {
        name: {f: evaluate_policy(POLICIES[name], targets(f), PROTOCOL_SPLIT)[0] for f in folds}
        for name in names
    }


def fold_bounds(folds: Sequence[int]) -> dict[int, float]:
    """The hindsight-optimal ratio-of-sums score of each fold's targets (10 LPs, ~5 s a fold).

    Raises:
        oracle.OracleUnavailable: without scipy.
    """
    return {f: oracle.set_schedules(targets(f), PROTOCOL_SPLIT).score for f in folds}


def write_report(runs_dir: Path, out_dir: Path, folds: Sequence[int], bound: bool = False) -> Path:
    """Write ``results.md`` (tables), ``results.json`` (per-run costs) and the figures.

    Args:
        runs_dir: the protocol's run directories.
        out_dir: where the report goes.
        folds: folds whose baselines to report beside those of the runs.
        bound: also compute the hindsight bounds and report the share of achievable savings.

    Returns:
        The path of ``results.md``.
    """
    results = load_results(runs_dir)
    if not results:
        raise ValueError(f"no finished runs under {runs_dir}")
    return write_results(results, out_dir, folds, bound)


def write_results(
    results: Sequence[RunResult], out_dir: Path, folds: Sequence[int], bound: bool = False
) -> Path:
    """:func:`write_report` of runs already read (gathered from several runs directories)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    every_fold = sorted({r.fold for r in results} | set(folds))
    baselines = baseline_costs(every_fold)
    bounds = fold_bounds(every_fold) if bound else None
    markdown = results_markdown(results, baselines, bounds)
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
            "test_cost": {s: _json_floats(v) for s, v in r.test_cost.items()},
            "final_cost": {s: _json_float(r.final(s)) for s in r.test_cost},
            "train_cost": _json_floats(r.train_cost),
            "action_std": _json_floats(r.action_std),
            "sigma_cv": _json_floats(r.sigma_cv),
            "source_cost": {s: _json_floats(v) for s, v in r.source_cost.items()},
        }
        for r in results
    ]
    payload: dict[str, object] = {
        "runs": raw,
        "baselines": {n: float(np.mean(list(v.values()))) for n, v in baselines.items()},
        "baseline_folds": {n: {str(f): c for f, c in v.items()} for n, v in baselines.items()},
    }
    if bounds is not None:
        payload["hindsight_bounds"] = {str(f): b for f, b in bounds.items()}
    (out_dir / "results.json").write_text(json.dumps(payload, indent=1) + "\n")
    return report


def _json_float(value: float) -> float | None:
    """JSON has no NaN: an untested value is null."""
    return float(value) if np.isfinite(value) else None


def _json_floats(values: FloatArray) -> list[float | None]:
    return [_json_float(float(v)) for v in values]
