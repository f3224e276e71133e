blueprint:
  name: Chorus readings
  description: >-
    Publishes one Chorus reading per clock hour (the home contract, docs/design.md §5.8) on
    `<prefix>/<home>/readings` for `chorus bridge mqtt --profile`, at hh:59:50 for the hour that
    ends at the next full hour. Energies are hourly utility meters (Settings → Devices & services →
    Helpers: an Integral of your PV, grid and battery power sensors, then a Utility meter with the
    hourly cycle on each; or the kWh sensors your inverter already has). The SoC is sent in percent:
    give the home's profile `"soc_unit": "percent"`. Unavailable sensors are sent as they are, so the
    bridge answers with an error naming the field and holds the battery (nothing is invented).
  domain: automation
  author: Chorus
  source_url: https://github.com/chorus-ensembles/chorus/blob/main/examples/home-assistant/chorus_readings.yaml
  homeassistant:
    min_version: 2024.10.0
  input:
    home_id:
      name: Home id
      description: The home's id in the topics (chorus bridge mqtt --home).
      default: home1
      selector:
        text: {}
    topic_prefix:
      name: Topic prefix
      description: The bridge's --topic-prefix.
      default: chorus
      selector:
        text: {}
    pv_energy:
      name: PV energy this hour
      description: Hourly utility meter of the PV energy (kWh); a home without PV can use a meter that stays 0.
      selector:
        entity:
          filter:
            - domain: sensor
              device_class: energy
    grid_import_energy:
      name: Grid import this hour
      description: Hourly utility meter of the energy bought from the grid (kWh), from the grid meter.
      selector:
        entity:
          filter:
            - domain: sensor
              device_class: energy
    grid_export_energy:
      name: Grid export this hour
      description: Hourly utility meter of the energy fed into the grid (kWh), from the grid meter.
      selector:
        entity:
          filter:
            - domain: sensor
              device_class: energy
    battery_charge_energy:
      name: Battery charge this hour
      description: Hourly utility meter of the energy into the battery (kWh).
      selector:
        entity:
          filter:
            - domain: sensor
              device_class: energy
    battery_discharge_energy:
      name: Battery discharge this hour
      description: Hourly utility meter of the energy out of the battery (kWh).
      selector:
        entity:
          filter:
            - domain: sensor
              device_class: energy
    battery_soc:
      name: Battery state of charge
      description: The battery's SoC in percent.
      selector:
        entity:
          filter:
            - domain: sensor
              device_class: battery
    price_sensor:
      name: Electricity price
      description: The import price of the current hour (a dynamic-price sensor, e.g. Nord Pool, Tibber, EPEX Spot).
      selector:
        entity:
          filter:
            - domain: sensor
    price_scale:
      name: Price scale
      description: Multiplies the price sensor to give currency per kWh (1 for EUR/kWh, 0.01 for ct/kWh).
      default: 1
      selector:
        number:
          min: 0.0001
          max: 1000
          step: 0.0001
          mode: box
    price_ahead_attribute:
      name: Prices ahead (attribute, optional)
      description: >-
        Attribute of the price sensor holding the coming hours' prices (a list of numbers, or of
        objects with a start and a value), e.g. raw_tomorrow; empty: none are sent.
      default: ""
      selector:
        text: {}
    price_ahead_start_key:
      name: Start key of a price entry
      description: Key of an entry's start time (Nord Pool start, EPEX Spot start_time).
      default: start
      selector:
        text: {}
    price_ahead_value_key:
      name: Value key of a price entry
      description: Key of an entry's price (Nord Pool value, EPEX Spot price_per_kwh).
      default: value
      selector:
        text: {}

mode: single

triggers:
  - trigger: time_pattern
    minutes: "59"
    seconds: "50"

variables:
  home_id: !input home_id
  topic_prefix: !input topic_prefix
  pv_energy: !input pv_energy
  grid_import_energy: !input grid_import_energy
  grid_export_energy: !input grid_export_energy
  battery_charge_energy: !input battery_charge_energy
  battery_discharge_energy: !input battery_discharge_energy
  battery_soc: !input battery_soc
  price_sensor: !input price_sensor
  price_scale: !input price_scale
  price_ahead_attribute: !input price_ahead_attribute
  price_ahead_start_key: !input price_ahead_start_key
  price_ahead_value_key: !input price_ahead_value_key

actions:
  - action: mqtt.publish
    data:
      topic: "{{ topic_prefix }}/{{ home_id }}/readings"
      qos: 1
      retain: false
      payload: >-
        {%- set end = (now() + timedelta(minutes=1)).replace(minute=0, second=0, microsecond=0) -%}
        {%- set imp = states(grid_import_energy) -%}
        {%- set exp = states(grid_export_energy) -%}
        {%- set chg = states(battery_charge_energy) -%}
        {%- set dis = states(battery_discharge_energy) -%}
        {%- set price = states(price_sensor) -%}
        {#- net = import - export, battery = charge - discharge: the bridge derives the load.
            A sensor that is not a number is sent as it is, so the bridge names it. -#}
        {%- set reading = {
          "timestamp": end.isoformat(),
          "pv_kwh": states(pv_energy),
          "net_kwh": (imp | float - exp | float) if (imp | is_number and exp | is_number)
                     else (exp if imp | is_number else imp),
          "battery_kwh": (chg | float - dis | float) if (chg | is_number and dis | is_number)
                         else (dis if chg | is_number else chg),
          "soc": states(battery_soc),
          "price_per_kwh": (price | float * price_scale | float) if price | is_number else price,
        } -%}
        {%- set ns = namespace(ahead=[]) -%}
        {%- if price_ahead_attribute -%}
          {%- for entry in state_attr(price_sensor, price_ahead_attribute) or [] -%}
            {%- if entry is mapping -%}
              {%- if as_timestamp(entry[price_ahead_start_key]) >= as_timestamp(end) -%}
                {%- set ns.ahead = ns.ahead + [entry[price_ahead_value_key] | float * price_scale | float] -%}
              {%- endif -%}
            {%- else -%}
              {%- set ns.ahead = ns.ahead + [entry | float * price_scale | float] -%}
            {%- endif -%}
          {%- endfor -%}
        {%- endif -%}
        {%- if ns.ahead -%}
          {%- set reading = dict(reading, price_ahead_per_kwh=ns.ahead[:48]) -%}
        {%- endif -%}
        {{ reading | to_json }}
