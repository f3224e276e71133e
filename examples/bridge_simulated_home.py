"""Drive `chorus bridge mqtt` from the simulated battery: the whole home loop before a real home.

Three things run beside this script (each in its own terminal):

    mosquitto -p 1883                                     # any MQTT broker
    .venv/bin/chorus serve                                # Chorus on 127.0.0.1:8000
    .venv/bin/chorus bridge mqtt --broker mqtt://127.0.0.1:1883 --home house6 --no-clock-check

Then:

    .venv/bin/python examples/bridge_simulated_home.py --broker mqtt://127.0.0.1:1883 --home house6

The script plays building 6 of CityLearn 2022 as a home: every hour it publishes the reading its
energy system would send to ``chorus/house6/readings``, waits for ``chorus/house6/setpoint`` and
applies the answer to the simulated battery; at the end it prints the week's costs against no
battery. `--no-clock-check` is needed only because a simulated week runs in seconds. Watch the
messages with ``mosquitto_sub -t 'chorus/#' -v``; Home Assistant sees the entities by discovery.
"""

from __future__ import annotations

import argparse

from clients.home.bridge import BrokerConfig, Topics
from clients.home.simulated import SimulatedHome


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--broker", default="mqtt://127.0.0.1:1883", help="mqtt://HOST:PORT")
    parser.add_argument("--home", default="house6", help="the home id the bridge was given")
    parser.add_argument("--building", type=int, default=6, help="CityLearn building 1..17")
    parser.add_argument("--hours", type=int, default=168, help="hours to drive (a week)")
    args = parser.parse_args()

    home = SimulatedHome(
        BrokerConfig.from_url(args.broker), Topics.for_home(args.home), args.building
    )
    run = home.run(args.hours)
    costs = run.env.costs()
    served = sum(source == "server" for source in run.sources)
    print(f"{args.hours} hours of building {args.building}: {served} answered by the ensemble")
    print(f"price {costs.price_cost[0]:.2f} vs {costs.noop_price_cost[0]:.2f} with no battery")
    print(f"emission {costs.emission_cost[0]:.2f} vs {costs.noop_emission_cost[0]:.2f} kg")
    print(
        f"score {costs.score[0]:.4f} (1 = no battery); setpoints from {run.power_w.min():.0f} "
        f"to {run.power_w.max():.0f} W; readings re-sent {run.republished} times"
    )


if __name__ == "__main__":
    main()
