"""The vendored CityLearn 2022 challenge data set: typed, validated arrays per building.

The files under `clients/sim/data/citylearn_challenge_2022/` are the originals from the
`CityLearn==2.1.2` wheel, gzip-compressed (see `PROVENANCE.md` there). They are read through
`importlib.resources`, so the loader works from a checkout and from an installed wheel alike.

Like CityLearn (`citylearn.data.EnergySimulation`, `Weather`, `Pricing`, `CarbonIntensity`), every
time series is stored as float32 and the calendar columns as integers, so our physics sees exactly
the numbers CityLearn sees. Any malformed or missing file raises `DataError` naming the file.

The 28 active observations of the 2022 schema, in CityLearn's order (`schema.json` "observations"
filtered by `active`), are `OBSERVATION_NAMES`; `OBSERVATION_UNITS` gives their units and
`SHARED_OBSERVATIONS` those that CityLearn marks `shared_in_central_agent` (identical for all
buildings: calendar, weather and carbon intensity; pricing is per building in the schema, though the
2022 buildings all read the same `pricing.csv`).
"""

from __future__ import annotations

import csv
import functools
import gzip
import hashlib
import io
import json
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from typing import Any

import numpy as np
from numpy.typing import NDArray

DATASET_NAME = "citylearn_challenge_2022"
NUM_BUILDINGS = 17
NUM_ROWS = 8760
"""Hourly rows in the data year (it opens with the last hour of July, then runs August to July)."""

OBSERVATIONS: tuple[tuple[str, str, bool], ...] = (
    # (CityLearn name, unit, shared_in_central_agent)
    ("month", "", True),
    ("day_type", "", True),
    ("hour", "h", True),
    ("outdoor_dry_bulb_temperature", "C", True),
    ("outdoor_dry_bulb_temperature_predicted_6h", "C", True),
    ("outdoor_dry_bulb_temperature_predicted_12h", "C", True),
    ("outdoor_dry_bulb_temperature_predicted_24h", "C", True),
    ("outdoor_relative_humidity", "%", True),
    ("outdoor_relative_humidity_predicted_6h", "%", True),
    ("outdoor_relative_humidity_predicted_12h", "%", True),
    ("outdoor_relative_humidity_predicted_24h", "%", True),
    ("diffuse_solar_irradiance", "W/m2", True),
    ("diffuse_solar_irradiance_predicted_6h", "W/m2", True),
    ("diffuse_solar_irradiance_predicted_12h", "W/m2", True),
    ("diffuse_solar_irradiance_predicted_24h", "W/m2", True),
    ("direct_solar_irradiance", "W/m2", True),
    ("direct_solar_irradiance_predicted_6h", "W/m2", True),
    ("direct_solar_irradiance_predicted_12h", "W/m2", True),
    ("direct_solar_irradiance_predicted_24h", "W/m2", True),
    ("carbon_intensity", "kg_CO2/kWh", True),
    ("non_shiftable_load", "kWh", False),
    ("solar_generation", "kWh", False),
    ("electrical_storage_soc", "", False),
    ("net_electricity_consumption", "kWh", False),
    ("electricity_pricing", "$/kWh", False),
    ("electricity_pricing_predicted_6h", "$/kWh", False),
    ("electricity_pricing_predicted_12h", "$/kWh", False),
    ("electricity_pricing_predicted_24h", "$/kWh", False),
)
OBSERVATION_NAMES: tuple[str, ...] = tuple(name for name, _, _ in OBSERVATIONS)
OBSERVATION_UNITS: tuple[str, ...] = tuple(unit for _, unit, _ in OBSERVATIONS)
SHARED_OBSERVATIONS: tuple[str, ...] = tuple(name for name, _, shared in OBSERVATIONS if shared)
STATE_OBSERVATIONS = ("electrical_storage_soc", "net_electricity_consumption")
"""The two observations that depend on control; every other one is read from the data."""

