"""`chorus drive`: the simulated battery driven by a Chorus server over HTTP (design §4, §5.1).

The `client` extra is enough: the progress line is our own (no tqdm), `--metrics-port` needs
prometheus-client and the plots need matplotlib (without it, `--out` still writes the CSVs and says
how to get the plots). `--fail-on-fallback` makes it a CI check: exit 1 if any hour fell back.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any, TextIO

from clients import metrics
from clients.cli_options import (
    add_controller_options,
    add_deprecated_alias,
    add_url_option,
    controller_config,
    server_url,
)
from clients.client import ChorusClient
from clients.drive import (
    DriveConfig,
    DriveResult,
    PlotsUnavailableError,
    drive,
    plot_scores,
    plot_week,
    simulate_policy,
    write_trajectory_csv,
)
from clients.errors import AuthError, BadRequestError, ChorusError, NotFoundError
from clients.metrics import MetricsUnavailableError
from clients.retry import NO_RETRY
from clients.sim import oracle, worlds
from clients.sim.costs import Costs, ratio_of_sums_score
from clients.sim.splits import DEFAULT_BUILDINGS, SPLITS, parse_buildings

REFERENCE_POLICY = "rbc_tou"
DEFAULT_LABEL = "default"  # a run with the bundle's own default strategy
PROGRESS_INTERVAL_SECONDS = 0.5
EXIT_FELL_BACK = 1
"""Exit status of a `--fail-on-fallback` drive in which some hour fell back."""
EXIT_BAD_ARGUMENTS = 2


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each default; an option defaulting to None says in its help what None means."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or isinstance(action.default, bool):
            return action.help
        return super()._get_help_string(action)


def register(sub: Any) -> None:
    """Add the `drive` subcommand to the `chorus` parser."""
    parser = sub.add_parser(
        "drive",
        help="drive the simulated battery with a Chorus server over HTTP",
        description=(
            "Run the CityLearn 2022 battery simulator for the chosen buildings and split, asking "
            "the server for every decision (one call per building-hour, or one batch call per "
            "hour with --batch). A BatteryController falls back to a rule when the server fails, "
            "so the drive always completes. Prints price, emission, score, fallbacks and mean "
            "diversity per building."
        ),
        formatter_class=_HelpFormatter,
    )
    add_url_option(parser)
    add_controller_options(parser, several_strategies=True)
    parser.add_argument(
        "--api-key",
        default=None,
        help="bearer key for the server (default: $CHORUS_API_KEY)",
    )
    parser.add_argument(
        "--buildings",
        default=DEFAULT_BUILDINGS,
        help="buildings as numbers and ranges; by default the held-out set",
    )
    parser.add_argument("--split", default="test", choices=sorted(SPLITS), help="data split")
    parser.add_argument(
        "--world",
        default=None,
        help="drive the buildings in a world of the zoo (chorus simulate --list-worlds: another "
        "tariff, export credit and battery, scored by the bill); a model with a price planner "
        "(home) gets each home's prices and battery as the request's context",
    )
    parser.add_argument("--batch", action="store_true", help="one act/batch call per hour")
    parser.add_argument("--hours", type=int, default=None, help="stop after this many decisions")
    parser.add_argument(
        "--jobs", type=int, default=None, help="concurrent requests (default: one per building)"
    )
    add_deprecated_alias(parser, "--threads", "jobs", type=int)
    parser.add_argument("--out", type=Path, default=None, help="write CSV, plots and summary here")
    parser.add_argument("--week", type=int, default=0, help="week of the drive to plot (0 = first)")
    parser.add_argument(
        "--plot-building",
        type=int,
        default=None,
        help="building whose week is plotted (default: first)",
    )
    parser.add_argument("--json", action="store_true", help="print the per-building rows as JSON")
    parser.add_argument(
        "--bound",
        action="store_true",
        help="also report the hindsight bound and the share of achievable savings, (1 - score) / "
        "(1 - bound), beside every score, as chorus simulate --bound (2 LPs per building, seconds "
        "each; needs scipy, the train extra; not with --hours)",
    )
    parser.add_argument(
        "--metrics-port",
        type=int,
        default=None,
        help="serve the controller's Prometheus metrics on 127.0.0.1:PORT during the drive",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    parser.add_argument(
        "--fail-on-fallback",
        action="store_true",
        help=f"exit {EXIT_FELL_BACK} when any hour fell back (a CI check that the server answered)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run `chorus drive`; returns the exit code (2: bad arguments, 1: see --fail-on-fallback)."""
    args.url = server_url(args.url)
    try:
        buildings = tuple(parse_buildings(args.buildings))
        if args.hours is not None and args.hours < 1:
            raise ValueError(f"--hours must be >= 1, got {args.hours}")
        if args.bound and args.hours is not None:
            raise ValueError("--bound is the optimum of the whole split; drop --hours")
        if args.world is not None and (args.bound or args.out is not None):
            raise ValueError(
                "--world drives without --bound and --out (chorus simulate --world NAME --bound "
                "gives a world's bound)"
            )
        the_world = None if args.world is None else worlds.world(args.world)
        configs = [_config(args, buildings, s, the_world) for s in _strategies(args.strategy)]
        _preflight(args, configs)
    except ValueError as exc:
        print(f"chorus drive: {exc}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    show = not (args.no_progress or args.json)
    try:
        serving = metrics.serving_metrics(args.metrics_port) if args.metrics_port else nullcontext()
        with serving:
            results = [_drive_with_progress(c, show=show) for c in configs]
    except MetricsUnavailableError as exc:
        print(f"chorus drive: {exc}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    bounds = _bounds(buildings, args.split) if args.bound else None
    if args.json:
        rows = [
            dict(
                row.as_json(),
                strategy=_label(r.config),
                discharge_guard=r.config.controller.discharge_guard,
                rule_blend=r.config.controller.rule_blend,
                blend_rule=None
                if r.config.controller.rule_blend is None
                else r.config.controller.blend_rule,
                **_bound_fields(bounds, i, row.score),
            )
            for r in results
            for i, row in enumerate(r.buildings)
        ]
        print(json.dumps(rows, indent=2))
    else:
        for result in results:
            print(format_result(result, bounds))
    if args.out is not None:
        _write_outputs(args, results)
    fallbacks = sum(b.fallbacks for r in results for b in r.buildings)
    if args.fail_on_fallback and fallbacks:
        print(f"chorus drive: {fallbacks} building-hours fell back", file=sys.stderr)
        return EXIT_FELL_BACK
    return 0


def _preflight(args: argparse.Namespace, configs: Sequence[DriveConfig]) -> None:
    """Refuse a model or strategy the server does not have, before hours of fallback driving.

    Only a refusal (auth, unknown model, bad request) is fatal. An unreachable or failing server,
    or a malformed answer, is a warning: the controller's fallback covers it, and the drive shows
    the controller riding out the outage.

    Raises:
        ValueError: the server answered that the model is unknown or lacks a strategy.
    """
    with ChorusClient(args.url, api_key=args.api_key, retry=NO_RETRY) as client:
        try:
            info = client.model(args.model)
        except (AuthError, NotFoundError, BadRequestError) as exc:
            raise ValueError(f"model {args.model!r}: {exc}") from None
        except ChorusError as exc:
            print(f"chorus drive: warning: cannot check the model ({exc})", file=sys.stderr)
            return
    for config in configs:
        strategy = config.controller.strategy
        if strategy is not None and strategy not in info.strategies:
            supported = ", ".join(info.strategies)
            raise ValueError(
                f"model {args.model!r} does not support strategy {strategy!r}; "
                f"it supports: {supported}"
            )


def _strategies(text: str | None) -> list[str | None]:
    if text is None:
        return [None]
    names = [s.strip() for s in text.split(",")]
    if not all(names):
        raise ValueError(f"bad --strategy {text!r}: empty name")
    return list(dict.fromkeys(names))  # keep order, drop repeats


def _config(
    args: argparse.Namespace,
    buildings: tuple[int, ...],
    strategy: str | None,
    world: worlds.World | None = None,
) -> DriveConfig:
    return DriveConfig(
        world=world,
        url=args.url,
        buildings=buildings,
        split=args.split,
        batch=args.batch,
        api_key=args.api_key,
        hours=args.hours,
        threads=args.jobs,
        controller=controller_config(args, strategy=strategy),
    )


def _label(config: DriveConfig) -> str:
    return config.controller.strategy or DEFAULT_LABEL


def _drive_with_progress(config: DriveConfig, *, show: bool) -> DriveResult:
    if not show:
        return drive(config)
    rows = SPLITS[config.split]
    total = rows.stop - rows.start - 1
    if config.hours is not None:
        total = min(total, config.hours)
    progress = Progress(_label(config), total, sys.stderr)
    try:
        return drive(config, progress=progress.update)
    finally:
        progress.close()


class Progress:
    """`label: done/total h` on one stderr line, rewritten at most every half second."""

    def __init__(self, label: str, total_hours: int, stream: TextIO) -> None:
        self.label = label
        self.total_hours = total_hours
        self.done_hours = 0
        self._stream = stream
        self._shown_at = -PROGRESS_INTERVAL_SECONDS

    def update(self, hours: int) -> None:
        """Count `hours` more decisions; redraw when the interval has passed."""
        self.done_hours += hours
        if time.monotonic() - self._shown_at >= PROGRESS_INTERVAL_SECONDS:
            self._draw()

    def close(self) -> None:
        """Draw the final count and end the line."""
        self._draw()
        self._stream.write("\n")
        self._stream.flush()

    def _draw(self) -> None:
        self._shown_at = time.monotonic()
        self._stream.write(f"\r{self.label}: {self.done_hours}/{self.total_hours} h")
        self._stream.flush()


def _bounds(buildings: Sequence[int], split: str) -> oracle.Bounds | None:
    """The hindsight bounds, or None (and a note on stderr) without scipy."""
    try:
        return oracle.hindsight_bounds(buildings, split)
    except oracle.OracleUnavailable as exc:
        print(f"chorus drive: no share of achievable savings: {exc}", file=sys.stderr)
        return None


def _bound_fields(bounds: oracle.Bounds | None, index: int, score: float) -> dict[str, float]:
    """`hindsight_bound` and `savings_share` of one building's JSON row (as chorus simulate)."""
    if bounds is None:
        return {}
    bound = float(bounds.per_building[index])
    return {"hindsight_bound": bound, "savings_share": oracle.savings_share(score, bound)}


def format_result(result: DriveResult, bounds: oracle.Bounds | None = None) -> str:
    """A human-readable table of one drive; with `bounds`, bound and share beside every score."""
    header = (
        f"{'building':>8} {'price':>10} {'emission':>10} {'score':>7} {'fallbacks':>9} "
        f"{'requests':>8} {'D^a':>7} {'D^σ':>7}"
    )
    lines = [
        f"strategy {_label(result.config)} · split {result.config.split} · "
        f"{'batch' if result.config.batch else 'per-request'}"
        + ("" if result.config.world is None else f" · world {result.config.world.name}")
        + _guard_label(result.config.controller.discharge_guard)
        + (
            ""
            if result.config.controller.rule_blend is None
            else f" · rule blend {result.config.controller.rule_blend:g} "
            f"({result.config.controller.blend_rule})"
        ),
        header + ("" if bounds is None else f" {'bound':>6} {'share':>6}"),
    ]
    for i, row in enumerate(result.buildings):
        line = (
            f"{row.building:>8} {row.price_cost:>10.2f} {row.emission_cost:>10.2f} "
            f"{row.score:>7.4f} {row.fallbacks:>9} {row.requests:>8} "
            f"{_num(row.mean_action_std):>7} {_num(row.mean_sigma_cv):>7}"
        )
        if bounds is not None:
            share = oracle.savings_share(row.score, float(bounds.per_building[i]))
            line += f" {bounds.per_building[i]:>6.4f} {share:>6.1%}"
        lines.append(line)
    lines.append(
        f"{'all':>8} score {result.score:.4f} (ratio of sums) · {result.requests} requests in "
        f"{result.wall_seconds:.1f} s = {result.requests_per_second:.0f} requests/s, "
        f"{result.decisions_per_second:.0f} building-hours/s"
    )
    if bounds is not None:
        share = oracle.savings_share(result.score, bounds.set_score)
        lines.append(
            f"hindsight bound of the set: {bounds.set_score:.4f}; "
            f"share of achievable savings: {share:.1%}"
        )
    return "\n".join(lines)


def _guard_label(share: float | None) -> str:
    return "" if share is None else f" · discharge guard {share:g} × shortfall"


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"


def _write_outputs(args: argparse.Namespace, results: Sequence[DriveResult]) -> None:
    """CSV and JSON per strategy, a markdown summary, and (with matplotlib) the plots."""
    out: Path = args.out
    config = results[0].config
    reference = simulate_policy(config.buildings, config.split, REFERENCE_POLICY, config.hours)
    for result in results:
        folder = out / _label(result.config)
        folder.mkdir(parents=True, exist_ok=True)
        write_trajectory_csv(result.trajectory, folder / "trajectory.csv")
        rows = [b.as_json() for b in result.buildings]
        (folder / "buildings.json").write_text(json.dumps(rows, indent=2) + "\n")
    (out / "summary.md").write_text(summary_markdown(results, reference))
    plot_building = config.buildings[0] if args.plot_building is None else args.plot_building
    if plot_building not in config.buildings:
        print(f"chorus drive: --plot-building {plot_building} was not driven", file=sys.stderr)
        return
    reference_scores = [float(s) for s in reference.score]
    try:
        for result in results:
            folder = out / _label(result.config)
            index = config.buildings.index(plot_building)
            name = f"week{args.week}_building{plot_building}.png"
            plot_week(result.trajectory, index, args.week, folder / name)
            own = {_label(result.config): [b.score for b in result.buildings]}
            plot_scores(
                config.buildings,
                {**own, REFERENCE_POLICY: reference_scores},
                folder / "scores.png",
                f"{_label(result.config)} vs {REFERENCE_POLICY}, split {config.split}",
            )
        every = {_label(r.config): [b.score for b in r.buildings] for r in results}
        plot_scores(
            config.buildings,
            {**every, REFERENCE_POLICY: reference_scores},
            out / "scores.png",
            f"score per building, split {config.split}",
        )
    except PlotsUnavailableError as exc:
        print(f"chorus drive: {exc}", file=sys.stderr)


def summary_markdown(results: Sequence[DriveResult], reference: Costs) -> str:
    """Markdown table: score per building and overall for each strategy beside RBC_ToU."""
    buildings = results[0].config.buildings
    header = "| strategy | all (ratio of sums) | " + " | ".join(f"b{b}" for b in buildings)
    header += " | fallbacks | requests | wall s | requests/s |"
    rule = "|" + "---|" * (len(buildings) + 6)
    lines = [header, rule]
    for r in results:
        cells = " | ".join(f"{b.score:.4f}" for b in r.buildings)
        fallbacks = sum(b.fallbacks for b in r.buildings)
        lines.append(
            f"| {_label(r.config)} | {r.score:.4f} | {cells} | {fallbacks} | {r.requests} | "
            f"{r.wall_seconds:.1f} | {r.requests_per_second:.0f} |"
        )
    cells = " | ".join(f"{s:.4f}" for s in reference.score)
    lines.append(
        f"| {REFERENCE_POLICY} (in-process) | {ratio_of_sums_score(reference):.4f} | {cells} "
        "| - | - | - | - |"
    )
    mode = "batch (one act/batch call per hour)" if results[0].config.batch else "per-request"
    return (
        f"Split `{results[0].config.split}`, {mode}; score 1.0 = no battery, lower is better.\n\n"
        + "\n".join(lines)
        + "\n"
    )
