# redis + api + worker (same image, different command) sharing one volume for job files.
#   docker compose up --build --scale worker=3
# Every MSLNET_* setting is documented in the README (and worker/settings.py).
x-mslnet-env: &mslnet-env
  MSLNET_BROKER_URL: redis://redis:6379/0
  MSLNET_DATA_DIR: /data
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

  api:
    build: .
    image: mslnet:latest
    command: ["uvicorn", "service.app:create_app", "--factory", "--host", "0.0.0.0", "--port", "8000", "--proxy-headers"]
    environment: *mslnet-env
    ports:
      - "${MSLNET_PORT:-8000}:8000"
    volumes:
      - jobs:/data
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker:
    build: .
    image: mslnet:latest
    command: ["python", "-m", "worker"]   # the same as `mslnet worker`
    environment:
      <<: *mslnet-env
      MSLNET_WORKER_CONCURRENCY: ${MSLNET_WORKER_CONCURRENCY:-1}
    volumes:
      - jobs:/data
    depends_on:
      redis:
        condition: service_healthy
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
  jobs:
  redis-data:
