r"""Worlds: the 2022 homes under another tariff, export credit and battery (issue #29, item 5).

A `World` is homes (2022 building ids) × a `Tariff` (an import price per hour and a feed-in rate)
× a `Battery` × whether emissions count. `CITYLEARN_2022` is the data as recorded: its own tariff,
its 6.4 kWh / 5 kW battery, no export credit, scored ½(price + emission) exactly as
`clients.sim.costs.ratio_of_sums_score` scores it today. Every other world scores the bill alone,
Σ pₜ·max(net, 0) − rₜ·max(−net, 0) over the homes divided by the same with no battery
(`clients.sim.costs.world_score`).

**Prices as a function of the timestamp.** The data year has no dates, only CityLearn's calendar;
a row of ``hour`` h covers the clock hour h − 1 (hour 24 closes the day) and ``day_type`` 6 and 7
are the weekend (the 2022 tariff's cheaper peak falls on them). A `PriceSchedule` maps that
calendar (`Calendar`) to a price per row: `Flat`, `TimeOfUse` (24 prices by clock hour, weekday and
weekend) or `Hourly` (a series over the 8 760 rows of the data year).

**Exports are credited at min(rₜ, pₜ)** (`Tariff.export_per_kwh`): never more than the hour's
import price. A meter settled per hour could not be paid more for a kWh out than it pays for a kWh
in; in a negative-price hour exporting therefore costs what importing earns, and the bill stays
convex in the net, so the oracle's LP is exact (`clients.sim.oracle`). With positive prices and no
feed-in (the 2022 tariff) the credit is 0.

**The zoo** (`zoo()`, names in `world_names()`): five tariffs × {no export credit, a feed-in rate} ×
four batteries, plus `citylearn2022`. Batteries keep the 2022 battery's efficiency and its
capacity-power and power-efficiency curves (they are relative to capacity and power, so they
scale), and change only capacity and power: 3.3 kWh / 1.6 kW, 6.4 / 5, 10 / 5, 13.5 / 5.

=============  ==========================================================  ================
tariff         import price ($/kWh)                                        feed-in ($/kWh)
=============  ==========================================================  ================
`flat`         0.30 every hour                                             0.08
`tou2022`      the 2022 data's own: 0.21/0.22, 0.40–0.54 from 15:00 to     0.08
               20:00 (the series itself)
`tou_evening`  one evening peak: 0.45 from 17:00 to 21:00 on weekdays,     0.08
               0.30 at weekends; 0.20 otherwise
`tou_twopeak`  winter-style: 0.15 at night (23:00–07:00), 0.40 from 07:00  0.08
               to 09:00, 0.45 from 16:00 to 20:00, 0.25 otherwise;
               weekends 0.15 at night, 0.25 by day
`dynamic`      day-ahead: 2·spotₜ + 0.07, + 0.10 from 16:00 to 19:00       spotₜ
               (Octopus Agile's shape), `DayAhead` below
=============  ==========================================================  ================

**The day-ahead generator** (`DayAhead`, seeded, never fitted: its parameters are set from
published European day-ahead statistics of 2023–24, not from anything Chorus is tested on):
spotₜ = shape(clock hour)·season(month)·weekend·exp(zₜ) − dipₜ + spikes, with

* shape: 0.07 $/kWh at night, 0.11 at 08:00, 0.09 at midday, 0.14 at 18:00–19:00 (the daily
  "duck" of a market with solar); weekends × 0.85; season × 1.25 Nov–Feb, × 0.9 May–Aug;
* zₜ an AR(1) of the log price, zₜ = 0.95·zₜ₋₁ + 0.08·εₜ: a stationary spread of
  0.08/√(1 − 0.95²) ≈ 26 % and a half-life of ~14 h, as day-ahead levels persist over a day;
* dipₜ: a midday solar dip, bell-shaped over 09:00–17:00, of up to 0.02 $/kWh in December to
  0.13 in June, times each day's sunniness (Beta(2, 1.2), drawn, not the homes' PV): on sunny
  spring and summer days it pushes the price below zero, as German and Dutch markets did for
  300–450 hours a year;
* spikes: on 4 % of days the evening (17:00–21:00) price is multiplied by 2–4 (scarcity).

`DayAhead().statistics()` gives what came out (the share of negative hours, the spread); the
worlds' README quotes it.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from clients.sim.citylearn_data import NUM_ROWS, BatterySpec, load_building
from clients.sim.splits import sources, split_rows, targets
from clients.sim.vec_env import VecBatteryEnv

FloatArray = NDArray[np.float64]
HOURS_PER_DAY = 24
CARBON_PRICE_SPLIT = "train"
"""The split a world's carbon price is derived on (`World.carbon_price_per_kg`): never the test."""
WEEKEND_DAY_TYPES = (6, 7)
"""CityLearn day types of Saturday and Sunday (the 2022 tariff's weekend peak is 0.40, not 0.50)."""


