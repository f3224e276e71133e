"""A home's profile: its battery, time zone, SoC unit and declared tariff (docs/design.md §5.8).

A profile is JSON (`load_profile`, `profile_from_dict`), one object per home::

    {"capacity_kwh": 10, "charge_power_kw": 5, "discharge_power_kw": 4.6, "reserve_soc": 0.1,
     "timezone": "Europe/Berlin", "soc_unit": "percent", "carbon_price_per_kg": 0.1,
     "tariff": {"import_per_kwh": 0.30, "export_per_kwh": 0.08,
                "time_of_use": [{"hours": [17, 21], "weekdays": [1, 2, 3, 4, 5],
                                 "import_per_kwh": 0.45}]}}

Numbers may be JSON numbers or numeric strings (``"10"``; what Home Assistant templates give).
Every bad or inconsistent value raises `ProfileError` (a `ReadingError`: ``field`` names it) when
the profile loads, so a home whose battery cannot exist (power ≤ 0, capacity ≤ 0, reserve ≥ 1,
efficiency outside (0, 1]) is refused before its first reading.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from datetime import UTC, date, datetime, timedelta
from pathlib import Path
from typing import Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
from numpy.typing import NDArray

from clients.home.features import (
    BATTERY_KWH,
    FORECAST_HORIZONS_H,
    NOT_COLUMNS,
    READINGS,
    ForecastFill,
    ReadingError,
    ServedInputs,
    build_observations,
    number,
    reading_hour,
    shown,
)
from clients.home.setpoints import HomeBattery

SocUnit = Literal["fraction", "percent"]
SOC_UNITS: tuple[SocUnit, ...] = ("fraction", "percent")
DEFAULT_EFFICIENCY = 0.9
"""Round-trip efficiency when the profile gives none: the CityLearn 2022 battery's
(`clients.home.setpoints.HomeBattery`), typical of a home lithium battery's inverter path."""
MAX_PRICE_PER_KWH = 10.0
"""Largest |price| a tariff may declare, as for a reading's price (`clients.home.features`)."""
MAX_CARBON_PRICE_PER_KG = 10.0
"""Largest carbon price a profile may declare: 10 per kg is 10 000 per tonne, a hundred times any
carbon market's; beyond it the price was given per tonne."""
ISO_WEEKDAYS = (1, 2, 3, 4, 5, 6, 7)
HOURS_PER_DAY = 24
MAX_PROFILE_BYTES = 65536
"""Largest profile file read (a profile is a few hundred bytes)."""


class ProfileError(ReadingError):
    """A profile value is missing, malformed or inconsistent; `field` names it (dotted path)."""


@dataclass(frozen=True)
class TariffPeriod:
    """One time-of-use period: the import price of the local hours it covers."""

    start_hour: int
    """First local clock hour covered, 0..23 (the hour starting then)."""
    end_hour: int
    """Hour the period ends, 1..24, after `start_hour` (24: midnight)."""
    import_per_kwh: float
    """Import price in the period, currency per kWh."""
    weekdays: tuple[int, ...] = ISO_WEEKDAYS
    """ISO weekdays it applies on (1 = Monday … 7 = Sunday)."""

    def covers(self, start: datetime) -> bool:
        """Whether the hour starting at local `start` lies in this period."""
        return start.isoweekday() in self.weekdays and self.start_hour <= start.hour < self.end_hour


@dataclass(frozen=True)
class Tariff:
    """What a home pays and is paid per kWh, for homes that send no prices.

    The import price of an hour is that of the first `time_of_use` period covering it, else the
    flat `import_per_kwh`; every hour of the week must be priced (checked when it loads).
    """

    import_per_kwh: float | None = None
    """Flat import price (currency/kWh); None: every hour is in a `time_of_use` period."""
    time_of_use: tuple[TariffPeriod, ...] = ()
    """Time-of-use periods, first match wins, over the flat price."""
    export_per_kwh: float = 0.0
    """Feed-in price paid for exported energy (currency/kWh); 0: no export credit."""

    def import_price(self, start: datetime) -> float:
        """The import price of the hour starting at local `start`."""
        for period in self.time_of_use:
            if period.covers(start):
                return period.import_per_kwh
        assert self.import_per_kwh is not None  # _check_covered: every hour is priced
        return self.import_per_kwh


