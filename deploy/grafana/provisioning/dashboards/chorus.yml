# Grafana dashboard provider: load every JSON file mounted at /var/lib/grafana/dashboards
# (deploy/grafana/dashboards/ in compose.yaml) into the "Chorus" folder, read-only.
apiVersion: 1
providers:
  - name: chorus
    folder: Chorus
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
