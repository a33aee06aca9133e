# farsight + Prometheus + Grafana on one host (a vehicle's computer, or a desk for development):
#
#   docker compose -f deploy/docker-compose.yml up -d --build
#
# Then: gRPC 127.0.0.1:50051, farsight HTTP 127.0.0.1:8080, Prometheus http://127.0.0.1:9090
# (alerts under /alerts), Grafana http://127.0.0.1:3000 (admin/admin; dashboard
# "farsight — selective SR" in folder farsight). Ports are published on loopback only.
# Relative paths below resolve against this file's folder (deploy/).
name: farsight

services:
  farsight:
    build:
      context: ..                    # the repository root
      dockerfile: deploy/Dockerfile
    image: farsight:latest
    restart: unless-stopped
    environment:
      # Any configuration key: FARSIGHT__<SECTION>__<KEY> (docs/CONFIG.md).
      FARSIGHT__LOG__FORMAT: json
      FARSIGHT__SERVER__WORKERS: "2"
      # The `vehicle` label on every metric (docs/FLEET.md): this vehicle's name.
      FARSIGHT__SERVER__VEHICLE: dev
    ports:
      - "127.0.0.1:50051:50051"      # gRPC
      - "127.0.0.1:8080:8080"        # HTTP: /healthz, /readyz, /metrics, POST /v1/detect
    volumes:
      - farsight-state:/var/lib/farsight   # learner database (--db /var/lib/farsight/learner.db)
    # SIGTERM, then up to server.shutdown_grace_s (10 s) to finish in-flight frames.
    stop_grace_period: 15s
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/readyz"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 3

  prometheus:
    image: prom/prometheus:v2.53.2
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ./prometheus:/etc/prometheus:ro    # prometheus.yml (scrapes farsight:8080) + alerts.yml + fleet.yml
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - farsight

  grafana:
    image: grafana/grafana:11.2.0
    restart: unless-stopped
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: admin      # change on first login (or set here)
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/farsight-sr.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro   # data source + dashboard provider
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro   # farsight-sr.json
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus

volumes:
  farsight-state:
  prometheus-data:
  grafana-data:
