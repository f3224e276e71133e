"""Why does the default ensemble fail on some target buildings? (issue #14.3, diagnosis only)

Runs three controllers closed-loop on a fold's targets (test split) and on its source buildings
(train split) and compares them hour by hour:

* the bundle's ensemble (onnxruntime on ``ensemble.onnx``, aggregated by the service's own code),
* ``rbc_chorus`` (the hand rule of ``clients.sim.baselines``),
* the hindsight-optimal LP schedule of the target set (``clients.sim.oracle``), replayed through the
  real physics (its relaxed score is the bound).

It prints Markdown tables (scores and shares; where the savings are lost by month and clock hour;
energy flows; which z-scored inputs lie outside the sources' train range; members' D^a and σ) and
writes small PNGs. Then it scores, **once** on the targets, fixes whose only free parameter is
chosen on the source buildings' train split: a disagreement fallback (D^a threshold) and clipping
of the inputs to the sources' train range. Looking at the targets is for the diagnosis only.

    .venv/bin/python tools/diagnose_buildings.py --fold 1 --focus 7,14 --out research/diagnosis
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
from numpy.typing import NDArray
from onnx import numpy_helper

from bundles.aggregation import aggregate, diversity
from bundles.manifest import ENSEMBLE_FILE
from clients.guard import discharge_guard
from clients.sim import oracle
from clients.sim.baselines import POLICIES, BatchPolicy
from clients.sim.citylearn_data import OBSERVATION_NAMES
from clients.sim.costs import Costs, ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import FOLDS, targets
from clients.sim.vec_env import NET_INDEX, SOC_INDEX, VecBatteryEnv
from trainer.evaluation import MembersFn, bundle_members_fn

FloatArray = NDArray[np.float64]
PRICE = OBSERVATION_NAMES.index("electricity_pricing")
CARBON = OBSERVATION_NAMES.index("carbon_intensity")
LOAD = OBSERVATION_NAMES.index("non_shiftable_load")
SOLAR = OBSERVATION_NAMES.index("solar_generation")
MONTH = OBSERVATION_NAMES.index("month")
HOUR = OBSERVATION_NAMES.index("hour")
PEAK_PRICE_PER_KWH = 0.3
"""The 2022 tariff is 0.21–0.22 $/kWh off-peak and 0.40–0.54 in the rows of hours 16–20."""
FALLBACK_QUANTILES = (0.5, 0.75, 0.9, 0.95, 0.99)
"""Candidate D^a thresholds: these quantiles of D^a on the sources' train split."""
DISCHARGE_SHARES = (0.8, 0.9, 1.0, 1.25, 1.5, np.inf)
"""Candidate discharge guards (share of the observed deficit; inf: no guard)."""
DEFAULT_BUNDLE = Path("service/models/default")


@dataclass
class Trace:
    """One closed-loop run: ``[T, E]`` arrays, row 0 uncontrolled, and the episode costs."""

    obs: NDArray[np.float32]
    action: FloatArray
    costs: Costs

    @property
    def net_kwh(self) -> FloatArray:
        return self.obs[:, :, NET_INDEX].astype(np.float64)

    @property
    def noop_net_kwh(self) -> FloatArray:
        return (self.obs[:, :, LOAD] - self.obs[:, :, SOLAR]).astype(np.float64)

    def hourly_score(self, net_kwh: FloatArray | None = None) -> FloatArray:
        """Each row's share of its building's score, w_t·max(net_t, 0) (sums to the score)."""
        price, carbon = self.obs[:, :, PRICE], self.obs[:, :, CARBON]
        weight = 0.5 * (price / self.costs.noop_price_cost + carbon / self.costs.noop_emission_cost)
        net = self.net_kwh if net_kwh is None else net_kwh
        result: FloatArray = weight * np.maximum(net, 0.0)
        return result

    def savings(self) -> FloatArray:
        """Per-row score saved against no battery (sums to 1 − score)."""
        return self.hourly_score(self.noop_net_kwh) - self.hourly_score()