@dataclass(frozen=True)
class HomeProfile:
    """What a home declares once, beside its hourly readings (the home contract, design §5.8)."""

    capacity_kwh: float
    """Usable battery capacity in kWh (> 0)."""
    charge_power_kw: float
    """Largest charging power in kW (> 0)."""
    discharge_power_kw: float
    """Largest discharging power in kW (> 0)."""
    efficiency: float = DEFAULT_EFFICIENCY
    """Round-trip efficiency in (0, 1]."""
    reserve_soc: float = 0.0
    """SoC (fraction, 0 ≤ r < 1) the battery is never discharged below."""
    timezone: str | None = None
    """IANA zone of the home (``Europe/Berlin``) for the calendar; None: each timestamp's offset."""
    soc_unit: SocUnit = "fraction"
    """Unit of the readings' ``soc``: ``fraction`` (0..1) or ``percent`` (0..100)."""
    tariff: Tariff | None = None
    """Declared tariff; None: each reading sends ``price_per_kwh``."""
    carbon_price_per_kg: float | None = None
    """What the home values a kg of CO₂ at (≥ 0, the prices' currency); with the readings' carbon
    intensity it plans with import price + this × intensity (`home_context`). None: carbon is not
    priced."""
    zone: ZoneInfo | None = field(default=None, repr=False, compare=False)
    """`timezone` resolved (set by `profile_from_dict`)."""

    def battery(self) -> HomeBattery:
        """The battery for setpoints: the lower of the two power limits, the reserve as depth of
        discharge (a setpoint never asks for more than the inverter gives either way)."""
        return HomeBattery(
            capacity_kwh=self.capacity_kwh,
            nominal_power_kw=min(self.charge_power_kw, self.discharge_power_kw),
            depth_of_discharge=1.0 - self.reserve_soc,
            efficiency=self.efficiency,
        )


_PROFILE_KEYS = frozenset(
    {"capacity_kwh", "charge_power_kw", "discharge_power_kw", "efficiency", "reserve_soc"}
    | {"timezone", "soc_unit", "tariff", "carbon_price_per_kg"}
)
_TARIFF_KEYS = frozenset({"import_per_kwh", "export_per_kwh", "time_of_use"})
_PERIOD_KEYS = frozenset({"hours", "weekdays", "import_per_kwh"})


def load_profile(path: Path | str) -> HomeProfile:
    """The profile in JSON file `path`.

    Raises:
        ProfileError: an unreadable file, bad JSON, or a bad value (`profile_from_dict`).
    """
    try:
        with open(path, "rb") as handle:
            raw = handle.read(MAX_PROFILE_BYTES + 1)
    except OSError as exc:
        raise ProfileError(
            None, f"cannot read profile {shown(str(path))}: {exc.strerror}"
        ) from None
    if len(raw) > MAX_PROFILE_BYTES:
        raise ProfileError(None, f"profile {shown(str(path))} is over {MAX_PROFILE_BYTES} bytes")
    try:
        data = json.loads(raw)
    except (ValueError, RecursionError):  # JSONDecodeError and UnicodeDecodeError among them
        raise ProfileError(None, f"profile {shown(str(path))} is not JSON") from None
    return profile_from_dict(data)


def profile_from_dict(data: Any) -> HomeProfile:
    """The profile a decoded JSON object describes (see the module docstring).

    Raises:
        ProfileError: naming the first missing, unknown, malformed or inconsistent field.
    """
    values = _object(data, None, _PROFILE_KEYS)
    capacity = _positive(values, "capacity_kwh")
    charge = _positive(values, "charge_power_kw")
    discharge = _positive(values, "discharge_power_kw")
    efficiency = _optional(values, "efficiency", DEFAULT_EFFICIENCY)
    if not 0.0 < efficiency <= 1.0:
        raise ProfileError("efficiency", f"efficiency = {efficiency:g} must be in (0, 1]")
    reserve = _optional(values, "reserve_soc", 0.0)
    if not 0.0 <= reserve < 1.0:
        raise ProfileError(
            "reserve_soc", f"reserve_soc = {reserve:g} must be a fraction in [0, 1) (0.1 = 10 %)"
        )
    timezone, zone = _zone(values.get("timezone"))
    soc_unit = values.get("soc_unit", "fraction")
    if soc_unit not in SOC_UNITS:
        raise ProfileError(
            "soc_unit", f"soc_unit = {shown(soc_unit)} must be one of {', '.join(SOC_UNITS)}"
        )
    tariff = None if values.get("tariff") is None else _tariff(values["tariff"])
    carbon_price = None
    if values.get("carbon_price_per_kg") is not None:
        carbon_price = _value(values, "carbon_price_per_kg")
        if not 0.0 <= carbon_price <= MAX_CARBON_PRICE_PER_KG:  # NaN fails too
            raise ProfileError(
                "carbon_price_per_kg",
                f"carbon_price_per_kg = {carbon_price:g} must be in 0..{MAX_CARBON_PRICE_PER_KG:g} "
                "per kg of CO2 (a price per tonne / 1000)",
            )
    return HomeProfile(
        capacity_kwh=capacity,
        charge_power_kw=charge,
        discharge_power_kw=discharge,
        efficiency=efficiency,
        reserve_soc=reserve,
        timezone=timezone,
        soc_unit=soc_unit,
        tariff=tariff,
        carbon_price_per_kg=carbon_price,
        zone=zone,
    )


