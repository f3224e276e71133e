"""Seed 001's Table 6 on CityLearn fold 1 (test cost), resumable, one JSON per run.

    python -m research.seed001.citylearn_study study --out research/seed001/citylearn
    python -m research.seed001.citylearn_study report --out research/seed001/citylearn

``study`` trains the grid (``member_specs.pendulum_grid``'s 24 configurations) as independent
members on fold 1's 5 source buildings, ranks them by a training metric only (each member's
noise-free cost on the source buildings' train split, ``citylearn_ensemble.member_train_costs``),
builds seed 001's groups from that ranking, measures the baselines, and then, seed by seed, trains
the best configuration alone and each group in Alternately Persistent (tested with every
aggregation) and Online training (one run per aggregation). Every run is tested after every pass
on fold 1's 10 target buildings (test split) by ``trainer.evaluation.evaluate_ensemble``; its test
cost is that of its last pass. Every finished run is one ``runs/<name>.json``; a run whose file
exists is skipped.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from clients.sim.baselines import rbc_chorus, rbc_tou
from clients.sim.splits import targets
from research.seed001.study import STRATEGIES, collect, table_lines, write_json
from trainer.config import DDPGConfig
from trainer.member_specs import MemberSpec, pendulum_grid, rank_specs, seed_groups

FOLD = 1
PASSES = 10
"""Passes over the train split (3 672 hours each) per run; the README says why so few."""
PASS_HOURS = 3672
BUILDINGS = 5
SAC_DEFAULT = Path("service/models/default")
"""The diverse SAC ensemble embedded in the service, tested with σ-weighted aggregation."""


def study_config(members: int, seed: int, hours: int = 0) -> DDPGConfig:
    """The CityLearn DDPG's settings for N members at the study's budget.

    The members' discount, learning rates, batch and widths come from their specs; the buffer
    keeps every transition of the run (a pass counts N episodes, so PASSES passes are run).
    ``hours`` > 0 cuts every pass and test to that many hours (a smoke run).
    """
    return DDPGConfig(
        max_pass_steps=hours,
        observation_steps=min(1000, hours // 2) if hours else 1000,
        fold=FOLD,
        members=members,
        episodes=PASSES * members,
        hidden_sizes=(64, 64),
        critic_hidden_sizes=(64, 64),
        batch_size=64,
        buffer_size=members * BUILDINGS * PASS_HOURS * PASSES,
        seed=seed,
    )


def run_record(trainer: Any, seconds: float) -> dict[str, Any]:
    """A finished run as plain data: per-pass train and test costs, the last pass's test."""
    passes = [
        {
            "pass": r["pass"],
            "train_cost": r["charts/train_cost"],
            "test_cost": {s: r[f"charts/test_cost/{s}"] for s in trainer.test_strategies},
        }
        for r in trainer.history
        if f"charts/test_cost/{trainer.test_strategies[0]}" in r
    ]
    return {
        "config": dataclasses.asdict(trainer.config),
        "specs": [s.as_dict() for s in trainer.learner.specs],
        "passes": passes,
        "test_cost": passes[-1]["test_cost"],
        "seconds": seconds,
    }


def train_run(
    path: Path, mode: str, strategy: str, specs: list[MemberSpec], seed: int, hours: int = 0
) -> None:
    """Train and test one run unless its JSON exists (``mode`` ``best``: one member alone)."""
    if path.exists():
        return
    from research.seed001.citylearn_ensemble import SharedMemoryTrainer  # torch only when training
    from trainer.deterministic import DeterministicTrainer
    from trainer.members import run_training

    start = time.perf_counter()
    config = study_config(len(specs), seed, hours)
    trainer = (
        DeterministicTrainer(config, specs)
        if mode == "best"
        else SharedMemoryTrainer(config, specs, mode, strategy)
    )
    if mode == "best":
        trainer.test_strategies = ("mean",)  # the mean of one member is that member
    run_training(trainer, None, None)
    record = run_record(trainer, time.perf_counter() - start) | {"mode": mode}
    write_json(path, record)
    print(f"{path.name}: {record['test_cost']} in {record['seconds']:.0f} s", flush=True)


def ranking(out: Path, hours: int = 0) -> list[int]:
    """The grid trained as independent members (seed 1000), ranked by train-split cost."""
    path = out / "ranking.json"
    if path.exists():
        return list(json.loads(path.read_text())["ranking"])
    from research.seed001.citylearn_ensemble import member_train_costs
    from trainer.deterministic import DeterministicTrainer
    from trainer.members import run_training

    grid = pendulum_grid()
    start = time.perf_counter()
    trainer = DeterministicTrainer(study_config(len(grid), 1000, hours), grid)
    trainer.test_strategies = ()  # the ranking must not look at the target buildings
    run_training(trainer, None, None)
    costs = member_train_costs(trainer, hours)
    order = rank_specs([-c for c in costs])  # lower cost is better
    write_json(
        path,
        {
            "metric": "noise-free cost of each member alone, fold 1 sources, train split",
            "ranking": order,
            "train_cost": [costs[i] for i in order],
            "specs": [grid[i].label() for i in order],
            "seconds": time.perf_counter() - start,
        },
    )
    return order


