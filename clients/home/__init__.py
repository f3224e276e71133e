"""Chorus for real homes: readings → observations, actions → power setpoints, and an MQTT bridge.

=============  =========================================================================
module         what it holds
=============  =========================================================================
`features`     a home's hourly readings → the 28 CityLearn observations (the conventions)
`profile`      a home's profile (battery, zone, SoC unit, tariff), its readings (home contract)
`setpoints`    action (fraction of capacity) ↔ charge/discharge power in W for a battery
`bridge`       `HomeBridge` (readings in, setpoint/diversity/error out) over MQTT (paho)
`simulated`    the simulated battery as a home that publishes readings (examples, tests)
`cli`          `chorus bridge mqtt`
=============  =========================================================================

`features` and `setpoints` need numpy only; `bridge` needs paho-mqtt, the `bridge` extra
(``pip install 'chorus-ensembles[bridge]'``).
"""