def _object(data: Any, where: str | None, keys: frozenset[str]) -> Mapping[str, Any]:
    """`data` if it is a JSON object with only `keys` (a typo is an error, not a default)."""
    what = "profile" if where is None else where
    if not isinstance(data, dict):
        raise ProfileError(where, f"{what} must be a JSON object, got {type(data).__name__}")
    unknown = sorted(str(k) for k in data if k not in keys)
    if unknown:
        name = unknown[0] if where is None else f"{where}.{unknown[0]}"
        known = ", ".join(sorted(keys))
        raise ProfileError(name, f"{what} has unknown field {shown(unknown[0])}; known: {known}")
    return data


def _value(values: Mapping[str, Any], key: str, where: str | None = None) -> float:
    """Field `key` (at `where`) as a number; numeric strings are read."""
    name = key if where is None else f"{where}.{key}"
    if key not in values or values[key] is None:
        raise ProfileError(name, f"profile field {name!r} is missing")
    try:
        return number(values[key], name, strings=True)
    except ReadingError as error:
        raise ProfileError(name, str(error).replace("reading", "profile field", 1)) from None


def _positive(values: Mapping[str, Any], key: str) -> float:
    value = _value(values, key)
    if not value > 0.0:
        raise ProfileError(key, f"{key} = {value:g} must be > 0 (a battery holds and moves energy)")
    return value


def _optional(values: Mapping[str, Any], key: str, default: float) -> float:
    return default if values.get(key) is None else _value(values, key)


def _price(values: Mapping[str, Any], key: str, where: str) -> float:
    price = _value(values, key, where)
    if abs(price) > MAX_PRICE_PER_KWH:
        raise ProfileError(
            f"{where}.{key}", f"{where}.{key} = {price:g} is outside ±{MAX_PRICE_PER_KWH:g} per kWh"
        )
    return price


def _zone(value: Any) -> tuple[str | None, ZoneInfo | None]:
    if value is None:
        return None, None
    if not isinstance(value, str):
        raise ProfileError("timezone", f"timezone = {shown(value)} must be an IANA zone name")
    try:
        return value, ZoneInfo(value)
    except (ZoneInfoNotFoundError, ValueError):
        raise ProfileError(
            "timezone", f"timezone {shown(value)} is not a known IANA zone (e.g. Europe/Berlin)"
        ) from None


def _tariff(data: Any) -> Tariff:
    values = _object(data, "tariff", _TARIFF_KEYS)
    flat = (
        None if values.get("import_per_kwh") is None else _price(values, "import_per_kwh", "tariff")
    )
    export = (
        0.0 if values.get("export_per_kwh") is None else _price(values, "export_per_kwh", "tariff")
    )
    periods = values.get("time_of_use") or []
    if not isinstance(periods, list):
        raise ProfileError("tariff.time_of_use", "tariff.time_of_use must be a list of periods")
    tariff = Tariff(
        import_per_kwh=flat,
        time_of_use=tuple(_period(p, f"tariff.time_of_use[{i}]") for i, p in enumerate(periods)),
        export_per_kwh=export,
    )
    _check_covered(tariff)
    return tariff


def _period(data: Any, where: str) -> TariffPeriod:
    values = _object(data, where, _PERIOD_KEYS)
    hours = values.get("hours")
    if (
        not isinstance(hours, list)
        or len(hours) != 2
        or not all(isinstance(h, int) and not isinstance(h, bool) for h in hours)
        or not 0 <= hours[0] < hours[1] <= HOURS_PER_DAY
    ):
        raise ProfileError(
            f"{where}.hours",
            f"{where}.hours = {shown(hours)} must be [start, end] local hours, "
            "0 <= start < end <= 24 (end excluded)",
        )
    weekdays = values.get("weekdays", list(ISO_WEEKDAYS))
    if (
        not isinstance(weekdays, list)
        or not weekdays
        or not all(isinstance(d, int) and not isinstance(d, bool) and 1 <= d <= 7 for d in weekdays)
    ):
        raise ProfileError(
            f"{where}.weekdays",
            f"{where}.weekdays = {shown(weekdays)} must be ISO weekdays 1 (Monday) .. 7 (Sunday)",
        )
    return TariffPeriod(
        hours[0], hours[1], _price(values, "import_per_kwh", where), tuple(weekdays)
    )


