"""A graph whose output shape is not the manifest's: refused at load, or a clear 503 when serving.

The bad graphs are built with ``onnx.helper``: ``sigma`` is declared ``[batch, N, 1]`` but sliced
to ``[b, N, k]`` with a ``k`` computed from the data, so neither onnxruntime's shape inference nor
the graph checks of `service.runtime` can see it before a run (issue 28, item 9).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import httpx
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from bundles.manifest import BundleError
from bundles.stacked import IR_VERSION, OPSET
from service.registry import Registry
from service.runtime import EnsembleRuntime, ModelOutputError, PredictCall
from tests.server_process import serve_process
from tests.service_fixtures import build_test_bundle

MEMBERS = 2
OBS_DIM = 3
WIDE = 500.0
"""A first observation above :data:`_THRESHOLD` makes the data-dependent graph's σ ``[b, N, 2]``."""
_THRESHOLD = 100.0


def _sigma_graph(wide_when: str, *, fail: bool = False) -> onnx.ModelProto:
    """Ensemble graph: action ``tanh(x W)``, σ ``exp(x W)``, σ's last axis 2 wide ``wide_when``.

    With ``fail``, σ is instead the product of two slices that are ``[b, N, 1]`` each normally
    and ``[b, N, 2]`` by ``[b, N, 3]`` ``wide_when``, which onnxruntime cannot broadcast: the run
    fails.

    ``wide_when``: ``"always"`` (some first observation is above −3.4e38: any finite one, but
    onnxruntime cannot fold that), ``"two_rows"`` (the batch has exactly 2 rows: a lone
    observation, which the runtime runs as two) or ``"large_input"`` (some first observation
    above 100).
    """
    weights = helper.make_tensor(
        "W", TensorProto.FLOAT, [OBS_DIM, MEMBERS], np.linspace(-0.5, 0.5, OBS_DIM * MEMBERS)
    )
    constants = [
        weights,
        helper.make_tensor("axis2", TensorProto.INT64, [1], [2]),
        helper.make_tensor("zero", TensorProto.INT64, [1], [0]),
        helper.make_tensor("one", TensorProto.INT64, [1], [1]),
        helper.make_tensor("two_rows", TensorProto.INT64, [1], [2]),
        helper.make_tensor(
            "threshold", TensorProto.FLOAT, [], [-3.4e38 if wide_when == "always" else _THRESHOLD]
        ),
    ]
    nodes = [
        helper.make_node("MatMul", ["observation", "W"], ["xw"]),
        helper.make_node("Unsqueeze", ["xw", "axis2"], ["xw3"]),
        helper.make_node("Tanh", ["xw3"], ["action"]),
        helper.make_node("Exp", ["xw3"], ["sigma1"]),
        helper.make_node("Concat", ["sigma1", "sigma1", "sigma1"], ["sigma3"], axis=2),
    ]
    if wide_when in ("always", "large_input"):
        nodes += [
            helper.make_node("Gather", ["observation", "zero"], ["first"], axis=1),
            helper.make_node("ReduceMax", ["first"], ["largest"], keepdims=0),
            helper.make_node("Greater", ["largest", "threshold"], ["wide"]),
        ]
    else:
        nodes += [
            helper.make_node("Shape", ["observation"], ["shape"], start=0, end=1),
            helper.make_node("Equal", ["shape", "two_rows"], ["wide1"]),
            helper.make_node("Squeeze", ["wide1"], ["wide"]),
        ]
    nodes += [
        helper.make_node("Cast", ["wide"], ["extra"], to=TensorProto.INT64),
        helper.make_node("Add", ["one", "extra"], ["width"]),
        helper.make_node("Slice", ["sigma3", "zero", "width", "axis2"], ["sliced"]),
    ]
    if fail:
        nodes += [
            helper.make_node("Add", ["width", "extra"], ["width_b"]),
            helper.make_node("Slice", ["sigma3", "zero", "width_b", "axis2"], ["sliced_b"]),
            helper.make_node("Mul", ["sliced", "sliced_b"], ["sigma"]),
        ]
    else:
        nodes.append(helper.make_node("Identity", ["sliced"], ["sigma"]))
    graph = helper.make_graph(
        nodes,
        "bad_sigma",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["batch", OBS_DIM])],
        [
            helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", MEMBERS, 1]),
            helper.make_tensor_value_info("sigma", TensorProto.FLOAT, ["batch", MEMBERS, 1]),
        ],
        initializer=constants,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    return model


