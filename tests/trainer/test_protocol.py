"""Protocol runner: methods, run layout, tables, p-values, figures, a tiny resumable run."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from bundles.manifest import read_manifest
from clients.sim.splits import sources, targets
from trainer.config import DDPGConfig, GatingConfig, PPOConfig, SACConfig, TD3Config
from trainer.evaluation import bundle_members_fn, evaluate_ensemble
from trainer.zeroshot import figures, report, runs
from trainer.zeroshot.results import (
    RunResult,
    best_diverse,
    is_lambda_method,
    load_results,
    run_from_report,
)

TINY = SACConfig(
    episodes=8,
    exploration_episodes=4,
    hidden_sizes=(16,),
    critic_hidden_sizes=(16,),
    batch_size=16,
    buffer_size=2048,
    max_pass_steps=24,
)


def _run(method: str, trial: int, members: int, costs: list[float]) -> RunResult:
    """A finished run evaluated at exploration end (cost 1.0) and then every N episodes."""
    episodes = np.array([8] + [8 + members * (i + 1) for i in range(len(costs))])
    cost = np.array([1.0, *costs])
    return RunResult(
        method,
        1,
        trial,
        members,
        episodes,
        {"sigma_weighted": cost, "mean": cost + 0.01, "min_sigma": cost + 0.02},
        cost + 0.05,
        np.full(len(cost), 0.1 * members),
        np.full(len(cost), 0.2),
    )


def test_methods_parse_and_reject_unknown_names() -> None:
    assert runs.method("single") == runs.Method("single", "Single Policy (N=1)", 1, 0.0, "sac")
    assert runs.method("diverse_0.6").diversity_lambda == 0.6
    assert runs.method("non_diverse").members == 4
    eight = runs.method("diverse_0.4_n8")
    assert (eight.members, eight.diversity_lambda, eight.label) == (8, 0.4, "Diverse (N=8, λ=0.4)")
    assert runs.method("diverse_0.2").label == "Diverse (N=4, λ=0.2)"
    base = dataclasses.replace(TINY, episodes=16, exploration_episodes=8)  # one random pass of 8
    config = runs.RunSpec(eight, fold=1, trial=0).config(base)
    assert (config.members, config.diversity_lambda) == (8, 0.4)
    for bad in (
        "diverse_0",
        "diverse_x",
        "ensemble",
        "diverse_0.4_n1",
        "diverse_0.4_n",
        "diverse_inf",
    ):
        with pytest.raises(ValueError, match="unknown method"):
            runs.method(bad)
    assert len(runs.run_specs(runs.DEFAULT_METHODS, [1, 2, 3], 5)) == 90


def test_run_spec_sets_members_lambda_fold_and_seed(tmp_path: Path) -> None:
    spec = runs.RunSpec(runs.method("diverse_0.2"), fold=2, trial=3)
    config = spec.config(dataclasses.replace(TINY, members=1, diversity_lambda=0.0))
    assert (config.members, config.diversity_lambda, config.fold, config.seed) == (4, 0.2, 2, 3)
    assert spec.directory(tmp_path) == tmp_path / "diverse_0.2" / "fold2" / "trial3"


def test_table_columns_take_the_first_learning_pass_and_the_report_episodes() -> None:
    single = [_run("single", t, 1, [0.9 - 0.001 * i for i in range(112)]) for t in range(2)]
    assert report.column_values(single, None, "sigma_weighted") == pytest.approx([90.0, 90.0])
    assert report.column_values(single, 40, "sigma_weighted") == pytest.approx(
        [100 * (0.9 - 0.031)] * 2
    )
    assert report.columns_for(single) == [("8+N", None), ("40", 40), ("80", 80), ("120", 120)]


def _marked_runs() -> list[RunResult]:
    """3 trials per method; every run's cost is the same at every column but the first pass.

    Single: 90, 91, 92 %. Non-diverse: 95-97 at 8+N, then 85-87. Diverse λ=0.4: 86-88 at 8+N,
    then 80-82. Exact one-sided p of 3 against 3 completely separated trials: 1/C(6, 3) = 0.05.
    """
    results = [_run("single", t, 1, [0.90 + 0.01 * t] * 112) for t in range(3)]
    results += [
        _run("non_diverse", t, 4, [0.95 + 0.01 * t] + [0.85 + 0.01 * t] * 27) for t in range(3)
    ]
    results += [
        _run("diverse_0.4", t, 4, [0.86 + 0.01 * t] + [0.80 + 0.01 * t] * 27) for t in range(3)
    ]
    return results


def test_table1_marks_bold_and_star_as_the_paper_states_them() -> None:
    text = report.results_markdown(_marked_runs(), {"rbc_tou": {1: 0.93}})
    single = " | ".join(["91.00 ± 0.58 (n=3)"] * 4)
    assert f"| Single Policy (N=1) | {single} |" in text
    # 8+N: 95-97 is above Single; later columns lie below every Single column (p = 0.05).
    bold = " | ".join(["**86.00** ± 0.58 (n=3)"] * 3)
    assert f"| Non-diverse (N=4) σ-weighted | 96.00 ± 0.58 (n=3) | {bold} |" in text
    # Diverse at 8+N (86-88) beats Single but not non-diverse's 85-87 columns: bold, no star.
    starred = " | ".join(["**81.00*** ± 0.58 (n=3)"] * 3)
    assert f"| Diverse (N=4, λ=0.4) σ-weighted | **87.00** ± 0.58 (n=3) | {starred} |" in text
    p_row = (
        "| Non-diverse (N=4) < every Single column | 1.000 | **0.050** | **0.050** | **0.050** |"
    )
    assert p_row in text
    assert "| Diverse < every column of every other | " in text
    assert text.count("| **0.050** | **0.050** | **0.050** |") >= 2
    assert "no comparison can be significant" not in text


def test_table2_bold_and_section_5_2_tests() -> None:
    text = report.results_markdown(_marked_runs(), {"rbc_tou": {1: 0.93}})
    # Diverse beats its non-diverse version in every column and every aggregation (mean = +1 %).
    assert "| Diverse (N=4, λ=0.4) Simple-averaging | **88.00** ± 0.58 (n=3) | **82.00** ±" in text
    assert "| Non-diverse (N=4) Min-σ | 98.00 ± 0.58 (n=3) | 88.00 ± 0.58 (n=3) |" in text
    row = "| Diverse < Non-diverse, Min-σ | " + " | ".join(["**0.050**"] * 4) + " |"
    assert row in text
    # σ-weighted is 1 % below Simple-averaging in each run: overlapping, not significant.
    line = next(x for x in text.splitlines() if "§5.2: Diverse σ-weighted < Diverse Simple" in x)
    assert "**" not in line


def test_every_cell_has_its_trial_count_and_missing_columns_count_zero() -> None:
    values = np.array([80.0, np.nan, 82.0])
    assert report.cell(values) == "81.00 ± 1.00 (n=2)"
    assert report.cell(np.array([np.nan])) == "– (n=0)"
    assert report.cell(np.array([83.0]), bold=True) == "**83.00** (n=1)"
    assert report.smallest_p(2, 2) == pytest.approx(1 / 6)
    assert report.smallest_p(5, 5) == pytest.approx(1 / 252)


def test_savings_share_per_run_against_its_folds_bound() -> None:
    text = report.results_markdown(_marked_runs(), {"rbc_tou": {1: 0.93}}, bounds={1: 0.6})
    # (1 - 0.90)/(1 - 0.6) = 25 %, 22.5 %, 20 %: mean 22.5, s.e. 2.5/√3.
    share = " | ".join(["22.50 ± 1.44 (n=3)"] * 4)
    assert f"| Single Policy (N=1) | {share} |" in text
    assert "fold 1 60.00 %" in text
    assert "| rbc_tou | 93.00 | 17.5 | 1 |" in text  # 0.07 / 0.4
    shares = report.share_matrix(_marked_runs()[:3], [("40", 40)], "sigma_weighted", {1: 0.6})
    np.testing.assert_allclose(shares, [[25.0, 22.5, 20.0]])


def test_markdown_report_holds_both_tables_with_hand_computed_means() -> None:
    results = [_run("single", t, 1, [0.90] * 112) for t in range(2)]
    results += [_run("non_diverse", t, 4, [0.85 + 0.01 * t] * 28) for t in range(2)]
    results += [_run("diverse_0.4", t, 4, [0.83] * 28) for t in range(2)]
    results += [_run("diverse_0.8", t, 4, [0.84] * 28) for t in range(2)]
    assert best_diverse(results) == "diverse_0.4"
    text = report.results_markdown(results, {"rbc_tou": {1: 0.93, 2: 0.91}})
    assert "| Single Policy (N=1) | 90.00 ± 0.00 (n=2) |" in text
    assert "| Non-diverse (N=4) σ-weighted | 85.50 ± 0.50 (n=2) |" in text
    assert "| Diverse (N=4, λ=0.4) Simple-averaging | 84.00 ± 0.00 (n=2) |" in text
    assert "| Diverse (N=4, λ=0.8) |" in text  # every-λ table
    assert "| rbc_tou | 92.00 | 1, 2 |" in text
    assert "Diverse < Non-diverse, σ-weighted" in text
    # 2 against 2 trials: p ≥ 1/6, so nothing can be marked, and the report says so.
    assert "smallest p an exact test can give is 0.167" in text
    assert "**" not in text


def test_the_n_sweep_has_its_own_table_and_never_stands_in_for_the_n4_ensemble() -> None:
    results = [_run("single", t, 1, [0.90] * 112) for t in range(2)]
    results += [_run("diverse_0.4", t, 4, [0.84] * 28) for t in range(2)]
    results += [_run("diverse_0.4_n2", t, 2, [0.86] * 56) for t in range(2)]
    results += [_run("diverse_0.4_n8", t, 8, [0.80] * 14) for t in range(2)]  # the best, N=8
    assert best_diverse(results) == "diverse_0.4"
    text = report.results_markdown(results, {"rbc_tou": {1: 0.93}})
    table = text[text.index("## Every N at λ = 0.4") :].split("\n\n")[1].splitlines()
    assert [row.split(" | ")[0] for row in table[2:]] == [
        "| Single Policy (N=1)",
        "| Diverse (N=2, λ=0.4)",
        "| Diverse (N=4, λ=0.4)",
        "| Diverse (N=8, λ=0.4)",
    ]
    assert table[-1].endswith("| 80.00 ± 0.00 (n=2) |")
    assert "## Every λ" not in text  # one λ at N=4


def test_figure_4_and_its_table_use_the_evaluation_on_the_training_data() -> None:
    runs_ = [
        dataclasses.replace(
            _run("single", t, 1, [0.90] * 4),
            source_cost={"sigma_weighted": np.array([1.0, 0.80, 0.78, 0.76, 0.70 + 0.02 * t])},
        )
        for t in range(2)
    ]
    _, mean, _ = figures._curve(runs_, "sigma_weighted", "source")
    np.testing.assert_allclose(mean, [80.0, 78.0, 76.0, 71.0])
    assert all(figures._evaluated_on_sources(r) for r in runs_)
    assert not figures._evaluated_on_sources(_run("single", 0, 1, [0.9]))
    text = report.results_markdown(runs_, {"rbc_tou": {1: 0.93}})
    assert "| Single Policy (N=1) | 71.00 ± 1.00 (n=2) |" in text
    # Runs logged before the evaluation existed have no such table (nor a source curve).
    assert "training data (Figure 4" not in report.results_markdown(
        [_run("single", 0, 1, [0.9])], {"rbc_tou": {1: 0.93}}
    )


def test_figures_are_written(tmp_path: Path) -> None:
    results = [
        _run(m, t, n, [0.85 - 0.001 * i for i in range(112 // n)])
        for m, n in (("single", 1), ("non_diverse", 4), ("diverse_0.4", 4))
        for t in range(2)
    ]
    paths = figures.write_figures(results, tmp_path)
    assert sorted(p.name for p in paths) == [
        "fig3_test_cost.png",
        "fig4_train_cost.png",
        "fig5_diversity.png",
        "fig6_aggregation.png",
    ]
    assert all(p.stat().st_size > 5_000 for p in paths)
    # A second λ at N=4 adds Figure 7 (an N=8 run is no λ of it).
    more = [_run("diverse_0.8", t, 4, [0.84] * 28) for t in range(2)]
    more += [_run("diverse_0.4_n8", t, 8, [0.84] * 14) for t in range(2)]
    paths = figures.write_figures(results + more, tmp_path)
    assert "fig7_lambda.png" in [p.name for p in paths]
    assert not figures.write_figures(results + more[2:], tmp_path)[4:]


def test_runs_held_by_a_live_process_are_skipped_and_stale_locks_taken_over(tmp_path: Path) -> None:
    directory = tmp_path / "run"
    directory.mkdir()
    (directory / runs.LOCK_NAME).write_text("1")  # pid 1 is always alive
    assert not runs.claim(directory)
    spec = runs.RunSpec(runs.method("single"), 1, 0)
    held = spec.directory(tmp_path / "runs")
    held.mkdir(parents=True)
    (held / runs.LOCK_NAME).write_text("1")
    assert runs.run_protocol([spec], TINY, tmp_path / "runs") == []
    (directory / runs.LOCK_NAME).write_text("999999999")  # no such process
    assert runs.claim(directory)
    assert (directory / runs.LOCK_NAME).read_text().split()[0] == str(__import__("os").getpid())


def test_tiny_protocol_runs_resumes_and_reports(tmp_path: Path) -> None:
    specs = runs.run_specs(["single", "diverse_0.4"], [1], trials=1)
    paths = runs.run_protocol(specs, TINY, tmp_path / "runs", jobs=1)
    assert all(p.exists() for p in paths)
    assert not list((tmp_path / "runs").rglob("checkpoint.pt"))  # finished runs drop their buffer
    assert not list((tmp_path / "runs").rglob(runs.LOCK_NAME))
    mtimes = [p.stat().st_mtime_ns for p in paths]
    runs.run_protocol(specs, TINY, tmp_path / "runs", jobs=1)  # finished runs are skipped
    assert [p.stat().st_mtime_ns for p in paths] == mtimes
    written = report.write_report(tmp_path / "runs", tmp_path / "out", [1], bound=True)
    text = written.read_text()
    assert "Table 1" in text and "rbc_tou" in text
    assert "Share of the achievable savings" in text
    saved = json.loads((tmp_path / "out" / "results.json").read_text())
    # The fold-1 bound of research/oracle/README.md, recomputed by the report.
    assert saved["hindsight_bounds"]["1"] == pytest.approx(0.6655, abs=5e-5)
    assert saved["baselines"]["rbc_tou"] == saved["baseline_folds"]["rbc_tou"]["1"]


TINY_DETERMINISTIC = {
    "episodes": 8,
    "observation_steps": 24,
    "hidden_sizes": (16,),
    "critic_hidden_sizes": (16,),
    "batch_size": 16,
    "buffer_size": 4096,
    "max_pass_steps": 24,
}
TINY_MEMBERS = {
    "td3": TD3Config(**TINY_DETERMINISTIC),  # type: ignore[arg-type]
    "ddpg": DDPGConfig(**TINY_DETERMINISTIC),  # type: ignore[arg-type]
    "ppo": PPOConfig(
        episodes=8,
        exploration_episodes=4,
        hidden_sizes=(16,),
        value_hidden_sizes=(16,),
        rollout_hours=12,
        epochs=2,
        minibatch_size=30,
        max_pass_steps=24,
    ),
    runs.GATING_KEY: GatingConfig(
        episodes=2,
        hidden_sizes=(16,),
        value_hidden_sizes=(16,),
        rollout_hours=12,
        epochs=2,
        minibatch_size=30,
        max_pass_steps=24,
    ),
}
"""Budgets of seconds: 24-hour passes, 24 random observation hours for TD3 (not 1 000)."""


def test_methods_declare_the_strategies_that_apply_to_their_members() -> None:
    sigma = set(runs.SIGMA_STRATEGIES)
    for name in ("single", "non_diverse", "diverse_0.4", "ppo"):  # every member stochastic
        assert sigma <= set(runs.method(name).strategies)
    for name in ("td3", "ddpg", "specialised", "heterogeneous"):  # some member deterministic
        assert not sigma & set(runs.method(name).strategies)
        assert runs.method(name).strategies == runs.FIXED_STRATEGIES
    assert runs.method("gated").strategies == ("gating",)
    assert runs.method("heterogeneous").requires == ("diverse_0.4", "td3", "ppo")


def test_dependent_methods_run_after_the_runs_they_need() -> None:
    specs = runs.run_specs(["gated", "td3", "heterogeneous"], [2], trials=1)
    first, second = runs.with_requirements(specs)
    assert [s.method.name for s in first] == ["td3", "diverse_0.4", "ppo"]
    assert [s.method.name for s in second] == ["gated", "heterogeneous"]
    assert {s.fold for s in first + second} == {2}
    assert runs.config_keys(specs) == {"sac", "td3", "ppo", runs.GATING_KEY}
    with pytest.raises(ValueError, match=r"unknown method 'sac'.*td3, ddpg, ppo"):
        runs.method("sac")


def test_every_method_table_marks_strategies_that_do_not_apply() -> None:
    sac = _run("diverse_0.4", 0, 4, [0.85])
    td3 = RunResult(
        "td3",
        1,
        0,
        4,
        np.array([8]),
        {s: np.array([0.9]) for s in ("mean", "data_center")},
        np.array([0.95]),
        np.array([0.1]),
        np.array([np.nan]),
        {"mean": 0.90, "data_center": 0.91, "density": 0.92, "majority_direction": 0.93},
    )
    lines = report.every_method_table([sac, td3])
    header = next(x for x in lines if x.startswith("| Method"))
    assert header.split(" | ")[2:5] == ["σ-weighted", "Simple-averaging", "Min-σ"]
    assert "Gating" not in header  # no method declares it
    row = next(x for x in lines if x.startswith("| TD3 (N=4)"))
    assert row == (
        "| TD3 (N=4) | 8 | — | 90.00 (n=1) | — | 91.00 (n=1) | 92.00 (n=1) | 93.00 (n=1) |"
    )
    # The SAC run (written before its final test) was never tested under data center.
    diverse = next(x for x in lines if x.startswith("| Diverse"))
    assert diverse == (
        "| Diverse (N=4, λ=0.4) | 12 | 85.00 (n=1) | 86.00 (n=1) | 87.00 (n=1) | – (n=0) "
        "| – (n=0) | – (n=0) |"
    )


def test_new_methods_run_end_to_end_resume_and_report_their_own_columns(tmp_path: Path) -> None:
    methods = ["td3", "ddpg", "ppo", "specialised", "heterogeneous", "gated"]
    specs = runs.run_specs(methods, [1], trials=1)
    paths = runs.run_protocol(specs, TINY, tmp_path / "runs", jobs=1, bases=TINY_MEMBERS)
    done = sorted(p.parent.parent.parent.name for p in paths)
    assert done == sorted([*methods, "diverse_0.4"])  # the runs they need were trained first
    assert not list((tmp_path / "runs").rglob("checkpoint.pt"))
    assert not list((tmp_path / "runs").rglob(runs.LOCK_NAME))
    mtimes = [p.stat().st_mtime_ns for p in paths]
    assert runs.run_protocol(specs, TINY, tmp_path / "runs", bases=TINY_MEMBERS) == paths  # reused
    assert [p.stat().st_mtime_ns for p in paths] == mtimes

    def bundle(name: str) -> Path:
        return tmp_path / "runs" / name / "fold1" / "trial0" / runs.BUNDLE_NAME

    hetero = read_manifest(bundle("heterogeneous"))
    assert [m.algorithm for m in hetero.members] == ["sac"] * 4 + ["td3"] * 4 + ["ppo"] * 4
    specialised = json.loads((bundle("specialised").parent / runs.HISTORY_NAME).read_text())
    assert [m["building"] for m in specialised["member_runs"]] == list(sources(1))
    assert [m.algorithm for m in read_manifest(bundle("specialised")).members] == ["td3"] * 5
    gated = read_manifest(bundle("gated"))
    assert gated.gating_head == "softmax"
    assert gated.gating is not None
    assert gated.gating.training["members_of"]["version"] == "diverse_0.4-f1-t0"

    results = {r.method: r for r in load_results(tmp_path / "runs")}
    for name in [*methods, "diverse_0.4"]:
        declared = runs.method(name).strategies
        final_cost = results[name].final_cost
        assert final_cost is not None
        assert sorted(final_cost) == sorted(declared)
        assert all(np.isfinite(results[name].final(s)) for s in declared), name
    text = report.write_report(tmp_path / "runs", tmp_path / "out", [1]).read_text()
    for name in methods:
        row = next(x for x in text.splitlines() if x.startswith(f"| {runs.method(name).label} |"))
        cells = row.split(" | ")[2:]
        assert len(cells) == 7  # σ-weighted … majority direction, gating
        applies = [not c.startswith("—") for c in cells]
        columns = (*runs.STOCHASTIC_STRATEGIES, "gating")
        assert applies == [s in runs.method(name).strategies for s in columns], name
    assert "Table 1" in text  # the SAC run they need has its tables


def test_a_run_trained_behind_the_guard_is_tested_behind_it_to_the_end(tmp_path: Path) -> None:
    guarded = dataclasses.replace(TINY, discharge_guard=1.0)
    spec = runs.RunSpec(runs.method("diverse_0.4"), 1, 0)
    (path,) = runs.run_protocol([spec], guarded, tmp_path / "runs", jobs=1)
    payload = json.loads(path.read_text())
    assert payload["config"]["discharge_guard"] == 1.0
    final = payload["history"][-1]
    assert final["final"] is True  # data center, density and majority, tested on the bundle
    bundle = path.parent / runs.BUNDLE_NAME
    assert read_manifest(bundle).training["discharge_guard"] == 1.0
    for guard in (1.0, None):
        again = evaluate_ensemble(
            bundle_members_fn(bundle),
            targets(1),
            strategies=["data_center"],
            max_steps=TINY.max_pass_steps,
            discharge_guard=guard,
        )
        same = again.scores["data_center"] == final["charts/test_cost/data_center"]
        assert same == (guard is not None)


def test_the_randomised_method_is_diverse_0_4_with_its_ranges_and_no_lambda_of_its_own(
    tmp_path: Path,
) -> None:
    randomised = runs.method("randomised")
    config = runs.RunSpec(randomised, fold=2, trial=1).config(TINY)
    plain = runs.RunSpec(runs.method("diverse_0.4"), fold=2, trial=1).config(TINY)
    assert config == dataclasses.replace(
        plain, load_scale_range=(0.5, 2.0), pv_scale_range=(0.5, 2.0)
    )
    assert config.randomizes_domain and not plain.randomizes_domain
    assert hash(randomised)  # a method stays usable as a key
    # Not a λ of Tables 1–2 or Figure 7: the paper's diverse row stays diverse_0.4.
    assert not is_lambda_method("randomised")
    assert best_diverse([_run("randomised", 0, 4, [0.5]), _run("diverse_0.4", 0, 4, [0.9])]) == (
        "diverse_0.4"
    )
    (path,) = runs.run_protocol([runs.RunSpec(randomised, 1, 0)], TINY, tmp_path, jobs=1)
    payload = json.loads(path.read_text())
    assert payload["method"] == "randomised"
    assert payload["config"]["load_scale_range"] == [0.5, 2.0]
    assert payload["config"]["pv_scale_range"] == [0.5, 2.0]
    assert payload["config"]["diversity_lambda"] == 0.4


def test_per_fold_table_weighs_each_fold_once_and_a_report_reads_back(tmp_path: Path) -> None:
    fold1 = [_run("diverse_0.4", t, 4, [0.80 + 0.02 * t]) for t in range(3)]  # 80, 82, 84
    fold2 = [dataclasses.replace(_run("diverse_0.4", 0, 4, [0.90]), fold=2)]
    baselines = {"rbc_tou": {1: 0.92, 2: 0.90, 3: 0.97}}
    text = "\n".join(report.per_fold_table(fold1 + fold2, {1: 0.6, 2: 0.7}, baselines))
    assert "| rbc_tou (baseline) | — | 92.00 | 90.00 | 91.00 |" in text  # the runs' folds only
    assert "fold 1 (bound 60.00) | fold 2 (bound 70.00)" in text
    # Fold means 82 and 90: the last column is their mean, 86, not the runs' mean, 84.
    row = "| Diverse (N=4, λ=0.4) | σ-weighted | 82.00 ± 1.15 (n=3) | 90.00 (n=1) | 86.00 |"
    assert row in text
    assert "| Min-σ | 84.00 ± 1.15 (n=3) | 92.00 (n=1) | 88.00 |" in text
    assert report.per_fold_table(fold1) == []  # one fold: the pooled tables say it all
    # The report's results.json holds every run, and reads back to the same finals.
    source = {"sigma_weighted": np.array([1.0, 0.7])}
    runs_ = [dataclasses.replace(r, source_cost=source) for r in fold1 + fold2]
    report.write_results(runs_, tmp_path, folds=[1, 2])
    entries = json.loads((tmp_path / "results.json").read_text())["runs"]
    back = [run_from_report(e) for e in entries]
    for before, after in zip(runs_, back, strict=True):
        assert (after.method, after.fold, after.trial) == (before.method, before.fold, before.trial)
        for strategy in ("sigma_weighted", "mean", "min_sigma"):
            assert after.final(strategy) == before.final(strategy)
        np.testing.assert_array_equal(after.source_cost["sigma_weighted"], [1.0, 0.7])


def test_ensembles_beyond_the_paper_are_tested_against_its_diverse_ensemble() -> None:
    results = [_run("single", t, 1, [0.90] * 32) for t in range(5)]
    results += [_run("diverse_0.4", t, 4, [0.84 + 0.001 * t] * 8) for t in range(5)]
    results += [_run("randomised", t, 4, [0.83 + 0.001 * t] * 8) for t in range(5)]
    text = report.results_markdown(results, {"rbc_tou": {1: 0.93}}, bounds={1: 0.6})
    table = text[text.index("## Beyond the paper") :]
    label = "Diverse (N=4, λ=0.4), randomised load and PV"
    # Each of its 5 runs below each of the diverse's 5: p = 1/252, bold in both columns.
    cells = "**83.20** ± 0.07 (n=5) | **83.20** ± 0.07 (n=5)"
    assert f"| {label} σ-weighted | {cells} |" in table
    assert f"| {label} σ-weighted < Diverse σ-weighted | **0.004** | **0.004** |" in table
    assert f"| {label} Min-σ |" in text[text.index("## Share of the achievable") :]
    # It is no λ of the paper's tables: Table 1 still has the diverse ensemble as its diverse row.
    table1 = text[: text.index("## Table 2")]
    assert label not in table1 and "Diverse (N=4, λ=0.4) σ-weighted" in table1