def baselines(out: Path) -> dict[str, float]:
    """Test costs of the SAC default (σ-weighted), the hand rule and RBC_ToU, same evaluation."""
    path = out / "baselines.json"
    if path.exists():
        return dict(json.loads(path.read_text()))
    from trainer.evaluation import bundle_members_fn, evaluate_ensemble, evaluate_policy

    buildings = targets(FOLD)
    sac = evaluate_ensemble(bundle_members_fn(SAC_DEFAULT), buildings, "test", ("sigma_weighted",))
    costs = {
        "sac_default_sigma_weighted": sac.scores["sigma_weighted"],
        "rbc_chorus": evaluate_policy(rbc_chorus, buildings, "test")[0],
        "rbc_tou": evaluate_policy(rbc_tou, buildings, "test")[0],
    }
    write_json(path, costs)
    return costs


def planned_runs(
    order: Sequence[int], groups: Sequence[str], seeds: Sequence[int]
) -> Iterator[tuple[str, str, str, list[MemberSpec], int]]:
    """(name, mode, strategy, specs, seed) of every run, seed by seed."""
    grid = pendulum_grid()
    members = seed_groups(order)
    for seed in seeds:
        yield f"best_seed{seed}", "best", "mean", [grid[order[0]]], seed
        for group in groups:
            specs = [grid[i] for i in members[group]]
            yield f"{group}_ap_seed{seed}", "alternately_persistent", "mean", specs, seed
            for strategy in STRATEGIES:
                name = f"{group}_online_{strategy}_seed{seed}"
                yield name, "online", strategy, specs, seed


def report(out: Path) -> str:
    """``table.md``: test cost (%) per row and aggregation, beside the baselines; figures."""
    rows = {
        name: {s: [100.0 * v for v in values] for s, values in by_strategy.items()}
        for name, by_strategy in collect(out, "test_cost").items()
    }
    lines = [
        "| Row | Mode | Aggregation | Runs | Test cost % (mean ± 95 % CI) |",
        "|---|---|---|---|---|",
        *table_lines(rows, digits=2),
    ]
    for name, cost in baselines(out).items():
        lines.append(f"| {name} | baseline | — | 1 | {100.0 * cost:.2f} |")
    table = "\n".join(lines) + "\n"
    (out / "table.md").write_text(table)
    figures(out)
    return table


def figures(out: Path) -> None:
    """Like seed 001's Figures 5–6: test cost per pass of *mostly good* AP and Online runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def curves(pattern: str, strategy: str) -> tuple[np.ndarray, np.ndarray] | None:
        """Pass numbers and the runs' test cost % per pass (None: no such run yet)."""
        runs = [json.loads(p.read_text())["passes"] for p in sorted((out / "runs").glob(pattern))]
        if not runs:
            return None
        data = [[100.0 * r["test_cost"][strategy] for r in run] for run in runs]
        return np.asarray([r["pass"] for r in runs[0]]), np.asarray(data)

    base = baselines(out)
    for mode, title in (("ap", "Alternately Persistent"), ("online", "Online")):
        fig, ax = plt.subplots(figsize=(6, 4))
        for strategy in STRATEGIES:
            run = "ap" if mode == "ap" else f"online_{strategy}"
            found = curves(f"mostly_good_{run}_seed*.json", strategy)
            if found is not None:
                passes, data = found
                ax.plot(passes, data.mean(0), marker="o", label=f"{strategy} ({len(data)} runs)")
        best = curves("best_seed*.json", "mean")
        if best is not None:
            passes, data = best
            ax.plot(passes, data.mean(0), "k--", label=f"best single DDPG ({len(data)} runs)")
        ax.axhline(100 * base["sac_default_sigma_weighted"], color="g", ls=":", label="SAC default")
        ax.axhline(100 * base["rbc_chorus"], color="r", ls=":", label="hand rule (rbc_chorus)")
        ax.set(
            xlabel="training pass (episode of the 5 source buildings)",
            ylabel="test cost % (fold 1 targets, test split)",
            title=f"CityLearn fold 1, mostly good, {title}",
        )
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"curves_mostly_good_{mode}.png", dpi=100)
        plt.close(fig)


def main(argv: Sequence[str] | None = None) -> None:
    """``study`` or ``report``."""
    parser = argparse.ArgumentParser(prog="python -m research.seed001.citylearn_study")
    parser.add_argument("command", choices=("study", "report"))
    parser.add_argument("--out", type=Path, default=Path("research/seed001/citylearn"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--groups", nargs="+", default=["mostly_good"])
    parser.add_argument("--hours", type=int, default=0, help="cut passes and tests (smoke run)")
    args = parser.parse_args(argv)
    if args.command == "study":
        order = ranking(args.out, args.hours)
        baselines(args.out)
        for name, mode, strategy, specs, seed in planned_runs(order, args.groups, args.seeds):
            path = args.out / "runs" / f"{name}.json"
            train_run(path, mode, strategy, specs, seed, args.hours)
    print(report(args.out))


if __name__ == "__main__":
    main()
