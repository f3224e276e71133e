"""Does any drift signal rank held-out homes and days by the controller's shortfall? (issue #30.2)

    PYTHONPATH=. .venv/bin/python research/drift/drift.py > research/drift/drift.md
    (≈ 3 min with OMP_NUM_THREADS=1 on one core)

**The controller**: per fold, the served default's configuration: that fold's pooled
``randomised`` members (``../training/pooled``) under min-σ, blended with the stochastic DP fitted
on the fold's 5 sources over the train split, ``a = (1 − β)·members + β·sdp`` with β = 0.9, the
default bundle's blend (fixed before this study; on folds 2 and 3 the sources chose β = 1, where
every served spread is 0 and ranks nothing). It acts on the fold's 10 targets over the test split
(Jan–Jul), which neither the members, the DP nor any signal below was fitted on.

**The shortfall**: per home, its test score minus its own hindsight bound
(``clients.sim.oracle.building_bounds``), in points. Per day, the same difference split by day:
½·Σ_day [(P_ctrl − P_opt)/P_noop + (E_ctrl − E_opt)/E_noop] with the oracle schedule's relaxed
hourly costs and the split's no-battery totals, so a home's days sum to its shortfall.

**The signals** (means over the home's, or the day's, hours), all computable while serving:

- ``served D^a``, ``served D^σ``: the served action's figures (``bundles.aggregation.
  served_diversity``, (1 − β) times the members'); ``member D^a``, ``member D^σ``.
- ``member pull``: |a_served − p| = (1 − β)·|ā_min-σ − p|, how far the members move the planner's
  action (a spread between the two components, which D^a of either alone does not see).
- ``Mahalanobis``: the squared Mahalanobis distance of the hour's (load, PV) in kWh from the
  sources' train-split hours of the same hour of day (mean and covariance per hour of day over the
  5 sources, ridge 1e-3·trace), a per-observation out-of-distribution score of the home's own
  inputs; ``mean load`` (kWh) beside it, a home's size, which is no drift signal but says what a
  trivial covariate would give.

**The test**: Spearman's ρ of each signal with the shortfall over the 10 targets of each fold
(homes), and with the share of the achievable savings missed, 1 − (1 − score)/(1 − bound)
(``clients.sim.oracle.savings_share``; a shortfall in points is larger where more can be saved),
the partial ρ with the shortfall given the home's mean load (Spearman on the ranks' residuals
after a least-squares fit on the load's ranks: does the signal rank homes beyond their size?),
and per fold the median over the 10 targets of ρ over their ~212 days (days). Nothing is
chosen: every signal tried is printed. n = 10 gives |ρ| ≥ 0.648 for a two-sided p < 0.05.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.stats import rankdata, spearmanr

from bundles.aggregation import aggregate, diversity, served_diversity
from clients.sim.citylearn_data import OBSERVATION_NAMES, load_building
from clients.sim.costs import hourly_costs
from clients.sim.oracle import HourlyData, savings_share, set_schedules
from clients.sim.rollout import run_policy
from clients.sim.sdp import fit_on
from clients.sim.splits import sources, split_rows, targets
from clients.sim.vec_env import VecBatteryEnv

sys.path.insert(0, str(Path(__file__).parents[1] / "training" / "protocol_3folds"))
sys.path.insert(0, str(Path(__file__).parents[1] / "training" / "pooled"))
from guard import bundles  # a sibling results script: the same bundle list
from pooled import pooled_members  # a sibling results script: the same pool

BLEND = 0.9
"""The planner's share in the default bundle (``../training/sdp/default_bundle.json``)."""
HOURS_PER_DAY = 24
RIDGE = 1e-3
"""Covariance ridge, as a share of its trace (PV is 0 at night: a singular covariance)."""
LOAD, SOLAR, HOUR = (
    OBSERVATION_NAMES.index(n) for n in ("non_shiftable_load", "solar_generation", "hour")
)
SIGNALS = (
    "served D^a",
    "served D^σ",
    "member D^a",
    "member D^σ",
    "member pull",
    "Mahalanobis",
    "mean load",
)


def inputs_by_hour(buildings: tuple[int, ...], split: str) -> tuple[np.ndarray, np.ndarray]:
    """[T·B, 2] (load, PV) kWh and [T·B] hour of day (0–23) of ``buildings`` over ``split``."""
    rows = split_rows(split)
    features, hours = [], []
    for building in buildings:
        data = load_building(building)
        load = data.non_shiftable_load_kwh[rows].astype(np.float64)
        solar = data.solar_generation_kwh[rows].astype(np.float64)
        features.append(np.stack([load, solar], axis=1))
        hours.append(np.arange(rows.start, rows.stop) % HOURS_PER_DAY)
    return np.concatenate(features), np.concatenate(hours)


