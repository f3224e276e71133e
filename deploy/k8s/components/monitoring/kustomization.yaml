# Optional, for clusters that run the Prometheus Operator (e.g. kube-prometheus-stack): the scrape
# target, the alert rules and the Grafana dashboard. The base stays applicable without its CRDs.
# Use it from an overlay:   resources: [<path>/deploy/k8s]   components: [<path>/deploy/k8s/components/monitoring]
# If your Helm release is not named `kube-prometheus-stack`, change the `release` label below.
#
# prometheusrule.yaml and chorus-dashboard.json are generated from deploy/prometheus/alerts.yml and
# deploy/grafana/dashboards/chorus.json (kustomize may not read files outside this directory):
#   python deploy/k8s/components/monitoring/generate.py
# tests/deploy/test_deploy_manifests.py fails when they differ from their sources.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - servicemonitor.yaml
  - prometheusrule.yaml
configMapGenerator:
  # Grafana's dashboard sidecar (kube-prometheus-stack) loads every ConfigMap with this label.
  - name: chorus-dashboard
    files:
      - chorus.json=chorus-dashboard.json
    options:
      disableNameSuffixHash: true
      labels:
        grafana_dashboard: "1"
# These objects must live in the Deployment's namespace, whatever it is (the base's `chorus`, or
# an overlay's): a component's own objects are not in the base, so the base's `namespace:` never
# reaches them, and a ServiceMonitor selects Services in its own namespace only.
replacements:
  - source:
      kind: Deployment
      name: chorus
      fieldPath: metadata.namespace
    targets:
      - select:
          kind: ServiceMonitor
          name: chorus
        fieldPaths: [metadata.namespace]
        options:
          create: true
      - select:
          kind: PrometheusRule
          name: chorus
        fieldPaths: [metadata.namespace]
        options:
          create: true
      - select:
          kind: ConfigMap
          name: chorus-dashboard
        fieldPaths: [metadata.namespace]
        options:
          create: true
