"""Shared test helpers for anything that needs a bundle or a running Chorus server.

Opt in from a test module with ``pytest_plugins = ["tests.service_fixtures"]``. Plain functions
(usable without pytest):

* :func:`random_weights` — random stacked actor weights of a chosen shape.
* :func:`build_test_bundle` — write a small bundle with :func:`bundles.stacked.write_bundle`.
* :func:`running_server` — a context manager running real uvicorn on 127.0.0.1 (free port) in a
  background thread; yields the base URL and shuts the server down on exit.
  :func:`running_app` does the same for an app the test built (and perhaps added middleware to).

Fixtures:

* ``model_repo`` — a temporary model repository holding ``default`` (4 stochastic members, 28
  observations, 1 action, seed 0), ``det`` (3 deterministic members, seed 1) and ``gated``
  (4 stochastic members with ``gating.onnx``, 2 actions, seed 2).
* ``server_url`` — ``running_server`` over ``model_repo`` with no keys configured.

Weights are random: these bundles test plumbing and maths, never control quality.

PYTEST_DONT_REWRITE (test modules import helpers from here before pytest loads it as a plugin).
"""

from __future__ import annotations

import socket
import subprocess
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from bundles.stacked import GatingWeights, StackedActorWeights, write_bundle

_SERVER_START_TIMEOUT_S = 30.0


def random_weights(
    *,
    members: int = 4,
    obs_dim: int = 28,
    action_dim: int = 1,
    hidden: Sequence[int] = (16,),
    stochastic: bool = True,
    seed: int = 0,
) -> StackedActorWeights:
    """Random stacked actor weights (Glorot-like scale, so outputs are not saturated)."""
    rng = np.random.default_rng(seed)
    layers = []
    width = obs_dim
    for size in hidden:
        w = rng.standard_normal((members, width, size)) / np.sqrt(width)
        layers.append((w, 0.1 * rng.standard_normal((members, size))))
        width = size

    def head() -> tuple[np.ndarray, np.ndarray]:
        w = rng.standard_normal((members, width, action_dim)) / np.sqrt(width)
        return w, 0.1 * rng.standard_normal((members, action_dim))

    mean_head = head()
    return StackedActorWeights(
        obs_mean=rng.standard_normal(obs_dim),
        obs_std=rng.uniform(0.5, 2.0, obs_dim),
        hidden=layers,
        mean_head=mean_head,
        log_std_head=head() if stochastic else None,
        action_scale=np.ones(action_dim),
        action_bias=np.zeros(action_dim),
    )


def random_gating(*, members: int, obs_dim: int, seed: int = 0) -> GatingWeights:
    """A random single-hidden-layer gating network for ``members`` members."""
    rng = np.random.default_rng(seed + 10_000)
    return GatingWeights(
        obs_mean=np.zeros(obs_dim),
        obs_std=np.ones(obs_dim),
        hidden=[(rng.standard_normal((obs_dim, 8)) / np.sqrt(obs_dim), np.zeros(8))],
        logits=(rng.standard_normal((8, members)), np.zeros(members)),
    )


def observation_names(obs_dim: int) -> list[str]:
    """The names test bundles give their observations: ``obs_0`` … ``obs_{F-1}``."""
    return [f"obs_{i}" for i in range(obs_dim)]