# CSV header -> CityLearn name. The column order is CityLearn's positional constructor order.
_BUILDING_COLUMNS = {
    "Month": "month",
    "Hour": "hour",
    "Day Type": "day_type",
    "Daylight Savings Status": "daylight_savings_status",
    "Indoor Temperature [C]": "indoor_dry_bulb_temperature",
    "Average Unmet Cooling Setpoint Difference [C]": "average_unmet_cooling_setpoint_difference",
    "Indoor Relative Humidity [%]": "indoor_relative_humidity",
    "Equipment Electric Power [kWh]": "non_shiftable_load",
    "DHW Heating [kWh]": "dhw_demand",
    "Cooling Load [kWh]": "cooling_demand",
    "Heating Load [kWh]": "heating_demand",
    "Solar Generation [W/kW]": "solar_generation_w_per_kw",
}
_CALENDAR = ("month", "hour", "day_type", "daylight_savings_status")
_UNUSED = (  # empty in the 2022 data and not observed by the battery task
    "indoor_dry_bulb_temperature",
    "average_unmet_cooling_setpoint_difference",
    "indoor_relative_humidity",
)
_THERMAL_LOADS = ("dhw_demand", "cooling_demand", "heating_demand")
_WEATHER_COLUMNS = {
    "Outdoor Drybulb Temperature [C]": "outdoor_dry_bulb_temperature",
    "Relative Humidity [%]": "outdoor_relative_humidity",
    "Diffuse Solar Radiation [W/m2]": "diffuse_solar_irradiance",
    "Direct Solar Radiation [W/m2]": "direct_solar_irradiance",
    "6h Prediction Outdoor Drybulb Temperature [C]": "outdoor_dry_bulb_temperature_predicted_6h",
    "12h Prediction Outdoor Drybulb Temperature [C]": "outdoor_dry_bulb_temperature_predicted_12h",
    "24h Prediction Outdoor Drybulb Temperature [C]": "outdoor_dry_bulb_temperature_predicted_24h",
    "6h Prediction Relative Humidity [%]": "outdoor_relative_humidity_predicted_6h",
    "12h Prediction Relative Humidity [%]": "outdoor_relative_humidity_predicted_12h",
    "24h Prediction Relative Humidity [%]": "outdoor_relative_humidity_predicted_24h",
    "6h Prediction Diffuse Solar Radiation [W/m2]": "diffuse_solar_irradiance_predicted_6h",
    "12h Prediction Diffuse Solar Radiation [W/m2]": "diffuse_solar_irradiance_predicted_12h",
    "24h Prediction Diffuse Solar Radiation [W/m2]": "diffuse_solar_irradiance_predicted_24h",
    "6h Prediction Direct Solar Radiation [W/m2]": "direct_solar_irradiance_predicted_6h",
    "12h Prediction Direct Solar Radiation [W/m2]": "direct_solar_irradiance_predicted_12h",
    "24h Prediction Direct Solar Radiation [W/m2]": "direct_solar_irradiance_predicted_24h",
}
_PRICING_COLUMNS = {
    "Electricity Pricing [$/kWh]": "electricity_pricing",
    "6h Prediction Electricity Pricing [$/kWh]": "electricity_pricing_predicted_6h",
    "12h Prediction Electricity Pricing [$/kWh]": "electricity_pricing_predicted_12h",
    "24h Prediction Electricity Pricing [$/kWh]": "electricity_pricing_predicted_24h",
}
_CARBON_COLUMNS = {"kg_CO2/kWh": "carbon_intensity"}

# CityLearn 2.1.2 defaults (citylearn.energy_model.Battery) for attributes the 2022 schema omits.
DEFAULT_POWER_EFFICIENCY_CURVE = ((0.0, 0.83), (0.3, 0.83), (0.7, 0.9), (0.8, 0.9), (1.0, 0.85))
DEFAULT_CAPACITY_POWER_CURVE = ((0.0, 1.0), (0.8, 1.0), (1.0, 0.2))
DEFAULT_DEPTH_OF_DISCHARGE = 1.0


