# The service stack: `docker compose up --build`, then `docker compose up --scale inpainting=4` to scale a stage.
# Docker does not run on the development machines: tests/service/test_deploy.py parses this file, and `hoi stack up` starts
# the same topology as local processes.
x-hoi-env: &hoi-env
  HOI_REDIS_URL: redis://redis:6379/0
  S3_ENDPOINT_URL: http://minio:9000
  # presigned artifact URLs must name an address the user's machine reaches, not the compose network's
  S3_PUBLIC_ENDPOINT_URL: http://localhost:9000
  S3_BUCKET: hoi
  AWS_ACCESS_KEY_ID: hoi
  AWS_SECRET_ACCESS_KEY: hoi-secret-change-me
  AWS_DEFAULT_REGION: us-east-1
  HOI_CHUNK_SIZE: "32"
  OMP_NUM_THREADS: "1"

x-worker: &worker
  build: {context: ., dockerfile: deploy/Dockerfile}
  image: hoi-amodal:latest
  environment:
    <<: *hoi-env
    HOI_METRICS_PORT: "9100"
    # learned backends' weights (`hoi models pull NAME ./models/NAME`); jobs name them as e.g. diffusion:/models/NAME
    HOI_MODELS_DIR: /models
  volumes: ["./models:/models:ro"]
  depends_on:
    redis: {condition: service_healthy}
    minio-init: {condition: service_completed_successfully}
  restart: unless-stopped
  stop_grace_period: 60s  # a chunk stops at its next frame boundary; acks_late redelivers one that is killed

services:
  redis:
    image: redis:7-alpine
    # the append-only file (fsync every second): a restart keeps the jobs, their leases and their queued chunks
    command: ["redis-server", "--save", "", "--appendonly", "yes", "--appendfsync", "everysec", "--dir", "/data"]
    volumes: ["redis-data:/data"]
    restart: unless-stopped
    healthcheck: {test: ["CMD", "redis-cli", "ping"], interval: 5s, retries: 10}

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: hoi
      MINIO_ROOT_PASSWORD: hoi-secret-change-me
    ports: ["9000:9000", "9001:9001"]
    volumes: ["minio-data:/data"]
    healthcheck: {test: ["CMD", "mc", "ready", "local"], interval: 5s, retries: 10}

  minio-init:  # creates the bucket once MinIO is up, then exits
    image: minio/mc:latest
    depends_on: {minio: {condition: service_healthy}}
    entrypoint: ["/bin/sh", "-c", "mc alias set local http://minio:9000 hoi hoi-secret-change-me && mc mb --ignore-existing local/hoi"]

  gateway:
    build: {context: ., dockerfile: deploy/Dockerfile}
    image: hoi-amodal:latest
    command: ["uvicorn", "services.gateway.app:app", "--host", "0.0.0.0", "--port", "8000"]
    environment: *hoi-env
    ports: ["8000:8000"]
    restart: unless-stopped  # it runs the reaper too (services/reaper.py): a job it was ingesting is failed or resumed
    depends_on:
      redis: {condition: service_healthy}
      minio-init: {condition: service_completed_successfully}
    healthcheck: {test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8000/readyz')"], interval: 10s, retries: 6}

  flow:
    <<: *worker
    command: ["celery", "-A", "services.flow.tasks", "worker", "-Q", "flow", "-c", "1", "--without-gossip", "--without-mingle", "-l", "info"]

  memory:
    <<: *worker
    command: ["celery", "-A", "services.memory.tasks", "worker", "-Q", "memory", "-c", "1", "--without-gossip", "--without-mingle", "-l", "info"]

  masking:
    <<: *worker
    command: ["celery", "-A", "services.masking.tasks", "worker", "-Q", "masking", "-c", "1", "--without-gossip", "--without-mingle", "-l", "info"]

  inpainting:
    <<: *worker
    command: ["celery", "-A", "services.inpainting.tasks", "worker", "-Q", "inpainting", "-c", "1", "--without-gossip", "--without-mingle", "-l", "info"]

  reconstruction:
    <<: *worker
    command: ["celery", "-A", "services.reconstruction.tasks", "worker", "-Q", "reconstruction", "-c", "1", "--without-gossip", "--without-mingle", "-l", "info"]

  prometheus:
    image: prom/prometheus:latest
    volumes: ["./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["9090:9090"]
    depends_on: [gateway]

volumes:
  minio-data: {}
  redis-data: {}