class Mahalanobis:
    """Squared Mahalanobis distance of (load, PV) from the sources' hours of that hour of day."""

    def __init__(self, features: np.ndarray, hours: np.ndarray) -> None:
        self.mean = np.zeros((HOURS_PER_DAY, 2))
        self.precision = np.zeros((HOURS_PER_DAY, 2, 2))
        for h in range(HOURS_PER_DAY):
            x = features[hours == h]
            cov = np.cov(x, rowvar=False)
            cov += RIDGE * max(float(np.trace(cov)), 1e-12) * np.eye(2)
            self.mean[h], self.precision[h] = x.mean(axis=0), np.linalg.inv(cov)

    def __call__(self, features: np.ndarray, hours: np.ndarray) -> np.ndarray:
        gap = features - self.mean[hours]
        return np.einsum("ti,tij,tj->t", gap, self.precision[hours], gap)


def rollout(fold: int) -> dict[str, np.ndarray]:
    """Per-hour signals [T+1, 10] and the controller's net kWh of the fold's targets (test)."""
    paths = [path for name, f, _, path in bundles() if name == "randomised" and f == fold]
    members = pooled_members(paths)
    sdp = fit_on(sources(fold), "train")
    homes = targets(fold)
    env = VecBatteryEnv(list(homes), "test")
    log: dict[str, list[np.ndarray]] = {k: [] for k in SIGNALS[:5]}
    log["net_kwh"] = []

    def policy(obs: np.ndarray) -> np.ndarray:
        actions, sigma = members(obs)
        combined = aggregate("min_sigma", actions, sigma).action[:, 0]
        planned = np.asarray(sdp(obs), dtype=np.float64)
        spread = diversity(actions, sigma)
        served = served_diversity(spread, BLEND)
        assert spread.sigma_cv is not None and served.sigma_cv is not None
        log["served D^a"].append(served.action_std[:, 0])
        log["served D^σ"].append(served.sigma_cv[:, 0])
        log["member D^a"].append(spread.action_std[:, 0])
        log["member D^σ"].append(spread.sigma_cv[:, 0])
        log["member pull"].append((1 - BLEND) * np.abs(combined - planned))
        return np.clip((1 - BLEND) * combined + BLEND * planned, -1.0, 1.0)

    def observe(env: VecBatteryEnv, obs: np.ndarray, action: np.ndarray) -> None:
        log["net_kwh"].append(env.net_kwh)

    costs = run_policy(env, policy, observe=observe)
    result = {k: np.stack(v) for k, v in log.items()}
    # The policy answers rows 0 … T−1 (row T's observation is never answered): repeat the last
    # row's signals so that every row of the split has one, as its costs do.
    for k in SIGNALS[:5]:
        result[k] = np.concatenate([result[k], result[k][-1:]])
    result["score"] = costs.score
    return result


