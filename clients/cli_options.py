"""What every ``chorus`` subcommand's options share: one spelling per concept.

- ``--out DIR``: where output files go (simulate, drive, train, export, evaluate);
- ``--jobs N``: how many things run at once (drive: requests, evaluate: training runs);
- ``--model NAME``: a model's name (drive and bridge: on the server; train and export: the bundle
  written), and ``--model-version`` its version (train, export);
- ``--url`` and ``--api-key``: the server (drive, bridge), by default ``$CHORUS_URL`` (else
  :data:`DEFAULT_URL`) and ``$CHORUS_API_KEY``;
- ``--buildings``: numbers and ranges, by default the held-out set
  (``clients.sim.splits.DEFAULT_BUILDINGS``; simulate, drive).

Old spellings (``--threads``, ``--name``, ``--version``) still parse, unlisted
(:func:`add_deprecated_alias`). Imported by ``trainer`` too, which may see ``clients``.
"""

from __future__ import annotations

import argparse
import os
from typing import Any

from clients.client import URL_ENV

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
