r"""Costs, the normalised score and the reward of the paper (docs/design.md §4, paper §2.2, §4.2).

Per hour t, with net electricity consumption netₜ = dₜ − gₜ + bₜ, price pₜ and carbon intensity cₜ:

    C_price(t)    = pₜ·max(netₜ, 0)             C_emission(t) = cₜ·max(netₜ, 0)

and C^noop_x(t) the same with bₜ = 0. Over an episode C_x = Σₜ C_x(t) (every row of the split,
the uncontrolled first one included — it is the same with and without the battery). The score of
one building is ½(C_price / C^noop_price + C_emission / C^noop_emission) (paper eq. 1); over a set
of buildings it is the ratio of sums
½(Σ_b C_price,b / Σ_b C^noop_price,b + Σ_b C_em,b / Σ_b C^noop_em,b).

**Worlds with an export credit** (`clients.sim.worlds`): the bill of an hour is
pₜ·max(netₜ, 0) − rₜ·max(−netₜ, 0), rₜ the feed-in rate (`hourly_bill`); with rₜ = 0 it is the
price cost above. A world that does not count emissions scores the bill alone, Σ bill / Σ bill^noop
(`world_score`, `world_scores`).

Reward components are rₜ^x = C^noop_x(t) − C_x(t); `RewardNormalizer` turns them into the paper's
training reward rₜ = ½(r̂ₜ^price + r̂ₜ^emission), each component z-scored with statistics gathered
in the random-exploration episodes and scaled by c_r.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def hourly_costs(
    net_kwh: FloatArray, price_per_kwh: FloatArray, carbon_kg_per_kwh: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Return (price cost [$], emission cost [kg_CO2]) of one hour; only imports are charged."""
    imported_kwh = np.maximum(net_kwh, 0.0)
    return price_per_kwh * imported_kwh, carbon_kg_per_kwh * imported_kwh


def export_credit(net_kwh: FloatArray, export_per_kwh: FloatArray) -> FloatArray:
    """What exports earn in an hour [$]: rₜ·max(−netₜ, 0) (negative when rₜ < 0)."""
    result: FloatArray = export_per_kwh * np.maximum(-net_kwh, 0.0)
    return result


def hourly_bill(
    net_kwh: FloatArray, import_per_kwh: FloatArray, export_per_kwh: FloatArray
) -> FloatArray:
    """The bill of an hour [$]: pₜ·max(netₜ, 0) − rₜ·max(−netₜ, 0)."""
    result: FloatArray = import_per_kwh * np.maximum(net_kwh, 0.0) - export_credit(
        net_kwh, export_per_kwh
    )
    return result


@dataclass(frozen=True)
class Costs:
    """Episode costs per environment (or per building), with their no-battery counterparts."""

    price_cost: FloatArray
    emission_cost: FloatArray
    noop_price_cost: FloatArray
    noop_emission_cost: FloatArray

    @property
    def score(self) -> FloatArray:
        """Per-entry score ½(Ĉ_price + Ĉ_emission); 1.0 means no better than no battery."""
        result: FloatArray = 0.5 * (
            self.price_cost / self.noop_price_cost + self.emission_cost / self.noop_emission_cost
        )
        return result

    def subset(self, index: ArrayLike) -> Costs:
        """The entries at `index` (e.g. the environments of a fold's target buildings)."""
        chosen = np.asarray(index)
        return Costs(*(getattr(self, name)[chosen] for name in _FIELDS))

    @classmethod
    def concatenate(cls, parts: Iterable[Costs]) -> Costs:
        """Join the entries of several `Costs` (e.g. one per building) into one."""
        items = list(parts)
        return cls(
            *(np.concatenate([np.atleast_1d(getattr(c, name)) for c in items]) for name in _FIELDS)
        )


_FIELDS = ("price_cost", "emission_cost", "noop_price_cost", "noop_emission_cost")


def ratio_of_sums_score(costs: Costs) -> float:
    """Score of a set of buildings: ½(ΣC_price / ΣC^noop_price + ΣC_emission / ΣC^noop_emission)."""
    price = float(np.sum(costs.price_cost)) / float(np.sum(costs.noop_price_cost))
    emission = float(np.sum(costs.emission_cost)) / float(np.sum(costs.noop_emission_cost))
    return 0.5 * (price + emission)


def world_scores(costs: Costs, emissions: bool) -> FloatArray:
    """Per-entry score of a world: `Costs.score` if emissions count, else the bill ratio
    C_price / C^noop_price (``price_cost`` holding the bill, export credit included)."""
    if emissions:
        return costs.score
    result: FloatArray = costs.price_cost / costs.noop_price_cost
    return result


def world_score(costs: Costs, emissions: bool) -> float:
    """A set's score in a world: `ratio_of_sums_score` if emissions count, else
    ΣC_price / ΣC^noop_price (the bill with its export credit, over the homes).

    Raises:
        ValueError: if the homes' bill without a battery is not positive (the ratio means
            nothing when exports pay for all the imports).
    """
    if emissions:
        return ratio_of_sums_score(costs)
    noop = float(np.sum(costs.noop_price_cost))
    if not noop > 0.0:
        raise ValueError(f"the homes' bill without a battery is {noop:.4g}, not positive")
    return float(np.sum(costs.price_cost)) / noop


@dataclass(frozen=True)
class RewardNormalizer:
    """The paper's reward: ½(r̂^price + r̂^emission) with r̂^x = c_r·(r^x − mean_x) / std_x."""

    price_mean: float
    price_std: float
    emission_mean: float
    emission_std: float
    scale: float = 1.0
    """c_r, the factor applied after z-scoring (paper Appendix C)."""

    @classmethod
    def fit(
        cls, reward_price: ArrayLike, reward_emission: ArrayLike, scale: float = 1.0
    ) -> RewardNormalizer:
        """Estimate the statistics from rewards collected during random exploration.

        Raises:
            ValueError: if there are no samples or a component is constant (std 0).
        """
        price = np.asarray(reward_price, dtype=np.float64).ravel()
        emission = np.asarray(reward_emission, dtype=np.float64).ravel()
        if price.size == 0 or emission.size == 0:
            raise ValueError("need at least one reward sample per component")
        price_std, emission_std = float(price.std()), float(emission.std())
        if price_std == 0.0 or emission_std == 0.0:
            raise ValueError("a reward component is constant; its standard deviation is 0")
        return cls(float(price.mean()), price_std, float(emission.mean()), emission_std, scale)

    def __call__(self, reward_price: ArrayLike, reward_emission: ArrayLike) -> FloatArray:
        """Combine raw components into the training reward, elementwise."""
        price = (np.asarray(reward_price, dtype=np.float64) - self.price_mean) / self.price_std
        emission = (
            np.asarray(reward_emission, dtype=np.float64) - self.emission_mean
        ) / self.emission_std
        result: FloatArray = 0.5 * self.scale * (price + emission)
        return result
