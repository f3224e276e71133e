"""Which pip extra brings each optional import, so a missing one is a one-line refusal.

``make serve`` installs only the ``serve`` extra; a command that needs more (the oracle's scipy,
``python -m trainer.sdp_actor``'s onnx and torch) must say which extra to install and exit 2,
not end in a ``ModuleNotFoundError`` traceback. ``tests/chorus/test_cli_refusals.py`` checks
this table against ``pyproject.toml``.
"""

from __future__ import annotations

import sys
from typing import NoReturn

from service.version import DISTRIBUTION

EXTRA_OF_MODULE: dict[str, str] = {
    "torch": "train",
    "onnx": "train",
    "scipy": "train",
    "matplotlib": "train",
    "tqdm": "train",
    "gymnasium": "train",
    "paho": "bridge",
    "ray": "cluster",
    "fastapi": "serve",
    "uvicorn": "serve",
    "pydantic": "serve",
    "pydantic_settings": "serve",
    "onnxruntime": "serve",
    "prometheus_client": "serve",
    "orjson": "serve",
    "httpx": "client",
}
"""Top-level import name → the smallest extra of ``pyproject.toml`` that installs it."""


def install_hint(extra: str) -> str:
    """The pip command that installs ``extra``."""
    return f"pip install '{DISTRIBUTION}[{extra}]'"


def missing_extra(exc: ImportError) -> str | None:
    """``needs 'scipy' (train extra): pip install …`` when ``exc`` is a module of an extra that
    is not installed; None for anything else (a broken install, a module of ours)."""
    if not isinstance(exc, ModuleNotFoundError):
        return None  # the module is there but fails to import: installing it again won't help
    module = (exc.name or "").partition(".")[0]
    extra = EXTRA_OF_MODULE.get(module)
    if extra is None:
        return None
    return f"needs {module!r} ({extra} extra): {install_hint(extra)}"


def exit_missing(command: str, exc: ImportError) -> NoReturn:
    """Refuse ``command`` in one line on stderr and exit 2 if ``exc`` is a missing extra;
    re-raise it otherwise."""
    hint = missing_extra(exc)
    if hint is None:
        raise exc
    print(f"{command}: {hint}", file=sys.stderr)
    raise SystemExit(2)
