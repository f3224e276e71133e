"""A home's hourly readings → the 28 CityLearn observations Chorus models expect.

This module is the one place where the conventions live. A *reading* describes the clock hour that
ends at its ``timestamp`` (the home's local time; an aware datetime, on the hour): the energy
columns are what the meters counted during that hour, the SoC is the battery's at its end, price
and carbon are those of that hour. The action Chorus answers acts on the hour that starts then.

Calendar (CityLearn 2022, checked against the vendored data year Aug 2022 – Jul 2023):

* ``hour`` runs 1..24: the hour ending at 13:00 is 13, the one ending at midnight is 24.
* ``month`` and ``day_type`` are those of the hour's *start*, so hour 24 still belongs to the day
  that it closes. ``day_type`` is ISO weekday 1..7 (Monday..Sunday), or 8 on a holiday.

Readings (JSON field names, as published to the bridge; `READINGS` holds the table):

========================  ==========  ================================================  =========
field                     unit        observation                                       range
========================  ==========  ================================================  =========
timestamp                 ISO 8601    month, day_type, hour                             aware, :00
holiday                   bool        day_type = 8 (optional, default false)
outdoor_temperature_c     °C          outdoor_dry_bulb_temperature                      −60..60
outdoor_humidity_pct      %           outdoor_relative_humidity                         0..100
diffuse_solar_w_m2        W/m²        diffuse_solar_irradiance                          0..1400
direct_solar_w_m2         W/m²        direct_solar_irradiance                           0..1400
carbon_kg_per_kwh         kg CO₂/kWh  carbon_intensity                                  0..5
load_kwh                  kWh         non_shiftable_load (the house without battery/PV) ≥ 0
pv_kwh                    kWh         solar_generation                                  ≥ 0
soc                       fraction    electrical_storage_soc                            0..1
net_kwh                   kWh         net_electricity_consumption (grid import − export) any
price_per_kwh             $/kWh       electricity_pricing                               −10..10
========================  ==========  ================================================  =========

``net_kwh`` may be left out when ``battery_kwh`` (energy into the battery during the hour, negative
when it discharged) is given: then net = load − pv + battery. Forecasts are the same field with
``_6h``, ``_12h`` or ``_24h`` appended (``price_per_kwh_6h``: the price 6 hours ahead, as in
CityLearn's ``electricity_pricing_predicted_6h``), for the four weather fields and the price. A
home gets them from its tariff (prices are usually known a day ahead) and a weather service. Those
it does not have are filled by ``forecasts="persistence"`` (the default): the forecast is the
current value, which for the 24 h forecasts is daily persistence (same hour tomorrow = now);
``forecasts="require"`` makes a missing forecast an error instead.

What a field is needed for depends on the served bundle: with `ServedInputs` (what ``GET
/v1/models/{name}`` says the bundle reads), an observation it does not read whose field is absent
gets the bundle's neutral value; one it reads is never filled. Homes with a profile send the home
contract instead (`clients.home.profile`: percent SoC, numeric strings, declared tariffs).

Every missing, non-numeric, non-finite or out-of-range value raises `ReadingError` naming the field;
its message shows at most `MAX_SHOWN_CHARS` of a bad value, so a hostile reading cannot make a huge
error message or log line.
"""

from __future__ import annotations

import math
import reprlib
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, date, datetime, timedelta, tzinfo
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from clients.sim.citylearn_data import OBSERVATION_NAMES

ForecastFill = Literal["persistence", "require"]
FORECAST_HORIZONS_H = (6, 12, 24)
HOLIDAY_DAY_TYPE = 8
HOURS_PER_DAY = 24
ONE_HOUR = timedelta(hours=1)
MAX_SHOWN_CHARS = 80
"""Longest value, or field name, that an error message shows (longer ones are cut with ...)."""
MAX_MESSAGE_CHARS = 1000
"""Longest `ReadingError` message: the error topic and the log get at most this much of one."""


def _make_repr() -> reprlib.Repr:
    shown = reprlib.Repr()  # bounded by size and depth: no huge or recursive repr of a payload
    shown.maxstring = shown.maxother = shown.maxlong = MAX_SHOWN_CHARS
    shown.maxlevel = 3
    return shown


_REPR = _make_repr()


def shown(value: Any) -> str:
    """`repr(value)`, cut to about `MAX_SHOWN_CHARS` (for error messages about untrusted input)."""
    try:
        text = _REPR.repr(value)
    except (ValueError, RecursionError):  # e.g. an int past Python's digit limit
        text = f"<{type(value).__name__}>"
    return clip(text, MAX_SHOWN_CHARS)


def clip(text: str, limit: int) -> str:
    """`text`, or its first `limit` characters followed by ``...`` and how many were left out."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text) - limit} more characters)"


class ReadingError(ValueError):
    """A reading is missing, malformed or out of range; `field` names it (None: the payload).

    The message is cut to `MAX_MESSAGE_CHARS` and the field name to `MAX_SHOWN_CHARS`: both go
    out on the error topic and into the log.
    """

    def __init__(self, field: str | None, message: str) -> None:
        super().__init__(clip(message, MAX_MESSAGE_CHARS))
        self.field = None if field is None else clip(field, MAX_SHOWN_CHARS)


@dataclass(frozen=True)
class Reading:
    """One reading field: its JSON name, the observation it becomes, unit and allowed range."""

    name: str
    observation: str
    unit: str
    low: float
    high: float
    forecast: bool = False
    """Whether the observation has 6/12/24 h forecasts (``<observation>_predicted_<h>h``)."""


READINGS: tuple[Reading, ...] = (
    Reading("outdoor_temperature_c", "outdoor_dry_bulb_temperature", "C", -60.0, 60.0, True),
    Reading("outdoor_humidity_pct", "outdoor_relative_humidity", "%", 0.0, 100.0, True),
    Reading("diffuse_solar_w_m2", "diffuse_solar_irradiance", "W/m2", 0.0, 1400.0, True),
    Reading("direct_solar_w_m2", "direct_solar_irradiance", "W/m2", 0.0, 1400.0, True),
    Reading("carbon_kg_per_kwh", "carbon_intensity", "kg_CO2/kWh", 0.0, 5.0),
    Reading("load_kwh", "non_shiftable_load", "kWh", 0.0, math.inf),
    Reading("pv_kwh", "solar_generation", "kWh", 0.0, math.inf),
    Reading("soc", "electrical_storage_soc", "", 0.0, 1.0),
    Reading("net_kwh", "net_electricity_consumption", "kWh", -math.inf, math.inf),
    Reading("price_per_kwh", "electricity_pricing", "$/kWh", -10.0, 10.0, True),
)
BATTERY_KWH = "battery_kwh"
"""Optional field: energy into the battery during the hour, used when `net_kwh` is absent."""


def forecast_field(reading: Reading, horizon_h: int) -> str:
    """The JSON name of a forecast, e.g. ``price_per_kwh_6h``."""
    return f"{reading.name}_{horizon_h}h"


def forecast_observation(reading: Reading, horizon_h: int) -> str:
    """The CityLearn name of a forecast, e.g. ``electricity_pricing_predicted_6h``."""
    return f"{reading.observation}_predicted_{horizon_h}h"


def _fields() -> dict[str, tuple[Reading, str]]:
    """Observation name → (reading, JSON field) for the 25 observations that readings carry."""
    fields = {}
    for reading in READINGS:
        fields[reading.observation] = (reading, reading.name)
        if reading.forecast:
            for horizon in FORECAST_HORIZONS_H:
                fields[forecast_observation(reading, horizon)] = (
                    reading,
                    forecast_field(reading, horizon),
                )
    return fields


_OBSERVATION_FIELDS = _fields()
OBSERVATION_FIELDS: dict[str, str] = {obs: field for obs, (_, field) in _OBSERVATION_FIELDS.items()}
"""Observation name → the reading field it is built from (all but the calendar)."""
_FIELD_READING = {field: reading for reading, field in _OBSERVATION_FIELDS.values()}
assert set(_OBSERVATION_FIELDS) | {"month", "day_type", "hour"} == set(OBSERVATION_NAMES)


def local_start(end: datetime, timezone: tzinfo | None = None) -> datetime:
    """The local start of the hour that ends at the aware datetime `end`.

    Raises:
        ReadingError: when that hour lies outside the years 1..9999 datetime can hold (field
            ``timestamp``), e.g. for ``0001-01-01T00:00:00+00:00``.
    """
    try:
        # Subtract in UTC: aware arithmetic is wall-clock, which names the wrong hour at DST.
        return (end.astimezone(UTC) - ONE_HOUR).astimezone(timezone or end.tzinfo)
    except OverflowError:
        raise ReadingError(
            "timestamp", f"timestamp {end.isoformat()} is outside the years 1..9999"
        ) from None


def calendar(
    timestamps: Sequence[datetime],
    *,
    holidays: Collection[date] = (),
    timezone: tzinfo | None = None,
) -> NDArray[np.int64]:
    """[T, 3] month, day_type, hour of the hours ending at `timestamps` (see the module docstring).

    Args:
        timestamps: aware datetimes, each on the hour.
        holidays: local dates whose hours get day_type 8.
        timezone: the home's zone; None keeps each timestamp's own offset.

    Raises:
        ReadingError: for a naive timestamp or one not on the hour (field ``timestamp``).
    """
    rows = np.empty((len(timestamps), 3), dtype=np.int64)
    for i, end in enumerate(timestamps):
        if end.tzinfo is None or end.utcoffset() is None:
            raise ReadingError("timestamp", f"timestamp {end.isoformat()} has no time zone")
        if (end.minute, end.second, end.microsecond) != (0, 0, 0):
            raise ReadingError(
                "timestamp", f"timestamp {end.isoformat()} is not on the hour (hh:00:00)"
            )
        start = local_start(end, timezone)
        day_type = HOLIDAY_DAY_TYPE if start.date() in holidays else start.isoweekday()
        rows[i] = (start.month, day_type, start.hour + 1)
    return rows


def _column(readings: Mapping[str, ArrayLike], name: str, rows: int) -> NDArray[np.float64]:
    """The float64 column of field `name`, checked to be numeric, finite and in range."""
    values = readings[name]
    reading = _FIELD_READING.get(name)  # None for battery_kwh: any finite value
    # One reading's number is checked without numpy's per-call cost (a fleet bridge builds
    # thousands of observations a second); out of range, the general path says why.
    if (
        rows == 1
        and type(values) is float
        and math.isfinite(values)
        and (reading is None or reading.low <= values <= reading.high)
    ):
        return np.array([values])
    try:
        column = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ReadingError(name, f"reading {name!r} = {shown(values)} is not a number") from None
    if column.shape != (rows,):
        raise ReadingError(name, f"reading {name!r} has {column.size} values, expected {rows}")
    bad = ~np.isfinite(column)
    if reading is not None:
        bad |= (column < reading.low) | (column > reading.high)
    if np.any(bad):
        row = int(np.argmax(bad))
        where = "" if rows == 1 else f" (row {row})"
        value = float(column[row])
        if not math.isfinite(value):
            raise ReadingError(name, f"reading {name!r} = {value}{where} is not a finite number")
        assert reading is not None  # only ranged fields can fail with a finite value
        allowed = f"{reading.low:g}..{reading.high:g} {reading.unit}".rstrip()
        raise ReadingError(name, f"reading {name!r} = {value:g}{where} is outside {allowed}")
    return column


def build_observations(
    readings: Mapping[str, ArrayLike],
    timestamps: Sequence[datetime],
    *,
    holidays: Collection[date] = (),
    timezone: tzinfo | None = None,
    forecasts: ForecastFill = "persistence",
    inputs: ServedInputs | None = None,
) -> NDArray[np.float32]:
    """[T, 28] observations in CityLearn's order from T hours of readings given as columns.

    Args:
        readings: field name → T values (the module table; `holiday` is given via `holidays`).
        timestamps: T aware datetimes, the end of each hour.
        holidays: local dates with day_type 8.
        timezone: the home's zone; None keeps each timestamp's own offset.
        forecasts: how missing forecasts are filled (see the module docstring).
        inputs: what the served bundle reads; an observation it does not read whose field is
            absent gets its neutral value. None: it reads all 28, every field is needed.

    Raises:
        ReadingError: naming the first missing or bad field.
    """
    rows = len(timestamps)
    columns = dict(readings)
    if "net_kwh" not in columns and BATTERY_KWH in columns:
        load, pv = (_column(columns, n, rows) for n in ("load_kwh", "pv_kwh"))
        columns["net_kwh"] = load - pv + _column(columns, BATTERY_KWH, rows)
    obs = np.empty((rows, len(OBSERVATION_NAMES)), dtype=np.float32)
    obs[:, :3] = calendar(timestamps, holidays=holidays, timezone=timezone)
    for index, name in enumerate(OBSERVATION_NAMES[3:], start=3):
        reading, field = _OBSERVATION_FIELDS[name]
        if field not in columns and inputs is not None and name not in inputs.required:
            obs[:, index] = inputs.neutral  # the served graphs never read it (design §2)
            continue
        if field not in columns and field != reading.name and forecasts == "persistence":
            field = reading.name  # a forecast the home lacks: persistence of the current value
        if field not in columns:
            hint = " (or battery_kwh)" if field == "net_kwh" else ""
            reads = "" if inputs is None else f"; the served model reads {name}"
            raise ReadingError(field, f"reading {field!r}{hint} is missing{reads}")
        obs[:, index] = _column(columns, field, rows)
    return obs


def number(value: Any, name: str, *, strings: bool = False) -> float:
    """A JSON value that must be a number: not a bool or null, nor a string unless `strings`
    (then a numeric string such as ``"2.5"``, what Home Assistant states are, is read)."""
    if strings and isinstance(value, str):
        try:
            if len(value) > MAX_SHOWN_CHARS:  # no number is this long; float() would still try
                raise ValueError(value)
            return float(value.strip())
        except ValueError:
            raise ReadingError(
                name, f"reading {shown(name)} = {shown(value)} is not a number"
            ) from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ReadingError(name, f"reading {shown(name)} = {shown(value)} is not a number")
    try:
        return float(value)
    except OverflowError:  # an int past float's range (1e308)
        raise ReadingError(name, f"reading {shown(name)} = {shown(value)} is too large") from None


def _scalar(reading: Mapping[str, Any], name: str, strings: bool = False) -> float:
    """Field `name` of `reading` as a number (`number`)."""
    return number(reading[name], name, strings=strings)


def parse_timestamp(value: Any) -> datetime:
    """An ISO 8601 timestamp with a UTC offset (``2023-01-01T13:00:00+01:00`` or ``...Z``)."""
    if value is None:
        raise ReadingError("timestamp", "reading 'timestamp' is missing")
    if isinstance(value, datetime):
        stamp = value
    elif isinstance(value, str):
        try:
            stamp = datetime.fromisoformat(value)
        except ValueError:
            raise ReadingError("timestamp", f"timestamp {shown(value)} is not ISO 8601") from None
    else:
        raise ReadingError("timestamp", f"timestamp {shown(value)} is not an ISO 8601 string")
    if stamp.tzinfo is None:
        raise ReadingError("timestamp", f"timestamp {shown(value)} has no time zone offset")
    return stamp


def build_observation(
    reading: Mapping[str, Any],
    *,
    holidays: Collection[date] = (),
    timezone: tzinfo | None = None,
    forecasts: ForecastFill = "persistence",
    inputs: ServedInputs | None = None,
) -> NDArray[np.float32]:
    """[28] observation from one reading as decoded from JSON (see `build_observations`).

    This is the 28-observation reading format (numbers only); a home with a profile sends the
    home contract instead (`clients.home.profile.home_observation`).

    Raises:
        ReadingError: naming the missing or bad field (a string where a number belongs included).
    """
    stamp, days, _ = reading_hour(reading, holidays, timezone)
    numeric = {k: _scalar(reading, k) for k in reading if k not in NOT_COLUMNS}
    return build_observations(
        numeric, [stamp], holidays=days, timezone=timezone, forecasts=forecasts, inputs=inputs
    )[0]


NOT_COLUMNS = ("timestamp", "holiday")
"""Reading fields that are not numeric columns."""


def reading_hour(
    reading: Mapping[str, Any], holidays: Collection[date], timezone: tzinfo | None
) -> tuple[datetime, set[date], datetime]:
    """A reading's timestamp, its holidays (with `holiday`'s day) and its hour's local start.

    Raises:
        ReadingError: for a missing or bad ``timestamp`` or ``holiday``.
    """
    stamp = parse_timestamp(reading.get("timestamp"))
    holiday = reading.get("holiday", False)
    if not isinstance(holiday, bool):
        raise ReadingError("holiday", f"reading 'holiday' = {shown(holiday)} is not true or false")
    start = local_start(stamp, timezone)
    return stamp, set(holidays) | ({start.date()} if holiday else set()), start


@dataclass(frozen=True)
class ServedInputs:
    """What the served bundle reads: ``GET /v1/models/{name}``'s ``inputs`` (design §2).

    An observation outside `required` is never read by the bundle's graphs; a home that lacks its
    field gets `neutral` there, the value the service itself would fill in.
    """

    required: frozenset[str]
    neutral: float = 0.0

    @classmethod
    def from_description(cls, inputs: Any) -> ServedInputs:
        """From the description's ``inputs`` object; ValueError if it is not one."""
        if not isinstance(inputs, Mapping):
            raise ValueError("the model description has no inputs object")
        required, neutral = inputs.get("required"), inputs.get("neutral", 0.0)
        if not isinstance(required, list) or not set(map(type, required)) <= {str}:
            raise ValueError("the model description's inputs.required is not a list of names")
        if isinstance(neutral, bool) or not isinstance(neutral, int | float):
            raise ValueError("the model description's inputs.neutral is not a number")
        unknown = sorted(set(required) - set(OBSERVATION_NAMES))
        if unknown:
            raise ValueError(f"the served model reads observations readings cannot give: {unknown}")
        return cls(frozenset(required), float(neutral))

    def fields(self) -> list[str]:
        """The reading fields of the observations the bundle reads (not counting forecasts,
        which persistence fills), in table order."""
        return [r.name for r in READINGS if r.observation in self.required]


def observation_dict(observation: ArrayLike) -> dict[str, float]:
    """The by-name form of a [28] observation (what `/act` accepts as an object)."""
    values = np.asarray(observation, dtype=np.float64).reshape(-1)
    if values.shape != (len(OBSERVATION_NAMES),):
        raise ValueError(f"observation has {values.size} values; expected {len(OBSERVATION_NAMES)}")
    return dict(zip(OBSERVATION_NAMES, values.tolist(), strict=True))
