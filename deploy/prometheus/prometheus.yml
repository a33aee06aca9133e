# Prometheus configuration for farsight (deploy/docker-compose.yml mounts this folder at
# /etc/prometheus). Checked by `promtool check config deploy/prometheus/prometheus.yml`.
#
# tests/prometheus.rs runs a real Prometheus with THIS file, rewriting only the two lines marked
# "test rewrites" (scrape interval -> 1s, target -> the test server's loopback HTTP address).
global:
  # farsight's gauges (SR activation ratio, learner threshold/phase) change per frame; 5 s keeps
  # the dashboard lively at ~20 samples per series per 100 s.
  scrape_interval: 5s # test rewrites
  evaluation_interval: 5s
  external_labels:
    stack: farsight

# Alerting and recording rules (relative paths resolve against this file's folder).
rule_files:
  - alerts.yml
  # The fleet view's recording rules (docs/FLEET.md); remote-write.example.yml sends them on.
  - fleet.yml

scrape_configs:
  - job_name: farsight
    # The sidecar's HTTP listener (server.http_addr) serves the Prometheus text at /metrics.
    metrics_path: /metrics
    scheme: http
    # A sidecar with server.vehicle set labels its metrics itself; that label wins over the
    # target's `vehicle` below, which then only names sidecars that set none.
    honor_labels: true
    # scrape_timeout defaults to the scrape interval here (the global default, 10 s, is longer).
    static_configs:
      # The compose service name; on a vehicle, the sidecar's HTTP address (default 127.0.0.1:8080).
      - targets: ["farsight:8080"] # test rewrites
        labels:
          # One vehicle per farsight instance; set it per vehicle when scraping a fleet.
          vehicle: dev
