# Grafana data source provisioning (deploy/docker-compose.yml mounts deploy/grafana/provisioning
# at /etc/grafana/provisioning). The fixed uid is the default of the dashboard's
# "datasource" variable.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    # The compose service; elsewhere, your Prometheus.
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # = Prometheus' scrape_interval, so $__rate_interval covers at least 4 scrapes.
      timeInterval: 5s
      httpMethod: POST
