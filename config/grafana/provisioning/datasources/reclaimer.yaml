# Grafana datasource provisioning for the reclaimer gateway's dashboard.
# Copy to /etc/grafana/provisioning/datasources/ (or the image's provisioning/datasources/).
# The dashboard picks its Prometheus through the ${datasource} variable; this one is the default.
apiVersion: 1

datasources:
  - name: Prometheus (reclaimer)
    uid: reclaimer-prometheus
    type: prometheus
    access: proxy
    url: http://localhost:9090   # the Prometheus of config/prometheus/prometheus.yml
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s           # = scrape_interval of the reclaimer-face job
