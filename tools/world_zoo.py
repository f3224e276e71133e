"""The world table with the embedded default bundle served in-process (issue #29, item 5).

    PYTHONPATH=. .venv/bin/python tools/world_zoo.py [--worlds A,B] [--fold 1] [--no-mpc]

`clients.sim.zoo` with one more column, ``default``: ``service/models/default`` as a client of the
server acts with it (`trainer.evaluation.served_policy`: the members by onnxruntime under the
manifest's strategy, blended with its ``planner.onnx``, JSON-rounded). The default reads the 28
CityLearn observations; in a world they are the home's data with the world's import price in
``electricity_pricing`` and its 6/12/24 h predictions (`clients.sim.vec_env`), and the SoC a
fraction of the world's battery. Its planner was made for the 2022 battery and tariff and its
actions are fractions of whatever battery it drives: this measures the default as it is served
today. It lives in tools/ because `clients` may not import the trainer or onnxruntime.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

from clients.sim import zoo
from clients.sim.baselines import BatchPolicy
from clients.sim.vec_env import VecBatteryEnv
from trainer.evaluation import served_policy

DEFAULT = Path("service/models/default")


def _default(env: VecBatteryEnv) -> BatchPolicy:
    return served_policy(DEFAULT)[1]


def main() -> int:
    manifest = (DEFAULT / "manifest.json").read_bytes()
    version = hashlib.sha256(manifest).hexdigest()[:16]
    return zoo.main(sys.argv[1:], extra={"default": (_default, version)})


if __name__ == "__main__":
    sys.exit(main())
