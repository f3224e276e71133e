"""`chorus bridge mqtt`: answer a home's MQTT readings with Chorus setpoints (design §5.7).

Importing this module imports neither paho-mqtt nor numpy: `chorus --help` works without the
`bridge` extra, and `chorus bridge mqtt` says which extra to install when paho is missing.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Mapping
from datetime import date
from typing import Any

from clients.cli_options import (
    add_controller_options,
    add_url_option,
    controller_config,
    server_url,
)
from clients.controller import ControllerConfig

BRIDGE_EXTRA = "pip install 'chorus-ensembles[bridge]'"
MAX_PASSWORD_CHARS = 4096
"""--password-file reads at most this much of its first line."""


def register(sub: Any) -> None:
    """Add `bridge` (with its `mqtt` transport) to the `chorus` parser."""
    bridge = sub.add_parser(
        "bridge",
        help="connect a home energy system to Chorus (MQTT)",
        description="Bridges between home energy systems and a Chorus server.",
    )
    transports = bridge.add_subparsers(dest="transport", required=True, metavar="TRANSPORT")
    parser = transports.add_parser(
        "mqtt",
        help="answer a home's readings topic with setpoints",
        description=(
            "Subscribe to a home's readings topic, ask the Chorus server for every hour through "
            "a BatteryController (deadline, circuit breaker and rule fallback), publish the power "
            "setpoint and the ensemble's diversity, and announce them to Home Assistant by MQTT "
            "discovery. Bad readings get a message on the error topic and an idle setpoint (0 W). "
            "Topics and payloads: docs/design.md §5.7."
        ),
    )
    broker = parser.add_argument_group("broker")
    broker.add_argument(
        "--broker", required=True, help="mqtt://[USER:PASS@]HOST[:PORT], or mqtts:// for TLS"
    )
    broker.add_argument("--username", default=None, help="MQTT user (overrides the URL's)")
    broker.add_argument(
        "--password-file",
        default=None,
        metavar="PATH",
        help="read the MQTT password from the first line of PATH (overrides the others)",
    )
    broker.add_argument(
        "--password",
        default=None,
        help="MQTT password (default: $CHORUS_MQTT_PASSWORD, then the URL's); other users can "
        "see a command line: prefer the variable or --password-file",
    )
    broker.add_argument("--tls", action="store_true", help="use TLS (implied by mqtts://)")
    broker.add_argument("--ca-file", default=None, help="CA bundle for TLS (default: system's)")
    broker.add_argument(
        "--client-id",
        default=None,
        help="MQTT client id, which keys the persistent session (default: chorus-bridge-HOME)",
    )
    broker.add_argument(
        "--qos", type=int, default=1, choices=(1, 2), help="QoS of every topic (at least 1)"
    )
    broker.add_argument(
        "--session-expiry",
        type=int,
        default=3600,  # clients.home.bridge.DEFAULT_SESSION_EXPIRY_SECONDS, without paho
        metavar="SECONDS",
        help="how long the broker queues readings for the bridge while it is away",
    )
    broker.add_argument(
        "--reconnect-max", type=int, default=30, help="longest wait between reconnects, seconds"
    )
    topics = parser.add_argument_group("topics")
    topics.add_argument(
        "--home",
        default=None,
        help="one home's id (topics and entity ids); without it the bridge serves a fleet",
    )
    topics.add_argument("--topic-prefix", default="chorus", help="topics are PREFIX/HOME/...")
    topics.add_argument("--readings-topic", default=None, help="input topic (PREFIX/HOME/readings)")
    topics.add_argument(
        "--discovery-prefix", default="homeassistant", help="Home Assistant discovery prefix"
    )
    topics.add_argument("--no-discovery", action="store_true", help="send no discovery messages")
    fleet = parser.add_argument_group(
        "fleet (many homes on one bridge: PREFIX/+/readings, homes from --homes and/or the "
        "retained PREFIX/HOME/config topics; the home options below are their defaults)"
    )
    fleet.add_argument(
        "--homes",
        default=None,
        metavar="FILE",
        help='JSON list of home profiles, e.g. [{"home": "h1", "capacity_kwh": 10}]',
    )
    fleet.add_argument(
        "--state-db",
        default=None,
        metavar="PATH",
        help="SQLite file of every home's answered hours and history (survives restarts)",
    )
    fleet.add_argument(
        "--history-hours", type=int, default=168, help="hours of history kept per home"
    )
    fleet.add_argument(
        "--share-group",
        default=None,
        help="MQTT 5 shared subscription group: bridges of one group split the homes",
    )
    fleet.add_argument("--max-batch", type=int, default=256, help="most readings per batch call")
    fleet.add_argument(
        "--batch-wait-ms", type=float, default=50.0, help="longest wait for a batch to fill"
    )
    fleet.add_argument(
        "--rate-burst", type=float, default=10.0, help="readings a home may send at once"
    )
    fleet.add_argument(
        "--rate-per-hour", type=float, default=120.0, help="sustained readings per home and hour"
    )
    server = parser.add_argument_group("Chorus server")
    add_url_option(server)
    server.add_argument(
        "--api-key",
        default=os.environ.get("CHORUS_API_KEY"),
        help="bearer key for the server (default: $CHORUS_API_KEY)",
    )
    add_controller_options(server)
    # None: chosen by the readings' format once the options are read (`_default_model`).
    server.set_defaults(model=None)
    home = parser.add_argument_group("home")
    home.add_argument(
        "--profile",
        default=None,
        metavar="PATH",
        help="the home's profile (JSON: battery, timezone, SoC unit, tariff; docs/design.md "
        "§5.8): readings then follow the home contract, and only what the served model reads is "
        "needed; it replaces --capacity-kwh, --nominal-power-kw and --timezone",
    )
    home.add_argument("--capacity-kwh", type=float, default=6.4, help="battery capacity")
    home.add_argument("--nominal-power-kw", type=float, default=5.0, help="inverter power limit")
    home.add_argument(
        "--timezone",
        default=None,
        help="IANA zone, e.g. Europe/Berlin (default: the timestamps' offsets)",
    )
    home.add_argument(
        "--holiday",
        action="append",
        type=date.fromisoformat,
        default=[],
        help="YYYY-MM-DD, repeatable",
    )
    home.add_argument(
        "--forecasts",
        default="persistence",
        choices=("persistence", "require"),
        help="missing forecasts: the current value, or an error",
    )
    home.add_argument(
        "--max-clock-skew",
        type=float,
        default=900.0,
        help="seconds a timestamp may be off the clock",
    )
    home.add_argument(
        "--no-clock-check", action="store_true", help="accept any timestamp (replays, simulations)"
    )
    parser.add_argument("--hours", type=int, default=None, help="exit after answering N hours")
    parser.add_argument("--log-level", default="info", help="logging level on stderr")
    parser.set_defaults(func=run)


HOME_DEFAULT_MODEL = "home"
"""The bundle a home-contract home is served by when ``--model`` is not given (design §5.8)."""


Profiles = list[tuple[str, dict[str, Any]]]
"""(home id, profile) of a ``--homes`` file's homes (`clients.home.fleet.load_profiles`)."""