@dataclass(frozen=True)
class Calendar:
    """The clock of every row of the data year (shared by all 2022 buildings)."""

    clock_hour: NDArray[np.int64]
    """[8760] the clock hour 0..23 the row covers (CityLearn's hour h covers h − 1)."""
    weekend: NDArray[np.bool_]
    """[8760] whether the row's day is a Saturday or Sunday."""
    month: NDArray[np.int64]
    """[8760] 1..12."""
    day: NDArray[np.int64]
    """[8760] a day counter: rows of one calendar day share it (row 0, 31 July, is day 0)."""

    @classmethod
    @functools.cache
    def data_year(cls) -> Calendar:
        """The 2022 data year's calendar."""
        series = load_building(1).series
        hour = np.asarray(series["hour"], dtype=np.int64)
        clock = (hour - 1) % HOURS_PER_DAY
        day_type = np.asarray(series["day_type"], dtype=np.int64)
        # A new day starts at every clock hour 0 (hour 1).
        day = np.cumsum(clock == 0) - int(clock[0] == 0)
        return cls(clock, np.isin(day_type, WEEKEND_DAY_TYPES), series["month"].copy(), day)


class PriceSchedule(Protocol):
    """A price per row of the data year, from its calendar."""

    def prices(self, calendar: Calendar) -> FloatArray:
        """[8760] $/kWh."""
        ...

    def describe(self) -> str:
        """A short, stable text for tables and cache keys."""
        ...


@dataclass(frozen=True)
class Flat:
    """One price every hour."""

    per_kwh: float

    def prices(self, calendar: Calendar) -> FloatArray:
        return np.full(calendar.clock_hour.size, self.per_kwh)

    def describe(self) -> str:
        return f"flat {self.per_kwh:g}"


@dataclass(frozen=True)
class TimeOfUse:
    """24 prices by clock hour, one day for weekdays and one for weekends."""

    weekday: tuple[float, ...]
    weekend: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.weekday) != HOURS_PER_DAY or len(self.weekend) != HOURS_PER_DAY:
            raise ValueError("a time-of-use schedule needs 24 weekday and 24 weekend prices")

    @classmethod
    def of_periods(
        cls,
        base: float,
        weekday: Sequence[tuple[int, int, float]],
        weekend: Sequence[tuple[int, int, float]] = (),
    ) -> TimeOfUse:
        """``base`` everywhere, then (start clock hour, end clock hour, price) periods, end
        exclusive, a period may wrap midnight (23, 7)."""

        def day(periods: Sequence[tuple[int, int, float]]) -> tuple[float, ...]:
            prices = [base] * HOURS_PER_DAY
            for start, end, price in periods:
                hours = range(start, end) if start < end else [*range(start, 24), *range(end)]
                for hour in hours:
                    prices[hour] = price
            return tuple(prices)

        return cls(day(weekday), day(weekend))

    def prices(self, calendar: Calendar) -> FloatArray:
        weekday, weekend = np.array(self.weekday), np.array(self.weekend)
        result: FloatArray = np.where(
            calendar.weekend, weekend[calendar.clock_hour], weekday[calendar.clock_hour]
        )
        return result

    def describe(self) -> str:
        return f"tou weekday {list(self.weekday)} weekend {list(self.weekend)}"