class DataError(ValueError):
    """A vendored data file is missing or malformed; the message names the file."""


@dataclass(frozen=True)
class BatterySpec:
    """Battery attributes of one building, as CityLearn 2.1.2 resolves them from `schema.json`."""

    capacity_kwh: float
    """Nominal (undegraded) capacity; SoC is always a fraction of this."""
    nominal_power_kw: float
    """Maximum charge/discharge power before the capacity-power curve."""
    efficiency: float
    """Technical efficiency before the first step (later steps use the power-efficiency curve)."""
    capacity_loss_coefficient: float
    """Fraction of the nominal capacity lost per full cycle."""
    loss_coefficient: float
    """Standby loss per hour, as a fraction of stored energy."""
    depth_of_discharge: float
    """Fraction of the capacity that may be discharged."""
    initial_soc: float
    """SoC at the first row of every episode (CityLearn: 1 − depth_of_discharge when unset)."""
    power_efficiency_curve: tuple[tuple[float, float], ...]
    """(power / nominal power, efficiency) knots."""
    capacity_power_curve: tuple[tuple[float, float], ...]
    """(SoC, max power / nominal power) knots."""


@dataclass(frozen=True)
class BuildingData:
    """One building's year of data (8 760 rows), read-only arrays in CityLearn's dtypes."""

    building: int
    """Building number, 1..17."""
    series: Mapping[str, NDArray[Any]]
    """Every data-driven observation by its CityLearn name (26 of the 28; all but the two in
    `STATE_OBSERVATIONS`), plus `daylight_savings_status` and `solar_generation_w_per_kw`
    (inverter output per kW of PV). Calendar series are int64, the rest float32."""
    pv_nominal_power_kw: float
    battery: BatterySpec

    @property
    def non_shiftable_load_kwh(self) -> NDArray[np.float32]:
        """Electricity demand d_t that must be met every hour."""
        return self.series["non_shiftable_load"]

    @property
    def solar_generation_kwh(self) -> NDArray[np.float32]:
        """PV generation g_t = nominal_power_kw · (W/kW) / 1000, in float32 like CityLearn."""
        return self.series["solar_generation"]

    @property
    def electricity_pricing(self) -> NDArray[np.float32]:
        """Price p_t in $/kWh."""
        return self.series["electricity_pricing"]

    @property
    def carbon_intensity(self) -> NDArray[np.float32]:
        """Carbon intensity c_t in kg_CO2/kWh."""
        return self.series["carbon_intensity"]


def data_root() -> Traversable:
    """The directory of the vendored data inside the installed `clients.sim` package."""
    return resources.files("clients.sim") / "data" / DATASET_NAME


def _read_original(name: str, root: Traversable | None) -> bytes:
    """Return the decompressed bytes of the original file `name` (stored as `name.gz`)."""
    path = (data_root() if root is None else root) / f"{name}.gz"
    try:
        return gzip.decompress(path.read_bytes())
    except FileNotFoundError as error:
        raise DataError(f"{name}.gz: missing from the data directory {path}") from error
    except (OSError, EOFError) as error:  # gzip.BadGzipFile is an OSError
        raise DataError(f"{name}.gz: not a readable gzip file ({error})") from error


def verify_checksums(root: Traversable | None = None) -> None:
    """Check every file against `SHA256SUMS` (hashes of the original, uncompressed files).

    Raises:
        DataError: naming the first file whose hash differs or that is missing.
    """
    base = data_root() if root is None else root
    try:
        listing = (base / "SHA256SUMS").read_text(encoding="utf-8")
    except FileNotFoundError as error:
        raise DataError(f"SHA256SUMS: missing from the data directory {base}") from error
    for line in listing.splitlines():
        expected, name = line.split()
        actual = hashlib.sha256(_read_original(name, root)).hexdigest()
        if actual != expected:
            raise DataError(f"{name}.gz: sha256 of the contents is {actual}, expected {expected}")


