"""Bundles declare the observations they read (`Manifest.inputs`), and the service holds a by-name
observation to them: the required names must be given, the unread ones may be left out and are
filled with a neutral value that cannot change the answer (design §2 "Inputs", §3)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bundles.manifest import NEUTRAL_INPUT, Manifest, read_manifest
from clients.sim.citylearn_data import OBSERVATION_NAMES
from service.runtime import EnsembleRuntime
from tests import REPO_ROOT
from tests.service_fixtures import running_server

MODELS = REPO_ROOT / "service" / "models"
SDP_READS = ["hour", "non_shiftable_load", "solar_generation", "electrical_storage_soc"]
# A reading of a sunny hour: the 28 observations in CityLearn's order.
FULL = dict(zip(OBSERVATION_NAMES, [
    3.0, 2.0, 13.0, 18.5, 20.1, 15.2, 12.0, 55.0, 50.0, 60.0, 70.0, 210.0, 180.0, 0.0, 190.0,
    640.0, 500.0, 0.0, 600.0, 0.21, 1.25, 2.75, 0.4, -1.5, 0.22, 0.35, 0.22, 0.22,
], strict=True))  # fmt: skip


def _manifest(name: str) -> Manifest:
    return read_manifest(MODELS / name)


def test_every_embedded_manifest_loads_and_declares_its_inputs() -> None:
    """Old manifests load unchanged; what they read follows from what they record."""
    expected_unread = {
        "sdp": [n for n in OBSERVATION_NAMES if n not in SDP_READS],
        "pooled": ["month", "day_type"],
        "heterogeneous": ["month", "day_type"],
        "default": [],  # its planner.onnx records no inputs: it may read every observation
        "gated": [],  # format 1: every member reads every observation
    }
    for name, unread in expected_unread.items():
        inputs = _manifest(name).inputs
        assert inputs.unread == unread, name
        assert inputs.required == [n for n in OBSERVATION_NAMES if n not in unread], name
        assert inputs.neutral == NEUTRAL_INPUT == 0.0
    assert _manifest("sdp").inputs.required == SDP_READS


def test_a_format_2_bundle_with_gating_reads_everything() -> None:
    raw = json.loads((MODELS / "sdp" / "manifest.json").read_text())
    raw["files"]["gating.onnx"] = "0" * 64
    assert Manifest.model_validate(raw).inputs.unread == []
    without = Manifest.model_validate(json.loads((MODELS / "sdp" / "manifest.json").read_text()))
    assert len(without.inputs.unread) == 24


def _runtime(name: str) -> EnsembleRuntime:
    runtime = EnsembleRuntime(MODELS / name)
    runtime.load()
    return runtime


@pytest.fixture(scope="module")
def runtimes() -> dict[str, EnsembleRuntime]:
    return {name: _runtime(name) for name in ("sdp", "pooled", "heterogeneous")}


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.floats(-1e4, 1e4, allow_nan=False, width=32), min_size=len(FULL), max_size=len(FULL)
    )
)
def test_unread_observations_cannot_change_the_answer(
    runtimes: dict[str, EnsembleRuntime], values: list[float]
) -> None:
    """Whatever an unread column holds, every member's action (and σ) is the same, bit for bit."""
    for runtime in runtimes.values():
        manifest = runtime.manifest
        neutral = np.array([[FULL[n] for n in manifest.observation.names]], np.float32)
        for name in manifest.inputs.unread:
            neutral[0, manifest.observation_index[name]] = manifest.inputs.neutral
        other = neutral.copy()
        for name in manifest.inputs.unread:
            index = manifest.observation_index[name]
            other[0, index] = values[index]
        a, b = runtime.infer(neutral), runtime.infer(other)
        assert a.actions.tobytes() == b.actions.tobytes(), manifest.name
        assert (a.sigma is None) == (b.sigma is None)
        if a.sigma is not None and b.sigma is not None:
            assert a.sigma.tobytes() == b.sigma.tobytes(), manifest.name


def test_a_read_observation_does_change_the_answer(runtimes: dict[str, EnsembleRuntime]) -> None:
    """The check above can fail: the required columns do move the sdp member's action."""
    runtime = runtimes["sdp"]
    base = np.array([[FULL[n] for n in OBSERVATION_NAMES]], np.float32)
    actions = set()
    for soc in (0.0, 0.5, 1.0):
        base[0, OBSERVATION_NAMES.index("electrical_storage_soc")] = soc
        actions.add(runtime.infer(base).actions.tobytes())
    assert len(actions) > 1


@pytest.fixture(scope="module")
def home_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    """A real server over copies of the embedded ``sdp`` and ``default`` bundles (as shipped)."""
    from service.settings import Settings

    repo = tmp_path_factory.mktemp("models")
    for name in ("sdp", "default"):
        shutil.copytree(MODELS / name, repo / name)
    with (
        running_server(Settings(model_dir=repo)) as url,
        httpx.Client(base_url=url, timeout=10.0) as http,
    ):
        yield http


def test_the_home_default_serves_a_home_with_only_the_required_readings(
    home_server: httpx.Client,
) -> None:
    """Through the real server: the four names sdp reads give the bytes of the full 28-vector."""
    full = home_server.post(
        "/v1/models/sdp/act", json={"observation": [FULL[n] for n in OBSERVATION_NAMES]}
    )
    few = home_server.post(
        "/v1/models/sdp/act", json={"observation": {n: FULL[n] for n in SDP_READS}}
    )
    assert full.status_code == few.status_code == 200
    assert few.content == full.content
    for row in ({**FULL, "hour": 1.0}, {**FULL, "electrical_storage_soc": 0.9}):
        batch = home_server.post(
            "/v1/models/sdp/act/batch",
            json={"observations": [{n: row[n] for n in SDP_READS}, list(row.values())]},
        ).json()
        assert batch["actions"][0] == batch["actions"][1]


def test_a_missing_required_name_is_a_422_naming_it(home_server: httpx.Client) -> None:
    partial = {n: FULL[n] for n in SDP_READS if n != "solar_generation"}
    response = home_server.post("/v1/models/sdp/act", json={"observation": partial})
    assert response.status_code == 422
    message = response.json()["error"]["message"]
    assert "observation is missing 1 names the model reads: solar_generation" in message
    # default's planner records no inputs: it reads all 28, so the same four names are refused.
    few = {n: FULL[n] for n in SDP_READS}
    response = home_server.post("/v1/models/default/act", json={"observation": few})
    assert response.status_code == 422
    message = response.json()["error"]["message"]
    assert "is missing 24 names the model reads: month, day_type, outdoor_dry_bulb" in message
    assert "(12 more)" in message


def test_the_description_reports_the_inputs(home_server: httpx.Client) -> None:
    body = home_server.get("/v1/models/sdp").json()
    assert body["inputs"] == {
        "required": SDP_READS,
        "unread": [n for n in OBSERVATION_NAMES if n not in SDP_READS],
        "neutral": 0.0,
    }
    assert "inputs" not in body["manifest"]  # the manifest is the file's, unchanged
    from clients.client import ChorusClient

    with ChorusClient(str(home_server.base_url)) as client:
        assert client.model("sdp").inputs == body["inputs"]
    assert body["manifest"] == json.loads((MODELS / "sdp" / "manifest.json").read_text())
