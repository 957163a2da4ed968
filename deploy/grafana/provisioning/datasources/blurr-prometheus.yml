# Grafana datasource provisioning: copy to /etc/grafana/provisioning/datasources/ (see deploy/README.md).
# The uid is the default of the dashboard's DS_PROMETHEUS variable; keep them equal.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: blurr-prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090
    isDefault: true
    editable: false
    jsonData:
      # = prometheus.yml's scrape_interval: Grafana's $__rate_interval is at least 4 x this.
      timeInterval: 5s
      httpMethod: POST