def _read_table(
    name: str, columns: Mapping[str, str], root: Traversable | None, optional: tuple[str, ...] = ()
) -> dict[str, NDArray[np.float64]]:
    """Parse CSV `name` whose header must be exactly `columns`' keys; rename to CityLearn names.

    Cells of the `optional` columns may be empty (read as NaN); every other cell must be a finite
    number. The table must have `NUM_ROWS` data rows.
    """
    text = _read_original(name, root).decode("utf-8")
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or rows[0] != list(columns):
        found = rows[0] if rows else "an empty file"
        raise DataError(f"{name}.gz: header is {found}, expected {list(columns)}")
    body = rows[1:]
    if len(body) != NUM_ROWS:
        raise DataError(f"{name}.gz: {len(body)} data rows, expected {NUM_ROWS}")
    names = list(columns.values())
    values = np.empty((NUM_ROWS, len(names)), dtype=np.float64)
    for i, row in enumerate(body):
        if len(row) != len(names):
            raise DataError(f"{name}.gz: row {i + 2} has {len(row)} cells, expected {len(names)}")
        for j, cell in enumerate(row):
            if cell == "" and names[j] in optional:
                values[i, j] = np.nan
                continue
            try:
                values[i, j] = float(cell)
            except ValueError:
                raise DataError(
                    f"{name}.gz: row {i + 2}, column {rows[0][j]!r}: {cell!r} is not a number"
                ) from None
            if not np.isfinite(values[i, j]):
                raise DataError(f"{name}.gz: row {i + 2}, column {rows[0][j]!r}: {cell!r}")
    return {n: values[:, j] for j, n in enumerate(names)}


_TABLE_KINDS: dict[str, tuple[Mapping[str, str], tuple[str, ...]]] = {
    "energy_simulation": (_BUILDING_COLUMNS, _UNUSED),
    "weather": (_WEATHER_COLUMNS, ()),
    "pricing": (_PRICING_COLUMNS, ()),
    "carbon_intensity": (_CARBON_COLUMNS, ()),
}


def _table(name: str, kind: str, root: Traversable | None) -> dict[str, NDArray[np.float64]]:
    """Read table `name` of `kind` (a schema file key); vendored tables are parsed only once."""
    if root is None:
        return _vendored_table(name, kind)
    columns, optional = _TABLE_KINDS[kind]
    return _read_table(name, columns, root, optional)


@functools.cache
def _vendored_table(name: str, kind: str) -> dict[str, NDArray[np.float64]]:
    columns, optional = _TABLE_KINDS[kind]
    return _read_table(name, columns, None, optional)


def load_schema(root: Traversable | None = None) -> dict[str, Any]:
    """Return the parsed `schema.json`, checked to list exactly our 28 active observations."""
    try:
        schema: dict[str, Any] = json.loads(_read_original("schema.json", root))
    except json.JSONDecodeError as error:
        raise DataError(f"schema.json.gz: not valid JSON ({error})") from error
    try:
        active = tuple(k for k, v in schema["observations"].items() if v["active"])
        buildings = schema["buildings"]
    except (KeyError, TypeError, AttributeError) as error:
        raise DataError(f"schema.json.gz: missing or malformed key {error}") from error
    if active != OBSERVATION_NAMES:
        raise DataError(f"schema.json.gz: active observations {active} != {OBSERVATION_NAMES}")
    if len(buildings) != NUM_BUILDINGS:
        raise DataError(f"schema.json.gz: {len(buildings)} buildings, expected {NUM_BUILDINGS}")
    return schema


@functools.cache
def _vendored_schema() -> dict[str, Any]:
    return load_schema(None)