def day_shortfall(homes: tuple[int, ...], net_kwh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[days, 10] per-day shortfalls (points) and [10] their sums, against each home's optimum."""
    rows = split_rows("test")
    day = (np.arange(rows.start, rows.stop) // HOURS_PER_DAY) - rows.start // HOURS_PER_DAY
    columns, bounds = [], []
    for i, home in enumerate(homes):
        hours = HourlyData.load(home, "test")
        optimum = set_schedules([home], "test")
        bounds.append(optimum.score)
        noop_price, noop_emission = hours.noop_costs()
        mine = hourly_costs(net_kwh[:, i], hours.price_per_kwh, hours.carbon_kg_per_kwh)
        best = hourly_costs(
            optimum.schedules[0].net_kwh, hours.price_per_kwh, hours.carbon_kg_per_kwh
        )
        hourly = 0.5 * ((mine[0] - best[0]) / noop_price + (mine[1] - best[1]) / noop_emission)
        columns.append(np.bincount(day, weights=100 * hourly))
    return np.stack(columns, axis=1), np.array(bounds)


def by_day(values: np.ndarray) -> np.ndarray:
    """[T+1, 10] hourly values → [days, 10] daily means."""
    rows = split_rows("test")
    day = (np.arange(rows.start, rows.stop) // HOURS_PER_DAY) - rows.start // HOURS_PER_DAY
    counts = np.bincount(day)
    return np.stack(
        [np.bincount(day, weights=values[:, i]) / counts for i in range(values.shape[1])], axis=1
    )


def partial_rho(signal: np.ndarray, shortfall: np.ndarray, control: np.ndarray) -> float:
    """Spearman's ρ of signal and shortfall with the control's ranks regressed out of both."""
    if np.ptp(signal) == 0:
        return float("nan")
    ranks = [rankdata(v) for v in (signal, shortfall, control)]
    design = np.stack([np.ones_like(ranks[2]), ranks[2]], axis=1)
    residuals = [r - design @ np.linalg.lstsq(design, r, rcond=None)[0] for r in ranks[:2]]
    if np.allclose(residuals[0], 0.0):  # the signal ranks as the control does: nothing is left
        return float("nan")
    return float(np.corrcoef(*residuals)[0, 1])


def rho(signal: np.ndarray, shortfall: np.ndarray) -> float:
    """Spearman's ρ, NaN for a constant signal (it ranks nothing)."""
    if np.ptp(signal) == 0:
        return float("nan")
    return float(spearmanr(signal, shortfall).statistic)


def main() -> None:
    print("# Drift signals against the shortfall to the hindsight bound (`drift.py`)")
    print(f"\nServed: 0.1 · pooled min-σ + {BLEND} · sdp; targets, test split (Jan–Jul).")
    rows = split_rows("test")
    homes_rho: dict[str, list[float]] = {s: [] for s in SIGNALS}
    days_rho: dict[str, list[float]] = {s: [] for s in SIGNALS}
    missed_rho: dict[str, list[float]] = {s: [] for s in SIGNALS}
    partial: dict[str, list[float]] = {s: [] for s in SIGNALS}
    for fold in (1, 2, 3):
        homes = targets(fold)
        log = rollout(fold)
        daily_short, bounds = day_shortfall(homes, log["net_kwh"])
        shortfall = 100 * (log["score"] - bounds)
        # The days add up to the home's shortfall up to the relaxed model's physics: printed.
        gap = np.abs(daily_short.sum(axis=0) - shortfall).max()
        distance = Mahalanobis(*inputs_by_hour(sources(fold), "train"))
        hourly = {k: log[k] for k in SIGNALS[:5]}
        features, hours = inputs_by_hour(homes, "test")
        length = rows.stop - rows.start
        hourly["Mahalanobis"] = distance(features, hours).reshape(len(homes), length).T
        hourly["mean load"] = features[:, 0].reshape(len(homes), length).T
        print(f"\n## fold {fold}: targets {homes}, sources {sources(fold)}")
        print(
            f"\nMean of the homes' scores {100 * log['score'].mean():.2f} %; days sum to the "
            f"homes' shortfalls within {gap:.3f} points."
        )
        header = " | ".join(f"{s}" for s in SIGNALS)
        print(f"\n| home | score | bound | shortfall (points) | {header} |")
        print("|---|---|---|---|" + "---|" * len(SIGNALS))
        per_home = {s: hourly[s].mean(axis=0) for s in SIGNALS}
        for i, home in enumerate(homes):
            cells = " | ".join(f"{per_home[s][i]:.4g}" for s in SIGNALS)
            print(
                f"| {home} | {100 * log['score'][i]:.2f} | {100 * bounds[i]:.2f} | "
                f"{shortfall[i]:.2f} | {cells} |"
            )
        missed = 1 - savings_share(log["score"], bounds)
        print(
            "\n| signal | ρ over the 10 homes | ρ with the missed share | partial ρ given load | "
            "median over homes of ρ over days |"
        )
        print("|---|---|---|---|---|")
        for s in SIGNALS:
            homes_rho[s].append(rho(per_home[s], shortfall))
            missed_rho[s].append(rho(per_home[s], missed))
            partial[s].append(partial_rho(per_home[s], shortfall, per_home["mean load"]))
            daily = by_day(hourly[s])
            days_rho[s].append(
                float(
                    np.nanmedian([rho(daily[:, i], daily_short[:, i]) for i in range(len(homes))])
                )
            )
            print(
                f"| {s} | {homes_rho[s][-1]:+.3f} | {missed_rho[s][-1]:+.3f} | "
                f"{partial[s][-1]:+.3f} | {days_rho[s][-1]:+.3f} |",
                flush=True,
            )
    print("\n## Over the folds")
    print(
        "\n| signal | ρ homes, fold 1 / 2 / 3 | mean | ρ missed share, fold 1 / 2 / 3 | "
        "partial ρ given load, fold 1 / 2 / 3 | ρ days (median), fold 1 / 2 / 3 |"
    )
    print("|---|---|---|---|---|---|")
    for s in SIGNALS:
        h = " / ".join(f"{v:+.3f}" for v in homes_rho[s])
        m = " / ".join(f"{v:+.3f}" for v in missed_rho[s])
        d = " / ".join(f"{v:+.3f}" for v in days_rho[s])
        q = " / ".join(f"{v:+.3f}" for v in partial[s])
        print(f"| {s} | {h} | {np.mean(homes_rho[s]):+.3f} | {m} | {q} | {d} |")


if __name__ == "__main__":
    main()