def _default_model(args: argparse.Namespace, profiles: Profiles) -> str:
    """``--model``'s default: the home default for homes that send the home contract (a
    ``--profile`` home, or a fleet whose ``--homes`` file gives a home a ``contract``), else the
    controller's default, the 28-observation bundle."""
    if args.profile is not None or any(p.get("contract") is not None for _, p in profiles):
        return HOME_DEFAULT_MODEL
    return ControllerConfig().model


def run(args: argparse.Namespace) -> int:
    """Run the bridge until SIGINT/SIGTERM (or `--hours`); 2 for bad arguments, 1 without paho."""
    try:
        from clients.home import bridge as mqtt_bridge
    except ImportError as exc:
        print(f"chorus bridge mqtt needs paho-mqtt ({exc}): {BRIDGE_EXTRA}", file=sys.stderr)
        return 1
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr)
    if args.home is not None and (args.homes is not None or args.share_group is not None):
        print(
            "chorus bridge mqtt: --home serves one home; --homes and --share-group a fleet "
            "(leave out --home)",
            file=sys.stderr,
        )
        return 2
    if args.home is None and args.profile is not None:
        print(
            "chorus bridge mqtt: --profile is one --home's; a fleet's homes come from --homes "
            "and their config topics",
            file=sys.stderr,
        )
        return 2
    try:
        profiles = _homes(args)
        if args.model is None:
            args.model = _default_model(args, profiles)
        bridge, broker = _build(args, mqtt_bridge)
    except ValueError as exc:
        print(f"chorus bridge mqtt: {exc}", file=sys.stderr)
        return 2
    prefix = None if args.no_discovery else args.discovery_prefix
    if args.home is None:
        try:
            runner: Any = _build_fleet(args, bridge, broker, prefix, profiles)
        except ValueError as exc:
            print(f"chorus bridge mqtt: {exc}", file=sys.stderr)
            bridge.controller.client.close()
            return 2
    else:
        runner = mqtt_bridge.MqttBridge(bridge, broker, prefix)
    _check_the_served_model(bridge, args, runner.fleet if args.home is None else None)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: runner.stop())
    try:
        runner.run(max_decisions=args.hours)
    finally:
        bridge.controller.client.close()
        if bridge.store is not None:
            bridge.store.close()
    return 0


