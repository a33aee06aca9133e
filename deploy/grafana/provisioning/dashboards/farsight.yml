# Grafana dashboard provisioning: loads every JSON file in /var/lib/grafana/dashboards
# (deploy/grafana/dashboards, mounted read-only by deploy/docker-compose.yml) into the
# "farsight" folder.
apiVersion: 1
providers:
  - name: farsight
    folder: farsight
    type: file
    disableDeletion: true
    # Edits made in the UI are not written back: change deploy/grafana/dashboards/*.json instead.
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
