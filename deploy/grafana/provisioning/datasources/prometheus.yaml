# Grafana datasource provisioning: the Prometheus of deploy/compose.yaml. The uid is the one
# every panel of dashboards/pushgen.json names.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: pushgen-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
