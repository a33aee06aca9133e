# A vehicle's Prometheus that keeps the fleet view in a long-term store (docs/FLEET.md): it
# scrapes the sidecar as deploy/prometheus/prometheus.yml does, evaluates fleet.yml (and the
# alerts) on the vehicle, and sends only the fleet series and the SR/latency/learner metrics to
# Thanos Receive or Grafana Mimir over Prometheus remote write, so a connection that drops while
# driving costs nothing but a delay (the WAL keeps ~2 h; queue_config retries with back-off).
# Checked by `promtool check config deploy/prometheus/remote-write.example.yml`
# (tests/prometheus.rs). Copy it next to alerts.yml and fleet.yml, edit the URLs, the vehicle
# name and the credentials, and start prometheus with --config.file pointing at it.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
  external_labels:
    # Every series this Prometheus sends carries it (also the recording rules' results). Use
    # the sidecar's server.vehicle; an external label never overrides a label the series has.
    vehicle: car-7
    stack: farsight

rule_files:
  - alerts.yml
  - fleet.yml

scrape_configs:
  - job_name: farsight
    metrics_path: /metrics
    # Keep the sidecar's own `vehicle` label (server.vehicle) when it sets one.
    honor_labels: true
    static_configs:
      - targets: ["127.0.0.1:8080"]

remote_write:
  # Thanos Receive: its remote-write endpoint (receive --remote-write.address, port 19291).
  - name: thanos-receive
    url: https://thanos-receive.example.com:19291/api/v1/receive
    # The tenant when Receive runs multi-tenant (--receive.tenant-header).
    headers:
      THANOS-TENANT: fleet
    tls_config:
      ca_file: /etc/prometheus/fleet-ca.pem
      cert_file: /etc/prometheus/vehicle.pem
      key_file: /etc/prometheus/vehicle-key.pem
    # Only what the fleet view needs: the recording rules of fleet.yml and the sidecar's SR,
    # latency and learner series (not per-stage histograms or request counters).
    write_relabel_configs:
      - source_labels: [__name__]
        regex: "(vehicle|vehicle_camera|vehicle_phase|fleet|fleet_phase):farsight_.*|farsight_(frames_total|sr_activations_total|sr_activation_ratio|frame_duration_seconds_bucket|learner_phase|learner_threshold|far_passes_total|far_yield_total|far_path_seconds_total|learner_capture_ratio|learner_yield_per_ms|learner_far_cost_ms)|up"
        action: keep
    queue_config:
      capacity: 10000
      max_samples_per_send: 2000
      batch_send_deadline: 30s
      min_backoff: 1s
      max_backoff: 5m

  # Grafana Mimir instead (its distributor's push endpoint; the tenant in X-Scope-OrgID): use
  # this entry and drop the one above (both at once send everything twice).
  # - name: mimir
  #   url: https://mimir.example.com/api/v1/push
  #   headers:
  #     X-Scope-OrgID: fleet
  #   basic_auth:
  #     username: car-7
  #     password_file: /etc/prometheus/mimir-password
  #   write_relabel_configs: (the same as above)