def build_test_bundle(
    directory: Path | str,
    name: str = "default",
    *,
    members: int = 4,
    stochastic: bool = True,
    obs_dim: int = 28,
    action_dim: int = 1,
    seed: int = 0,
    version: str = "test.1",
    hidden: Sequence[int] = (16,),
    gating: bool = False,
    default_strategy: str | None = None,
) -> Path:
    """Write a small random bundle to ``directory/name`` and return that bundle directory.

    Args:
        directory: The model repository (created if missing).
        name: Bundle name and sub-directory.
        members: Ensemble size N.
        stochastic: Whether members output σ.
        obs_dim: Observation length; observations are named ``obs_0`` … (see
            :func:`observation_names`).
        action_dim: Action dimensions, named ``a0`` …, each bounded to [-1, 1].
        seed: Seed of the random weights.
        version: Manifest version string.
        hidden: Hidden layer widths.
        gating: Also write a random ``gating.onnx``.
        default_strategy: Defaults to ``sigma_weighted`` (stochastic) or ``mean``.
    """
    weights = random_weights(
        members=members,
        obs_dim=obs_dim,
        action_dim=action_dim,
        hidden=hidden,
        stochastic=stochastic,
        seed=seed,
    )
    return write_bundle(
        Path(directory) / name,
        weights,
        name=name,
        version=version,
        observation={"names": observation_names(obs_dim), "units": [""] * obs_dim},
        action={
            "names": [f"a{d}" for d in range(action_dim)],
            "low": [-1.0] * action_dim,
            "high": [1.0] * action_dim,
        },
        members=[
            {"algorithm": "sac", "seed": seed + i, "stochastic": stochastic} for i in range(members)
        ],
        default_strategy=default_strategy or ("sigma_weighted" if stochastic else "mean"),
        training={"note": "random test weights"},
        gating=random_gating(members=members, obs_dim=obs_dim, seed=seed) if gating else None,
    )


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def stop_process(proc: subprocess.Popen[str], timeout_seconds: float = 15.0) -> None:
    """Stop a child process: SIGTERM, then SIGKILL if it has not exited within the timeout."""
    proc.terminate()
    try:
        proc.wait(timeout=timeout_seconds)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_seconds)


@contextmanager
def running_server(settings: Any, *, port: int | None = None) -> Iterator[str]:
    """Run ``create_app(settings)`` under real uvicorn on 127.0.0.1 in a background thread.

    Args:
        settings: A :class:`service.settings.Settings`.
        port: Port to bind; a free one by default.

    Yields:
        The base URL, e.g. ``"http://127.0.0.1:54321"``, once ``/healthz`` answers.
    """
    from service.app import create_app

    with running_app(create_app(settings), port=port) as url:
        yield url


@contextmanager
def running_app(app: Any, *, port: int | None = None) -> Iterator[str]:
    """Run the ASGI ``app`` (a Chorus app) like :func:`running_server`, yielding its base URL."""
    import uvicorn

    port = port or free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name=f"uvicorn-{port}", daemon=True)
    thread.start()
    base_url = f"http://127.0.0.1:{port}"
    try:
        _wait_until_up(base_url, thread)
        yield base_url
    finally:
        server.should_exit = True
        thread.join(timeout=_SERVER_START_TIMEOUT_S)


def _wait_until_up(base_url: str, thread: threading.Thread) -> None:
    deadline = time.monotonic() + _SERVER_START_TIMEOUT_S
    while time.monotonic() < deadline:
        if not thread.is_alive():
            raise RuntimeError(f"server at {base_url} exited during startup")
        try:
            if httpx.get(f"{base_url}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise RuntimeError(f"server at {base_url} did not answer /healthz within the timeout")


@pytest.fixture(scope="module")
def model_repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A model repository with ``default``, ``det`` and ``gated`` (see the module docstring)."""
    repo = tmp_path_factory.mktemp("models")
    build_test_bundle(repo, "default", members=4, seed=0)
    build_test_bundle(repo, "det", members=3, stochastic=False, seed=1)
    build_test_bundle(repo, "gated", members=4, action_dim=2, gating=True, seed=2)
    return repo


@pytest.fixture(scope="module")
def server_url(model_repo: Path) -> Iterator[str]:
    """A real server over ``model_repo`` (no API keys), for the duration of a test module."""
    from service.settings import Settings

    with running_server(Settings(model_dir=model_repo)) as url:
        yield url


def named_observation(**values: float) -> list[float]:
    """A CityLearn observation (28 values in `OBSERVATION_NAMES` order) of zeros but ``values``,
    given by observation name."""
    from clients.sim.citylearn_data import OBSERVATION_NAMES

    row = [0.0] * len(OBSERVATION_NAMES)
    for name, value in values.items():
        row[OBSERVATION_NAMES.index(name)] = value
    return row


@contextmanager
def serving_embedded(tmp_path_factory: pytest.TempPathFactory, *names: str) -> Iterator[str]:
    """A real server (`running_server`) of copies of the embedded bundles ``names``; its URL."""
    import shutil

    from service.settings import Settings
    from tests import REPO_ROOT

    root = tmp_path_factory.mktemp("models")
    for name in names:
        shutil.copytree(REPO_ROOT / "service" / "models" / name, root / name)
    with running_server(Settings(model_dir=root)) as url:
        yield url
