"""Seed 001's Table 6 and Figures 5–7 on a Gymnasium env, resumable, one JSON per run.

    python -m research.seed001.study study --out research/seed001      # grid, ranking, every run
    python -m research.seed001.study report --out research/seed001     # table.md and figures
    python -m research.seed001.study bundle --out research/seed001     # mostly good, Online, DC
    python -m research.seed001.study play --out research/seed001       # that bundle on Pendulum-v1
    python -m research.seed001.study study --env cartpole --out research/seed001/cartpole

``--env`` picks the environment (``ENVS``: Pendulum-v1, seed 001's cart-pole swing-up of
``research.seed001.cartpole``, HalfCheetah-v5, which needs the ``mujoco`` wheel); Pendulum-v1 is
the default, so the committed Pendulum commands are unchanged.

``study`` first trains the grid (``member_specs.pendulum_grid``) as independent members, ranks it by
the seed's metric, builds the groups (``member_specs.seed_groups``) and then trains, seed by seed,
the best single DDPG and each group in Alternately Persistent (tested with every aggregation) and
Online training (one run per aggregation). Every finished run is one ``runs/<name>.json``; a run
whose file exists is skipped, so an interrupted study resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from research.seed001.cartpole import ENV_ID as CARTPOLE_ID
from trainer.member_specs import (
    ActionEnsembleConfig,
    MemberSpec,
    last_episodes_mean,
    pendulum_grid,
    rank_specs,
    seed_groups,
)

STRATEGIES = ("mean", "data_center", "density")
"""Seed 001's three aggregations."""

ENVS = {"pendulum": "Pendulum-v1", "cartpole": CARTPOLE_ID, "halfcheetah": "HalfCheetah-v5"}
"""``--env`` names and their Gymnasium ids (importing ``research.seed001.cartpole`` registers
the cart-pole)."""

T_975 = {
    1: 12.706,
    2: 4.303,
    3: 3.182,
    4: 2.776,
    5: 2.571,
    6: 2.447,
    7: 2.365,
    8: 2.306,
    9: 2.262,
    10: 2.228,
    20: 2.086,
    29: 2.045,
}
"""Student-t 97.5 % quantiles by degrees of freedom (for the 95 % interval of a mean)."""


def study_config(env_id: str = "Pendulum-v1", **changes: Any) -> ActionEnsembleConfig:
    """The study's budget on ``env_id`` (README: what was cut and why); ``changes`` override it."""
    base: dict[str, Any] = {
        "env_id": env_id,
        "episodes": 20,
        "observation_steps": 600,
        "buffer_size": 100_000,
    }
    return ActionEnsembleConfig(**(base | changes))


def write_json(path: Path, data: Any) -> None:
    """Write atomically, so a killed study never leaves half a result."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def train_run(path: Path, config: ActionEnsembleConfig, specs: list[MemberSpec]) -> dict[str, Any]:
    """Train one run unless its result exists; returns the result."""
    if path.exists():
        result: dict[str, Any] = json.loads(path.read_text())
        return result
    from trainer.action_ensemble import ActionEnsembleTrainer  # torch only when training

    trainer = ActionEnsembleTrainer(config, specs)
    history = trainer.train()
    tests = {k: [r["test_return"][k] for r in history] for k in history[-1]["test_return"]}
    result = {
        "config": {k: getattr(config, k) for k in config.__dataclass_fields__},
        "specs": [s.as_dict() for s in specs],
        "test_returns": tests,
        "scores": {k: last_episodes_mean(v) for k, v in tests.items()},
        "seconds": sum(r["seconds"] for r in history),
    }
    write_json(path, result)
    print(f"{path.name}: {result['scores']} in {result['seconds']:.0f} s", flush=True)
    return result


def ranking(out: Path, grid_seeds: int, budget: dict[str, Any] | None = None) -> list[int]:
    """Grid configurations ranked by their mean score over ``grid_seeds`` independent runs;
    ``budget``: ``study_config``'s arguments (env, episodes) for every run."""
    grid = pendulum_grid()
    scores = np.zeros(len(grid))
    for seed in range(grid_seeds):
        run = train_run(
            out / "grid" / f"seed{seed}.json",
            study_config(**(budget or {}), mode="independent", seed=1000 + seed),
            grid,
        )
        scores += [run["scores"][f"member_{n}"] for n in range(len(grid))]
    order = rank_specs((scores / grid_seeds).tolist())
    write_json(
        out / "ranking.json",
        {
            "ranking": order,
            "scores": [float(scores[i] / grid_seeds) for i in order],
            "specs": [grid[i].label() for i in order],
        },
    )
    return order


