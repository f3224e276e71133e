"""Protocol runner engines: Ray (a real local instance) trains the same runs as local processes."""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import sys
from pathlib import Path
from typing import Any

import pytest

from chorus.cli import main
from tests.trainer.test_protocol import TINY, TINY_MEMBERS
from trainer.zeroshot import engines, runs

TIMING_SUFFIX = "_seconds"
"""Record keys that measure wall time (``charts/pass_seconds``): the one thing engines change."""

needs_ray = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None,
    reason=f"Ray is not installed (the cluster extra: {engines.CLUSTER_EXTRA_HINT})",
)


def _payload(path: Path) -> dict[str, Any]:
    """A run's history.json without its timings."""
    payload = json.loads(path.read_text())
    payload["history"] = [
        {k: v for k, v in record.items() if not k.endswith(TIMING_SUFFIX)}
        for record in payload["history"]
    ]
    return payload


@needs_ray
def test_ray_engine_trains_the_local_runs_bit_for_bit_and_resumes(tmp_path: Path) -> None:
    import ray

    # Two waves: single and gated's diverse_0.4 (2 tasks at once), then gated over diverse_0.4.
    specs = runs.run_specs(["single", "gated"], [1], trials=1)
    gating = {runs.GATING_KEY: TINY_MEMBERS[runs.GATING_KEY]}
    local = runs.run_protocol(specs, TINY, tmp_path / "local", bases=gating)
    on_ray = runs.run_protocol(specs, TINY, tmp_path / "ray", jobs=2, bases=gating, engine="ray")
    assert not ray.is_initialized()  # the runner stopped the instance it started
    assert [p.relative_to(tmp_path / "ray") for p in on_ray] == [
        p.relative_to(tmp_path / "local") for p in local
    ]
    assert len(on_ray) == 3
    for ours, theirs in zip(local, on_ray, strict=True):
        assert _payload(theirs) == _payload(ours)  # same seeds, same records
    assert not list((tmp_path / "ray").rglob(runs.LOCK_NAME))
    assert not list((tmp_path / "ray").rglob("checkpoint.pt"))

    # A rerun on a Ray the caller started (and keeps): finished runs are skipped, a missing one
    # is trained again, to the same records.
    single = on_ray[0]
    assert single.parts[-4] == "single"
    kept = {p: p.stat().st_mtime_ns for p in on_ray[1:]}
    expected = _payload(single)
    single.unlink()
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        again = runs.run_protocol(specs, TINY, tmp_path / "ray", bases=gating, engine="ray")
        assert ray.is_initialized()
    finally:
        ray.shutdown()
    assert again == on_ray
    assert {p: p.stat().st_mtime_ns for p in on_ray[1:]} == kept
    assert _payload(single) == expected


def test_ray_engine_without_ray_names_the_cluster_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    hint = r"pip install 'chorus-ensembles\[cluster\]'"
    with pytest.raises(engines.EngineError, match=hint), engines.open_engine("ray"):
        pass


def test_engines_reject_unknown_names_and_a_ray_address_without_ray() -> None:
    with pytest.raises(ValueError, match="unknown engine"), engines.open_engine("dask"):
        pass
    with pytest.raises(ValueError, match="ray engine"), engines.open_engine("local", address="x"):
        pass


def test_locks_taken_on_another_host_are_respected(tmp_path: Path) -> None:
    directory = tmp_path / "run"
    directory.mkdir()
    lock = directory / runs.LOCK_NAME
    lock.write_text(f"999999999 {socket.gethostname()}-other")  # a pid of another host
    assert not runs.claim(directory)
    lock.write_text(f"999999999 {socket.gethostname()}")  # this host, process gone: stale
    assert runs.claim(directory)
    assert lock.read_text().split() == [str(os.getpid()), socket.gethostname()]


def test_evaluate_refuses_a_ray_address_without_the_ray_engine(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["evaluate", "--folds", "1", "--trials", "1", "--runs-dir", str(tmp_path)]
    assert main([*argv, "--ray-address", "auto"]) == 2
    assert "--ray-address needs --engine ray" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing trained