def _homes(args: argparse.Namespace) -> Profiles:
    """The ``--homes`` file's profiles, read once (none without one; ValueError naming the
    problem)."""
    if getattr(args, "homes", None) is None:
        return []
    from clients.home.fleet import load_profiles

    return load_profiles(args.homes)


def _build_fleet(
    args: argparse.Namespace, bridge: Any, broker: Any, prefix: str | None, profiles: Profiles
) -> Any:
    """The `MqttFleet` the arguments describe, with `profiles`' homes (ValueError if they are
    bad).

    `bridge` is the single-home bridge `_build` made for the defaults: its controller's client
    and config serve every home, and its store is the fleet's."""
    from clients.home import fleet

    if args.readings_topic is not None:
        raise ValueError("--readings-topic is for one --home; a fleet reads PREFIX/+/readings")
    defaults: dict[str, Any] = {
        "capacity_kwh": args.capacity_kwh,
        "nominal_power_kw": args.nominal_power_kw,
        "timezone": args.timezone,
        "holidays": [d.isoformat() for d in args.holiday],
        "forecasts": args.forecasts,
    }
    homes = fleet.Fleet(
        bridge.controller.client,
        bridge.controller.config,
        prefix=args.topic_prefix,
        store=bridge.store,
        limits=fleet.FleetLimits(args.rate_burst, args.rate_per_hour / 3600.0),
        default_skew_seconds=None if args.no_clock_check else args.max_clock_skew,
        defaults=defaults,
    )
    for home, profile in profiles:
        try:
            homes.add(home, profile)
        except fleet.ProfileError as exc:
            raise ValueError(f"--homes: home {home!r}: {exc}") from None
    if args.share_group is not None and broker.client_id is None:
        # Each member's session holds the readings the broker gave it: a stable id of its own.
        raise ValueError("--share-group needs --client-id, one stable id per bridge of the group")
    return fleet.MqttFleet(
        homes,
        broker,
        discovery_prefix=prefix,
        share_group=args.share_group,
        max_batch=args.max_batch,
        batch_wait_seconds=args.batch_wait_ms / 1000.0,
    )


def planner_battery_warning(
    manifest: Mapping[str, Any], capacity_kwh: float, power_kw: float
) -> str | None:
    """Why a bundle's planner may not fit this home's battery, or None.

    A planner (design §2; the embedded default's is the stochastic DP) answers a fraction of the
    capacity it planned for: on a battery of another capacity or power the same fraction is
    another amount of energy, so its plan no longer means what it meant. The manifest says which
    battery in ``planner.training.battery`` (``capacity_kwh``, ``nominal_power_kw``).
    """
    planner = manifest.get("planner")
    if not isinstance(planner, Mapping):
        return None
    training = planner.get("training")
    battery = training.get("battery") if isinstance(training, Mapping) else None
    if not isinstance(battery, Mapping):
        return None
    values = (battery.get("capacity_kwh"), battery.get("nominal_power_kw"))
    if not all(isinstance(v, int | float) for v in values):
        return None
    planned = [float(v) for v in values]  # type: ignore[arg-type]  # numbers, checked above
    if abs(planned[0] - capacity_kwh) <= 1e-9 and abs(planned[1] - power_kw) <= 1e-9:
        return None
    return (
        f"model {manifest.get('name')!r} blends every action with a planner made for a "
        f"{planned[0]:g} kWh / {planned[1]:g} kW battery, and this home's is "
        f"{capacity_kwh:g} kWh / {power_kw:g} kW: its plan is a fraction of the other "
        "battery. Serve a bundle composed with a planner for this battery (python -m "
        "trainer.sdp_actor --capacity-kwh C --power-kw P, then chorus compose), or use "
        "--model pooled --rule-blend 0.9 --blend-rule sdp, which plans for "
        "--capacity-kwh / --nominal-power-kw"
    )