def _battery_spec(attributes: Mapping[str, Any]) -> BatterySpec:
    """Resolve battery attributes with CityLearn 2.1.2's defaults for the ones left out."""
    depth = float(attributes.get("depth_of_discharge", DEFAULT_DEPTH_OF_DISCHARGE))
    initial_soc = attributes.get("initial_soc")
    return BatterySpec(
        capacity_kwh=float(attributes["capacity"]),
        nominal_power_kw=float(attributes["nominal_power"]),
        efficiency=float(attributes.get("efficiency", 0.9)),
        capacity_loss_coefficient=float(attributes.get("capacity_loss_coefficient", 1e-5)),
        loss_coefficient=float(attributes.get("loss_coefficient", 0.006)),
        depth_of_discharge=depth,
        initial_soc=1.0 - depth if initial_soc is None else float(initial_soc),
        power_efficiency_curve=tuple(
            (float(x), float(y))
            for x, y in attributes.get("power_efficiency_curve", DEFAULT_POWER_EFFICIENCY_CURVE)
        ),
        capacity_power_curve=tuple(
            (float(x), float(y))
            for x, y in attributes.get("capacity_power_curve", DEFAULT_CAPACITY_POWER_CURVE)
        ),
    )


def _frozen(array: NDArray[Any]) -> NDArray[Any]:
    array.setflags(write=False)
    return array


def load_building(building: int, root: Traversable | None = None) -> BuildingData:
    """Load building `building` (1..17) with its weather, pricing, carbon and schema attributes.

    Args:
        building: building number as in the file names (`Building_6.csv`).
        root: data directory; defaults to the vendored package data (cached after the first load).

    Raises:
        ValueError: for a building number outside 1..17.
        DataError: for a missing or malformed file, naming it.
    """
    if isinstance(building, bool) or not isinstance(building, int | np.integer):
        raise ValueError(f"building must be an integer 1..{NUM_BUILDINGS}, got {building!r}")
    if not 1 <= building <= NUM_BUILDINGS:
        raise ValueError(f"building must be in 1..{NUM_BUILDINGS}, got {building}")
    if root is None:
        return _load_vendored(int(building))
    return _load(int(building), root)


@functools.cache
def _load_vendored(building: int) -> BuildingData:
    return _load(building, None)


def _load(building: int, root: Traversable | None) -> BuildingData:
    schema = _vendored_schema() if root is None else load_schema(root)
    key = f"Building_{building}"
    try:
        entry = schema["buildings"][key]
        files = {kind: entry[kind] for kind in _TABLE_KINDS}
        battery = _battery_spec(entry["electrical_storage"]["attributes"])
        pv_nominal_power_kw = float(entry["pv"]["attributes"]["nominal_power"])
    except (KeyError, TypeError) as error:
        raise DataError(f"schema.json.gz: building {key} lacks {error}") from error
    raw = _table(files["energy_simulation"], "energy_simulation", root)
    for load in _THERMAL_LOADS:
        if np.any(raw[load] != 0.0):
            # The battery task models no heat pumps or storage tanks; refuse data that needs them.
            name = files["energy_simulation"]
            raise DataError(f"{name}.gz: column for {load} must be all zero in this task")
    series: dict[str, NDArray[Any]] = {n: raw[n].astype(np.int64) for n in _CALENDAR}
    series["non_shiftable_load"] = raw["non_shiftable_load"].astype(np.float32)
    w_per_kw = raw["solar_generation_w_per_kw"].astype(np.float32)
    series["solar_generation_w_per_kw"] = w_per_kw
    # citylearn.energy_model.PV.get_generation: float32 array times Python floats stays float32.
    series["solar_generation"] = (w_per_kw * np.float32(pv_nominal_power_kw)) / np.float32(1000.0)
    for kind in ("weather", "pricing", "carbon_intensity"):
        table = _table(files[kind], kind, root)
        series.update({k: v.astype(np.float32) for k, v in table.items()})
    return BuildingData(
        building=building,
        series={k: _frozen(v) for k, v in series.items()},
        pv_nominal_power_kw=pv_nominal_power_kw,
        battery=battery,
    )
