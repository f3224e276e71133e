"""What an RL user meets first (issue #32 item 10): ``gym.make("chorus/Battery-v0")`` and
``torch.onnx.export`` under the pinned torch.

Gymnasium's own env checker runs on the registered env unmodified. torch 2.13's default
``torch.onnx.export`` is the dynamo exporter, which needs ``onnxscript`` (not a dependency):
every call in this repository passes ``dynamo=False``, the TorchScript exporter SB3's docs
describe, and the README says so.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

from clients.sim import env as battery_env
from tests import REPO_ROOT

REPO = REPO_ROOT


def test_the_registered_env_passes_gymnasiums_env_checker() -> None:
    env = gym.make(battery_env.ENV_ID, building=6, split="test")
    assert isinstance(env.unwrapped, battery_env.BatteryEnv)
    assert (env.unwrapped.building, env.unwrapped.split) == (6, "test")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any complaint of the checker fails the test
        check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    step = env.step(np.zeros(1, np.float32))
    assert obs.shape == (28,) and env.observation_space.contains(step[0])
    assert step[2:4] == (False, False)


def test_make_defaults_to_a_source_building_of_fold_1_and_its_train_split() -> None:
    env = gym.make(battery_env.ENV_ID)
    assert (env.unwrapped.building, env.unwrapped.split) == (1, "train")
    assert env.unwrapped.episode_length == battery_env.BatteryEnv(1, "train").episode_length


def test_make_with_the_module_prefix_needs_no_import_first() -> None:
    """Gymnasium's ``"module:id"`` form imports the module that registers the env."""
    code = (
        "import gymnasium as gym\n"
        "env = gym.make('clients.sim.env:chorus/Battery-v0', building=3)\n"
        "print(type(env.unwrapped).__name__, env.unwrapped.building)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["BatteryEnv", "3"]


def _onnx_export_calls(path: Path) -> list[ast.Call]:
    calls = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Call) and ast.unparse(node.func) == "torch.onnx.export":
            calls.append(node)
    return calls


def test_every_torch_onnx_export_call_passes_dynamo_false() -> None:
    found = 0
    for path in sorted(REPO.glob("**/*.py")):
        if ".venv" in path.parts:
            continue
        for call in _onnx_export_calls(path):
            found += 1
            dynamo = [k for k in call.keywords if k.arg == "dynamo"]
            assert dynamo and ast.unparse(dynamo[0].value) == "False", f"{path}:{call.lineno}"
    assert found >= 2  # trainer/sdp_actor.py and the SB3-style test actor at least
