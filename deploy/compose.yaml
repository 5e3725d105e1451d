# sm4depth with compose: the CPU server and Prometheus by default, a CUDA server besides with
# the gpu profile. From the repository root, with the checkpoint at ./models/best_ckpt (or
# SM4DEPTH_MODELS=/abs/dir):
#   docker compose -f deploy/compose.yaml up -d                 # CPU server + Prometheus
#   docker compose -f deploy/compose.yaml --profile gpu up -d   # + the CUDA server
# (podman-compose reads the same file.) gRPC on localhost:50051 (GPU: 50052), the server's
# metrics on localhost:9091 (GPU: 9092), Prometheus on localhost:9090. The servers read the
# Kubernetes ConfigMap's own file, k8s/base/server.toml.

x-server: &server
  read_only: true
  user: "10001:10001"
  cap_drop: [ALL]
  security_opt:
    - no-new-privileges:true
  tmpfs:
    - /tmp
  volumes:
    - type: bind
      source: ./k8s/base/server.toml
      target: /etc/sm4depth/server.toml
      read_only: true
    - type: bind
      source: ${SM4DEPTH_MODELS:-../models}
      target: /models
      read_only: true
  # As the image's HEALTHCHECK: grpc.health.v1, SERVING once the model is loaded.
  healthcheck:
    test: ["CMD", "sm4depth", "health", "-q", "--timeout", "5", "127.0.0.1:50051"]
    interval: 10s
    timeout: 6s
    retries: 3
    start_period: 180s
  # SIGTERM drains for up to --shutdown-grace-ms (30 s) and closes gRPC within 2 s.
  stop_grace_period: 35s
  restart: unless-stopped

services:
  server:
    <<: *server
    image: ${SM4DEPTH_IMAGE:-sm4depth:latest}
    command: ["--config", "/etc/sm4depth/server.toml", "--checkpoint", "/models/best_ckpt",
              "--device", "cpu"]
    ports:
      - "50051:50051"
      - "9091:9090"
    deploy:
      resources:
        limits:
          cpus: "4"
          memory: 8g

  server-gpu:
    <<: *server
    profiles: [gpu]
    image: ${SM4DEPTH_CUDA_IMAGE:-sm4depth:cuda}
    command: ["--config", "/etc/sm4depth/server.toml", "--checkpoint", "/models/best_ckpt",
              "--device", "cuda"]
    environment:
      CUDA_CACHE_PATH: /tmp/cuda-cache
    ports:
      - "50052:50051"
      - "9092:9090"
    deploy:
      resources:
        limits:
          cpus: "4"
          memory: 12g
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v2.53.0}
    read_only: true
    command: ["--config.file=/etc/prometheus/prometheus.yml",
              "--storage.tsdb.path=/prometheus"]
    volumes:
      - type: bind
        source: ./prometheus.yml
        target: /etc/prometheus/prometheus.yml
        read_only: true
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    restart: unless-stopped

volumes:
  prometheus-data:
