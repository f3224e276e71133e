# Grafana datasource for the compose stack: the `prometheus` service of deploy/compose.yaml.
# The fixed uid is what every panel of dashboards/chorus.json refers to.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 15s
