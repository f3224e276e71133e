"""Can the next hour's load be forecast from the house's own history? (issue #14.3)

    PYTHONPATH=. .venv/bin/python research/diagnosis/next_hour_load.py > next_hour_load.md

``forecast_gap.py`` found that knowing the next hour's load is worth 5–7 points to the rule. This
measures how much of that causal forecasts recover. Three forecasts of the load d of row t + 1,
each from rows ≤ t only (what a controller that keeps the house's history knows):

* **persistence**: d_t, what the rule and the ensembles' observation use;
* **profile**: ½·d_t + ½·(mean of d at the same hour over the last 7 days);
* **ridge**: a ridge regression (λ = 1) on d_t, d_{t−1}, d_{t−2}, the same hour 1 and 2 days
  ago, the 7-day same-hour mean (all divided by the house's mean load over the last week, so
  one model fits houses of any size), one-hot hour of row t + 1 and a weekend flag, fitted on
  the fold's **sources' train split** (5 buildings, Aug–Dec) and applied to the targets.

Per fold: mean absolute error (kWh) on the targets' test split, and the test cost of the rule
(``rbc_chorus``, constants unchanged) reading each forecast in place of the observed load.
"""

from __future__ import annotations

import numpy as np

from clients.guard import LOAD_NAME
from clients.sim.baselines import rbc_chorus
from clients.sim.citylearn_data import OBSERVATION_NAMES, load_building
from clients.sim.costs import ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import sources, split_rows, targets
from clients.sim.vec_env import VecBatteryEnv

LOAD = OBSERVATION_NAMES.index(LOAD_NAME)
DAYS = 7
RIDGE = 1.0


def _lag(x: np.ndarray, k: int) -> np.ndarray:
    """x[t − k] (the first row repeated before the start)."""
    return np.concatenate([np.full(k, x[0]), x[: len(x) - k]]) if k else x


def _same_hour_mean(load: np.ndarray) -> np.ndarray:
    """Row t: the mean of d at row t + 1's hour over the last ``DAYS`` days (rows t + 1 − 24k)."""
    return np.mean([_lag(load, 24 * k - 1) for k in range(1, DAYS + 1)], axis=0)


def features(load: np.ndarray, hour: np.ndarray, day_type: np.ndarray) -> np.ndarray:
    """Row t's ridge features for d_{t+1} / scale_t, and scale_t last (see the module doc)."""
    scale = np.array([load[max(0, t - 24 * DAYS + 1) : t + 1].mean() for t in range(len(load))])
    scale = scale + 1e-3  # an all-zero week
    lags = [_lag(load, 0), _lag(load, 1), _lag(load, 2), _lag(load, 23), _lag(load, 47)]
    columns = [c / scale for c in [*lags, _same_hour_mean(load)]]
    next_hour = (hour + 1) % 24
    columns += [(next_hour == h).astype(float) for h in range(24)]
    columns += [(day_type >= 6).astype(float), scale]
    return np.stack(columns, axis=1)


def building(b: int, split: str) -> tuple[np.ndarray, np.ndarray]:
    """(load kWh, features) of building ``b`` over ``split``."""
    data = load_building(b)
    rows = split_rows(split)
    load = data.non_shiftable_load_kwh[rows].astype(np.float64)
    hour = data.series["hour"][rows].astype(int) % 24
    return load, features(load, hour, data.series["day_type"][rows].astype(int))


def fit(fold: int) -> np.ndarray:
    """Ridge weights on the fold's sources' train split."""
    xs, ys = [], []
    for b in sources(fold):
        load, f = building(b, "train")
        xs.append(f[:-1, :-1])
        ys.append(load[1:] / f[:-1, -1])
    x, y = np.concatenate(xs), np.concatenate(ys)
    weights: np.ndarray = np.linalg.solve(x.T @ x + RIDGE * np.eye(x.shape[1]), x.T @ y)
    return weights


def forecasts(weights: np.ndarray, b: int) -> dict[str, np.ndarray]:
    """Row t → the forecast of d_{t+1}, by name, for target ``b`` over the test split."""
    load, f = building(b, "test")
    return {
        "persistence": load,
        "profile": 0.5 * load + 0.5 * _same_hour_mean(load),
        "ridge": np.maximum(f[:, :-1] @ weights * f[:, -1], 0.0),
    }


def rule_cost(fold: int, forecast: np.ndarray) -> float:
    """The rule's test cost on the fold's targets reading ``forecast [T, E]`` as the load."""
    env = VecBatteryEnv(list(targets(fold)), "test")

    def policy(obs: np.ndarray) -> np.ndarray:
        seen = np.array(obs, copy=True)
        seen[:, LOAD] = forecast[env.t]
        return rbc_chorus(seen)

    return ratio_of_sums_score(run_policy(env, policy))


def main() -> None:
    names = ("persistence", "profile", "ridge")
    print("# Next-hour load forecasts (`next_hour_load.py`)\n")
    print("Targets' test split (Jan–Jul); MAE in kWh per building-hour; rule cost in %.\n")
    header = [f"MAE {n}" for n in names] + [f"rule with {n}" for n in names]
    print("| fold | " + " | ".join(header) + " |")
    print("|---" * (1 + 2 * len(names)) + "|")
    for fold in (1, 2, 3):
        truth = np.stack(
            [load_building(b).non_shiftable_load_kwh[split_rows("test")] for b in targets(fold)],
            axis=1,
        ).astype(np.float64)
        weights = fit(fold)
        by_name = [forecasts(weights, b) for b in targets(fold)]
        stacked = {n: np.stack([f[n] for f in by_name], axis=1) for n in names}
        mae = [np.abs(stacked[n][:-1] - truth[1:]).mean() for n in names]
        cost = [100 * rule_cost(fold, stacked[n]) for n in names]
        cells = [f"{m:.3f}" for m in mae] + [f"{c:.2f}" for c in cost]
        print(f"| {fold} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