def _check_covered(tariff: Tariff) -> None:
    """Every hour of the week has an import price (a period or the flat rate)."""
    if tariff.import_per_kwh is not None:
        return
    for day in ISO_WEEKDAYS:
        for hour in range(HOURS_PER_DAY):
            if not any(
                day in p.weekdays and p.start_hour <= hour < p.end_hour for p in tariff.time_of_use
            ):
                raise ProfileError(
                    "tariff.import_per_kwh",
                    f"tariff prices no import for weekday {day} hour {hour}:00; give a flat "
                    "import_per_kwh or periods covering the whole week",
                )


# --- readings of the home contract ---------------------------------------------------------------


def home_observation(
    reading: Mapping[str, Any],
    profile: HomeProfile,
    *,
    inputs: ServedInputs | None = None,
    holidays: Collection[date] = (),
    forecasts: ForecastFill = "persistence",
) -> NDArray[np.float32]:
    """[28] observation from one home-contract reading (design §5.8) of the home `profile` says.

    Beyond the 28-observation format (`clients.home.features.build_observation`): numbers may be
    numeric strings; ``soc`` is in the profile's unit; ``load_kwh`` may be left out when
    ``net_kwh`` and ``battery_kwh`` are given (load = net + pv − battery); ``price_per_kwh``
    defaults to the declared tariff's; the price forecasts come from ``price_ahead_per_kwh`` or
    the tariff; the calendar is in the profile's zone. `inputs` says what the served bundle reads:
    only those observations are needed, the others get its neutral value when absent.

    Raises:
        ReadingError: naming the missing or bad field.
    """
    stamp, days, start = reading_hour(reading, holidays, profile.zone)
    columns = home_columns(reading, profile, start)
    return build_observations(
        columns, [stamp], holidays=days, timezone=profile.zone, forecasts=forecasts, inputs=inputs
    )[0]


PRICE_AHEAD = "price_ahead_per_kwh"
"""Optional: the import prices of the next hours, [0] the hour the action acts on (day-ahead)."""
EXPORT_PRICE = "export_price_per_kwh"
"""Optional: the feed-in price of the hour (the declared tariff's export rate when absent)."""
EXPORT_AHEAD = "export_ahead_per_kwh"
"""Optional: the feed-in prices of the next hours, as `PRICE_AHEAD`."""
PV_AHEAD = "pv_ahead_kwh"
"""Optional: forecast PV energy of the next hours, kWh each, as `PRICE_AHEAD`."""
CARBON = "carbon_kg_per_kwh"
"""Optional: the grid's carbon intensity in the hour (kg CO₂/kWh; `clients.home.features`)."""
CARBON_AHEAD = "carbon_ahead_kg_per_kwh"
"""Optional: the carbon intensities of the next hours, as `PRICE_AHEAD`."""
_CARBON = next(r for r in READINGS if r.name == CARBON)
"""Its range and unit, as the observation's (one range for the hour and the hours ahead)."""
MAX_AHEAD_HOURS = 48
"""Longest list of prices or forecasts ahead (day-ahead tariffs publish 12–36 h)."""
_AHEAD_RANGES = {
    PRICE_AHEAD: (-10.0, 10.0),
    EXPORT_AHEAD: (-10.0, 10.0),
    PV_AHEAD: (0.0, math.inf),
    CARBON_AHEAD: (_CARBON.low, _CARBON.high),
}


def home_columns(
    reading: Mapping[str, Any], profile: HomeProfile, start: datetime
) -> dict[str, float]:
    """The reading fields of a home-contract `reading` (design §5.8), as `build_observations`
    takes them, for the hour starting at local `start`.

    Raises:
        ReadingError: naming the missing or bad field.
    """
    _check_required(reading, profile)
    ahead = {name: _ahead(reading, name) for name in _AHEAD_RANGES if name in reading}
    columns = {
        k: number(reading[k], k, strings=True)
        for k in reading
        if k not in NOT_COLUMNS and k not in _AHEAD_RANGES
    }
    if "soc" in columns and profile.soc_unit == "percent":
        percent = columns["soc"]
        if not 0.0 <= percent <= 100.0:  # NaN fails too
            raise ReadingError("soc", f"reading 'soc' = {percent:g} is outside 0..100 % (percent)")
        columns["soc"] = percent / 100.0
    if "load_kwh" not in columns and {"net_kwh", BATTERY_KWH} <= set(columns):
        # net = load − pv + battery (module docstring), so the house's own load follows.
        load = columns["net_kwh"] + columns.get("pv_kwh", 0.0) - columns[BATTERY_KWH]
        if load < -LOAD_TOLERANCE_KWH:
            raise ReadingError(
                "load_kwh",
                f"load derived from net_kwh + pv_kwh − battery_kwh is {load:g} kWh < 0: check the "
                "signs (net: import − export; battery: energy into it)",
            )
        columns["load_kwh"] = max(load, 0.0)
    if EXPORT_PRICE in columns and not -10.0 <= columns[EXPORT_PRICE] <= 10.0:
        raise ReadingError(
            EXPORT_PRICE, f"reading {EXPORT_PRICE!r} = {columns[EXPORT_PRICE]:g} is outside -10..10"
        )
    tariff = profile.tariff
    if "price_per_kwh" not in columns and tariff is not None:
        columns["price_per_kwh"] = tariff.import_price(start)
    prices = ahead.get(PRICE_AHEAD)
    for horizon in FORECAST_HORIZONS_H:
        name = f"price_per_kwh_{horizon}h"
        if name in columns:
            continue
        if prices is not None and len(prices) >= horizon:
            columns[name] = float(prices[horizon - 1])
        elif tariff is not None:
            columns[name] = tariff.import_price(_hours_later(start, horizon))
    return columns


def _check_required(reading: Mapping[str, Any], profile: HomeProfile) -> None:
    """The home contract's required fields are there, whatever the served bundle reads: the load
    (or net and battery flow), PV, SoC and the hour's price (or a declared tariff)."""
    missing = None
    if "load_kwh" not in reading and not {"net_kwh", BATTERY_KWH} <= set(reading):
        missing = ("load_kwh", "reading 'load_kwh' (or net_kwh and battery_kwh) is missing")
    for name in ("pv_kwh", "soc"):
        if missing is None and name not in reading:
            hint = " (0 for a home without PV)" if name == "pv_kwh" else ""
            missing = (name, f"reading {name!r} is missing{hint}")
    if missing is None and "price_per_kwh" not in reading and profile.tariff is None:
        missing = (
            "price_per_kwh",
            "reading 'price_per_kwh' is missing: send the hour's import price, or declare a "
            "tariff in the home's profile",
        )
    if missing is not None:
        raise ReadingError(*missing)


LOAD_TOLERANCE_KWH = 0.01
"""Meter rounding a derived load may fall below zero by before it is refused (then read as 0)."""


def _hours_later(start: datetime, hours: int) -> datetime:
    """The local start `hours` after `start` (in UTC: wall-clock arithmetic misses DST)."""
    zone = start.tzinfo
    return (start.astimezone(UTC) + timedelta(hours=hours)).astimezone(zone)


def _ahead(reading: Mapping[str, Any], name: str) -> NDArray[np.float64]:
    """A list of 1..`MAX_AHEAD_HOURS` numbers (or numeric strings), checked like a field."""
    values = reading[name]
    if not isinstance(values, list) or not 1 <= len(values) <= MAX_AHEAD_HOURS:
        raise ReadingError(
            name, f"reading {name!r} must be a list of 1..{MAX_AHEAD_HOURS} numbers, one per hour"
        )
    column = np.array([number(v, f"{name}[{i}]", strings=True) for i, v in enumerate(values)])
    low, high = _AHEAD_RANGES[name]
    bad = ~np.isfinite(column) | (column < low) | (column > high)
    if np.any(bad):
        row = int(np.argmax(bad))
        raise ReadingError(
            name, f"reading {name!r}[{row}] = {column[row]:g} is outside {low:g}..{high:g}"
        )
    return column


# --- the context a price planner plans with ------------------------------------------------------

CONTEXT_HOURS = 48
"""Hours of a declared tariff sent ahead (the served price planner's horizon, design §2)."""


