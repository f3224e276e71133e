"""End to end: the simulated battery driving the real Chorus server over HTTP (real uvicorn).

* A week of one building over HTTP equals the same bundle run in-process (onnxruntime +
  `bundles.aggregation`), action for action and cost for cost, for several strategies.
* Ten buildings driven concurrently each equal their solo run.
* The server killed (SIGKILL) mid-drive and restarted on the same port: the drive completes, the
  outage hours are fallbacks, counted and reported, and the controller returns to the server.
* OIP v2 `infer` gives the same action as `/v1` `act`.

The model tests use the embedded default bundle when it is present; the outage test uses a small
built bundle, because it is about failures, not the model.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from bundles.aggregation import aggregate, blend_planner
from bundles.manifest import PLANNER_FILE, read_manifest
from bundles.numbers import to_json_numbers
from clients.client import ChorusClient
from clients.controller import ControllerConfig
from clients.drive import DriveConfig, DriveResult, drive
from clients.sim.vec_env import VecBatteryEnv
from tests import REPO_ROOT

pytest.register_assert_rewrite("tests.service_fixtures")
from tests.service_fixtures import build_test_bundle, free_port, running_server  # noqa: E402

WEEK_HOURS = 168
STRATEGIES = ("sigma_weighted", "mean", "min_sigma", "data_center", "density")
TARGET_BUILDINGS = (6, 7, 8, 9, 10, 11, 13, 14, 16, 17)
SERVER_START_TIMEOUT_SECONDS = 60.0
EMBEDDED_DEFAULT = REPO_ROOT / "service" / "models" / "default"


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The embedded model repository if it holds the default bundle, else a built one."""
    if (EMBEDDED_DEFAULT / "manifest.json").exists():
        return EMBEDDED_DEFAULT.parent
    repo = tmp_path_factory.mktemp("models")
    build_test_bundle(repo, "default", members=4, seed=3)
    return repo


@pytest.fixture(scope="module")
def server_url(model_dir: Path) -> Iterator[str]:
    from service.settings import Settings

    with running_server(Settings(model_dir=model_dir)) as url:
        yield url


def _in_process_week(
    bundle: Path, buildings: tuple[int, ...], strategy: str
) -> tuple[np.ndarray, np.ndarray]:
    """A week of `buildings` with the bundle in-process, all buildings in one onnxruntime batch.

    Actions are blended with the bundle's planner when it has one (the embedded default does:
    `bundles.aggregation.blend_planner`) and rounded as the service writes numbers into its JSON
    answers (`service.payloads.to_json_numbers`), so that they are the values a client receives.
    Returns the actions `[hours, buildings]` and the costs `[2, buildings]` (price, emission).
    """
    session = ort.InferenceSession(
        str(bundle / "ensemble.onnx"), providers=["CPUExecutionProvider"]
    )
    manifest = read_manifest(bundle)
    planner = None
    if manifest.planner is not None:
        planner = ort.InferenceSession(
            str(bundle / PLANNER_FILE), providers=["CPUExecutionProvider"]
        )
    bounds = (np.array(manifest.action.low), np.array(manifest.action.high))
    env = VecBatteryEnv(list(buildings), "test")
    obs = env.reset()
    actions = []
    for _ in range(WEEK_HOURS):
        # Twice the rows: a lone observation must not take onnxruntime's single-row path, which
        # the service avoids too (service.runtime: rows do not depend on the batch size).
        doubled = np.concatenate((obs, obs))
        member_actions, sigma = (
            out[: len(obs)] for out in session.run(["action", "sigma"], {"observation": doubled})
        )
        combined = aggregate(strategy, member_actions, sigma)
        if planner is not None and manifest.planner is not None:
            planned = planner.run(["action"], {"observation": doubled})[0][: len(obs), 0, :]
            combined = blend_planner(combined, planned, manifest.planner.blend, bounds)
        action = np.asarray(to_json_numbers(combined.action[:, 0]))
        actions.append(action)
        obs = env.step(action).obs
    costs = env.costs()
    return np.array(actions), np.stack([costs.price_cost, costs.emission_cost])


# These tests compare answers, not deadlines: on a loaded machine a 1 s deadline can turn a late
# answer into a fallback, which would fail an equality for a reason the test is not about.
EQUALITY_DEADLINE_SECONDS = 10.0


def _drive(url: str, buildings: tuple[int, ...], strategy: str, **kwargs: object) -> DriveResult:
    controller = ControllerConfig(strategy=strategy, deadline_seconds=EQUALITY_DEADLINE_SECONDS)
    config = DriveConfig(
        url=url,
        buildings=buildings,
        hours=WEEK_HOURS,
        controller=controller,
        **kwargs,  # type: ignore[arg-type]
    )
    return drive(config)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_week_over_http_equals_in_process(server_url: str, model_dir: Path, strategy: str) -> None:
    result = _drive(server_url, (6,), strategy)
    expected_actions, expected_costs = _in_process_week(model_dir / "default", (6,), strategy)
    assert result.trajectory.from_server.all()
    np.testing.assert_array_equal(result.trajectory.action, expected_actions)
    building = result.buildings[0]
    np.testing.assert_array_equal([[building.price_cost], [building.emission_cost]], expected_costs)


