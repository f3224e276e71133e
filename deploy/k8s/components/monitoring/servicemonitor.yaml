# Prometheus Operator scrape target (CRD monitoring.coreos.com/v1): every ready endpoint behind
# the `chorus` Service, port `http`, path /metrics. The operator names the job after the Service,
# `chorus`, which is what the ChorusDown alert selects on.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: chorus
  labels:
    app.kubernetes.io/name: chorus
    # kube-prometheus-stack's Prometheus selects monitors and rules by its Helm release name.
    release: kube-prometheus-stack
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
