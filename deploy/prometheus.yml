# Prometheus for deploy/compose.yaml: scrapes the servers' /metrics over the compose network
# (the metrics port, metrics-listen in k8s/base/server.toml). server-gpu runs only with
# `--profile gpu`; without it that target shows as down.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
scrape_configs:
  - job_name: sm4depth
    metrics_path: /metrics
    static_configs:
      - targets: ["server:9090"]
        labels:
          variant: cpu
      - targets: ["server-gpu:9090"]
        labels:
          variant: gpu
