# Generated from deploy/prometheus/alerts.yml by generate.py beside this file: do not edit.
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: chorus
  labels:
    app.kubernetes.io/name: chorus
    release: kube-prometheus-stack
spec:
  groups:
  - name: chorus
    rules:
    - record: chorus:request_errors:ratio_rate5m
      expr: "sum by (namespace, job) (rate(chorus_requests_total{code=~\"5..\"}[5m]))\n  / sum by (namespace,\
        \ job) (rate(chorus_requests_total[5m]))\n"
    - record: chorus:request_duration_seconds:p99_5m
      expr: "histogram_quantile(0.99,\n  sum by (le, namespace, job, endpoint) (rate(chorus_request_duration_seconds_bucket[5m])))\n"
    - record: chorus:action_std:mean_15m
      expr: "sum by (namespace, job, model) (rate(chorus_action_std_sum[15m]))\n  / sum by (namespace,\
        \ job, model) (rate(chorus_action_std_count[15m]))\n"
    - record: chorus:action_std:mean_1d
      expr: "sum by (namespace, job, model) (rate(chorus_action_std_sum[1d]))\n  / sum by (namespace,\
        \ job, model) (rate(chorus_action_std_count[1d]))\n"
    - record: chorus:sigma_cv:mean_15m
      expr: "sum by (namespace, job, model) (rate(chorus_sigma_cv_sum[15m]))\n  / sum by (namespace, job,\
        \ model) (rate(chorus_sigma_cv_count[15m]))\n"
    - record: chorus:sigma_cv:mean_1d
      expr: "sum by (namespace, job, model) (rate(chorus_sigma_cv_sum[1d]))\n  / sum by (namespace, job,\
        \ model) (rate(chorus_sigma_cv_count[1d]))\n"
    - alert: ChorusDown
      expr: up{job="chorus"} == 0 or absent(up{job="chorus"})
      for: 2m
      labels:
        severity: critical
      annotations:
        runbook_url: deploy/README.md#chorusdown
        summary: '{{ if $labels.instance }}Chorus target {{ $labels.instance }} is not answering /metrics{{
          else }}Prometheus has no Chorus target to scrape{{ end }}'
        description: '{{ if $labels.instance }}Prometheus has failed to scrape {{ $labels.instance }}
          for 2 minutes.{{ else }}No job="chorus" target has existed for 2 minutes: no pod is running,
          or discovery lost them.{{ end }}'
    - alert: ChorusHighErrorRate
      expr: chorus:request_errors:ratio_rate5m > 0.01
      for: 5m
      labels:
        severity: critical
      annotations:
        runbook_url: deploy/README.md#chorushigherrorrate
        summary: Chorus answers {{ $value | humanizePercentage }} of requests with a 5xx
        description: More than 1% of requests have failed with a server error for 5 minutes. Client mistakes
          are 4xx and do not count; a 5xx is a bug or a broken bundle.
    - alert: ChorusHighP99Latency
      expr: chorus:request_duration_seconds:p99_5m > 0.1
      for: 10m
      labels:
        severity: warning
      annotations:
        runbook_url: deploy/README.md#chorushighp99latency
        summary: p99 latency of {{ $labels.endpoint }} is {{ $value | humanizeDuration }}
        description: The 99th percentile of request duration has stayed above 100 ms for 10 minutes. One
          ensemble forward pass takes well under a millisecond, so look for CPU throttling, oversized
          batches or too few replicas.
    - alert: ChorusActionDiversityDrift
      expr: '(chorus:action_std:mean_15m / (chorus:action_std:mean_1d > 0) > 2)

        or

        (chorus:action_std:mean_15m / (chorus:action_std:mean_1d > 0) < 0.5)

        '
      for: 15m
      labels:
        severity: warning
      annotations:
        runbook_url: deploy/README.md#chorusactiondiversitydrift
        summary: D^a of model {{ $labels.model }} is {{ $value | printf "%.2f" }}x its daily mean
        description: The members' action spread has stayed outside [0.5x, 2x] of its 1-day mean for 15
          minutes.
    - alert: ChorusSigmaDiversityDrift
      expr: '(chorus:sigma_cv:mean_15m / (chorus:sigma_cv:mean_1d > 0) > 2)

        or

        (chorus:sigma_cv:mean_15m / (chorus:sigma_cv:mean_1d > 0) < 0.5)

        '
      for: 15m
      labels:
        severity: warning
      annotations:
        runbook_url: deploy/README.md#chorussigmadiversitydrift
        summary: D^sigma of model {{ $labels.model }} is {{ $value | printf "%.2f" }}x its daily mean
        description: The coefficient of variation of the members' sigmas has stayed outside [0.5x, 2x]
          of its 1-day mean for 15 minutes.
    - alert: ChorusReloadFailed
      expr: increase(chorus_reloads_total{outcome="failure"}[15m]) > 0
      labels:
        severity: warning
      annotations:
        runbook_url: deploy/README.md#chorusreloadfailed
        summary: A reload of model {{ $labels.model }} was refused
        description: The new bundle failed a load check (hash, graph shape or finite outputs); the previous
          version keeps serving. See the server log for the reason.
