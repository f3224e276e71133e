"""A request's ``context`` (a home's prices and battery) for a bundle's price planner.

A bundle with ``price_planner.npz`` (docs/design.md §2) plans every action with the prices and
the battery the request carries (design §3): this module turns the JSON ``context`` into
`bundles.planning.HomeContext` rows, refusing every bad value with a 422 that names the field.
The plan itself is `bundles.planning.ServedPlanner`'s (`service.runtime` calls it and blends its
action as it blends ``planner.onnx``'s), the code `trainer.evaluation.served_policy` runs too.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import ValidationError

from bundles.manifest import BatteryProfile, Manifest
from bundles.planning import HomeBattery, HomeContext
from service.errors import INVALID_REQUEST, ServiceError

MAX_PRICE_HOURS = 72
"""Most prices a context may give per series: 48 planned hours and a day beyond (day-ahead
tariffs publish 12–36 h)."""
CONTEXT_FIELDS = (
    "import_prices",
    "export_prices",
    "battery",
    "carbon_kg_per_kwh",
    "carbon_price_per_kg",
)
_LARGEST_PRICE = 1e12
"""A price beyond this is a unit mistake (and integers beyond a float's range are refused)."""
_LARGEST_INTENSITY_KG = 10.0
"""kg CO₂ per kWh: coal is about 1; beyond 10 it is g/kWh sent as kg."""


def invalid(message: str) -> ServiceError:
    """The 422 of a context that breaks a field rule (as `service.payloads.invalid`)."""
    return ServiceError(422, INVALID_REQUEST, message)


def parse_context(
    value: Any, manifest: Manifest, rows: int, *, batch: bool
) -> tuple[HomeContext, ...] | None:
    """A request's ``context``: absent → None; one object (every row's) or, on a batch, a list of
    one object per observation.

    Raises:
        ServiceError: 422 naming the field and what was expected.
    """
    if value is None:
        return None
    if manifest.price_planner is None:
        raise invalid(
            f"context gives prices and a battery, but bundle {manifest.name!r} has no price "
            "planner to plan with them; leave context out"
        )
    if isinstance(value, dict):
        return (_home_context(value, "context"),) * rows
    if batch and isinstance(value, list):
        if len(value) != rows:
            raise invalid(
                f"context has {len(value)} entries; expected one per observation ({rows}) or "
                "one object for all"
            )
        return tuple(_home_context(entry, f"context[{i}]") for i, entry in enumerate(value))
    expected = "an object, or a list of one object per observation" if batch else "an object"
    raise invalid(f"context must be {expected}")


def _home_context(value: Any, field: str) -> HomeContext:
    if not isinstance(value, dict):
        raise invalid(f"{field} must be an object")
    unknown = sorted(set(value) - set(CONTEXT_FIELDS))
    if unknown:
        expected = ", ".join(CONTEXT_FIELDS)
        raise invalid(f"{field} has unknown field {unknown[0]!r}; expected {expected}")
    if "import_prices" not in value:
        raise invalid(
            f"{field}.import_prices is required: the import price per kWh of the hour acted on "
            "and of the hours after it"
        )
    for name in CONTEXT_FIELDS[1:]:
        if name in value and value[name] is None:
            raise invalid(f"{field}.{name} is null; leave it out for the default")
    imports = _prices(value["import_prices"], f"{field}.import_prices")
    exports = None
    if "export_prices" in value:
        exports = _prices(value["export_prices"], f"{field}.export_prices")
    battery = None
    if "battery" in value:
        battery = _battery(value["battery"], f"{field}.battery")
    carbon, carbon_price = _carbon(value, field)
    return HomeContext(imports, exports, battery, carbon, carbon_price)


def _carbon(value: dict[str, Any], field: str) -> tuple[np.ndarray | None, float]:
    """The intensity series and λ: both or neither (one alone plans nothing different)."""
    given = [name in value for name in ("carbon_kg_per_kwh", "carbon_price_per_kg")]
    if not any(given):
        return None, 0.0
    if not all(given):
        missing = "carbon_price_per_kg" if given[0] else "carbon_kg_per_kwh"
        raise invalid(
            f"{field}.{missing} is required with the other carbon field: the grid's intensity "
            "(kg per kWh, hour by hour) and what the home values a kg at come together"
        )
    series = value["carbon_kg_per_kwh"]
    where = f"{field}.carbon_kg_per_kwh"
    unit = "kg per kWh, hour by hour"
    carbon = _numbers(series, where, unit, "intensity", _LARGEST_PRICE)
    for index, number in enumerate(series):
        if not 0.0 <= number <= _LARGEST_INTENSITY_KG:  # g per kWh sent as kg, or negative
            raise invalid(
                f"{where}[{index}] = {number!r} is not an intensity in kg per kWh "
                f"(0 to {_LARGEST_INTENSITY_KG:g}; g per kWh / 1000)"
            )
    price = value["carbon_price_per_kg"]
    where = f"{field}.carbon_price_per_kg"
    if type(price) not in (int, float):
        raise invalid(f"{where} must be a number (per kg of CO2, in the prices' currency)")
    if not (0.0 <= price <= _LARGEST_PRICE and math.isfinite(price)):
        raise invalid(f"{where} = {price!r} must be a finite price >= 0")
    return carbon, float(price)


def _numbers(value: Any, field: str, unit: str, noun: str, largest: float) -> np.ndarray:
    """A non-empty list of at most `MAX_PRICE_HOURS` finite numbers, none beyond ± `largest`."""
    if not isinstance(value, list) or not value:
        raise invalid(f"{field} must be a non-empty list of numbers ({unit})")
    if len(value) > MAX_PRICE_HOURS:
        raise invalid(f"{field} has {len(value)} values; the most is {MAX_PRICE_HOURS}")
    for index, number in enumerate(value):
        if type(number) not in (int, float):
            raise invalid(f"{field}[{index}] must be a number")
        # The bound first: math.isfinite raises on an int beyond a float's range; NaN fails it.
        if not (abs(number) <= largest and math.isfinite(number)):
            raise invalid(f"{field}[{index}] = {number!r} is not a finite {noun}")
    return np.array(value, dtype=np.float64)


def _prices(value: Any, field: str) -> np.ndarray:
    return _numbers(value, field, "per kWh, hour by hour", "price", _LARGEST_PRICE)


def _battery(value: Any, field: str) -> HomeBattery:
    if not isinstance(value, dict):
        raise invalid(f"{field} must be an object")
    try:
        profile = BatteryProfile.model_validate(value, strict=True)
    except ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(str(p) for p in error["loc"])
        raise invalid(f"{field}.{where}: {error['msg']}") from None
    return profile.home_battery()
