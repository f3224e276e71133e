"""Compose the embedded ``heterogeneous`` bundle and score it on fold 1's targets (README.md here).

Members: the default bundle's 4 diverse SAC members, a TD3 run's 4 and a PPO run's 4 (fold 1
bundles given on the command line), and one external ONNX actor: an MLP fitted outside our trainers
(supervised, to imitate the hand rule ``rbc_chorus`` on fold 1's train split) and exported the way
Stable-Baselines3's docs export actors (``torch.onnx.export``, obs → action in [−1, 1]), its z-score
declared in the file's ``chorus.*`` metadata. The bundle's default strategy is the one of
:data:`STRATEGIES` with the lowest cost on the source buildings' train split (never the targets).

    PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python research/heterogeneous/make_bundle.py \
        --td3 TD3_BUNDLE --ppo PPO_BUNDLE [--td3-label TEXT] [--ppo-label TEXT] [--note TEXT]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from torch import nn

from bundles.heterogeneous import parts_forward
from clients.sim.baselines import POLICIES
from clients.sim.costs import ratio_of_sums_score
from clients.sim.rollout import run_policy
from clients.sim.splits import sources, targets
from clients.sim.vec_env import VecBatteryEnv
from service.runtime import EnsembleRuntime
from trainer.compose import compose
from trainer.evaluation import evaluate_ensemble
from trainer.external import external_members, write_metadata

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
# The embedded default of 2026-12-13.3, whose SAC members this bundle takes (it was
# ``service/models/default`` when the bundle was made, and its source label still says so); the
# default changed on 2026-12-18 (research/training/protocol_3folds/), so a copy is kept.
DEFAULT = ROOT / "docs" / "results" / "training" / "histories" / "bundle_2026-12-13.3"
FOLD = 1
EXTERNAL_INPUTS = ("hour", "non_shiftable_load", "solar_generation", "electrical_storage_soc")
STRATEGIES = ("mean", "data_center", "density", "majority_direction")
FIT_STEPS = 3000
VERSION = "2026-12-18.1"


def fit_external_actor(path: Path) -> dict[str, Any]:
    """Fit an MLP to ``rbc_chorus`` on fold 1's train split and export it SB3-style."""
    env = VecBatteryEnv(sources(FOLD), "train")
    rows: list[np.ndarray] = []
    run_policy(env, POLICIES["rbc_chorus"], observe=lambda _env, obs, _a: rows.append(obs.copy()))
    obs = np.concatenate(rows)
    names = list(env.observation_names)
    x = obs[:, [names.index(n) for n in EXTERNAL_INPUTS]].astype(np.float64)
    target = np.clip(POLICIES["rbc_chorus"](obs), -1.0, 1.0)
    mean, std = x.mean(0), x.std(0) + 1e-6
    torch.manual_seed(0)
    actor = nn.Sequential(
        nn.Linear(4, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 1), nn.Tanh()
    )
    optimiser = torch.optim.Adam(actor.parameters(), lr=3e-3)
    inputs = torch.as_tensor((x - mean) / std, dtype=torch.float32)
    labels = torch.as_tensor(target[:, None], dtype=torch.float32)
    rng = np.random.default_rng(0)
    for _ in range(FIT_STEPS):
        batch = torch.as_tensor(rng.integers(0, len(inputs), 512))
        loss = (actor(inputs[batch]) - labels[batch]).pow(2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        mse = float((actor(inputs) - labels).pow(2).mean())
    torch.onnx.export(
        actor.eval(),
        (inputs[:1],),
        str(path),
        input_names=["input"],
        output_names=["action"],
        dynamic_axes={"input": {0: "batch"}, "action": {0: "batch"}},
        opset_version=17,
        dynamo=False,
    )
    model = onnx.load(str(path))
    write_metadata(
        model,
        {
            "observation_names": list(EXTERNAL_INPUTS),
            "obs_mean": mean.tolist(),
            "obs_std": std.tolist(),
            "output": "action",
            "action_low": [-1.0],
            "action_high": [1.0],
            "algorithm": "bc_rbc_chorus",
        },
    )
    onnx.save(model, str(path))
    return {"fit_steps": FIT_STEPS, "train_mse": mse, "rows": len(inputs)}


def runtime_members(bundle: Path) -> Any:
    runtime = EnsembleRuntime(bundle)
    runtime.load()

    def members(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        out = runtime.infer(np.ascontiguousarray(obs, np.float32), gating=False)
        return out.actions, out.sigma

    return members


def score(members: Any, strategies: tuple[str, ...], split: str = "test") -> dict[str, Any]:
    """Cost (ratio of sums) per strategy and D^a: on fold 1's 10 targets over the test split, or
    on its 5 source buildings over the train split."""
    buildings = targets(FOLD) if split == "test" else sources(FOLD)
    result = evaluate_ensemble(members, buildings, split=split, strategies=strategies)
    return {**{s: result.scores[s] for s in strategies}, "action_std": result.action_std}


def external_members_fn(path: Path) -> Any:
    """The external actor alone, through its declared preprocessing (trainer.external)."""
    part = external_members(
        path,
        {},
        observation_names=VecBatteryEnv.observation_names,
        action_low=[-1.0],
        action_high=[1.0],
    ).part
    return lambda obs: parts_forward([part], np.asarray(obs, np.float32))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--td3", type=Path, required=True)
    parser.add_argument("--ppo", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=ROOT / "service" / "models" / "heterogeneous")
    parser.add_argument("--work", type=Path, default=Path("/tmp/het-compose"))
    parser.add_argument("--version", default=VERSION)
    parser.add_argument("--td3-label", default=None, help="the TD3 source's name in the manifest")
    parser.add_argument("--ppo-label", default=None, help="the PPO source's name in the manifest")
    parser.add_argument(
        "--note",
        default="TD3 and PPO members of 40-episode runs (research/heterogeneous/README.md)",
    )
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    actor_path = args.work / "bc_rbc_chorus.onnx"
    fit = fit_external_actor(actor_path)
    spec = {
        "name": "heterogeneous",
        "version": args.version,
        "default_strategy": "mean",
        "sources": [
            {"bundle": str(DEFAULT), "label": "service/models/default"},
            {"bundle": str(args.td3.resolve()), "label": args.td3_label or str(args.td3)},
            {"bundle": str(args.ppo.resolve()), "label": args.ppo_label or str(args.ppo)},
            {
                "onnx": str(actor_path),
                "label": "bc_rbc_chorus.onnx, research/heterogeneous/make_bundle.py",
            },
        ],
        "training": {
            "dataset": "citylearn_challenge_2022",
            "fold": FOLD,
            "buildings": list(sources(FOLD)),
            "note": args.note,
            "external_actor": fit,
        },
    }
    spec_path = args.work / "heterogeneous.json"
    spec_path.write_text(json.dumps(spec, indent=2))
    bundle = compose(spec_path, args.out)
    # The default strategy is chosen on the sources' train split; recomposed if it is not mean.
    source_train = score(runtime_members(bundle), STRATEGIES, split="train")
    chosen = min(STRATEGIES, key=lambda s: source_train[s])
    if chosen != spec["default_strategy"]:
        spec["default_strategy"] = chosen
        spec_path.write_text(json.dumps(spec, indent=2))
        bundle = compose(spec_path, args.out)
    rows: dict[str, dict[str, float]] = {
        "heterogeneous (13 members)": score(runtime_members(bundle), STRATEGIES),
        "default, diverse SAC (4)": score(
            runtime_members(DEFAULT), ("sigma_weighted", *STRATEGIES)
        ),
        "TD3 members (4)": score(runtime_members(args.td3), ("mean", "data_center")),
        "PPO members (4)": score(runtime_members(args.ppo), ("sigma_weighted", "mean")),
        "external bc_rbc_chorus (1)": score(external_members_fn(actor_path), ("mean",)),
    }
    env = VecBatteryEnv(targets(FOLD), "test")
    baselines = {
        name: ratio_of_sums_score(run_policy(env, POLICIES[name]))
        for name in ("rbc_tou", "rbc_chorus")
    }
    (HERE / "results.json").write_text(
        json.dumps(
            {
                "rows": rows,
                "baselines": baselines,
                "source_train": source_train,
                "default_strategy": chosen,
                "spec": spec,
            },
            indent=2,
        )
        + "\n"
    )
    (args.work / "spec_used.json").write_text(json.dumps(spec, indent=2))
    print(
        json.dumps({"rows": rows, "baselines": baselines, "source_train": source_train}, indent=2)
    )


if __name__ == "__main__":
    main()
