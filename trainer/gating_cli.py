"""``chorus train-gating``: a learned selection model over any bundle's members (seed 002 §4.3).

Nothing here imports torch (``register`` runs with only the ``serve`` extra installed); the options
are generated from the torch-free ``trainer.config.GatingConfig``; ``run`` imports the trainer
(``trainer.gating``) and says which extra to install when it is missing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from clients.cli_options import add_model_options
from trainer.config import GatingConfig
from trainer.train_cli import _require_training_extra, add_config_options, config_kwargs

DEFAULT_RUN_DIR = Path("runs/gating")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``train-gating`` to the ``chorus`` parser."""
    parser = sub.add_parser(
        "train-gating",
        help="train a gating network (per-observation member weights) over a bundle's members",
        description="PPO over the frozen members of --bundle on its fold's source buildings "
        "(train split): the policy's action is one weight per member, the env is stepped with "
        "their weighted action. Checkpoints every pass (rerun to resume), then writes the bundle "
        "with gating.onnx (checked: onnx.checker, onnxruntime vs torch <= 1e-5) as a new version.",
    )
    parser.add_argument(
        "--bundle", type=Path, required=True, help="bundle directory whose members are weighed"
    )
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help=f"checkpoint and history directory; resumed if it holds a checkpoint "
        f"(default: {DEFAULT_RUN_DIR}/<bundle name>-<head>)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="bundle directory to write (default: RUN_DIR/bundle)"
    )
    add_model_options(
        parser,
        default=None,
        name_help="new bundle's name (default: the bundle's name + '-gated')",
        version_help="new bundle's version (default: the bundle's version + '.gating-<head>')",
    )
    add_config_options(parser, GatingConfig)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Train (resuming), then export the gated bundle."""
    if not _require_training_extra():
        return 2
    from bundles.manifest import BundleError, read_manifest
    from trainer import gating
    from trainer.checkpoint import CHECKPOINT_NAME, CheckpointError

    try:
        source = read_manifest(args.bundle)
        config = gating.resolve_config(
            GatingConfig(**config_kwargs(args, GatingConfig)), args.bundle
        )
    except (BundleError, ValueError) as exc:
        print(f"chorus train-gating: {exc}", file=sys.stderr)
        return 2
    run_dir = args.run_dir or DEFAULT_RUN_DIR / f"{source.name}-{config.head}"

    def on_pass(record: dict[str, Any]) -> None:
        test = record.get("charts/test_cost/gating")
        shown = "" if test is None else f" test {test:.4f}"
        print(
            f"pass {record['pass']}/{config.total_passes}: train {record['charts/train_cost']:.4f}"
            f"{shown} ({record['charts/pass_seconds']:.1f} s, {record['env_steps']} env steps)",
            flush=True,
        )

    try:
        result = gating.train(config, args.bundle, run_dir, on_pass=on_pass)
    except (CheckpointError, ValueError) as exc:
        print(f"chorus train-gating: {exc}", file=sys.stderr)
        return 2
    (run_dir / "history.json").write_text(json.dumps(result.history) + "\n")
    out = args.out or run_dir / "bundle"
    gating.export(
        result,
        args.bundle,
        out,
        name=args.name or f"{source.name}-gated",
        version=args.version or f"{source.version}.gating-{config.head}",
    )
    print(f"checkpoint {run_dir / CHECKPOINT_NAME}; bundle written to {out}")
    return 0