@dataclass(frozen=True)
class Hourly:
    """A price for every row of the data year."""

    name: str
    series: FloatArray = field(repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.series.shape != (NUM_ROWS,) or not np.all(np.isfinite(self.series)):
            raise ValueError(f"an hourly series needs {NUM_ROWS} finite prices")

    def prices(self, calendar: Calendar) -> FloatArray:
        return np.asarray(self.series, dtype=np.float64).copy()

    def describe(self) -> str:
        digest = hashlib.sha256(np.asarray(self.series, np.float64).tobytes()).hexdigest()[:16]
        return f"hourly {self.name} sha256:{digest}"


@dataclass(frozen=True)
class Tariff:
    """An import price and a feed-in rate per hour; exports are credited at most at the import
    price (module docstring)."""

    name: str
    import_price: PriceSchedule
    export_price: PriceSchedule = Flat(0.0)
    """`Flat(0.0)`: no export credit."""

    def import_per_kwh(self, calendar: Calendar | None = None) -> FloatArray:
        """[8760] $/kWh."""
        return self.import_price.prices(calendar or Calendar.data_year())

    def export_per_kwh(self, calendar: Calendar | None = None) -> FloatArray:
        """[8760] the rate exports are credited at, min(feed-in, import) $/kWh."""
        calendar = calendar or Calendar.data_year()
        result: FloatArray = np.minimum(
            self.export_price.prices(calendar), self.import_price.prices(calendar)
        )
        return result

    def describe(self) -> str:
        return f"import {self.import_price.describe()}; export {self.export_price.describe()}"


@dataclass(frozen=True)
class DayAhead:
    """The seeded synthetic day-ahead market of the `dynamic` tariff (module docstring)."""

    seed: int = 29
    shape_per_kwh: tuple[float, ...] = (
        0.07, 0.065, 0.065, 0.065, 0.07, 0.08, 0.095, 0.105, 0.11, 0.10, 0.095, 0.09,
        0.09, 0.09, 0.095, 0.105, 0.12, 0.135, 0.14, 0.14, 0.125, 0.105, 0.09, 0.08,
    )  # fmt: skip
    weekend_factor: float = 0.85
    season_factor: tuple[float, ...] = (
        1.25, 1.25, 1.1, 1.0, 0.9, 0.9, 0.9, 0.9, 1.0, 1.1, 1.25, 1.25,
    )  # fmt: skip
    """By month, January first."""
    ar_coefficient: float = 0.95
    ar_sigma: float = 0.08
    dip_per_kwh: tuple[float, ...] = (
        0.02, 0.035, 0.06, 0.09, 0.115, 0.13, 0.13, 0.115, 0.085, 0.055, 0.03, 0.02,
    )  # fmt: skip
    """The midday solar dip's amplitude by month, at full sun."""
    sunniness: tuple[float, float] = (2.0, 1.2)
    """Beta(a, b) of each day's sunniness."""
    spike_probability: float = 0.04
    spike_factor: tuple[float, float] = (2.0, 4.0)
    spike_hours: tuple[int, int] = (17, 21)

    def spot_per_kwh(self, calendar: Calendar | None = None) -> FloatArray:
        """[8760] the wholesale price, $/kWh."""
        calendar = calendar or Calendar.data_year()
        rng = np.random.default_rng(self.seed)
        rows = calendar.clock_hour.size
        days = int(calendar.day.max()) + 1
        noise = rng.standard_normal(rows) * self.ar_sigma
        log_level = np.empty(rows)
        log_level[0] = noise[0] / np.sqrt(1.0 - self.ar_coefficient**2)
        for t in range(1, rows):  # 8760 steps: fast enough, and the AR(1) stays readable
            log_level[t] = self.ar_coefficient * log_level[t - 1] + noise[t]
        sun = rng.beta(*self.sunniness, size=days)[calendar.day]
        spike_day = rng.random(days) < self.spike_probability
        spike_size = rng.uniform(*self.spike_factor, size=days)
        hour = calendar.clock_hour
        shape = np.array(self.shape_per_kwh)[hour]
        season = np.array(self.season_factor)[calendar.month - 1]
        weekend = np.where(calendar.weekend, self.weekend_factor, 1.0)
        bell = np.where((hour >= 9) & (hour < 17), np.sin(np.pi * (hour - 8.5) / 8.0), 0.0)
        dip = np.array(self.dip_per_kwh)[calendar.month - 1] * sun * np.maximum(bell, 0.0)
        start, end = self.spike_hours
        spiking = spike_day[calendar.day] & (hour >= start) & (hour < end)
        spike = np.where(spiking, spike_size[calendar.day], 1.0)
        result: FloatArray = shape * season * weekend * np.exp(log_level) * spike - dip
        return result

    def statistics(self, calendar: Calendar | None = None) -> dict[str, float]:
        """What the generator produced: shares of negative hours, mean, spread, daily range."""
        calendar = calendar or Calendar.data_year()
        spot = self.spot_per_kwh(calendar)
        imported = _dynamic_import(spot, calendar)
        daily = [imported[calendar.day == d] for d in range(int(calendar.day.max()) + 1)]
        return {
            "spot_mean": float(spot.mean()),
            "spot_std": float(spot.std()),
            "spot_negative_hours": float(np.sum(spot < 0.0)),
            "import_mean": float(imported.mean()),
            "import_std": float(imported.std()),
            "import_negative_hours": float(np.sum(imported < 0.0)),
            "import_min": float(imported.min()),
            "import_max": float(imported.max()),
            "import_daily_range_mean": float(np.mean([d.max() - d.min() for d in daily])),
        }


DYNAMIC_MULTIPLIER = 2.0
"""Import = 2·spot + adders: Octopus Agile's formula (2.2·wholesale + 12 p, + 13 p 16–19 h)."""
DYNAMIC_ADDER_PER_KWH = 0.07
DYNAMIC_PEAK_ADDER_PER_KWH = 0.10
DYNAMIC_PEAK_HOURS = (16, 19)


def _dynamic_import(spot: FloatArray, calendar: Calendar) -> FloatArray:
    start, end = DYNAMIC_PEAK_HOURS
    peak = (calendar.clock_hour >= start) & (calendar.clock_hour < end)
    result: FloatArray = (
        DYNAMIC_MULTIPLIER * spot
        + DYNAMIC_ADDER_PER_KWH
        + np.where(peak, DYNAMIC_PEAK_ADDER_PER_KWH, 0.0)
    )
    return result


@functools.cache
def _spot() -> Hourly:
    return Hourly("day-ahead spot (DayAhead seed 29)", DayAhead().spot_per_kwh())


@functools.cache
def _dynamic_import_series() -> Hourly:
    calendar = Calendar.data_year()
    return Hourly("day-ahead import", _dynamic_import(_spot().series, calendar))


@functools.cache
def _tou2022_series() -> Hourly:
    return Hourly("citylearn 2022 pricing", load_building(1).electricity_pricing.astype(np.float64))


FEED_IN_PER_KWH = 0.08
"""The feed-in rate of the flat and time-of-use tariffs (about a quarter of the retail price)."""

FLAT = Tariff("flat", Flat(0.30))
TOU_EVENING = Tariff("tou_evening", TimeOfUse.of_periods(0.20, [(17, 21, 0.45)], [(17, 21, 0.30)]))
TOU_TWOPEAK = Tariff(
    "tou_twopeak",
    TimeOfUse.of_periods(0.25, [(23, 7, 0.15), (7, 9, 0.40), (16, 20, 0.45)], [(23, 7, 0.15)]),
)


def tou2022_tariff() -> Tariff:
    """The 2022 data's own time-of-use tariff as a `Tariff` (no export credit)."""
    return Tariff("tou2022", _tou2022_series())


def dynamic_tariff() -> Tariff:
    """The day-ahead tariff of `DayAhead` (no export credit)."""
    return Tariff("dynamic", _dynamic_import_series())


@dataclass(frozen=True)
class Battery:
    """A home battery: the 2022 one's physics with another capacity and power."""

    capacity_kwh: float
    power_kw: float

    @property
    def label(self) -> str:
        return f"{self.capacity_kwh:g}kwh"

    def spec(self) -> BatterySpec:
        """The 2022 battery's spec (efficiency, curves, loss, degradation) at this size."""
        return replace(
            load_building(1).battery, capacity_kwh=self.capacity_kwh, nominal_power_kw=self.power_kw
        )


BATTERIES = (Battery(3.3, 1.6), Battery(6.4, 5.0), Battery(10.0, 5.0), Battery(13.5, 5.0))
BATTERY_2022 = Battery(6.4, 5.0)


@dataclass(frozen=True)
class World:
    """Homes × tariff × battery × export credit × whether emissions count."""

    name: str
    tariff: Tariff | None
    """None: the data's own tariff, no export credit (the CityLearn 2022 world)."""
    battery: Battery
    emissions: bool
    """True: score ½(price + emission) (2022); False: the bill alone."""
    homes: tuple[int, ...] = field(default_factory=lambda: targets(1))
    """The 2022 buildings it is measured on (fold 1's targets unless `with_homes`)."""

    def with_homes(self, homes: Sequence[int]) -> World:
        return replace(self, homes=tuple(int(h) for h in homes))

    @property
    def has_export_credit(self) -> bool:
        return self.tariff is not None and bool(np.any(self.tariff.export_per_kwh() != 0.0))

    def import_per_kwh(self) -> FloatArray:
        """[8760] the import price over the data year."""
        if self.tariff is None:
            return load_building(1).electricity_pricing.astype(np.float64)
        return self.tariff.import_per_kwh()

    def export_per_kwh(self) -> FloatArray:
        """[8760] the rate exports are credited at (0 without an export credit)."""
        if self.tariff is None:
            return np.zeros(NUM_ROWS)
        return self.tariff.export_per_kwh()

    def carbon_per_kwh(self) -> FloatArray:
        """[8760] the grid's carbon intensity, kg/kWh (the data's: every 2022 building's)."""
        return load_building(1).carbon_intensity.astype(np.float64)

    def carbon_price_per_kg(
        self, buildings: Sequence[int] | None = None, split: str = CARBON_PRICE_SPLIT
    ) -> float:
        """λ, what a kg of CO₂ is worth in the world's score, in $ per kg; 0 where emissions do
        not count.

        The score ½(ΣC_price / P₀ + ΣC_emission / E₀) grows by ½(pₜ / P₀ + cₜ / E₀) per kWh
        imported at hour t, i.e. by (pₜ + λ·cₜ) / (2·P₀) with λ = P₀ / E₀: the homes' no-battery
        price cost over their no-battery emissions. The scored homes' P₀ and E₀ are not known
        when acting, so λ is that ratio on ``buildings`` (default fold 1's sources) over
        ``split`` (default train), the data the chain was fitted on. (`clients.sim.sdp` weighs
        its clock hours with the same ratio.)
        """
        if not self.emissions:
            return 0.0
        chosen = tuple(sources(1) if buildings is None else buildings)
        return _noop_price_per_emission(chosen, split)

    def env(self, split: str, homes: Sequence[int] | None = None) -> WorldEnv:
        """The world's environments, one per home (default `homes`), over `split`."""
        buildings = list(self.homes if homes is None else homes)
        if self.tariff is None and self.battery == BATTERY_2022:
            return WorldEnv(self, buildings, split)  # the data as recorded, bit for bit
        columns = len(buildings)
        return WorldEnv(
            self,
            buildings,
            split,
            import_per_kwh=np.repeat(self.import_per_kwh()[:, None], columns, axis=1),
            export_per_kwh=np.repeat(self.export_per_kwh()[:, None], columns, axis=1),
            batteries=[self.battery.spec()] * columns,
        )

    def key(self) -> str:
        """A hash of everything that defines the world's costs (homes excluded)."""
        text = json.dumps(
            {
                "tariff": None if self.tariff is None else self.tariff.describe(),
                "battery": [self.battery.capacity_kwh, self.battery.power_kw],
                "emissions": self.emissions,
                "export": hashlib.sha256(self.export_per_kwh().tobytes()).hexdigest(),
                "import": hashlib.sha256(self.import_per_kwh().tobytes()).hexdigest(),
            },
            sort_keys=True,
        )
        return hashlib.sha256(text.encode()).hexdigest()[:20]


class WorldEnv(VecBatteryEnv):
    """`World.env`'s environments: a `VecBatteryEnv` that names its world, for a policy that
    plans with what the world scores (its carbon price, `World.carbon_price_per_kg`)."""

    def __init__(self, world: World, buildings: Sequence[int], split: str, **kwargs: Any) -> None:
        super().__init__(buildings, split, **kwargs)
        self.world = world


@functools.cache
def _noop_price_per_emission(buildings: tuple[int, ...], split: str) -> float:
    """ΣC^noop_price / ΣC^noop_emission of ``buildings`` over ``split`` (the data's tariff)."""
    rows = split_rows(split)
    price_kg, emission_kg = 0.0, 0.0
    for building in buildings:
        data = load_building(building)
        imported = np.maximum(
            (data.non_shiftable_load_kwh - data.solar_generation_kwh)[rows].astype(np.float64), 0.0
        )
        price_kg += float(np.sum(data.electricity_pricing[rows] * imported))
        emission_kg += float(np.sum(data.carbon_intensity[rows] * imported))
    return price_kg / emission_kg


CITYLEARN_2022 = World("citylearn2022", None, BATTERY_2022, emissions=True)


def _with_feed_in(tariff: Tariff) -> Tariff:
    if tariff.name == "dynamic":
        return replace(tariff, export_price=_spot())
    return replace(tariff, export_price=Flat(FEED_IN_PER_KWH))


@functools.cache
def zoo() -> tuple[World, ...]:
    """Every world, `citylearn2022` first; names are stable (tests/clients/sim/test_worlds.py).
    Built on first use (it reads the data and runs the day-ahead generator, ~0.1 s), not at
    import."""
    worlds = [CITYLEARN_2022]
    for tariff in (FLAT, tou2022_tariff(), TOU_EVENING, TOU_TWOPEAK, dynamic_tariff()):
        for exported, label in ((tariff, "noexp"), (_with_feed_in(tariff), "fit")):
            for battery in BATTERIES:
                name = f"{tariff.name}_{label}_{battery.label}"
                worlds.append(World(name, exported, battery, emissions=False))
    return tuple(worlds)


def world_names() -> list[str]:
    return [w.name for w in zoo()]


def world(name: str) -> World:
    """The zoo's world called `name`.

    Raises:
        ValueError: naming the unknown world and how to list the known ones.
    """
    for candidate in zoo():
        if candidate.name == name:
            return candidate
    raise ValueError(f"unknown world {name!r}; `chorus simulate --list-worlds` lists them")


def persistence_ahead(series: FloatArray, t: int, horizon: int) -> FloatArray:
    """What a home that sees a series only as it happens (CityLearn's carbon intensity: an
    observation of the hour just past, never a forecast) assumes at the decision on row t for
    ``horizon`` hours: each hour as at the same clock hour of the last 24 observed (rows < t)."""
    offsets = np.arange(horizon)
    back = 24 * ((offsets + 24) // 24)  # 24 for the next 24 hours, 48 for the day after, …
    index = np.clip(t + offsets - back, 0, len(series) - 1)
    result: FloatArray = series[index]
    return result


def known_ahead(prices: FloatArray, t: int, clock: int, horizon: int) -> FloatArray:
    """The prices a day-ahead home knows at the decision on row t (clock hour ``clock``) for
    ``horizon`` hours: through the end of today, and of tomorrow once tomorrow's are published
    at 13:00; beyond, each hour's price of the latest known day (the last day repeated)."""
    known = (24 - clock) + (24 if clock >= 13 else 0)
    offsets = np.arange(horizon)
    back = 24 * np.ceil(np.maximum(offsets - known + 1, 0) / 24.0).astype(np.int64)
    index = np.clip(t + offsets - back, 0, len(prices) - 1)
    result: FloatArray = prices[index]
    return result
