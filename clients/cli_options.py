"""What every ``chorus`` subcommand's options share: one spelling per concept.

- ``--out DIR``: where output files go (simulate, drive, train, export, evaluate);
- ``--jobs N``: how many things run at once (drive: requests, evaluate: training runs);
- ``--model NAME``: a model's name (drive and bridge: on the server; train and export: the bundle
  written), and ``--model-version`` its version (train, export);
- ``--url`` and ``--api-key``: the server (drive, bridge), by default ``$CHORUS_URL`` (else
  :data:`DEFAULT_URL`) and ``$CHORUS_API_KEY``;
- ``--buildings``: numbers and ranges, by default the held-out set
  (``clients.sim.splits.DEFAULT_BUILDINGS``; simulate, drive);
- the controller's settings (drive and bridge): :func:`add_controller_options` declares them once
  and :func:`controller_config` turns them into the one ``ControllerConfig``, so both commands
  spell, default and check them alike (a bad value: exit 2 with one line naming it).

Old spellings (``--threads``, ``--name``, ``--version``) still parse, unlisted
(:func:`add_deprecated_alias`). Imported by ``trainer`` too, which may see ``clients``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from typing import Any

from clients.client import URL_ENV
from clients.controller import DEFAULT_FALLBACK, ControllerConfig
from clients.sim.baselines import POLICIES
from clients.sim.blend import BLEND_RULES

DEFAULT_URL = "http://127.0.0.1:8000"
"""The server `--url` means when neither the option nor ``$CHORUS_URL`` names one."""


def add_deprecated_alias(
    parser: argparse.ArgumentParser, option: str, dest: str, **kwargs: Any
) -> None:
    """Accept ``option``, an old spelling of the option storing ``dest``, without listing it.

    ``kwargs`` are the current option's (its ``type``); ``default=SUPPRESS`` leaves the default
    to the current spelling, which argparse set first.
    """
    parser.add_argument(
        option, dest=dest, default=argparse.SUPPRESS, help=argparse.SUPPRESS, **kwargs
    )


def add_url_option(parser: Any) -> None:
    """``--url`` on a parser or argument group; :func:`server_url` reads it."""
    parser.add_argument(
        "--url", default=None, help=f"server base URL (default: ${URL_ENV}, else {DEFAULT_URL})"
    )


def server_url(value: str | None) -> str:
    """The server a ``--url`` value names: itself, else ``$CHORUS_URL``, else the default."""
    return value or os.environ.get(URL_ENV) or DEFAULT_URL


def add_model_options(
    parser: argparse.ArgumentParser, *, default: str | None, name_help: str, version_help: str
) -> None:
    """``--model`` and ``--model-version`` of a command that writes a bundle (stored as ``name``
    and ``version``), accepting the old ``--name`` and ``--version``."""
    parser.add_argument("--model", dest="name", default=default, help=name_help)
    parser.add_argument("--model-version", dest="version", default=None, help=version_help)
    add_deprecated_alias(parser, "--name", "name")
    add_deprecated_alias(parser, "--version", "version")


# --- the controller's settings (drive, bridge) ---------------------------------------------------


def json_object(text: str) -> dict[str, Any]:
    """argparse type for ``--params``: a JSON object, with a message that says what is wrong."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON ({exc.msg}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object, got {text!r}")
    return value