def _check_the_served_model(bridge: Any, args: argparse.Namespace, fleet: Any = None) -> None:
    """Learn what the served model reads (so a profile home needs only that) and whether it
    plans with a context (a price planner: profile homes then send their prices and battery,
    `clients.home.profile.home_context`), and print `planner_battery_warning`, if the server can
    say. A server that cannot say yet is asked again as readings come (`clients.home.served`);
    until then every reading field is needed and no context is sent. `fleet`: a fleet's `Fleet`,
    told the same for all its homes."""
    import dataclasses

    from clients.home.served import RETRY_SECONDS, ServedModel

    served_model = ServedModel(bridge.controller.client, args.model)
    served = served_model.ask()
    if served is None:
        if bridge.config.profile is not None or fleet is not None:
            print(
                "chorus bridge mqtt: warning: cannot ask the server what the model reads; "
                "every reading field is needed and no prices are sent until it answers (asked "
                f"again every {RETRY_SECONDS:g} s)",
                file=sys.stderr,
            )
            if fleet is not None:
                fleet.served_model = served_model
            else:
                bridge.served_model = served_model
        return
    inputs, info, plans = served.inputs, served.info, served.plans
    if inputs is not None:
        logging.getLogger("chorus.bridge").info(
            "model %r reads the reading fields %s (forecasts: persistence unless sent)",
            info.name,
            ", ".join(inputs.fields()),
        )
    bridge.config = dataclasses.replace(
        bridge.config, inputs=inputs or bridge.config.inputs, send_context=plans
    )
    if fleet is not None:
        fleet.served(inputs, plans)
    if plans and bridge.config.profile is not None:
        logging.getLogger("chorus.bridge").info(
            "model %r plans with each reading's prices and the profile's battery", info.name
        )
    battery = bridge.config.battery
    warning = planner_battery_warning(info.manifest, battery.capacity_kwh, battery.nominal_power_kw)
    if warning is not None:
        print(f"chorus bridge mqtt: warning: {warning}", file=sys.stderr)


def _build(args: argparse.Namespace, mqtt_bridge: Any) -> tuple[Any, Any]:
    """The `HomeBridge` and `BrokerConfig` the arguments describe (ValueError if they are bad)."""
    from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

    from clients.client import ChorusClient, RetryPolicy
    from clients.controller import BatteryController
    from clients.home.profile import ProfileError, load_profile
    from clients.home.setpoints import HomeBattery

    try:
        zone = None if args.timezone is None else ZoneInfo(args.timezone)
    except (ZoneInfoNotFoundError, ValueError):
        raise ValueError(f"unknown --timezone {args.timezone!r}") from None
    try:
        profile = None if args.profile is None else load_profile(args.profile)
    except ProfileError as exc:
        raise ValueError(f"--profile {args.profile}: {exc}") from None
    battery = (
        HomeBattery(capacity_kwh=args.capacity_kwh, nominal_power_kw=args.nominal_power_kw)
        if profile is None
        else profile.battery()
    )
    broker = mqtt_bridge.BrokerConfig.from_url(
        args.broker,
        tls=args.tls,
        ca_file=args.ca_file,
        username=args.username,
        password=_password(args),
        client_id=args.client_id,
        qos=args.qos,
        session_expiry_seconds=args.session_expiry,
        reconnect_max_seconds=args.reconnect_max,
    )
    if not args.no_discovery:
        mqtt_bridge.check_topic("discovery prefix", args.discovery_prefix)
    from clients.home.store import HomeStore

    home = mqtt_bridge.HomeConfig(
        home=args.home or "defaults",  # a fleet's defaults: never subscribed nor published
        topics=mqtt_bridge.Topics.for_home(
            args.home or "defaults", args.topic_prefix, args.readings_topic
        ),
        battery=battery,
        timezone=zone if profile is None else profile.zone,
        holidays=frozenset(args.holiday),
        forecasts=args.forecasts,
        max_clock_skew_seconds=None if args.no_clock_check else args.max_clock_skew,
        profile=profile,
    )
    config = controller_config(
        args,
        battery_capacity_kwh=battery.capacity_kwh,
        battery_power_kw=battery.nominal_power_kw,
    )
    # Short retries, as `chorus drive` uses: the controller's deadline bounds each decision.
    retry = RetryPolicy(max_attempts=2, backoff_initial_seconds=0.02, backoff_max_seconds=0.1)
    client = ChorusClient(
        server_url(args.url),
        api_key=args.api_key,
        connect_timeout_seconds=config.deadline_seconds,
        read_timeout_seconds=config.deadline_seconds,
        retry=retry,
    )
    store = (
        None
        if args.state_db is None
        else HomeStore(args.state_db, max_rows_per_home=args.history_hours)
    )
    controller = BatteryController(client, config)
    return mqtt_bridge.HomeBridge(home, controller, store=store), broker


def _password(args: argparse.Namespace) -> str | None:
    """The MQTT password: --password-file, else --password, else $CHORUS_MQTT_PASSWORD (None: the
    URL's, if any). ValueError, never showing the file's content, if the file cannot be read."""
    if args.password_file is None:
        return args.password or os.environ.get("CHORUS_MQTT_PASSWORD") or None
    try:
        with open(args.password_file, encoding="utf-8") as handle:
            return handle.readline(MAX_PASSWORD_CHARS).rstrip("\r\n")
    except (OSError, UnicodeDecodeError) as exc:
        reason = (exc.strerror or type(exc).__name__) if isinstance(exc, OSError) else "not UTF-8"
        raise ValueError(f"cannot read --password-file {args.password_file!r}: {reason}") from None
