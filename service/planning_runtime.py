"""A bundle's price planner at serve time: the request's ``context`` and the planner's actions.

A bundle with ``price_planner.npz`` (docs/design.md §2) plans every action with the prices and
the battery the request carries (``context``, design §3), through `bundles.planning.PricePlanner`,
and the runtime blends that plan into the ensemble's action as it blends ``planner.onnx``'s.

Nothing of any home is kept: a planner's tables depend only on the chain and the battery, so they
are cached per battery in a bounded LRU (`PricePlanRuntime.planner_for`); the prices are the
request's. `PricePlanRuntime.actions` is what the server computes and what
`trainer.evaluation.served_policy` computes in-process, so both give the same actions bit for bit.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from bundles.manifest import (
    PRICE_PLANNER_INPUTS,
    BatteryProfile,
    BundleError,
    Manifest,
    PricePlannerSpec,
)
from bundles.planning import (
    BatteryModel,
    PlannerFile,
    PricePlanner,
    flat_battery,
    next_clock_hour,
    padded_prices,
)
from service.errors import INVALID_REQUEST, ServiceError

MAX_PRICE_HOURS = 72
"""Most prices a context may give per series: 48 planned hours and a day beyond (day-ahead
tariffs publish 12–36 h)."""
PLANNER_CACHE_SIZE = 16
"""Batteries whose tables are kept (each ~3 MB for the 2022 chain, tens of ms to build)."""
CONTEXT_FIELDS = ("import_prices", "export_prices", "battery")

Float32Array = NDArray[np.float32]
FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class HomeContext:
    """One home's prices and battery, validated (``context`` of design §3)."""

    import_prices: FloatArray
    """[L]: per kWh, from the hour acted on."""
    export_prices: FloatArray | None = None
    """[L']: the export credit per kWh likewise; None: 0."""
    battery: BatteryProfile | None = None
    """None: the bundle's ``price_planner.battery``."""


def battery_model(profile: BatteryProfile) -> BatteryModel:
    """The planner's battery of a profile."""
    return flat_battery(
        profile.capacity_kwh,
        profile.charge_kw,
        profile.discharge_kw,
        profile.efficiency,
        profile.reserve_soc,
    )


