"""The model-repository watcher and the file reads behind it (issue 28, items 4 and 5).

Item 4: a FIFO (or any other non-regular file) in a bundle is refused at once, never read, and no
file is read under the registry's write lock, so a real server with ``CHORUS_WATCH`` keeps
answering, reloads other bundles and stops on SIGTERM. Item 5: the fingerprint covers every file a
manifest may list (a graph written after its manifest is retried) and tells apart a symlink swap
between trees of equal sizes and mtimes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import onnx
import pytest

from bundles.manifest import (
    ENSEMBLE_FILE,
    GATING_FILE,
    MANIFEST_FILE,
    MAX_GRAPH_BYTES,
    MAX_MANIFEST_BYTES,
    PLANNER_FILE,
    BundleError,
)
from service.registry import Registry
from service.runtime import EnsembleRuntime
from service.settings import embedded_model_dir
from tests.server_process import serve_process
from tests.service_fixtures import build_test_bundle

ADMIN_KEY = "watch-admin"
_WAIT_S = 30.0
_STOP_S = 10.0
"""SIGTERM must end the server within this (it drains in milliseconds when nothing hangs)."""


def _wait_for(condition: Callable[[], bool], what: str, timeout_s: float = _WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def _load_within(bundle: Path, timeout_s: float = 10.0) -> BaseException | None:
    """`EnsembleRuntime(bundle).load()` in a thread: what it raised, or fail if it blocks."""
    outcome: list[BaseException | None] = []

    def load() -> None:
        try:
            EnsembleRuntime(bundle).load()
            outcome.append(None)
        except BaseException as exc:  # reported to the test thread
            outcome.append(exc)

    thread = threading.Thread(target=load, daemon=True)  # a blocked read must not hang pytest
    thread.start()
    thread.join(timeout_s)
    assert outcome, f"loading {bundle} blocked for {timeout_s} s"
    return outcome[0]


def _swap_in_fifo(path: Path) -> None:
    """Replace ``path`` by a FIFO of the same name in one rename."""
    fifo = path.with_name(path.name + ".fifo")
    os.mkfifo(fifo)
    os.replace(fifo, path)


@pytest.mark.parametrize("file_name", [MANIFEST_FILE, ENSEMBLE_FILE])
def test_a_fifo_is_refused_without_blocking(tmp_path: Path, file_name: str) -> None:
    bundle = build_test_bundle(tmp_path, "piped", members=2, obs_dim=3)
    _swap_in_fifo(bundle / file_name)
    error = _load_within(bundle)
    assert isinstance(error, BundleError), error
    assert f"{file_name} is not a regular file (a FIFO)" in str(error)


def test_directories_and_oversized_files_are_refused_unread(tmp_path: Path) -> None:
    bundle = build_test_bundle(tmp_path, "odd", members=2, obs_dim=3)
    (bundle / ENSEMBLE_FILE).unlink()
    (bundle / ENSEMBLE_FILE).mkdir()
    error = _load_within(bundle)
    assert isinstance(error, BundleError) and "not a regular file (a directory)" in str(error)
    (bundle / ENSEMBLE_FILE).rmdir()
    with (bundle / ENSEMBLE_FILE).open("wb") as sparse:  # sparse: no disk, no read
        sparse.truncate(MAX_GRAPH_BYTES + 1)
    error = _load_within(bundle)
    assert isinstance(error, BundleError), error
    assert f"{ENSEMBLE_FILE} has {MAX_GRAPH_BYTES + 1} bytes, more than the" in str(error)
    manifest = bundle / MANIFEST_FILE
    manifest.write_bytes(manifest.read_bytes() + b" " * MAX_MANIFEST_BYTES)
    error = _load_within(bundle)
    assert isinstance(error, BundleError) and "more than the" in str(error)


def test_a_fifo_neither_hangs_the_watching_server_nor_its_shutdown(tmp_path: Path) -> None:
    repo, staging = tmp_path / "models", tmp_path / "staging"
    build_test_bundle(repo, "steady", members=2, obs_dim=3, version="v1")
    build_test_bundle(repo, "updated", members=2, obs_dim=3, version="v1")
    env = {
        "CHORUS_MODEL_DIR": str(repo),
        "CHORUS_WATCH": "true",
        "CHORUS_WATCH_INTERVAL_S": "0.2",
        "CHORUS_ADMIN_KEYS": ADMIN_KEY,
    }
    with serve_process(tmp_path / "server.log", env) as server, httpx.Client(timeout=10) as client:
        url = server.url
        assert client.get(f"{url}/readyz").status_code == 200
        # A serving bundle's graph becomes a FIFO; two new bundles arrive with a FIFO manifest
        # and a FIFO graph (each built aside, then renamed in whole).
        _swap_in_fifo(repo / "steady" / ENSEMBLE_FILE)
        for name, fifo in (("piped_graph", ENSEMBLE_FILE), ("piped_manifest", MANIFEST_FILE)):
            _swap_in_fifo(build_test_bundle(staging, name, members=2, obs_dim=3) / fifo)
            os.rename(staging / name, repo / name)

        def refused() -> bool:
            return len(client.get(f"{url}/readyz").json()["problems"]) == 2

        _wait_for(refused, "/readyz to name both new bundles")
        readiness = client.get(f"{url}/readyz")
        assert readiness.status_code == 503
        # The open probe names the refused bundles; their reasons are in the server's log.
        problems = readiness.json()["problems"]
        assert {p.split(":")[0] for p in problems} == {"piped_graph", "piped_manifest"}
        assert server.log().count("is not a regular file (a FIFO)") >= 2
        # The old version of `steady` keeps serving; another bundle still hot-reloads.
        observation = {"observation": [0.1, 0.2, 0.3]}
        assert client.post(f"{url}/v1/models/steady/act", json=observation).status_code == 200
        build_test_bundle(repo, "updated", members=2, obs_dim=3, version="v2")

        def updated() -> bool:
            description = client.get(f"{url}/v1/models/updated").json()
            return bool(description["manifest"]["version"] == "v2")

        _wait_for(updated, "the watcher to reload `updated`")
        admin = {"Authorization": f"Bearer {ADMIN_KEY}"}
        reload = client.post(f"{url}/v1/models/piped_graph/reload", headers=admin)
        assert reload.status_code == 422 and "not a regular file" in reload.text
        assert client.post(f"{url}/v1/models/updated/reload", headers=admin).status_code == 200
        seconds = server.stop(timeout_s=_STOP_S)
    assert seconds is not None, f"SIGTERM did not stop the server within {_STOP_S} s"
    assert "Traceback" not in server.log()


def _rewritten_graph(path: Path) -> bytes:
    """The same graph with another doc string: new bytes and hash, the same answers."""
    model = onnx.load(str(path))
    model.doc_string = "rewritten (tests/service/test_watcher.py)"
    return model.SerializeToString()


@pytest.mark.parametrize(("bundle", "graph"), [("default", PLANNER_FILE), ("gated", GATING_FILE)])
def test_a_graph_written_after_its_manifest_is_retried(
    tmp_path: Path, bundle: str, graph: str
) -> None:
    shutil.copytree(embedded_model_dir() / bundle, tmp_path / bundle)
    registry = Registry(tmp_path)
    registry.load_all()
    old_version = registry.get(bundle).manifest.version
    new_graph = _rewritten_graph(tmp_path / bundle / graph)
    manifest = json.loads((tmp_path / bundle / MANIFEST_FILE).read_text())
    manifest["version"] = f"{old_version}.rewritten"
    manifest["files"][graph] = hashlib.sha256(new_graph).hexdigest()
    # The manifest first: the poll between the two writes sees a hash mismatch.
    (tmp_path / bundle / MANIFEST_FILE).write_text(json.dumps(manifest))
    assert registry.poll() == [(bundle, "failure")]
    assert registry.get(bundle).manifest.version == old_version
    assert registry.poll() == []  # unchanged files: not retried
    (tmp_path / bundle / graph).write_bytes(new_graph)
    assert registry.poll() == [(bundle, "success")]
    assert registry.get(bundle).manifest.version == f"{old_version}.rewritten"


def test_a_symlink_swap_between_equal_looking_trees_is_reloaded(tmp_path: Path) -> None:
    # Two trees of the same bundle: equal file names, sizes and mtimes; only the version differs.
    trees = [build_test_bundle(tmp_path / t, "swapped", version=t) for t in ("va", "vb")]
    files = sorted(p.name for p in trees[0].iterdir())
    assert files == sorted(p.name for p in trees[1].iterdir())
    for tree in trees:
        for name in files:
            os.utime(tree / name, ns=(1_700_000_000 * 10**9, 1_700_000_000 * 10**9))
    assert [(trees[1] / n).stat().st_size for n in files] == [
        (trees[0] / n).stat().st_size for n in files
    ]
    repo = tmp_path / "models"
    repo.mkdir()
    (repo / "swapped").symlink_to(trees[0], target_is_directory=True)
    registry = Registry(repo)
    registry.load_all()
    assert registry.get("swapped").manifest.version == "va"
    assert registry.poll() == []
    # The swap as a deployment tool does it: a new link renamed over the old one.
    (repo / ".swapped.next").symlink_to(trees[1], target_is_directory=True)
    os.replace(repo / ".swapped.next", repo / "swapped")
    assert registry.poll() == [("swapped", "success")]
    assert registry.get("swapped").manifest.version == "vb"
