# Grafana dashboard provisioning: copy to /etc/grafana/provisioning/dashboards/ and the dashboard JSON
# (deploy/grafana/dashboards/blurr-serve.json) into the path below (see deploy/README.md).
apiVersion: 1
providers:
  - name: blurr-serve
    folder: BLURR serve
    type: file
    disableDeletion: false
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/blurr-serve
