"""Chorus: serve, train and evaluate ensembles of RL home-battery controllers.

The import packages are `service` (the server), `clients` (client, controller, home bridge,
simulator), `bundles` (the bundle contract), `trainer` (trainers and bundle writers) and this
one, the `chorus` command's entry point (`chorus.cli`)."""

from service.version import version as _version

__version__ = _version()
