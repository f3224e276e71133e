"""Hot reload under load: no request fails, the version switches, a bad bundle never serves."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import httpx

from service.settings import Settings
from tests.service_fixtures import build_test_bundle, running_server

ADMIN = {"Authorization": "Bearer reload-admin"}
BODY = {"observation": [0.3] * 28}
WORKERS = 3
REQUESTS_PER_WORKER = 60
_WATCH_TIMEOUT_S = 20.0


def _hammer(url: str, seen: list[tuple[int, str]], errors: list[str]) -> None:
    with httpx.Client(base_url=url, timeout=10.0) as client:
        for _ in range(REQUESTS_PER_WORKER):
            response = client.post("/v1/models/hot/act", json=BODY)
            if response.status_code != 200:
                errors.append(f"{response.status_code} {response.text}")
                continue
            body = response.json()
            # The version answered and the member count must belong to the same bundle.
            seen.append((len(body["weights"]), body["model"]["version"]))


def test_reload_under_concurrent_requests(tmp_path: Path) -> None:
    build_test_bundle(tmp_path, "hot", members=2, seed=0, version="v1")
    settings = Settings(model_dir=tmp_path, admin_keys="reload-admin", access_log=False)
    with running_server(settings) as url:
        seen: list[tuple[int, str]] = []
        errors: list[str] = []
        threads = [
            threading.Thread(target=_hammer, args=(url, seen, errors)) for _ in range(WORKERS)
        ]
        for thread in threads:
            thread.start()
        while len(seen) < 20 and all(t.is_alive() for t in threads):
            time.sleep(0.01)
        build_test_bundle(tmp_path, "hot", members=5, seed=1, version="v2")
        reload = httpx.post(f"{url}/v1/models/hot/reload", headers=ADMIN, timeout=30.0)
        for thread in threads:
            thread.join(timeout=60.0)
        assert reload.status_code == 200, reload.text
        assert reload.json()["model"] == {"name": "hot", "version": "v2"}
        assert errors == []
        assert len(seen) == WORKERS * REQUESTS_PER_WORKER
        assert set(seen) == {(2, "v1"), (5, "v2")}  # both served, never a mix
        final = httpx.post(f"{url}/v1/models/hot/act", json=BODY).json()
        assert final["model"]["version"] == "v2"


def test_refused_reload_keeps_the_old_version(tmp_path: Path) -> None:
    build_test_bundle(tmp_path, "hot", members=2, version="v1")
    with running_server(Settings(model_dir=tmp_path, admin_keys="reload-admin")) as url:
        build_test_bundle(tmp_path, "hot", members=3, version="v2")
        (tmp_path / "hot" / "ensemble.onnx").write_bytes(b"truncated")
        refused = httpx.post(f"{url}/v1/models/hot/reload", headers=ADMIN)
        assert refused.status_code == 422
        message = refused.json()["error"]["message"]
        assert "sha256" in message and "previous version keeps serving" in message
        served = httpx.post(f"{url}/v1/models/hot/act", json=BODY).json()
        assert served["model"]["version"] == "v1"
        assert httpx.get(f"{url}/readyz").status_code == 200


def test_reload_adds_a_new_bundle_and_refuses_unknown_names(tmp_path: Path) -> None:
    build_test_bundle(tmp_path, "hot", members=2)
    with running_server(Settings(model_dir=tmp_path, admin_keys="reload-admin")) as url:
        build_test_bundle(tmp_path, "fresh", members=2, version="f1")
        added = httpx.post(f"{url}/v1/models/fresh/reload", headers=ADMIN)
        assert added.status_code == 200
        assert httpx.post(f"{url}/v1/models/fresh/act", json=BODY).status_code == 200
        missing = httpx.post(f"{url}/v1/models/ghost/reload", headers=ADMIN)
        assert missing.status_code == 404 and missing.json()["error"]["code"] == "unknown_model"


def test_watch_picks_up_changes(tmp_path: Path) -> None:
    build_test_bundle(tmp_path, "hot", members=2, version="v1")
    settings = Settings(model_dir=tmp_path, watch=True, watch_interval_s=0.1)
    with running_server(settings) as url:
        build_test_bundle(tmp_path, "hot", members=3, version="v2")
        build_test_bundle(tmp_path, "late", members=2, version="l1")
        deadline = time.monotonic() + _WATCH_TIMEOUT_S
        versions: dict[str, str] = {}
        while time.monotonic() < deadline:
            models = httpx.get(f"{url}/v1/models").json()["models"]
            versions = {m["name"]: m["version"] for m in models}
            if versions == {"hot": "v2", "late": "l1"}:
                break
            time.sleep(0.1)
        assert versions == {"hot": "v2", "late": "l1"}
