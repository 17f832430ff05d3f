# Grafana dashboard provisioning: loads every JSON under /var/lib/grafana/dashboards (where
# compose.yaml mounts deploy/grafana/dashboards) into the folder "pushgen".
apiVersion: 1
providers:
  - name: pushgen
    folder: pushgen
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