def run_traced(env: VecBatteryEnv, policy: BatchPolicy) -> Trace:
    """`run_policy` with every row's observation and action kept."""
    rows: list[NDArray[np.float32]] = []
    actions: list[FloatArray] = []

    def keep(_: VecBatteryEnv, obs: NDArray[np.float32], action: FloatArray) -> None:
        rows.append(obs.copy())
        actions.append(np.asarray(action, np.float64).copy())

    costs = run_policy(env, policy, observe=keep)
    trace = Trace(np.stack(rows), np.stack(actions), costs)
    np.testing.assert_allclose(trace.hourly_score().sum(axis=0), costs.score, rtol=1e-4)
    return trace


@dataclass
class EnsemblePolicy:
    """The bundle's members, σ-weighted (or ``strategy``), optionally with clipped inputs or a D^a
    fallback.

    ``max_action_std`` may be one threshold per environment (several thresholds in one run);
    where D^a exceeds it the ``fallback`` rule acts, as `clients.controller` falls back.
    """

    members: MembersFn
    clip: tuple[FloatArray, FloatArray] | None = None
    max_action_std: FloatArray | None = None
    discharge_share: FloatArray | None = None
    """Discharge at most this share of the observed row's deficit max(d − g, 0) (persistence),
    one per environment (inf: no guard), with `clients.guard.discharge_guard`."""
    fallback: BatchPolicy = POLICIES["rbc_chorus"]
    strategy: str = "sigma_weighted"
    """The aggregation (`bundles.aggregation`) that combines the members."""
    action_std: list[FloatArray] = field(default_factory=list)
    sigma: list[FloatArray] = field(default_factory=list)
    fell_back: list[NDArray[np.bool_]] = field(default_factory=list)

    def __call__(self, obs: NDArray[np.floating]) -> FloatArray:
        seen = obs if self.clip is None else np.clip(obs, *self.clip).astype(np.float32)
        actions, sigma = self.members(np.asarray(seen, np.float32))
        action: FloatArray = aggregate(self.strategy, actions, sigma).action[:, 0]
        spread = diversity(actions, sigma)
        self.action_std.append(spread.action_std[:, 0])
        if sigma is not None:
            self.sigma.append(np.asarray(sigma, np.float64).mean(axis=1)[:, 0])
        if self.max_action_std is not None:
            away = ~(spread.action_std[:, 0] <= self.max_action_std)
            self.fell_back.append(away)
            action = np.where(away, self.fallback(obs), action)
        if self.discharge_share is not None:  # the controller's guard (clients.guard)
            action = discharge_guard(action, obs, self.discharge_share)
        return action


def oracle_policy(env: VecBatteryEnv, result: oracle.OracleResult, copies: int = 1) -> BatchPolicy:
    """The LP's plan replayed open-loop (as `oracle.replay`), for `run_traced`."""
    planned = np.repeat(np.stack([s.actions for s in result.schedules], axis=1), copies, axis=1)

    def policy(_: NDArray[np.floating]) -> FloatArray:
        row: FloatArray = planned[env.t + 1]
        return row

    return policy


def z_scores(bundle: Path) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """The bundle's observation z-score (``obs_mean``, ``obs_std``) and which inputs it reads.

    An input is read when some first-layer weight of it is non-zero (``layer0_W``, [F, N·H]).
    """
    graph = onnx.load(str(bundle / ENSEMBLE_FILE)).graph
    values = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    used = np.abs(values["layer0_W"]).sum(axis=1) > 0.0
    return values["obs_mean"].astype(np.float64), values["obs_std"].astype(np.float64), used