def _bad_bundle(repo: Path, name: str, wide_when: str, *, fail: bool = False) -> Path:
    """A valid test bundle whose ensemble.onnx is :func:`_sigma_graph`, the manifest re-signed."""
    bundle = build_test_bundle(repo, name, members=MEMBERS, obs_dim=OBS_DIM)
    model_bytes = _sigma_graph(wide_when, fail=fail).SerializeToString()
    (bundle / "ensemble.onnx").write_bytes(model_bytes)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["files"]["ensemble.onnx"] = hashlib.sha256(model_bytes).hexdigest()
    (bundle / "manifest.json").write_text(json.dumps(manifest))
    return bundle


@pytest.mark.parametrize("wide_when", ["always", "two_rows"])
def test_a_wrongly_shaped_sigma_is_refused_at_load(tmp_path: Path, wide_when: str) -> None:
    bundle = _bad_bundle(tmp_path, "bad", wide_when)
    with pytest.raises(BundleError, match=r"ensemble.onnx output 'sigma' has shape \[\d, 2, 2\]"):
        EnsembleRuntime(bundle).load()
    registry = Registry(tmp_path)
    registry.load_all()
    assert not registry.ready and registry.names() == []
    (problem,) = registry.readiness_problems()
    assert problem.startswith("bad: test inference of ") and "the manifest implies" in problem


def test_the_probe_bundle_graph_is_right_for_ordinary_inputs(tmp_path: Path) -> None:
    # The graph of the serving test below loads and answers: only large inputs break it.
    runtime = EnsembleRuntime(_bad_bundle(tmp_path, "late", "large_input"))
    runtime.load()
    outputs = runtime.infer(np.ones((4, OBS_DIM), np.float32))
    assert outputs.sigma is not None and outputs.sigma.shape == (4, MEMBERS, 1)


def test_a_graph_run_that_fails_is_a_model_output_error(tmp_path: Path) -> None:
    runtime = EnsembleRuntime(_bad_bundle(tmp_path, "broken", "large_input", fail=True))
    runtime.load()
    assert (
        runtime.predict(np.ones((2, OBS_DIM), np.float32), "mean", None).outputs.sigma is not None
    )
    wide = np.full((2, OBS_DIM), WIDE, np.float32)
    with pytest.raises(ModelOutputError, match=r"^ensemble.onnx failed to run: "):
        runtime.predict(wide, "mean", None)
    with pytest.raises(ModelOutputError, match=r"^ensemble.onnx failed to run: "):
        runtime.predict_many([PredictCall(wide, "mean", None)])


def _v2_body(observation: list[float]) -> dict[str, object]:
    tensor = {"name": "observation", "datatype": "FP32", "shape": [1, OBS_DIM]}
    return {"inputs": [{**tensor, "data": observation}]}


def test_a_graph_that_breaks_at_serving_time_is_a_503_without_traceback(tmp_path: Path) -> None:
    repo = tmp_path / "models"
    _bad_bundle(repo, "late", "large_input")  # a wrongly shaped σ for large inputs
    _bad_bundle(repo, "broken", "large_input", fail=True)  # a failed run for large inputs
    ordinary, wide = [1.0, 2.0, 3.0], [WIDE, 2.0, 3.0]
    with serve_process(tmp_path / "server.log", {"CHORUS_MODEL_DIR": str(repo)}) as server:
        url = server.url
        answers = {}
        for name in ("late", "broken"):
            answers[name] = httpx.post(
                f"{url}/v1/models/{name}/act", json={"observation": ordinary}
            )
            assert answers[name].status_code == 200, answers[name].text
        reasons = {"late": "output 'sigma' has shape [", "broken": "failed to run"}
        calls = [
            (name, path, body)
            for name in reasons
            for path, body in (
                (f"/v1/models/{name}/act", {"observation": wide}),
                (f"/v1/models/{name}/act/batch", {"observations": [wide] * 3}),  # micro-batched
                (f"/v1/models/{name}/act/batch", {"observations": [wide] * 200}),  # big: thread
                (f"/v2/models/{name}/infer", _v2_body(wide)),
            )
        ]
        for name, path, body in calls:
            response = httpx.post(f"{url}{path}", json=body, timeout=30.0)
            assert response.status_code == 503, (path, response.status_code, response.text)
            assert response.headers["Chorus-Error-Code"] == "model_error"
            error = response.json()["error"]
            message = error if path.startswith("/v2") else error["message"]
            assert f"model {name!r} version " in message and reasons[name] in message, message
        # The server still answers ordinary observations.
        for name in ("late", "broken"):
            again = httpx.post(f"{url}/v1/models/{name}/act", json={"observation": ordinary})
            assert again.status_code == 200 and again.json() == answers[name].json()
        assert server.stop(timeout_s=15.0) is not None
        log = server.log()
    # Every line is the service's JSON (no traceback, no onnxruntime line of its own).
    records = [json.loads(line) for line in log.splitlines()]
    failures = [r for r in records if r.get("msg") == "model failed to answer"]
    assert sorted(f["model"] for f in failures) == sorted(name for name, _, _ in calls)