class PricePlanRuntime:
    """The loaded ``price_planner.npz`` of one bundle."""

    def __init__(
        self,
        spec: PricePlannerSpec,
        data: bytes,
        observation_names: Sequence[str],
        cache_size: int = PLANNER_CACHE_SIZE,
    ) -> None:
        """Read the file and build the default battery's planner.

        Raises:
            BundleError: the file is unreadable or the planner refuses its chain, knobs or
                default battery.
        """
        try:
            self.file = PlannerFile.from_bytes(data)
        except ValueError as exc:
            raise BundleError(f"{spec.file} is invalid: {exc}") from exc
        self.spec = spec
        names = list(observation_names)
        self._columns = [names.index(spec.inputs[name]) for name in PRICE_PLANNER_INPUTS]
        self._price_column = (
            None if spec.price_observation is None else names.index(spec.price_observation)
        )
        self._cache: OrderedDict[BatteryProfile, PricePlanner] = OrderedDict()
        self._cache_size = max(1, cache_size)
        self._lock = threading.Lock()
        try:
            self.planner_for(spec.battery)
        except ValueError as exc:
            raise BundleError(f"{spec.file} cannot be planned with: {exc}") from exc

    @property
    def horizon_hours(self) -> int:
        return self.file.horizon_hours

    @property
    def cached_batteries(self) -> int:
        """How many batteries' tables are held now."""
        return len(self._cache)

    def planner_for(self, battery: BatteryProfile) -> PricePlanner:
        """The planner of ``battery``, from the LRU cache or built (and cached) now."""
        with self._lock:
            found = self._cache.get(battery)
            if found is not None:
                self._cache.move_to_end(battery)
                return found
            planner = self.file.planner(battery_model(battery))
            self._cache[battery] = planner
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
            return planner

    def actions(
        self, observations: Float32Array, context: Sequence[HomeContext] | None
    ) -> Float32Array:
        """``[B, 1]`` the planner's action of each row (a fraction of its battery's capacity).

        Rows without a context plan with the bundle's default prices (``price_observation``
        repeated, or 1) and battery, no export credit. Each row is planned alone
        (`bundles.planning.PricePlanner.act`), so a row's action does not depend on the batch.
        """
        rows = observations.shape[0]
        obs = observations[:, self._columns].astype(np.float64)
        hour = next_clock_hour(obs[:, 0])
        deficit = obs[:, 1] - obs[:, 2]
        soc = np.clip(obs[:, 3], 0.0, 1.0)
        groups: dict[tuple[BatteryProfile, int], list[int]] = {}
        series: list[tuple[FloatArray, FloatArray]] = []
        for row in range(rows):
            home = None if context is None else context[row]
            imports, exports = self._prices(observations, row, home)
            battery = self.spec.battery if home is None or home.battery is None else home.battery
            groups.setdefault((battery, len(imports)), []).append(row)
            series.append((imports, exports))
        result = np.empty((rows, 1), dtype=np.float32)
        for (battery, _), members in groups.items():
            planner = self.planner_for(battery)
            picked = np.array(members)
            planned = planner.act(
                hour[picked],
                deficit[picked],
                soc[picked] * planner.battery.capacity_kwh,
                np.stack([series[r][0] for r in members]),
                np.stack([series[r][1] for r in members]),
            )
            result[picked, 0] = planned
        return result

    def _prices(
        self, observations: Float32Array, row: int, home: HomeContext | None
    ) -> tuple[FloatArray, FloatArray]:
        """One row's import and export prices, padded to a common length ≥ the horizon."""
        horizon = self.horizon_hours
        if home is None:
            if self._price_column is None:
                imports = np.ones(horizon)
            else:
                imports = np.full(horizon, float(observations[row, self._price_column]))
            return imports, np.zeros(horizon)
        given = home.export_prices
        hours = max(horizon, len(home.import_prices), 0 if given is None else len(given))
        imports = padded_prices(home.import_prices, hours)
        exports = np.zeros(hours) if given is None else padded_prices(given, hours)
        return imports, exports


# --- the request's context -----------------------------------------------------------------------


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
            f"{field}.import_prices is required: the import price per kWh of the hour "
            "acted on and of the hours after it"
        )
    imports = _prices(value["import_prices"], f"{field}.import_prices")
    exports = None
    if value.get("export_prices") is not None:
        exports = _prices(value["export_prices"], f"{field}.export_prices")
    battery = None
    if value.get("battery") is not None:
        battery = _battery(value["battery"], f"{field}.battery")
    return HomeContext(imports, exports, battery)


def _prices(value: Any, field: str) -> FloatArray:
    if not isinstance(value, list) or not value:
        raise invalid(f"{field} must be a non-empty list of numbers (per kWh, hour by hour)")
    if len(value) > MAX_PRICE_HOURS:
        raise invalid(f"{field} has {len(value)} values; the most is {MAX_PRICE_HOURS}")
    for index, number in enumerate(value):
        if type(number) not in (int, float):
            raise invalid(f"{field}[{index}] must be a number")
        if not math.isfinite(number) or abs(number) > 1e12:
            raise invalid(f"{field}[{index}] = {number!r} is not a finite price")
    return np.array(value, dtype=np.float64)


def _battery(value: Any, field: str) -> BatteryProfile:
    if not isinstance(value, dict):
        raise invalid(f"{field} must be an object")
    try:
        return BatteryProfile.model_validate(value, strict=True)
    except ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(str(p) for p in error["loc"])
        raise invalid(f"{field}.{where}: {error['msg']}") from None