def home_context(reading: Mapping[str, Any], profile: HomeProfile) -> dict[str, Any]:
    """The request ``context`` (design §3) of a home-contract `reading`: the prices of the hour
    the action acts on — the one that starts at the reading's timestamp — and after, and the
    profile's battery.

    Import prices: ``price_ahead_per_kwh`` when sent (its [0] is the hour acted on), else the
    declared tariff's for the next `CONTEXT_HOURS` hours (a tariff is known ahead), else the
    reading's ``price_per_kwh`` held (persistence; the server repeats one price over its
    horizon). Export credit: ``export_ahead_per_kwh``, else the tariff's ``export_per_kwh``, else
    the reading's ``export_price_per_kwh`` held, else none (no ``export_prices``: 0). Carbon, when
    the profile prices it and the reading gives an intensity: ``carbon_kg_per_kwh`` =
    ``carbon_ahead_kg_per_kwh``, else the reading's ``carbon_kg_per_kwh`` held, and the
    profile's ``carbon_price_per_kg``; with only one of the price and an intensity the plan has
    no carbon in it (the context has neither field).

    Raises:
        ReadingError: naming the missing or bad field (as `home_observation`).
    """
    _check_required(reading, profile)
    _, _, start = reading_hour(reading, (), profile.zone)
    tariff = profile.tariff
    context: dict[str, Any] = {}
    if PRICE_AHEAD in reading:
        context["import_prices"] = _ahead(reading, PRICE_AHEAD).tolist()
    elif tariff is not None:
        context["import_prices"] = list(_declared_ahead(tariff, start, start.tzinfo))
    else:
        context["import_prices"] = [_held_price(reading, "price_per_kwh")]
    if EXPORT_AHEAD in reading:
        context["export_prices"] = _ahead(reading, EXPORT_AHEAD).tolist()
    elif tariff is not None:
        if tariff.export_per_kwh != 0.0:
            context["export_prices"] = [tariff.export_per_kwh]
    elif EXPORT_PRICE in reading:
        context["export_prices"] = [_held_price(reading, EXPORT_PRICE)]
    # Checked whether priced or not: a bad intensity is the reading's error either way.
    carbon = _carbon(reading)
    if carbon is not None and profile.carbon_price_per_kg is not None:
        context["carbon_kg_per_kwh"] = carbon
        context["carbon_price_per_kg"] = profile.carbon_price_per_kg
    context["battery"] = {
        "capacity_kwh": profile.capacity_kwh,
        "charge_kw": profile.charge_power_kw,
        "discharge_kw": profile.discharge_power_kw,
        "reserve_soc": profile.reserve_soc,
        "efficiency": profile.efficiency,
    }
    return context


@functools.lru_cache(maxsize=4096)
def _declared_ahead(tariff: Tariff, start: datetime, zone: Any) -> tuple[float, ...]:
    """The declared `tariff`'s import prices of the `CONTEXT_HOURS` hours after the one starting
    at local `start`. Cached: a fleet's homes on one tariff ask for the same hours, and each hour
    costs two zone conversions. `zone` is in the key because aware datetimes of one instant
    compare equal whatever their zone, while the local hours (and so the prices) differ."""
    return tuple(tariff.import_price(_hours_later(start, 1 + k)) for k in range(CONTEXT_HOURS))


def _held_price(reading: Mapping[str, Any], name: str) -> float:
    """The hour's price `name` (a number or numeric string) within ±`MAX_PRICE_PER_KWH`."""
    limit = MAX_PRICE_PER_KWH
    return _held(reading, name, (-limit, limit), f"±{limit:g} per kWh")


def _held(
    reading: Mapping[str, Any], name: str, bounds: tuple[float, float], allowed: str
) -> float:
    """The hour's value `name` (a number or numeric string) within `bounds` (named `allowed`)."""
    value = number(reading[name], name, strings=True)
    if not bounds[0] <= value <= bounds[1]:  # NaN fails too
        raise ReadingError(name, f"reading {name!r} = {value:g} is outside {allowed}")
    return value


def _carbon(reading: Mapping[str, Any]) -> list[float] | None:
    """The intensities ahead (`CARBON_AHEAD`), else the hour's (`CARBON`) held, else None."""
    if CARBON_AHEAD in reading:
        return list(_ahead(reading, CARBON_AHEAD).tolist())
    if CARBON not in reading:
        return None
    allowed = f"{_CARBON.low:g}..{_CARBON.high:g} {_CARBON.unit}"  # as the observation says it
    return [_held(reading, CARBON, (_CARBON.low, _CARBON.high), allowed)]