def number_in(text: str, low: float, high: float, closed: bool, what: str) -> float:
    """A float in [low, high] (``closed``) or [low, high), else argparse's error naming ``what``;
    NaN is never in a range."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (low <= value <= high if closed else low <= value < high):
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
    return value


def positive_seconds(text: str) -> float:
    """argparse type for a time: finite and > 0 (``inf`` would never time out)."""
    value = number_in(text, 0.0, math.inf, False, "a finite number of seconds > 0")
    if value == 0.0:
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds > 0, got {text!r}")
    return value


def _threshold(text: str) -> float:
    """argparse type for --max-action-std / --max-sigma-cv: finite and >= 0."""
    return number_in(text, 0.0, math.inf, False, "a finite number >= 0")


def _guard_share(text: str) -> float:
    """argparse type for --discharge-guard: a finite fraction >= 0."""
    return number_in(text, 0.0, math.inf, False, "a finite fraction >= 0")


def _blend_weight(text: str) -> float:
    """argparse type for --rule-blend: a weight in [0, 1]."""
    return number_in(text, 0.0, 1.0, True, "a weight in [0, 1]")


def add_controller_options(parser: Any, *, several_strategies: bool = False) -> None:
    """The ``BatteryController``'s settings on a parser or argument group; read them with
    :func:`controller_config`. ``several_strategies``: ``--strategy`` may list several, comma
    separated (``chorus drive`` compares them; the caller splits the list)."""
    defaults = ControllerConfig()
    parser.add_argument("--model", default=defaults.model, help="bundle name on the server")
    parser.add_argument(
        "--strategy",
        default=None,
        help="aggregation strategy"
        + (", or several separated by commas to compare them" if several_strategies else "")
        + " (default: the bundle's default strategy)",
    )
    parser.add_argument(
        "--params",
        type=json_object,
        default=None,
        help="strategy params as a JSON object, e.g. '{\"radius\": 0.05}'",
    )
    parser.add_argument(
        "--deadline",
        type=positive_seconds,
        default=defaults.deadline_seconds,
        help="seconds the controller waits per decision",
    )
    parser.add_argument(
        "--max-action-std", type=_threshold, default=None, help="fall back when D^a exceeds this"
    )
    parser.add_argument(
        "--max-sigma-cv", type=_threshold, default=None, help="fall back when D^σ exceeds this"
    )
    parser.add_argument(
        "--fallback",
        default=DEFAULT_FALLBACK,
        choices=sorted(POLICIES),
        help="fallback rule (clients.sim.baselines)",
    )
    parser.add_argument(
        "--discharge-guard",
        type=_guard_share,
        default=None,
        metavar="FRACTION",
        help="discharge at most FRACTION of the observed hour's shortfall max(load - PV, 0), so "
        "stored energy is not exported; applied to the server's and the fallback's actions "
        "(clients.guard; 1.0 was chosen on fold 1's sources' train split; default: no guard)",
    )
    parser.add_argument(
        "--rule-blend",
        type=_blend_weight,
        default=None,
        metavar="ALPHA",
        help="act with (1 - ALPHA) x the server's action + ALPHA x the --blend-rule's "
        "(clients.controller; for rbc_chorus 0.4 and for sdp 0.9 were chosen on each fold's "
        "sources' train split; default: the server's action); the discharge guard, if set, "
        "bounds the blend",
    )
    parser.add_argument(
        "--blend-rule",
        choices=sorted(BLEND_RULES),
        default=None,
        help="the rule --rule-blend mixes in: rbc_chorus, the hand rule (the default), or sdp, "
        "the stochastic dynamic program fitted on fold 1's sources for the battery "
        "(clients/sim/sdp.py; seconds at start)",
    )


def controller_config(args: argparse.Namespace, **settings: Any) -> ControllerConfig:
    """The ``ControllerConfig`` of :func:`add_controller_options`'s options in ``args``.

    ``settings`` are the command's own (``strategy`` when it split a list, the home's battery);
    they override the options. Raises ValueError, naming the option, for a combination no single
    option's check can see.
    """
    if args.blend_rule is not None and args.rule_blend is None:
        raise ValueError("--blend-rule needs --rule-blend ALPHA, the rule's weight")
    options: dict[str, Any] = {
        # None: the command picks by what it serves (the bridge: `home` for a profile home).
        "model": ControllerConfig().model if args.model is None else args.model,
        "strategy": args.strategy,
        "params": args.params,
        "deadline_seconds": args.deadline,
        "max_action_std": args.max_action_std,
        "max_sigma_cv": args.max_sigma_cv,
        "fallback": args.fallback,
        "discharge_guard": args.discharge_guard,
        "rule_blend": args.rule_blend,
    }
    if args.blend_rule is not None:
        options["blend_rule"] = args.blend_rule
    return ControllerConfig(**(options | settings))
