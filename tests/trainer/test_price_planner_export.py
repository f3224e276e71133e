"""trainer.price_planner_export: a bundle given a price planner, and the writer's refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bundles.manifest import BundleError, read_files, read_manifest
from bundles.planning import DeficitChain, PlannerFile
from tests import REPO_ROOT
from trainer.price_planner_export import add_price_planner, main

MODELS = REPO_ROOT / "service" / "models"


def chain() -> DeficitChain:
    rng = np.random.default_rng(1)
    return DeficitChain(np.sort(rng.normal(0.5, 1.0, (24, 3, 4)), axis=2), np.array([0.0, 1.0]))


def test_the_copy_carries_a_hashed_planner_and_the_source_is_untouched(tmp_path: Path) -> None:
    before = {p.name: p.read_bytes() for p in (MODELS / "sdp").iterdir()}
    written = add_price_planner(MODELS / "sdp", tmp_path / "priced", PlannerFile(chain()), 0.5)
    assert {p.name: p.read_bytes() for p in (MODELS / "sdp").iterdir()} == before
    manifest = read_manifest(tmp_path / "priced")
    assert manifest == written and manifest.price_planner is not None
    assert manifest.price_planner.price_observation == "electricity_pricing"
    assert "price_planner.npz" in read_files(tmp_path / "priced", manifest)


def test_a_bundle_with_a_planner_gets_no_second(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="already has a planner"):
        add_price_planner(MODELS / "default", tmp_path / "x", PlannerFile(chain()), 0.5)


def test_a_chain_the_planner_refuses_is_not_written(tmp_path: Path) -> None:
    bad = DeficitChain(np.full((24, 3, 4), np.nan), np.array([0.0, 1.0]))
    with pytest.raises(BundleError, match="finite"):
        add_price_planner(MODELS / "sdp", tmp_path / "x", PlannerFile(bad), 0.5)
    assert not (tmp_path / "x").exists()


def test_a_manifest_listing_the_file_without_its_spec_is_refused(tmp_path: Path) -> None:
    add_price_planner(MODELS / "sdp", tmp_path / "priced", PlannerFile(chain()), 0.5)
    path = tmp_path / "priced" / "manifest.json"
    fields = json.loads(path.read_text())
    del fields["price_planner"]
    path.write_text(json.dumps(fields))
    with pytest.raises(
        BundleError, match=r"price_planner and files' price_planner\.npz go together"
    ):
        read_manifest(tmp_path / "priced")


@pytest.mark.parametrize(
    ("source", "out_exists", "message"),
    [("default", False, "already has a planner"), ("sdp", True, "exists; give a new directory")],
)
def test_the_command_refuses_in_one_line_before_fitting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], source: str, out_exists: bool, message: str
) -> None:
    out = tmp_path / "out"
    if out_exists:
        out.mkdir()
    assert main([str(MODELS / source), str(out)]) == 2
    error = capsys.readouterr().err
    assert message in error and error.count("\n") == 1


def test_the_price_planners_inputs_are_required_inputs(tmp_path: Path) -> None:
    """The sdp bundle's members read four observations; its price planner also reads the price
    a request without context plans with, so a by-name observation must give it."""
    add_price_planner(MODELS / "sdp", tmp_path / "priced", PlannerFile(chain()), 0.5)
    assert read_manifest(tmp_path / "priced").inputs.required == [
        "hour",
        "non_shiftable_load",
        "solar_generation",
        "electrical_storage_soc",
        "electricity_pricing",
    ]
