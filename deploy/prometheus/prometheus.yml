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

  # Optional: a `chorus drive --metrics-port 9100` run (compose profile `drive`, which shares
  # this container's network namespace because drive listens on loopback) exports the
  # controller-side fallback and decision counters. Without one, this job's target is simply
  # down (up == 0); no alert depends on it.
  - job_name: chorus-drive
    scrape_interval: 5s
    static_configs:
      - targets: ["localhost:9100"]
