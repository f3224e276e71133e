# Prometheus Operator scrape target (CRD monitoring.coreos.com/v1): every ready endpoint behind
# the `chorus` Service, port `http`, path /metrics. The rules of deploy/prometheus/alerts.yml apply
# unchanged (wrap them in a PrometheusRule, or load them into a plain Prometheus): the operator
# names the job after the Service, `chorus`, which is what the ChorusDown alert selects on.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: chorus
  labels:
    app.kubernetes.io/name: chorus
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: chorus
      app.kubernetes.io/component: server
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
      scrapeTimeout: 5s