def ood_table(
    source: NDArray[np.float32],
    target: NDArray[np.float32],
    mean: FloatArray,
    std: FloatArray,
    used: NDArray[np.bool_],
) -> list[tuple[str, float, float, float, float, float]]:
    """Per input: source z range (0.5–99.5 %), target's z range, share of target hours outside.

    ``source`` and ``target`` are ``[rows, 28]`` raw observations.
    """
    zs, zt = (source - mean) / std, (target - mean) / std
    # Inputs whose first-layer weights are all zero (the config's ignored_observations) are skipped.
    lo, hi = np.percentile(zs, 0.5, axis=0), np.percentile(zs, 99.5, axis=0)
    outside = ((zt < zs.min(axis=0)) | (zt > zs.max(axis=0))).mean(axis=0)
    rows = [
        (
            name,
            float(lo[i]),
            float(hi[i]),
            float(np.percentile(zt[:, i], 0.5)),
            float(np.percentile(zt[:, i], 99.5)),
            float(outside[i]),
        )
        for i, name in enumerate(OBSERVATION_NAMES)
        if used[i]
    ]
    return sorted(rows, key=lambda r: -r[5])


def flows(trace: Trace, e: int) -> dict[str, float]:
    """Energy flows of environment ``e`` (kWh): what the battery did and when."""
    battery = trace.net_kwh[:, e] - trace.noop_net_kwh[:, e]  # + charging, − discharging
    net = trace.net_kwh[:, e]
    peak = trace.obs[:, e, PRICE] >= PEAK_PRICE_PER_KWH
    charging, importing = battery > 0, net > 1e-9
    return {
        "charged": float(battery[charging].sum()),
        "charged from grid": float(np.minimum(battery, np.maximum(net, 0.0))[charging].sum()),
        "discharged": float(-battery[~charging].sum()),
        "discharged at peak": float(-battery[~charging & peak].sum()),
        "discharge exported": float(np.minimum(-battery, -net)[(battery < 0) & ~importing].sum()),
        "peak import": float(np.maximum(net, 0.0)[peak].sum()),
        "mean SoC": float(trace.obs[:, e, SOC_INDEX].mean()),
    }


def by_group(values: FloatArray, keys: NDArray[np.floating], groups: Sequence[int]) -> FloatArray:
    """Sum of ``values`` over the rows of each key in ``groups``."""
    return np.array([values[np.rint(keys) == g].sum() for g in groups])


@dataclass(frozen=True)
class Run:
    """The three controllers on one set of buildings and one split."""

    buildings: tuple[int, ...]
    ensemble: Trace
    rule: Trace
    optimum: Trace
    bound: oracle.OracleResult
    action_std: FloatArray
    """``[T−1, E]`` D^a of the ensemble's own trajectory."""
    sigma: FloatArray


def run_all(bundle: Path, buildings: Sequence[int], split: str) -> Run:
    members = bundle_members_fn(bundle)
    policy = EnsemblePolicy(members)
    ensemble = run_traced(VecBatteryEnv(buildings, split), policy)
    rule = run_traced(VecBatteryEnv(buildings, split), POLICIES["rbc_chorus"])
    bound = oracle.set_schedules(buildings, split)
    env = VecBatteryEnv(buildings, split)
    optimum = run_traced(env, oracle_policy(env, bound))
    return Run(
        tuple(buildings),
        ensemble,
        rule,
        optimum,
        bound,
        np.stack(policy.action_std),
        np.stack(policy.sigma),
    )


def fallback_scores(
    bundle: Path,
    buildings: Sequence[int],
    split: str,
    thresholds: FloatArray,
    fallback: BatchPolicy,
) -> tuple[FloatArray, FloatArray]:
    """Ratio-of-sums score and fallback share per threshold (one run, a copy per threshold)."""
    k = len(thresholds)
    env = VecBatteryEnv(buildings, split, copies=k)
    policy = EnsemblePolicy(
        bundle_members_fn(bundle),
        max_action_std=np.tile(thresholds, len(buildings)),
        fallback=fallback,
    )
    costs = run_policy(env, policy)
    fell = np.stack(policy.fell_back)
    scores = np.array(
        [ratio_of_sums_score(costs.subset(np.arange(i, env.num_envs, k))) for i in range(k)]
    )
    shares = np.array([fell[:, i::k].mean() for i in range(k)])
    return scores, shares