def planned_runs(
    order: Sequence[int],
    groups: Sequence[str],
    seeds: int,
    budget: dict[str, Any] | None = None,
    online: Sequence[str] = STRATEGIES,
) -> Iterator[tuple[str, ActionEnsembleConfig, list[MemberSpec]]]:
    """(name, config, specs) of every run, group by group, seed by seed; ``budget`` as in
    ``ranking``, ``online`` the aggregations trained Online (each its own run)."""
    budget = budget or {}
    grid = pendulum_grid()
    members = seed_groups(order)
    for seed in range(seeds):
        yield (
            f"best_seed{seed}",
            study_config(**budget, mode="independent", seed=seed),
            [grid[order[0]]],
        )
    for group in groups:
        specs = [grid[i] for i in members[group]]
        for seed in range(seeds):
            yield (
                f"{group}_ap_seed{seed}",
                study_config(**budget, mode="alternately_persistent", seed=seed),
                specs,
            )
            for strategy in online:
                yield (
                    f"{group}_online_{strategy}_seed{seed}",
                    study_config(**budget, mode="online", strategy=strategy, seed=seed),
                    specs,
                )


def interval(values: Sequence[float]) -> tuple[float, float]:
    """Mean and half-width of its 95 % Student-t interval."""
    x = np.asarray(values, dtype=np.float64)
    if len(x) < 2:
        return float(x.mean()), math.nan
    df = len(x) - 1
    t = T_975.get(df, T_975[max(k for k in T_975 if k <= df)])
    return float(x.mean()), float(t * x.std(ddof=1) / math.sqrt(len(x)))


def collect(out: Path, field: str = "scores") -> dict[str, dict[str, list[float]]]:
    """Scores by row (``best``, ``<group>_ap``, ``<group>_online_<s>``) and aggregation.

    ``field`` is the runs' JSON entry holding ``{aggregation: score}`` of each run.
    """
    rows: dict[str, dict[str, list[float]]] = {}
    for path in sorted((out / "runs").glob("*.json")):
        name = path.stem.rsplit("_seed", 1)[0]
        for key, score in json.loads(path.read_text())[field].items():
            rows.setdefault(name, {}).setdefault(key, []).append(score)
    return rows


def table_lines(rows: dict[str, dict[str, list[float]]], digits: int = 0) -> list[str]:
    """One markdown row per row and aggregation: group, mode, aggregation, runs, mean ± 95 %
    (the interval left out for a single run)."""
    lines = []
    for name, by_key in sorted(rows.items()):
        for key, values in sorted(by_key.items()):
            mean, half = interval(values)
            mode = "single" if name == "best" else ("AP" if "_ap" in name else "Online")
            group = name.split("_ap")[0].split("_online")[0]
            shown = "—" if name == "best" else key  # a single member is not aggregated
            spread = "" if math.isnan(half) else f" ± {half:.{digits}f}"
            lines.append(
                f"| {group} | {mode} | {shown} | {len(values)} | {mean:.{digits}f}{spread} |"
            )
    return lines


