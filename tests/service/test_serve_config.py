"""`chorus serve` refuses a configuration it cannot serve safely: exit 2 with one line, before
uvicorn starts, never a traceback and never a server that is open or unready by mistake."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import SecretStr, ValidationError

from service.settings import Settings
from tests.server_process import SERVE
from tests.service_fixtures import free_port


def _serve(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """``chorus serve`` that must exit by itself (it refuses to start)."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("CHORUS_")}
    return subprocess.run(
        [sys.executable, "-c", SERVE, "--port", str(free_port()), *args],
        env={**base, **env},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def _refused(result: subprocess.CompletedProcess[str], *fragments: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("chorus serve: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.mark.parametrize("variable", ["CHORUS_API_KEYS", "CHORUS_ADMIN_KEYS"])
@pytest.mark.parametrize("value", [",", " , ", " ", ",,,"])
def test_keys_that_name_no_key_refuse_to_start(variable: str, value: str, tmp_path: Path) -> None:
    _refused(_serve("--model-dir", str(tmp_path), env={variable: value}), variable, "names no key")


@pytest.mark.parametrize("key", ["clé-secrète", "key\twith-tab", "ключ"])
def test_keys_no_client_can_send_refuse_to_start_without_showing_them(
    key: str, tmp_path: Path
) -> None:
    result = _serve("--model-dir", str(tmp_path), env={"CHORUS_API_KEYS": f"good-key,{key}"})
    _refused(result, "CHORUS_API_KEYS", "key 2", "printable ASCII")
    assert key not in result.stderr and "good-key" not in result.stderr


def test_keys_are_checked_from_python_too() -> None:
    with pytest.raises(ValidationError, match="names no key"):
        Settings(api_keys=" , ")
    with pytest.raises(ValidationError, match="key 1 is blank"):
        Settings(admin_keys=(SecretStr("  "),))
    with pytest.raises(ValidationError, match="printable ASCII"):
        Settings(api_keys=(SecretStr("ok"), SecretStr("naïve")))
    # Unset, empty, and blank entries between real keys stay as they were.
    assert Settings(api_keys="").api_keys == ()
    assert [k.get_secret_value() for k in Settings(api_keys="a,,b ,").api_keys] == ["a", "b"]


def test_a_bad_log_level_is_one_line(tmp_path: Path) -> None:
    result = _serve("--model-dir", str(tmp_path), env={"CHORUS_LOG_LEVEL": "bogus"})
    _refused(result, "CHORUS_LOG_LEVEL", "'critical'")
    assert "bogus" in result.stderr or "Input should be" in result.stderr


@pytest.mark.parametrize("how", ["option", "environment", "a file"])
def test_a_missing_model_directory_is_one_line(how: str, tmp_path: Path) -> None:
    missing = tmp_path / "nonexistent"
    if how == "option":
        result = _serve("--model-dir", str(missing), env={})
    elif how == "environment":
        result = _serve(env={"CHORUS_MODEL_DIR": str(missing)})
    else:
        missing.write_text("a file, not a repository")
        result = _serve("--model-dir", str(missing), env={})
    _refused(result, str(missing), "does not exist or is not a directory")
