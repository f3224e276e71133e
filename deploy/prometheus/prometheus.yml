# Prometheus for the compose stack (deploy/compose.yaml). On Kubernetes the Prometheus Operator
# builds the equivalent scrape config from deploy/k8s/servicemonitor.yaml instead.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
  external_labels:
    stack: chorus-compose

rule_files:
  - alerts.yml

scrape_configs:
  # The inference server: request, latency, batch-size, diversity (D^a, D^sigma), model and reload
  # metrics of docs/design.md §5.5.
  - job_name: chorus
    metrics_path: /metrics
    static_configs:
      - targets: ["chorus:8000"]

  # Optional: a `chorus drive` run started with --metrics-port 9100 (compose profile `drive`)
  # exports the controller-side fallback and decision counters. Until one runs, this job's target
  # is simply down (up == 0); no alert depends on it.
  - job_name: chorus-drive
    scrape_interval: 5s
    static_configs:
      - targets: ["drive:9100"]