def guarded_scores(
    bundle: Path,
    buildings: Sequence[int],
    split: str,
    shares: FloatArray,
    strategy: str = "sigma_weighted",
) -> tuple[FloatArray, FloatArray]:
    """Ratio-of-sums score ``[k]`` and per-building scores ``[k, B]`` per discharge guard."""
    k = len(shares)
    env = VecBatteryEnv(buildings, split, copies=k)
    guard = np.tile(shares, len(buildings))
    policy = EnsemblePolicy(bundle_members_fn(bundle), discharge_share=guard, strategy=strategy)
    costs = run_policy(env, policy)
    per_guard = [costs.subset(np.arange(i, env.num_envs, k)) for i in range(k)]
    return np.array([ratio_of_sums_score(c) for c in per_guard]), np.stack(
        [c.score for c in per_guard]
    )


def clipped_score(
    bundle: Path, buildings: Sequence[int], split: str, clip: tuple[FloatArray, FloatArray]
) -> tuple[float, FloatArray]:
    costs = run_policy(
        VecBatteryEnv(buildings, split), EnsemblePolicy(bundle_members_fn(bundle), clip=clip)
    )
    return ratio_of_sums_score(costs), costs.score


# --- the report -----------------------------------------------------------------------------------

POLICY_NAMES = ("ensemble", "rbc_chorus", "oracle (replayed)")
MONTHS = tuple(range(1, 8))
CLOCK_HOURS = tuple(range(1, 25))


def _traces(run: Run) -> tuple[Trace, Trace, Trace]:
    return run.ensemble, run.rule, run.optimum


def _pct(value: float) -> str:
    return f"{100.0 * value:.1f}"


def score_table(run: Run, own_bounds: FloatArray) -> list[str]:
    lines = [
        "| building | ensemble | rbc_chorus | oracle replayed | own bound | share: ensemble "
        "| share: rbc_chorus |",
        "|---|---|---|---|---|---|---|",
    ]
    for e, b in enumerate(run.buildings):
        scores = [t.costs.score[e] for t in _traces(run)]
        shares = [oracle.savings_share(float(s), float(own_bounds[e])) for s in scores[:2]]
        cells = " | ".join(_pct(s) for s in scores)
        lines.append(
            f"| {b} | {cells} | {_pct(own_bounds[e])} | {_pct(shares[0])} | {_pct(shares[1])} |"
        )
    totals = [ratio_of_sums_score(t.costs) for t in _traces(run)]
    set_shares = [oracle.savings_share(s, run.bound.score) for s in totals[:2]]
    cells = " | ".join(_pct(s) for s in totals)
    lines.append(
        f"| all (ratio of sums) | {cells} | {_pct(run.bound.score)} | {_pct(set_shares[0])} | "
        f"{_pct(set_shares[1])} |"
    )
    return lines


def _groups(run: Run, focus: Sequence[int]) -> list[tuple[str, list[int]]]:
    others = [e for e, b in enumerate(run.buildings) if b not in focus]
    chosen = [(f"building {b}", [run.buildings.index(b)]) for b in focus]
    return [*chosen, (f"other {len(others)} targets (mean)", others)]


def _grouped_savings(trace: Trace, envs: list[int], key: int, groups: Sequence[int]) -> FloatArray:
    """Mean over ``envs`` of each group's savings (percentage points of the building's score)."""
    savings = trace.savings()
    per_env = [by_group(savings[:, e], trace.obs[:, e, key], groups) for e in envs]
    return 100.0 * np.mean(per_env, axis=0)


def savings_table(run: Run, focus: Sequence[int]) -> list[str]:
    header = "| group | policy | " + " | ".join(f"m{m}" for m in MONTHS) + " | total |"
    lines = [header, "|" + "---|" * (len(MONTHS) + 3)]
    for label, envs in _groups(run, focus):
        for name, trace in zip(POLICY_NAMES, _traces(run), strict=True):
            values = _grouped_savings(trace, envs, MONTH, MONTHS)
            cells = " | ".join(f"{v:.1f}" for v in values)
            lines.append(f"| {label} | {name} | {cells} | {values.sum():.1f} |")
    return lines


