# Grafana dashboard provisioning: loads config/grafana/dashboards/*.json from the installed tree.
# Copy to /etc/grafana/provisioning/dashboards/ (or the image's provisioning/dashboards/).
apiVersion: 1

providers:
  - name: reclaimer-gateway
    orgId: 1
    folder: Reclaimer
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /opt/reclaimer-gateway/config/grafana/dashboards
      foldersFromFilesStructure: false
