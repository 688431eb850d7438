# One image for the API and the worker (docker-compose.yml picks the command).
# CPU-only torch, a non-root user, a healthcheck on the API's /healthz.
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
RUN pip install . \
    # compile the numba kernels once, into the image (a cold start would otherwise JIT them)
    && python -c "import numpy as np, mslcore; p = np.random.default_rng(0).random((3000, 3)); p[:, 2] = 0; mslcore.detect(p)" \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin mslnet \
    && mkdir -p /data \
    && chown mslnet:mslnet /data

USER mslnet
VOLUME ["/data"]
EXPOSE 8000

# The API's liveness; the worker service overrides it (python -m worker.healthcheck).
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

CMD ["uvicorn", "service.app:create_app", "--factory", "--host", "0.0.0.0", "--port", "8000", "--proxy-headers"]