def versus_best_lines(rows: dict[str, dict[str, list[float]]], digits: int = 0) -> list[str]:
    """Each ensemble row against the best single DDPG: difference of the means and Welch's
    two-sided t-test p (``—`` where a side has fewer than 2 runs)."""
    from scipy.stats import ttest_ind

    best = rows.get("best", {}).get("member_0", [])
    lines = [
        "| Row | Mode | Aggregation | Runs | Δ mean vs best | Welch two-sided p |",
        "|---|---|---|---|---|---|",
    ]
    for name, by_key in sorted(rows.items()):
        if name == "best" or not best:
            continue
        for key, values in sorted(by_key.items()):
            mode = "AP" if "_ap" in name else "Online"
            group = name.split("_ap")[0].split("_online")[0]
            diff = float(np.mean(values) - np.mean(best))
            p = (
                f"{ttest_ind(values, best, equal_var=False).pvalue:.3f}"
                if len(values) > 1 and len(best) > 1
                else "—"
            )
            lines.append(f"| {group} | {mode} | {key} | {len(values)} | {diff:+.{digits}f} | {p} |")
    return lines


def report(out: Path, env_id: str = "Pendulum-v1") -> str:
    """Table 6 as markdown (``table.md``: scores, then each row against the best single DDPG)
    and the learning-curve figures."""
    rows = collect(out)
    lines = [
        "| Row | Mode | Aggregation | Runs | Score (mean ± 95 % CI) |",
        "|---|---|---|---|---|",
        *table_lines(rows),
        "",
        *versus_best_lines(rows),
    ]
    table = "\n".join(lines) + "\n"
    (out / "table.md").write_text(table)
    figures(out, env_id)
    return table


def run_curves(out: Path, pattern: str, key: str) -> np.ndarray | None:
    """Test return per episode, ``[runs, episodes]``, of aggregation ``key`` in the runs whose
    file names match ``pattern`` (None if there are none)."""
    runs = [
        json.loads(p.read_text())["test_returns"].get(key)
        for p in sorted((out / "runs").glob(pattern))
    ]
    runs = [r for r in runs if r is not None]
    return np.asarray(runs) if runs else None


def figures(out: Path, env_id: str = "Pendulum-v1") -> None:
    """Figures 5 and 6: mean test return per episode of each group (AP, Online) and best;
    on HalfCheetah-v5, ``curves_mostly_good_ap.png`` is the seed's Figure 7."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def curves(pattern: str, key: str) -> np.ndarray | None:
        return run_curves(out, pattern, key)

    for group in ("mostly_good", "3_best", "mostly_bad"):
        for mode, title in (("ap", "Alternately Persistent"), ("online", "Online")):
            fig, ax = plt.subplots(figsize=(6, 4))
            drawn = False
            for strategy in STRATEGIES:
                pattern = (
                    f"{group}_ap_seed*.json"
                    if mode == "ap"
                    else f"{group}_online_{strategy}_seed*.json"
                )
                data = curves(pattern, strategy)
                if data is None:
                    continue
                drawn = True
                mean, std = data.mean(0), data.std(0)
                ax.plot(mean, label=f"{strategy} ({len(data)} runs)")
                ax.fill_between(range(len(mean)), mean - std, mean + std, alpha=0.2)
            best = curves("best_seed*.json", "member_0")
            if best is not None:
                ax.plot(best.mean(0), "k--", label=f"best single DDPG ({len(best)} runs)")
            if not drawn:
                plt.close(fig)
                continue
            ax.set(
                xlabel="episode",
                ylabel="test return (no noise)",
                title=f"{env_id}, {group}, {title}",
            )
            ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(out / f"curves_{group}_{mode}.png", dpi=100)
            plt.close(fig)


BUNDLE_RUN = ("mostly_good", "data_center", 0)
"""The run committed as a bundle: group, Online aggregation, seed."""


def bundle(out: Path) -> Path:
    """Retrain the study's *mostly good* Online data-center run of seed 0 and export it.

    The study keeps no weights (one small JSON per run); with one torch thread the run is
    reproducible, so the bundle's score is compared with the study's in its ``training``.
    """
    from trainer.action_ensemble import ActionEnsembleTrainer, export_bundle

    group, strategy, seed = BUNDLE_RUN
    order = json.loads((out / "ranking.json").read_text())["ranking"]
    grid = pendulum_grid()
    specs = [grid[i] for i in seed_groups(order)[group]]
    trainer = ActionEnsembleTrainer(
        study_config(mode="online", strategy=strategy, seed=seed), specs
    )
    history = trainer.train()
    score = last_episodes_mean([r["test_return"][strategy] for r in history])
    name = f"{group}_online_{strategy}_seed{seed}"
    study_path = out / "runs" / f"{name}.json"
    study = json.loads(study_path.read_text())["scores"][strategy] if study_path.exists() else None
    training = {"score_last_10_test_returns": score, "study_run": name, "study_score": study}
    path = export_bundle(
        trainer,
        out / "pendulum-mostly-good-online",
        name="pendulum-mostly-good-online",
        version="seed001.1",
        default_strategy=strategy,
        training=training,
    )
    print(f"{path}: score {score:.1f} (study run {study})", flush=True)
    return path


def play(bundle_dir: Path, episodes: int = 5) -> dict[str, float]:
    """Mean return of ``episodes`` Pendulum-v1 episodes per aggregation, through the service's
    own runtime (``service.runtime.EnsembleRuntime``: the bundle's checks, inference, aggregate)."""
    import gymnasium as gym

    from service.runtime import EnsembleRuntime

    runtime = EnsembleRuntime(bundle_dir)
    runtime.load()
    params = {"mean": None, "data_center": None, "density": {"radius_scaled": 0.025}}
    means = {}
    for strategy, strategy_params in params.items():
        env, returns = gym.make("Pendulum-v1"), []
        for episode in range(episodes):
            obs, _ = env.reset(seed=episode)
            total, done = 0.0, False
            while not done:
                prediction = runtime.predict(
                    obs[None].astype(np.float32), strategy, strategy_params
                )
                obs, reward, terminated, truncated, _ = env.step(
                    prediction.aggregate.action[0].astype(np.float32)
                )
                total, done = total + float(reward), terminated or truncated
            returns.append(total)
        means[strategy] = float(np.mean(returns))
        print(
            f"{strategy}: mean return {means[strategy]:.1f} over {episodes} episodes "
            f"(seeds 0..{episodes - 1}): {[round(r) for r in returns]}",
            flush=True,
        )
    return means


def main(argv: Sequence[str] | None = None) -> None:
    """``study``, ``report``, ``bundle`` or ``play``."""
    parser = argparse.ArgumentParser(prog="python -m research.seed001.study")
    parser.add_argument("command", choices=("study", "report", "bundle", "play"))
    parser.add_argument("--out", type=Path, default=Path("research/seed001"))
    parser.add_argument("--seeds", type=int, default=5, help="runs per table cell")
    parser.add_argument("--grid-seeds", type=int, default=1, help="runs per grid configuration")
    parser.add_argument("--groups", nargs="+", default=["mostly_good", "3_best", "mostly_bad"])
    parser.add_argument("--env", choices=tuple(ENVS), default="pendulum")
    parser.add_argument("--episodes", type=int, default=20, help="training episodes per run")
    parser.add_argument(
        "--grid-episodes", type=int, default=0, help="episodes of a grid run (0: --episodes)"
    )
    parser.add_argument(
        "--online",
        nargs="*",
        choices=STRATEGIES,
        default=list(STRATEGIES),
        help="aggregations trained Online (one run each)",
    )
    args = parser.parse_args(argv)
    env_id = ENVS[args.env]
    if args.command == "report":
        print(report(args.out, env_id))
        return
    if args.command == "bundle":
        bundle(args.out)
        return
    if args.command == "play":
        play(args.out / "pendulum-mostly-good-online")
        return
    budget = {"env_id": env_id, "episodes": args.episodes}
    grid_budget = budget | {"episodes": args.grid_episodes or args.episodes}
    order = ranking(args.out, args.grid_seeds, grid_budget)
    for name, config, specs in planned_runs(order, args.groups, args.seeds, budget, args.online):
        train_run(args.out / "runs" / f"{name}.json", config, specs)
    print(report(args.out, env_id))


if __name__ == "__main__":
    main()
