"""``chorus compose``: build a format 2 bundle from a compose spec (``trainer.compose``).

``register`` imports nothing heavy; ``run`` imports onnx (train extra) and, for checkpoint
sources, torch, and says which extra to install when they are missing (torch: through
``chorus.cli.main``'s check for missing extras).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

from trainer.train_cli import TRAIN_EXTRA_HINT


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``compose`` to the ``chorus`` parser."""
    parser = sub.add_parser(
        "compose",
        help="build one bundle from members of checkpoints, bundles and ONNX actor files",
        description="Compose a format 2 bundle (docs/design.md §2) from the sources a JSON spec "
        "lists: our checkpoints, other bundles (format 1 or 2) and external ONNX actors with "
        "their declared preprocessing and action scaling (trainer/compose.py documents the "
        "spec). Checks onnx.checker, parity of every source with the composed graph (≤ 1e-5) "
        "and batch invariance, then writes the manifest with hashes.",
    )
    parser.add_argument("spec", type=Path, help="the compose spec (JSON)")
    parser.add_argument("--out", type=Path, required=True, help="bundle directory to write")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Compose, or say why not (exit 2)."""
    if importlib.util.find_spec("onnx") is None:
        print(f"chorus compose: needs 'onnx' (train extra): {TRAIN_EXTRA_HINT}", file=sys.stderr)
        return 2
    from bundles.manifest import BundleError
    from trainer.checkpoint import CheckpointError
    from trainer.compose import compose
    from trainer.validation import one_line

    try:
        out = compose(args.spec, args.out)
    except (ValueError, BundleError, CheckpointError) as exc:
        print(f"chorus compose: {one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # the output directory (reading sources gives ValueErrors)
        print(f"chorus compose: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"bundle written to {out}")
    return 0
