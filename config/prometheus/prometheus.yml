# Minimal Prometheus configuration for the reclaimer gateway's plant-floor face.
# The face (`reclaimer-gateway face`, face.enabled: true) serves /metrics on
# face.bind_address:face.prometheus.port (default 127.0.0.1:9464). Check with:
#   promtool check config config/prometheus/prometheus.yml
global:
  scrape_interval: 5s          # the face builds /metrics from the bus at each scrape
  evaluation_interval: 5s

rule_files:
  - reclaimer-alerts.yml       # relative to this file

scrape_configs:
  - job_name: reclaimer-face
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:9464"]   # one target per reclaimer's face
        labels:
          machine: reclaimer-1
