"""The `chorus` console script: one argparse tree, each part adds its own subcommands.

This package is the one place that imports every part (docs/design.md §1, §5.1); no part imports
it. Nothing imported here pulls torch: training commands import it lazily.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from clients import drive_cli
from clients.home import cli as bridge_cli
from clients.sim import cli as simulate_cli
from service import cli as service_cli
from service.version import DISTRIBUTION, version
from trainer import compose_cli, gating_cli, train_cli
from trainer.extras import missing_extra


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """Return the full `chorus` parser with every subcommand registered.

    `argv` (None: `sys.argv`) is the command line the parser is for: `chorus train`'s options
    depend on its `--algorithm` (`trainer.train_cli.requested_algorithm`).
    """
    parser = argparse.ArgumentParser(
        prog="chorus",
        description="Serve, train and evaluate ensembles of RL home-battery controllers.",
    )
    parser.add_argument(
        "--version", action="version", version=f"%(prog)s {version()} ({DISTRIBUTION})"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    service_cli.register(sub)
    simulate_cli.register(sub)
    drive_cli.register(sub)
    bridge_cli.register(sub)
    train_cli.register(sub, train_cli.requested_algorithm(argv))
    gating_cli.register(sub)
    compose_cli.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse `argv` and run the chosen subcommand; returns the process exit code."""
    args = build_parser(argv).parse_args(argv)
    try:
        code: int = args.func(args)
    except ModuleNotFoundError as exc:
        # The commands import their extras lazily; one that finds an extra missing where it has
        # no check of its own is refused in one line, naming the extra (exit 2).
        hint = missing_extra(exc)
        if hint is None:
            raise
        print(f"chorus {args.command}: {hint}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
