# One image for the API and the worker (docker-compose.yml picks the command).
# CPU-only torch, a non-root user, a healthcheck on the API's /healthz. CI runs these steps
# without an engine (.ci/smoke_install.py dockerfile).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MSLNET_DATA_DIR=/data

WORKDIR /app

# CPU wheels of torch first (the default index would pull the CUDA build, ~2 GB more).
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch>=2.2"

COPY pyproject.toml README.md ./
COPY mslcore ./mslcore
COPY service ./service
COPY worker ./worker
# install, then compile the numba kernels once, into the image: each worker process warms up the
# same way before its first job, and then loads them from this cache in a second or two
RUN pip install . && python -m worker.warmup
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin mslnet \
    && mkdir -p /data \
    && chown mslnet:mslnet /data

USER mslnet
VOLUME ["/data"]
EXPOSE 8000

# The API's liveness; the worker service overrides it (python -m worker.healthcheck).
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

# the same as `mslnet api`: a setting it cannot take is one line naming it, exit 2
CMD ["python", "-m", "service.api", "--host", "0.0.0.0", "--port", "8000", "--proxy-headers"]
