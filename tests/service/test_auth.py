"""Bearer keys: 401 without or with an unknown key, 403 for a valid key lacking the privilege."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from pydantic import SecretStr

from service.auth import KeyRing
from service.settings import Settings
from tests.service_fixtures import running_server

API_KEY = "api-key-0123456789"
ADMIN_KEY = "admin-key-9876543210"
ACT_BODY = {"observation": [0.0] * 28}


@pytest.fixture(scope="module")
def secured(model_repo: Path) -> Iterator[httpx.Client]:
    settings = Settings(model_dir=model_repo, api_keys=f"{API_KEY},other-key", admin_keys=ADMIN_KEY)
    with running_server(settings) as url, httpx.Client(base_url=url, timeout=10.0) as http:
        yield http


@pytest.fixture(scope="module")
def open_server(model_repo: Path) -> Iterator[httpx.Client]:
    with (
        running_server(Settings(model_dir=model_repo)) as url,
        httpx.Client(base_url=url, timeout=10.0) as http,
    ):
        yield http


def _bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _code(response: httpx.Response) -> str:
    """The error code, from the header every error carries (v1 and v2 bodies differ)."""
    code: str = response.headers["chorus-error-code"]
    return code


def _message(response: httpx.Response) -> str:
    """The error message: ``error.message`` in v1, the OIP's ``error`` string under /v2."""
    error = response.json()["error"]
    message: str = error if isinstance(error, str) else error["message"]
    return message


def test_settings_split_comma_separated_keys() -> None:
    settings = Settings(api_keys=" key-a , key-b,,key-c ")
    assert [k.get_secret_value() for k in settings.api_keys] == ["key-a", "key-b", "key-c"]
    assert "key-" not in repr(settings)  # secrets do not leak into reprs or logs


def test_key_ring_membership() -> None:
    ring = KeyRing([SecretStr("alpha"), SecretStr("beta")])
    assert "alpha" in ring and "beta" in ring
    assert "alph" not in ring and "alphaa" not in ring and "" not in ring and None not in ring
    assert not KeyRing([])


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("POST", "/v1/models/default/act", ACT_BODY),
        ("POST", "/v1/models/default/act/batch", {"observations": [[0.0] * 28]}),
        ("GET", "/v1/models", None),
        ("GET", "/v1/models/default", None),
        ("GET", "/v2/models/default", None),
        ("GET", "/v2/models/default/ready", None),
        (
            "POST",
            "/v2/models/default/infer",
            {
                "inputs": [
                    {
                        "name": "observation",
                        "shape": [1, 28],
                        "datatype": "FP32",
                        "data": [0.0] * 28,
                    }
                ]
            },
        ),
    ],
)
def test_inference_needs_a_known_key(
    secured: httpx.Client, method: str, path: str, body: object
) -> None:
    missing = secured.request(method, path, json=body)
    assert missing.status_code == 401 and _code(missing) == "unauthorized"
    assert missing.headers["www-authenticate"].startswith("Bearer")
    wrong = secured.request(method, path, json=body, headers=_bearer("guess"))
    assert wrong.status_code == 401
    malformed = secured.request(method, path, json=body, headers={"Authorization": API_KEY})
    assert malformed.status_code == 401 and "Bearer <key>" in _message(malformed)
    for key in (API_KEY, "other-key", ADMIN_KEY):
        assert secured.request(method, path, json=body, headers=_bearer(key)).status_code == 200


def test_health_and_metrics_stay_open(secured: httpx.Client) -> None:
    for path in ("/healthz", "/readyz", "/metrics", "/v2/health/live", "/v2/health/ready"):
        assert secured.get(path).status_code == 200, path


def test_reload_needs_an_admin_key(secured: httpx.Client) -> None:
    path = "/v1/models/default/reload"
    assert secured.post(path).status_code == 401
    assert secured.post(path, headers=_bearer("guess")).status_code == 401
    api = secured.post(path, headers=_bearer(API_KEY))
    assert api.status_code == 403 and _code(api) == "forbidden"
    admin = secured.post(path, headers=_bearer(ADMIN_KEY))
    assert admin.status_code == 200 and admin.json()["model"]["name"] == "default"


def test_without_admin_keys_reload_is_disabled(open_server: httpx.Client) -> None:
    assert open_server.post("/v1/models/default/act", json=ACT_BODY).status_code == 200
    assert open_server.post("/v1/models/default/reload").status_code == 401
    refused = open_server.post("/v1/models/default/reload", headers=_bearer("anything"))
    assert refused.status_code == 403 and "CHORUS_ADMIN_KEYS" in refused.json()["error"]["message"]


def test_keys_are_never_logged(secured: httpx.Client, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.DEBUG):
        secured.post("/v1/models/default/act", json=ACT_BODY, headers=_bearer(API_KEY))
        secured.post("/v1/models/default/reload", headers=_bearer(ADMIN_KEY))
        secured.post("/v1/models/default/act", json=ACT_BODY, headers=_bearer("leaked-guess"))
    assert any(r.name == "service.access" for r in caplog.records)  # logging did happen
    text = caplog.text + " ".join(str(vars(r)) for r in caplog.records)
    for secret in (API_KEY, ADMIN_KEY, "leaked-guess"):
        assert secret not in text