def test_ten_buildings_concurrently_equal_their_solo_runs(server_url: str) -> None:
    together = _drive(server_url, TARGET_BUILDINGS, "sigma_weighted", threads=10)
    assert together.requests == WEEK_HOURS * len(TARGET_BUILDINGS)
    assert together.trajectory.from_server.all()
    for e, building in enumerate(TARGET_BUILDINGS):
        solo = _drive(server_url, (building,), "sigma_weighted")
        np.testing.assert_array_equal(
            together.trajectory.action[:, e], solo.trajectory.action[:, 0]
        )
        assert together.buildings[e] == solo.buildings[0]


def test_batch_drive_equals_in_process_batch(server_url: str, model_dir: Path) -> None:
    buildings = (6, 7, 8)
    batch = _drive(server_url, buildings, "mean", batch=True)
    assert batch.requests == WEEK_HOURS and batch.trajectory.from_server.all()
    expected_actions, expected_costs = _in_process_week(model_dir / "default", buildings, "mean")
    np.testing.assert_array_equal(batch.trajectory.action, expected_actions)
    costs = [[b.price_cost for b in batch.buildings], [b.emission_cost for b in batch.buildings]]
    np.testing.assert_array_equal(costs, expected_costs)
    # A row's outputs do not depend on its batch (service.runtime), so per-request driving gives
    # the same actions bit for bit.
    single = _drive(server_url, buildings, "mean")
    np.testing.assert_array_equal(batch.trajectory.action, single.trajectory.action)


def test_oip_v2_infer_equals_v1_act(server_url: str) -> None:
    """Same observations, same batch size: v2's `action` tensor holds exactly v1's numbers."""
    env = VecBatteryEnv([9, 14], "test")
    obs = env.reset()
    for _ in range(30):
        obs = env.step(np.full(2, 0.1)).obs
    with ChorusClient(server_url) as client:
        for strategy in ("sigma_weighted", "min_sigma", "density"):
            for row in range(len(obs)):
                v1 = client.act("default", obs[row], strategy=strategy)
                v2 = client.infer("default", obs[row : row + 1], strategy=strategy, binary=False)
                np.testing.assert_array_equal(v2.action[0], v1.action)
                assert v2.action_std is not None
                np.testing.assert_array_equal(v2.action_std[0], v1.action_std)
            v1_batch = client.act_batch("default", obs, strategy=strategy)
            v2_batch = client.infer("default", obs, strategy=strategy, binary=False)
            np.testing.assert_array_equal(v2_batch.action, v1_batch.actions)


# The server's app under uvicorn in a child process, so that it can be killed like a crashed one.
_SERVE = (
    "import sys, uvicorn\n"
    "from service.app import create_app\n"
    "from service.settings import Settings\n"
    "app = create_app(Settings(model_dir=sys.argv[1]))\n"
    "uvicorn.run(app, host='127.0.0.1', port=int(sys.argv[2]), log_level='warning')\n"
)


class _ServerProcess:
    """The real Chorus server in a child process on 127.0.0.1:`port`, ready when constructed."""

    def __init__(self, model_dir: Path, port: int) -> None:
        self.url = f"http://127.0.0.1:{port}"
        command = [sys.executable, "-c", _SERVE, str(model_dir), str(port)]
        env = dict(os.environ, OMP_NUM_THREADS="1")
        self.process = subprocess.Popen(
            command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        deadline = time.monotonic() + SERVER_START_TIMEOUT_SECONDS
        with ChorusClient(self.url) as client:
            while not client.ready():
                if self.process.poll() is not None or time.monotonic() > deadline:
                    stderr = self.process.stderr.read().decode() if self.process.stderr else ""
                    self.kill()
                    raise RuntimeError(f"chorus serve did not become ready: {stderr[-2000:]}")
                time.sleep(0.1)

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=10)
        if self.process.stderr is not None:
            self.process.stderr.close()


def test_server_killed_and_restarted_mid_drive(tmp_path: Path) -> None:
    build_test_bundle(tmp_path, "default", members=3, seed=5)
    port = free_port()
    kill_at, restart_at = 40, 80
    servers = [_ServerProcess(tmp_path, port)]

    def chaos(hour: int) -> None:
        if hour == kill_at:
            servers[-1].kill()
        elif hour == restart_at:
            servers.append(_ServerProcess(tmp_path, port))  # blocks until ready, like time passing

    config = DriveConfig(
        url=servers[0].url,
        buildings=(6,),
        hours=WEEK_HOURS,
        controller=ControllerConfig(
            deadline_seconds=0.5, reprobe_initial_seconds=0.2, reprobe_max_seconds=1.0
        ),
    )
    try:
        result = drive(config, on_hour=chaos)
    finally:
        servers[-1].kill()
    trajectory = result.trajectory
    assert trajectory.action.shape == (WEEK_HOURS, 1) and np.isfinite(trajectory.action).all()
    from_server = trajectory.from_server[:, 0]
    assert from_server[:kill_at].all() and from_server[restart_at:].all()
    assert not from_server[kill_at:restart_at].any()
    building = result.buildings[0]
    assert building.fallbacks == restart_at - kill_at
    assert sum(building.fallback_reasons.values()) == building.fallbacks
    assert building.fallback_reasons["connection"] >= 1
    assert building.as_json()["fallbacks"] == restart_at - kill_at  # what `chorus drive` prints
