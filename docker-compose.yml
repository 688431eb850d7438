# redis + minio + api + worker (same image, different command). The API and the workers share
# nothing but Redis (job records, queue) and the S3-compatible store (job files): run workers on
# any number of hosts that reach both (set MSLNET_BROKER_URL and AWS_ENDPOINT_URL to their
# addresses there).
#   docker compose up --build --scale worker=3
# Every MSLNET_* setting is documented in the README (and worker/settings.py).
x-mslnet-env: &mslnet-env
  MSLNET_BROKER_URL: redis://redis:6379/0
  MSLNET_STORAGE_URL: s3://mslnet/jobs
  MSLNET_DATA_DIR: /data   # each container's own local copies
  AWS_ENDPOINT_URL: http://minio:9000
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-mslnet}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-mslnet-secret}
  AWS_REGION: us-east-1
  MSLNET_API_KEYS: ${MSLNET_API_KEYS:-}
  MSLNET_ADMIN_KEYS: ${MSLNET_ADMIN_KEYS:-}
  MSLNET_CORS_ORIGINS: ${MSLNET_CORS_ORIGINS:-}
  MSLNET_MAX_UPLOAD_BYTES: ${MSLNET_MAX_UPLOAD_BYTES:-536870912}
  MSLNET_RESULT_TTL: ${MSLNET_RESULT_TTL:-86400}
  MSLNET_CALLBACK_ALLOWED_HOSTS: ${MSLNET_CALLBACK_ALLOWED_HOSTS:-}
  MSLNET_CALLBACK_SECRET: ${MSLNET_CALLBACK_SECRET:-}

services:
  redis:
    image: redis:7-alpine
    # append-only file: queued jobs survive a Redis restart
    command: ["redis-server", "--appendonly", "yes", "--save", ""]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  minio:
    image: minio/minio:latest
    command: ["server", "/data"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-mslnet}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-mslnet-secret}
    volumes:
      - objects:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  bucket:   # once: the bucket the jobs' files go to
    image: minio/mc:latest
    entrypoint: ["sh", "-c", "mc alias set store http://minio:9000 \"$$AWS_ACCESS_KEY_ID\" \"$$AWS_SECRET_ACCESS_KEY\" && mc mb --ignore-existing store/mslnet"]
    environment: *mslnet-env
    depends_on:
      minio:
        condition: service_healthy

  api:
    build: .
    image: mslnet:latest
    command: ["python", "-m", "service.api", "--host", "0.0.0.0", "--port", "8000", "--proxy-headers"]   # the image's CMD, `mslnet api`
    environment: *mslnet-env
    ports:
      - "${MSLNET_PORT:-8000}:8000"
    depends_on:
      redis:
        condition: service_healthy
      bucket:
        condition: service_completed_successfully
    restart: unless-stopped

  worker:
    build: .
    image: mslnet:latest
    command: ["python", "-m", "worker"]   # the same as `mslnet worker`
    environment:
      <<: *mslnet-env
      MSLNET_WORKER_CONCURRENCY: ${MSLNET_WORKER_CONCURRENCY:-1}
    depends_on:
      redis:
        condition: service_healthy
      bucket:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-m", "worker.healthcheck"]
      interval: 30s
      timeout: 10s
      start_period: 60s
      retries: 3
    # a warm shutdown lets the running job finish; past this, Redis redelivers it
    stop_grace_period: 120s
    restart: unless-stopped

volumes:
  objects:
  redis-data:
