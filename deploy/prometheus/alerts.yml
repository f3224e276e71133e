# Recording and alerting rules for Chorus (metric names: docs/design.md §5.5).
# Loaded by deploy/prometheus/prometheus.yml; unit-tested by alerts_test.yml (`promtool test rules`).
groups:
  - name: chorus
    rules:
      # Every recorded series keeps `namespace` and `job` (target labels: the Kubernetes
      # namespace, absent under compose), so two deployments never mix in one series or alert and
      # the dashboard's namespace and job variables select them.
      # Share of requests answered with a server error (5xx); client mistakes (4xx) are not ours.
      - record: chorus:request_errors:ratio_rate5m
        expr: |
          sum by (namespace, job) (rate(chorus_requests_total{code=~"5.."}[5m]))
            / sum by (namespace, job) (rate(chorus_requests_total[5m]))
      - record: chorus:request_duration_seconds:p99_5m
        expr: |
          histogram_quantile(0.99,
            sum by (le, namespace, job, endpoint) (rate(chorus_request_duration_seconds_bucket[5m])))
      # Mean ensemble diversity per model: D^a (spread of the members' actions) and D^sigma
      # (coefficient of variation of their sigmas) of the served action, over a short and a long
      # window (docs/design.md §5.3: on a bundle with a planner of blend beta, (1 - beta) times the
      # members' own figures, which chorus_member_action_std / chorus_member_sigma_cv carry). The
      # long window is the model's own normal, so the drift alerts need no per-model threshold.
      - record: chorus:action_std:mean_15m
        expr: |
          sum by (namespace, job, model) (rate(chorus_action_std_sum[15m]))
            / sum by (namespace, job, model) (rate(chorus_action_std_count[15m]))
      - record: chorus:action_std:mean_1d
        expr: |
          sum by (namespace, job, model) (rate(chorus_action_std_sum[1d]))
            / sum by (namespace, job, model) (rate(chorus_action_std_count[1d]))
      - record: chorus:sigma_cv:mean_15m
        expr: |
          sum by (namespace, job, model) (rate(chorus_sigma_cv_sum[15m]))
            / sum by (namespace, job, model) (rate(chorus_sigma_cv_count[15m]))
      - record: chorus:sigma_cv:mean_1d
        expr: |
          sum by (namespace, job, model) (rate(chorus_sigma_cv_sum[1d]))
            / sum by (namespace, job, model) (rate(chorus_sigma_cv_count[1d]))

      # Alerts live in the recording rules' group on purpose: rules of one group run in order at
      # the same timestamp, so each alert reads this evaluation's recorded values, not a
      # previous one's (across groups the order, and so the value, would vary).
      # `absent`: a target that vanished from service discovery (every pod gone, a broken
      # ServiceMonitor) leaves no `up` series at all, which `== 0` alone never sees.
      - alert: ChorusDown
        expr: up{job="chorus"} == 0 or absent(up{job="chorus"})
        for: 2m
        labels:
          severity: critical
        annotations:
          runbook_url: "deploy/README.md#chorusdown"
          summary: "{{ if $labels.instance }}Chorus target {{ $labels.instance }} is not answering /metrics{{ else }}Prometheus has no Chorus target to scrape{{ end }}"
          description: "{{ if $labels.instance }}Prometheus has failed to scrape {{ $labels.instance }} for 2 minutes.{{ else }}No job=\"chorus\" target has existed for 2 minutes: no pod is running, or discovery lost them.{{ end }}"

      - alert: ChorusHighErrorRate
        expr: chorus:request_errors:ratio_rate5m > 0.01
        for: 5m
        labels:
          severity: critical
        annotations:
          runbook_url: "deploy/README.md#chorushigherrorrate"
          summary: "Chorus answers {{ $value | humanizePercentage }} of requests with a 5xx"
          description: >-
            More than 1% of requests have failed with a server error for 5 minutes. Client
            mistakes are 4xx and do not count; a 5xx is a bug or a broken bundle.

      - alert: ChorusHighP99Latency
        expr: chorus:request_duration_seconds:p99_5m > 0.1
        for: 10m
        labels:
          severity: warning
        annotations:
          runbook_url: "deploy/README.md#chorushighp99latency"
          summary: "p99 latency of {{ $labels.endpoint }} is {{ $value | humanizeDuration }}"
          description: >-
            The 99th percentile of request duration has stayed above 100 ms for 10 minutes. One
            ensemble forward pass takes well under a millisecond, so look for CPU throttling,
            oversized batches or too few replicas.

      # Ensemble members disagree far more (or far less) than they normally do for this model: the
      # observations have likely left the training distribution (or the members collapsed), and the
      # sigma-weighted answer deserves less trust. Ratio of the 15-minute mean to the 1-day mean;
      # a bundle's beta is fixed, so the ratio of the served figures is the members' ratio.
      # It flags a change of inputs, not a worse controller: on held-out homes no diversity (nor a
      # Mahalanobis score of the inputs) ranked homes by their shortfall to the hindsight bound
      # with rho >= 0.5 (research/drift/README.md; D^a ranks them the other way, with home size).
      - alert: ChorusActionDiversityDrift
        expr: |
          (chorus:action_std:mean_15m / (chorus:action_std:mean_1d > 0) > 2)
          or
          (chorus:action_std:mean_15m / (chorus:action_std:mean_1d > 0) < 0.5)
        for: 15m
        labels:
          severity: warning
        annotations:
          runbook_url: "deploy/README.md#chorusactiondiversitydrift"
          summary: "D^a of model {{ $labels.model }} is {{ $value | printf \"%.2f\" }}x its daily mean"
          description: >-
            The members' action spread has stayed outside [0.5x, 2x] of its 1-day mean for
            15 minutes.

      - alert: ChorusSigmaDiversityDrift
        expr: |
          (chorus:sigma_cv:mean_15m / (chorus:sigma_cv:mean_1d > 0) > 2)
          or
          (chorus:sigma_cv:mean_15m / (chorus:sigma_cv:mean_1d > 0) < 0.5)
        for: 15m
        labels:
          severity: warning
        annotations:
          runbook_url: "deploy/README.md#chorussigmadiversitydrift"
          summary: "D^sigma of model {{ $labels.model }} is {{ $value | printf \"%.2f\" }}x its daily mean"
          description: >-
            The coefficient of variation of the members' sigmas has stayed outside [0.5x, 2x] of
            its 1-day mean for 15 minutes.

      - alert: ChorusReloadFailed
        expr: increase(chorus_reloads_total{outcome="failure"}[15m]) > 0
        labels:
          severity: warning
        annotations:
          runbook_url: "deploy/README.md#chorusreloadfailed"
          summary: "A reload of model {{ $labels.model }} was refused"
          description: >-
            The new bundle failed a load check (hash, graph shape or finite outputs); the previous
            version keeps serving. See the server log for the reason.
