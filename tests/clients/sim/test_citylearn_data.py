"""The vendored CityLearn 2022 data: integrity, typed arrays, and clear errors for bad files."""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from clients.sim.citylearn_data import (
    NUM_BUILDINGS,
    NUM_ROWS,
    OBSERVATION_NAMES,
    OBSERVATION_UNITS,
    SHARED_OBSERVATIONS,
    STATE_OBSERVATIONS,
    DataError,
    data_root,
    load_building,
    load_schema,
    verify_checksums,
)


@pytest.fixture
def data_copy(tmp_path: Path) -> Path:
    """A writable copy of the vendored data directory."""
    root = tmp_path / "data"
    shutil.copytree(str(data_root()), root)
    return root


def rewrite(root: Path, name: str, edit: object) -> None:
    """Replace the text of `name` (stored gzipped) by `edit(text)`."""
    path = root / f"{name}.gz"
    text = gzip.decompress(path.read_bytes()).decode()
    path.write_bytes(gzip.compress(edit(text).encode()))  # type: ignore[operator]


def test_vendored_files_match_their_recorded_hashes() -> None:
    verify_checksums()
    listed = (data_root() / "SHA256SUMS").read_text().split()[1::2]
    assert len(listed) == NUM_BUILDINGS + 4  # buildings, weather, pricing, carbon, schema
    assert (data_root() / "LICENSE").read_text().startswith("MIT License")


def test_checksum_mismatch_names_the_file(data_copy: Path) -> None:
    rewrite(data_copy, "pricing.csv", lambda text: text.replace("0.22", "0.23", 1))
    with pytest.raises(DataError, match=r"pricing\.csv\.gz: sha256"):
        verify_checksums(data_copy)


def test_observation_metadata() -> None:
    assert len(OBSERVATION_NAMES) == len(OBSERVATION_UNITS) == 28
    active = [k for k, v in load_schema()["observations"].items() if v["active"]]
    assert tuple(active) == OBSERVATION_NAMES
    assert "carbon_intensity" in SHARED_OBSERVATIONS
    assert "electricity_pricing" not in SHARED_OBSERVATIONS
    assert set(STATE_OBSERVATIONS) <= set(OBSERVATION_NAMES)


@pytest.mark.parametrize("building", range(1, NUM_BUILDINGS + 1))
def test_every_building_loads_typed_arrays(building: int) -> None:
    data = load_building(building)
    assert data.building == building
    for name in OBSERVATION_NAMES:
        if name in STATE_OBSERVATIONS:
            continue
        series = data.series[name]
        assert series.shape == (NUM_ROWS,)
        assert series.dtype == (np.int64 if name in ("month", "day_type", "hour") else np.float32)
        assert not series.flags.writeable
    assert data.battery.capacity_kwh == 6.4 and data.battery.nominal_power_kw == 5.0
    assert data.pv_nominal_power_kw in (4.0, 5.0)


def test_pv_generation_is_nominal_power_times_inverter_output() -> None:
    data = load_building(4)  # 5 kW of PV
    expected = data.series["solar_generation_w_per_kw"] * np.float32(5.0) / np.float32(1000.0)
    np.testing.assert_array_equal(data.solar_generation_kwh, expected)
    assert data.solar_generation_kwh.max() > 3.0


def test_first_row_is_the_last_hour_of_july() -> None:
    data = load_building(1)
    assert (data.series["month"][0], data.series["hour"][0]) == (7, 24)
    assert (data.series["month"][1], data.series["hour"][1]) == (8, 1)
    assert data.non_shiftable_load_kwh[0] == np.float32(2.2758)


@pytest.mark.parametrize("bad", [0, 18, -3, True, "6"])
def test_unknown_building_is_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="building"):
        load_building(bad)  # type: ignore[arg-type]


def test_missing_file_is_named(data_copy: Path) -> None:
    (data_copy / "weather.csv.gz").unlink()
    with pytest.raises(DataError, match=r"weather\.csv\.gz: missing"):
        load_building(1, data_copy)


def test_not_gzip_is_named(data_copy: Path) -> None:
    (data_copy / "Building_2.csv.gz").write_bytes(b"Month,Hour\n")
    with pytest.raises(DataError, match=r"Building_2\.csv\.gz: not a readable gzip"):
        load_building(2, data_copy)


def test_wrong_header_is_named(data_copy: Path) -> None:
    rewrite(data_copy, "Building_3.csv", lambda text: text.replace("Month", "Monat", 1))
    with pytest.raises(DataError, match=r"Building_3\.csv\.gz: header"):
        load_building(3, data_copy)


def test_bad_number_is_named_with_row_and_column(data_copy: Path) -> None:
    def corrupt(text: str) -> str:
        lines = text.splitlines()
        lines[5] = "x" + lines[5][3:]
        return "\n".join(lines) + "\n"

    rewrite(data_copy, "carbon_intensity.csv", corrupt)
    with pytest.raises(DataError, match=r"carbon_intensity\.csv\.gz: row 6, column 'kg_CO2/kWh'"):
        load_building(1, data_copy)


def test_missing_rows_are_named(data_copy: Path) -> None:
    rewrite(data_copy, "pricing.csv", lambda text: "\n".join(text.splitlines()[:-2]) + "\n")
    with pytest.raises(DataError, match=r"pricing\.csv\.gz: 8758 data rows, expected 8760"):
        load_building(1, data_copy)


def test_non_finite_value_is_named(data_copy: Path) -> None:
    rewrite(data_copy, "Building_5.csv", lambda text: text.replace(",0.0\n", ",nan\n", 1))
    with pytest.raises(DataError, match=r"Building_5\.csv\.gz: row \d+, column 'Solar"):
        load_building(5, data_copy)


def test_thermal_loads_are_refused(data_copy: Path) -> None:
    rewrite(data_copy, "Building_1.csv", lambda text: text.replace(",0,0,0,", ",0,1.5,0,", 1))
    with pytest.raises(DataError, match=r"Building_1\.csv\.gz: column for cooling_demand"):
        load_building(1, data_copy)


def test_bad_schema_is_named(data_copy: Path) -> None:
    def drop_observation(text: str) -> str:
        schema = json.loads(text)
        schema["observations"]["hour"]["active"] = False
        return json.dumps(schema)

    rewrite(data_copy, "schema.json", drop_observation)
    with pytest.raises(DataError, match=r"schema\.json\.gz: active observations"):
        load_building(1, data_copy)
    rewrite(data_copy, "schema.json", lambda text: text[:-10])
    with pytest.raises(DataError, match=r"schema\.json\.gz: not valid JSON"):
        load_schema(data_copy)
