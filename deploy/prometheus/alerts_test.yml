# Unit tests for alerts.yml: `promtool test rules alerts_test.yml`. Each alert is shown firing on
# a synthetic series that should page and staying quiet on one that should not.
rule_files:
  - alerts.yml

evaluation_interval: 1m

tests:
  # 2% of requests fail with a 500 (fires); 4xx client mistakes alone never fire.
  - interval: 1m
    input_series:
      - series: 'chorus_requests_total{model="default",strategy="sigma_weighted",endpoint="/v1/models/{name}/act",code="200"}'
        values: '0+98x30'
      - series: 'chorus_requests_total{model="default",strategy="sigma_weighted",endpoint="/v1/models/{name}/act",code="500"}'
        values: '0+2x30'
      - series: 'chorus_requests_total{model="default",strategy="sigma_weighted",endpoint="/v1/models/{name}/act",code="422"}'
        values: '0+50x30'
    alert_rule_test:
      - eval_time: 4m
        alertname: ChorusHighErrorRate
        exp_alerts: []
      - eval_time: 15m
        alertname: ChorusHighErrorRate
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              runbook_url: "deploy/README.md#chorushigherrorrate"
              summary: "Chorus answers 1.333% of requests with a 5xx"
              description: "More than 1% of requests have failed with a server error for 5 minutes. Client mistakes are 4xx and do not count; a 5xx is a bug or a broken bundle."

  - interval: 1m
    input_series:
      - series: 'chorus_requests_total{model="default",strategy="mean",endpoint="/v1/models/{name}/act",code="422"}'
        values: '0+100x30'
      - series: 'chorus_requests_total{model="default",strategy="mean",endpoint="/v1/models/{name}/act",code="200"}'
        values: '0+100x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: ChorusHighErrorRate
        exp_alerts: []

  # Two deployments: 2% of namespace a's requests fail, b's busy traffic is clean. Summed over
  # both the ratio is 0.02% and nothing would fire; per namespace and job, a's alert fires.
  - interval: 1m
    input_series:
      - series: 'chorus_requests_total{namespace="a",job="chorus",endpoint="/v1/models/{name}/act",code="200"}'
        values: '0+98x30'
      - series: 'chorus_requests_total{namespace="a",job="chorus",endpoint="/v1/models/{name}/act",code="500"}'
        values: '0+2x30'
      - series: 'chorus_requests_total{namespace="b",job="chorus",endpoint="/v1/models/{name}/act",code="200"}'
        values: '0+10000x30'
    alert_rule_test:
      - eval_time: 15m
        alertname: ChorusHighErrorRate
        exp_alerts:
          - exp_labels:
              severity: critical
              namespace: a
              job: chorus
            exp_annotations:
              runbook_url: "deploy/README.md#chorushigherrorrate"
              summary: "Chorus answers 2% of requests with a 5xx"
              description: "More than 1% of requests have failed with a server error for 5 minutes. Client mistakes are 4xx and do not count; a 5xx is a bug or a broken bundle."

  # Every `act` request takes 0.25-0.5 s (fires); fast `act/batch` traffic does not.
  - interval: 1m
    input_series:
      - series: 'chorus_request_duration_seconds_bucket{endpoint="/v1/models/{name}/act",le="0.1"}'
        values: '0x30'
      - series: 'chorus_request_duration_seconds_bucket{endpoint="/v1/models/{name}/act",le="0.5"}'
        values: '0+60x30'
      - series: 'chorus_request_duration_seconds_bucket{endpoint="/v1/models/{name}/act",le="+Inf"}'
        values: '0+60x30'
      - series: 'chorus_request_duration_seconds_bucket{endpoint="/v1/models/{name}/act/batch",le="0.001"}'
        values: '0+60x30'
      - series: 'chorus_request_duration_seconds_bucket{endpoint="/v1/models/{name}/act/batch",le="0.1"}'
        values: '0+60x30'
      - series: 'chorus_request_duration_seconds_bucket{endpoint="/v1/models/{name}/act/batch",le="+Inf"}'
        values: '0+60x30'
    alert_rule_test:
      - eval_time: 8m
        alertname: ChorusHighP99Latency
        exp_alerts: []
      - eval_time: 20m
        alertname: ChorusHighP99Latency
        exp_alerts:
          - exp_labels:
              severity: warning
              endpoint: /v1/models/{name}/act
            exp_annotations:
              runbook_url: "deploy/README.md#chorushighp99latency"
              summary: "p99 latency of /v1/models/{name}/act is 496ms"
              description: "The 99th percentile of request duration has stayed above 100 ms for 10 minutes. One ensemble forward pass takes well under a millisecond, so look for CPU throttling, oversized batches or too few replicas."

  # D^a is 0.1 per response for 6 h, then 0.5 (5x): fires once the jump has lasted 15 min + the
  # 15-min window; D^sigma stays flat throughout and never fires.
  - interval: 1m
    input_series:
      - series: 'chorus_action_std_sum{model="default"}'
        values: '0+6x360 2190+30x59'
      - series: 'chorus_action_std_count{model="default"}'
        values: '0+60x421'
      - series: 'chorus_sigma_cv_sum{model="default"}'
        values: '0+12x421'
      - series: 'chorus_sigma_cv_count{model="default"}'
        values: '0+60x421'
    alert_rule_test:
      - eval_time: 6h
        alertname: ChorusActionDiversityDrift
        exp_alerts: []
      - eval_time: 6h40m
        alertname: ChorusActionDiversityDrift
        exp_alerts:
          - exp_labels:
              severity: warning
              model: default
            exp_annotations:
              runbook_url: "deploy/README.md#chorusactiondiversitydrift"
              summary: "D^a of model default is 3.57x its daily mean"
              description: "The members' action spread has stayed outside [0.5x, 2x] of its 1-day mean for 15 minutes."
      - eval_time: 6h40m
        alertname: ChorusSigmaDiversityDrift
        exp_alerts: []

  # A refused reload fires at once and clears 15 minutes later; successful reloads never fire.
  # The series do not exist before the server starts (`_`): the server creates both at 0 when it
  # loads the bundle (2m), so the process's very first refusal (5m) is a step 0 -> 1.
  - interval: 1m
    input_series:
      - series: 'chorus_reloads_total{model="default",outcome="success"}'
        values: '_ _ 0 0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19 20 21 22 23 24 25 26 27'
      - series: 'chorus_reloads_total{model="default",outcome="failure"}'
        values: '_ _ 0 0 0 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 3m
        alertname: ChorusReloadFailed
        exp_alerts: []
      - eval_time: 6m
        alertname: ChorusReloadFailed
        exp_alerts:
          - exp_labels:
              severity: warning
              model: default
              outcome: failure
            exp_annotations:
              runbook_url: "deploy/README.md#chorusreloadfailed"
              summary: "A reload of model default was refused"
              description: "The new bundle failed a load check (hash, graph shape or finite outputs); the previous version keeps serving. See the server log for the reason."
      - eval_time: 30m
        alertname: ChorusReloadFailed
        exp_alerts: []

  # Why the server creates the series at 0: one born at 1 (the first refusal of a process) has
  # no earlier sample, so increase() sees no step and the alert stays silent.
  - interval: 1m
    input_series:
      - series: 'chorus_reloads_total{model="default",outcome="failure"}'
        values: '_ _ _ _ _ 1 1 1 1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 6m
        alertname: ChorusReloadFailed
        exp_alerts: []

  # Every target gone (last `up` sample at 2m): `up` stays visible for Prometheus's 5-minute
  # lookback, then `absent` holds, and the alert fires once that has lasted the 2m `for`.
  - interval: 1m
    input_series:
      - series: 'up{job="chorus",instance="chorus:8000"}'
        values: '1 1 1 _ _ _ _ _ _ _ _ _'
    alert_rule_test:
      - eval_time: 6m
        alertname: ChorusDown
        exp_alerts: []
      - eval_time: 11m
        alertname: ChorusDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: chorus
            exp_annotations:
              runbook_url: "deploy/README.md#chorusdown"
              summary: "Prometheus has no Chorus target to scrape"
              description: "No job=\"chorus\" target has existed for 2 minutes: no pod is running, or discovery lost them."

  - interval: 1m
    input_series:
      - series: 'up{job="chorus",instance="chorus:8000"}'
        values: '1 1 1 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 3m
        alertname: ChorusDown
        exp_alerts: []
      - eval_time: 6m
        alertname: ChorusDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: chorus
              instance: chorus:8000
            exp_annotations:
              runbook_url: "deploy/README.md#chorusdown"
              summary: "Chorus target chorus:8000 is not answering /metrics"
              description: "Prometheus has failed to scrape chorus:8000 for 2 minutes."
