# Production-like deployment of the job service: PostgreSQL, Redis, MinIO (the S3-compatible
# artifact store every host shares), a one-shot migration and bucket creation, the API, compute
# workers (scale with `docker compose up --scale worker=4`, or run them on other hosts: they
# share only PostgreSQL, Redis and the bucket), the robot gateway, and a mocked ABB controller
# in the `dev` profile. Every setting is an ALIGNER_* variable of the settings classes
# (services/common/settings.py and one subclass per service); the S3 credentials are the
# standard AWS variables. docs/deployment.md: sizing, adding a host, logs and metrics.
# Logs: JSON lines on stderr (production mode). Metrics: each container's processes share
# PROMETHEUS_MULTIPROC_DIR on a tmpfs (empty at every start); the API serves them at /metrics
# (operator key), the worker and the gateway at :9100/metrics (ALIGNER_METRICS_PORT).
#
#   POSTGRES_PASSWORD=... S3_ACCESS_KEY=... S3_SECRET_KEY=... ALIGNER_WEBHOOK_SECRET=... \
#     ALIGNER_WEBHOOK_SECRETS_KEY=... \
#     ALIGNER_SESSION_SECRET=... docker compose up -d
#   docker compose run --rm api aligner keys create --role admin --name ops

x-aligner-env: &aligner-env
  ALIGNER_MODE: production
  ALIGNER_DATABASE_URL: postgresql+psycopg://aligner:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/aligner
  ALIGNER_BROKER_URL: redis://redis:6379/0
  ALIGNER_DATA_DIR: /data   # per container: the S3 store's download cache
  ALIGNER_ARTIFACT_STORE: s3://aligner-artifacts/jobs
  ALIGNER_S3_ENDPOINT_URL: http://minio:9000
  ALIGNER_S3_REGION: us-east-1
  AWS_ACCESS_KEY_ID: ${S3_ACCESS_KEY:?set S3_ACCESS_KEY}
  AWS_SECRET_ACCESS_KEY: ${S3_SECRET_KEY:?set S3_SECRET_KEY}
  ALIGNER_WEBHOOK_SECRET: ${ALIGNER_WEBHOOK_SECRET:?set ALIGNER_WEBHOOK_SECRET}
  ALIGNER_WEBHOOK_SECRETS_KEY: ${ALIGNER_WEBHOOK_SECRETS_KEY:?set ALIGNER_WEBHOOK_SECRETS_KEY}
  PROMETHEUS_MULTIPROC_DIR: /run/aligner-metrics

x-aligner-image: &aligner-image
  image: aligner-cam:latest
  build:
    context: .
    dockerfile: Dockerfile

# Where a container's processes share their metrics: emptied by every (re)start.
x-metrics-dir: &metrics-dir
  - /run/aligner-metrics

