"""The embedded ``home`` bundle: what it reads, that its committed command rebuilds it, and that it
plans with a request's context (issue #29, item 1)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bundles.manifest import PRICE_PLANNER_FILE, read_manifest
from bundles.planning import DeficitChain, PlannerFile
from clients.sim.sdp import default_policy
from tests import REPO_ROOT
from trainer.price_planner_export import main

HOME = REPO_ROOT / "service" / "models" / "home"
COMMAND = [
    str(REPO_ROOT / "service" / "models" / "sdp"),
    "--fit-buildings",
    "1",
    "2",
    "3",
    "4",
    "5",
    "--blend",
    "1.0",
    "--no-price-observation",
    "--version",
    "2026-12-24.1",
]
"""service/models/README.md's command, OUT left out."""


def test_the_home_bundle_reads_only_the_required_home_readings() -> None:
    manifest = read_manifest(HOME)
    assert manifest.inputs.required == [
        "hour",
        "non_shiftable_load",
        "solar_generation",
        "electrical_storage_soc",
    ]
    assert manifest.price_planner is not None
    assert manifest.price_planner.price_observation is None
    assert manifest.price_planner.blend == 1.0


def test_its_chain_is_the_default_policys() -> None:
    planner = PlannerFile.from_bytes((HOME / PRICE_PLANNER_FILE).read_bytes())
    chain = DeficitChain.from_policy(default_policy())
    assert np.array_equal(planner.chain.next_deficit_kwh, chain.next_deficit_kwh)
    assert np.array_equal(planner.chain.deficit_edges_kwh, chain.deficit_edges_kwh)


def test_the_committed_command_writes_the_committed_bytes(tmp_path: Path) -> None:
    out = tmp_path / "home"
    assert main([COMMAND[0], str(out), *COMMAND[1:]]) == 0
    written = {p.name: p.read_bytes() for p in out.iterdir()}
    assert written == {p.name: p.read_bytes() for p in HOME.iterdir()}