def flows_table(run: Run, focus: Sequence[int]) -> list[str]:
    keys = list(flows(run.ensemble, 0))
    lines = ["| group | policy | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 2)]
    for label, envs in _groups(run, focus):
        for name, trace in zip(POLICY_NAMES, _traces(run), strict=True):
            values = [np.mean([flows(trace, e)[k] for e in envs]) for k in keys]
            lines.append(f"| {label} | {name} | " + " | ".join(f"{v:.2f}" for v in values) + " |")
    return lines


HOUR_BLOCKS = ((1, 6), (7, 9), (10, 15), (16, 20), (21, 24))
"""Observed-hour blocks: night, morning, midday (PV), evening peak (16–20), late evening."""


def timing_table(run: Run, focus: Sequence[int]) -> list[str]:
    """Where grid charging and exported discharge happen, by observed-hour block (kWh)."""
    blocks = [f"h{a}–{b}" for a, b in HOUR_BLOCKS]
    lines = [
        "| group | policy | flow | " + " | ".join(blocks) + " |",
        "|" + "---|" * (len(blocks) + 3),
    ]
    for label, envs in _groups(run, focus):
        for name, trace in zip(POLICY_NAMES, _traces(run), strict=True):
            battery = trace.net_kwh - trace.noop_net_kwh
            net = trace.net_kwh
            grid = np.where(battery > 0, np.minimum(battery, np.maximum(net, 0.0)), 0.0)
            exported = np.where((battery < 0) & (net <= 1e-9), np.minimum(-battery, -net), 0.0)
            hour = np.rint(trace.obs[:, :, HOUR])
            for flow, values in (("charged from grid", grid), ("discharge exported", exported)):
                cells = [
                    values[:, envs][(hour[:, envs] >= a) & (hour[:, envs] <= b)].sum() / len(envs)
                    for a, b in HOUR_BLOCKS
                ]
                lines.append(
                    f"| {label} | {name} | {flow} | " + " | ".join(f"{c:.0f}" for c in cells) + " |"
                )
    return lines


def ood_lines(train: Run, test: Run, focus: Sequence[int], bundle: Path, top: int) -> list[str]:
    mean, std, used = z_scores(bundle)
    source = train.ensemble.obs.reshape(-1, len(OBSERVATION_NAMES))
    lines = []
    for label, envs in _groups(test, focus):
        target = test.ensemble.obs[:, envs].reshape(-1, len(OBSERVATION_NAMES))
        lines += [
            f"**{label}** (test) against sources {', '.join(map(str, train.buildings))} (train):",
            "",
            "| input | source z 0.5 % | source z 99.5 % | target z 0.5 % | target z 99.5 % "
            "| target hours outside source range |",
            "|---|---|---|---|---|---|",
        ]
        for name, *values, outside in ood_table(source, target, mean, std, used)[:top]:
            cells = " | ".join(f"{v:.2f}" for v in values)
            lines.append(f"| {name} | {cells} | {100.0 * outside:.1f} % |")
        lines.append("")
    return lines


def members_table(train: Run, test: Run, focus: Sequence[int]) -> list[str]:
    lines = [
        "| data | D^a mean | D^a 90 % | D^a 99 % | mean member σ |",
        "|---|---|---|---|---|",
    ]
    rows = [(f"sources {train.buildings} train", train, list(range(len(train.buildings))))]
    rows += [(f"{label} test", test, envs) for label, envs in _groups(test, focus)]
    for label, run, envs in rows:
        a, s = run.action_std[:, envs], run.sigma[:, envs]
        lines.append(
            f"| {label} | {a.mean():.3f} | {np.quantile(a, 0.9):.3f} | {np.quantile(a, 0.99):.3f} "
            f"| {s.mean():.3f} |"
        )
    return lines


def _figure(out: Path, name: str, panels: int) -> tuple[object, NDArray[np.object_]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, panels, figsize=(3.6 * panels, 2.8), squeeze=False)
    return fig, axes[0]


def _save(fig: object, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()  # type: ignore[attr-defined]
    fig.savefig(path, dpi=72)  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]
    return path


def savings_figure(
    run: Run, focus: Sequence[int], key: int, groups: Sequence[int], path: Path
) -> Path:
    panels = _groups(run, focus)
    fig, axes = _figure(path.parent, path.name, len(panels))
    for ax, (label, envs) in zip(axes, panels, strict=True):
        for name, trace in zip(POLICY_NAMES, _traces(run), strict=True):
            ax.plot(groups, _grouped_savings(trace, envs, key, groups), marker=".", label=name)
        ax.axhline(0.0, color="grey", lw=0.5)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("clock hour (observed)" if key == HOUR else "month")
    axes[0].set_ylabel("score saved (pp)")
    axes[0].legend(fontsize=7)
    return _save(fig, path)


def week_figure(run: Run, building: int, path: Path) -> Path:
    """The week of ``building`` where the ensemble loses most against rbc_chorus."""
    e = run.buildings.index(building)
    loss = run.ensemble.hourly_score()[:, e] - run.rule.hourly_score()[:, e]
    week = int(np.argmax(np.add.reduceat(loss, np.arange(0, len(loss), 168))))
    rows = slice(168 * week, 168 * (week + 1))
    fig, axes = _figure(path.parent, path.name, 2)
    hours = np.arange(rows.stop - rows.start)
    for name, trace in zip(POLICY_NAMES, _traces(run), strict=True):
        axes[0].plot(hours, trace.obs[rows, e, SOC_INDEX], label=name, lw=1)
    axes[0].set_title(f"building {building}, week {week}: SoC", fontsize=9)
    axes[0].legend(fontsize=7)
    obs = run.ensemble.obs[rows, e]
    axes[1].plot(hours, obs[:, LOAD], label="load kWh", lw=1)
    axes[1].plot(hours, obs[:, SOLAR], label="PV kWh", lw=1)
    axes[1].plot(hours, 10 * obs[:, PRICE], label="price ×10 $/kWh", lw=1)
    axes[1].set_title("load, PV, price", fontsize=9)
    axes[1].legend(fontsize=7)
    return _save(fig, path)


def ood_figure(train: Run, test: Run, focus: Sequence[int], bundle: Path, path: Path) -> Path:
    mean, std, _ = z_scores(bundle)
    inputs = (LOAD, SOLAR, NET_INDEX)
    fig, axes = _figure(path.parent, path.name, len(inputs))
    for ax, i in zip(axes, inputs, strict=True):
        source = (train.ensemble.obs[:, :, i].ravel() - mean[i]) / std[i]
        ax.hist(source, bins=60, density=True, histtype="step", label="sources (train)")
        for b in focus:
            e = test.buildings.index(b)
            ax.hist(
                (test.ensemble.obs[:, e, i] - mean[i]) / std[i],
                bins=60,
                density=True,
                histtype="step",
                label=f"building {b} (test)",
            )
        ax.set_yscale("log")
        ax.set_title(f"z-scored {OBSERVATION_NAMES[i]}", fontsize=9)
    axes[0].legend(fontsize=7)
    return _save(fig, path)


def fixes(bundle: Path, train: Run, test: Run) -> list[str]:
    """Each fix's parameter chosen on the sources' train split, then one score on the targets."""
    quantiles = np.quantile(train.action_std, FALLBACK_QUANTILES)
    thresholds = np.append(quantiles, np.inf)
    lines = [
        "| fix | chosen on sources' train split | sources train score | targets test score "
        "| hours fallen back (targets) |",
        "|---|---|---|---|---|",
        f"| none (the default ensemble) | – | {_pct(ratio_of_sums_score(train.ensemble.costs))} | "
        f"{_pct(ratio_of_sums_score(test.ensemble.costs))} | 0 |",
    ]
    for name in ("rbc_chorus", "rbc_tou"):
        scores, _ = fallback_scores(bundle, train.buildings, "train", thresholds, POLICIES[name])
        best = int(np.argmin(scores))
        chosen = thresholds[best : best + 1]
        target, share = fallback_scores(bundle, test.buildings, "test", chosen, POLICIES[name])
        label = (
            "no fallback"
            if np.isinf(chosen[0])
            else (f"D^a > {chosen[0]:.3f} (train q{FALLBACK_QUANTILES[best]:g})")
        )
        tried = ", ".join(f"{t:.3f}→{_pct(s)}" for t, s in zip(thresholds, scores, strict=True))
        lines.append(
            f"| fallback to {name} | {label}; tried {tried} | {_pct(scores[best])} | "
            f"{_pct(target[0])} | {100.0 * share[0]:.1f} % |"
        )
    shares = np.array(DISCHARGE_SHARES)
    scores, _ = guarded_scores(bundle, train.buildings, "train", shares)
    best = int(np.argmin(scores))
    target, per_building = guarded_scores(bundle, test.buildings, "test", shares[best : best + 1])
    tried = ", ".join(f"{g:g}→{_pct(v)}" for g, v in zip(shares, scores, strict=True))
    buildings = ", ".join(
        f"b{b} {_pct(test.ensemble.costs.score[e])}→{_pct(per_building[0, e])}"
        for e, b in enumerate(test.buildings)
    )
    lines.append(
        f"| discharge ≤ share × observed deficit max(d − g, 0) | share {shares[best]:g}; tried "
        f"{tried} | {_pct(scores[best])} | {_pct(target[0])} ({buildings}) | – |"
    )
    source_obs = train.ensemble.obs.reshape(-1, len(OBSERVATION_NAMES)).astype(np.float64)
    clip = (source_obs.min(axis=0), source_obs.max(axis=0))
    train_clipped, _ = clipped_score(bundle, train.buildings, "train", clip)
    test_clipped, _ = clipped_score(bundle, test.buildings, "test", clip)
    lines.append(
        f"| inputs clipped to the sources' train range | min/max of every input | "
        f"{_pct(train_clipped)} | {_pct(test_clipped)} | – |"
    )
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE)
    parser.add_argument("--fold", type=int, default=1, help="the bundle's training fold")
    parser.add_argument("--focus", default="7,14", help="target buildings to look at closely")
    parser.add_argument("--out", type=Path, default=Path("research/diagnosis"))
    parser.add_argument("--top", type=int, default=8, help="inputs listed per OOD table")
    args = parser.parse_args(argv)
    focus = [int(b) for b in args.focus.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    test = run_all(args.bundle, targets(args.fold), "test")
    train = run_all(args.bundle, FOLDS[args.fold - 1], "train")
    own = oracle.building_bounds(test.buildings, "test")
    sections: list[tuple[str, Callable[[], list[str]]]] = [
        (
            "Scores and shares of the achievable savings (targets, test)",
            lambda: score_table(test, own),
        ),
        (
            "Score saved against no battery, by month (percentage points)",
            lambda: savings_table(test, focus),
        ),
        ("Energy flows (kWh over the split, per building)", lambda: flows_table(test, focus)),
        (
            "Grid charging and exported discharge by observed hour of the row (kWh, per building)",
            lambda: timing_table(test, focus),
        ),
        (
            "Inputs outside the sources' train range (z-scored by the bundle)",
            lambda: ood_lines(train, test, focus, args.bundle, args.top),
        ),
        ("Members' disagreement D^a and σ", lambda: members_table(train, test, focus)),
        (
            "Fixes: parameter chosen on the sources' train split, scored once on the targets",
            lambda: fixes(args.bundle, train, test),
        ),
    ]
    for title, make in sections:
        print(f"### {title}\n")
        print("\n".join(make()) + "\n", flush=True)
    figures = [
        savings_figure(test, focus, HOUR, CLOCK_HOURS, args.out / "savings_by_hour.png"),
        savings_figure(test, focus, MONTH, MONTHS, args.out / "savings_by_month.png"),
        *(week_figure(test, b, args.out / f"worst_week_building{b}.png") for b in focus),
        ood_figure(train, test, focus, args.bundle, args.out / "ood_inputs.png"),
    ]
    print("\n".join(f"figure: {p}" for p in figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