x-needs-store: &needs-store
  migrate:
    condition: service_completed_successfully
  redis:
    condition: service_healthy
  create_bucket:
    condition: service_completed_successfully

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: aligner
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
      POSTGRES_DB: aligner
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U aligner -d aligner"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  redis:
    image: redis:7
    # The database is the history; Redis persistence only saves a re-enqueue sweep.
    command: ["redis-server", "--appendonly", "yes"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  minio:
    image: minio/minio:RELEASE.2025-09-07T16-13-09Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${S3_ACCESS_KEY:?set S3_ACCESS_KEY}
      MINIO_ROOT_PASSWORD: ${S3_SECRET_KEY:?set S3_SECRET_KEY}
    volumes:
      - objects:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  create_bucket:
    image: minio/mc:RELEASE.2025-08-13T08-35-41Z
    depends_on:
      minio:
        condition: service_healthy
    environment:
      S3_ACCESS_KEY: ${S3_ACCESS_KEY:?set S3_ACCESS_KEY}
      S3_SECRET_KEY: ${S3_SECRET_KEY:?set S3_SECRET_KEY}
    # Idempotent; the staging prefix of multipart uploads is cleaned after a day whatever a
    # crashed process left there.
    entrypoint:
      - /bin/sh
      - -c
      - >-
        mc alias set store http://minio:9000 "$$S3_ACCESS_KEY" "$$S3_SECRET_KEY" &&
        mc mb --ignore-existing store/aligner-artifacts &&
        (mc ilm rule add --prefix jobs/.incoming/ --expire-days 1 store/aligner-artifacts ||
        echo "warning: no lifecycle rule on jobs/.incoming/ (clean it by hand)")
    restart: "no"

  migrate:
    <<: *aligner-image
    command: ["aligner", "migrate"]
    environment:
      <<: *aligner-env
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  api:
    <<: *aligner-image
    # Two processes: uploads are hashed and written as they stream in, one core each.
    command: ["uvicorn", "--factory", "services.api.main:app_from_env",
              "--host", "0.0.0.0", "--port", "8000", "--proxy-headers", "--workers", "2"]
    environment:
      <<: *aligner-env
      ALIGNER_HOST: 0.0.0.0
      ALIGNER_PORT: "8000"
      ALIGNER_MAX_UPLOAD_BYTES: "104857600"
      ALIGNER_RUN_SWEEPER: "true"
      ALIGNER_SESSION_SECRET: ${ALIGNER_SESSION_SECRET:?set ALIGNER_SESSION_SECRET}
    ports:
      - "8000:8000"
    tmpfs: *metrics-dir
    depends_on: *needs-store
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 6
    restart: unless-stopped

  worker:
    <<: *aligner-image
    command: ["celery", "-A", "services.worker.main", "worker", "-Q", "compute",
              "-c", "2", "--pool", "prefork", "--without-gossip", "--without-mingle",
              "--loglevel", "INFO"]
    environment:
      <<: *aligner-env
      ALIGNER_QUEUES: compute
      ALIGNER_CONCURRENCY: "2"
      ALIGNER_CPU_NICE: "10"   # registrations yield the CPU to the API and the uploads
      ALIGNER_TASK_SOFT_TIME_LIMIT_S: "600"
      ALIGNER_TASK_HARD_TIME_LIMIT_S: "660"
      ALIGNER_METRICS_HOST: 0.0.0.0
      ALIGNER_METRICS_PORT: "9100"   # per container, on the compose network only
    tmpfs: *metrics-dir
    depends_on: *needs-store
    healthcheck:
      test: ["CMD-SHELL", "celery -A services.worker.main inspect ping -d celery@$$HOSTNAME --timeout 5 || exit 1"]
      interval: 30s
      timeout: 10s
      retries: 3
    stop_grace_period: 11m   # let a running registration finish (hard limit 660 s)
    restart: unless-stopped

  robot_gateway:
    <<: *aligner-image
    command: ["aligner", "gateway", "--concurrency", "4"]
    environment:
      <<: *aligner-env
      ALIGNER_CONCURRENCY: "4"
      ALIGNER_METRICS_HOST: 0.0.0.0
      ALIGNER_METRICS_PORT: "9100"
    tmpfs: *metrics-dir
    depends_on: *needs-store
    healthcheck:
      test: ["CMD-SHELL", "celery -A services.robot_gateway.main inspect ping --timeout 5 || exit 1"]
      interval: 30s
      timeout: 10s
      retries: 3
    restart: unless-stopped

  mock_controller:
    <<: *aligner-image
    image: aligner-cam-dev:latest
    build:
      context: .
      dockerfile: Dockerfile
      args:
        EXTRAS: "[mock-controller]"
    profiles: ["dev"]
    command: ["aligner", "mock-controller", "--protocols", "ftp,rws1,rws2,sftp",
              "--host", "0.0.0.0", "--base-port", "2121", "--home", "/data/mock-controller"]
    ports:
      - "2121-2124:2121-2124"

volumes:
  pgdata:
  objects:   # MinIO's disks: the artifact store
