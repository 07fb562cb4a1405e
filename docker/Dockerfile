# One image for the API server and the worker (different commands; see compose.yaml).
# Build from the repository root:  docker build -f docker/Dockerfile -t icgd .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN useradd --create-home --uid 1000 icgd \
    && mkdir /data \
    && chown icgd:icgd /data

WORKDIR /opt/icgd
COPY pyproject.toml README.md ./
COPY icgd ./icgd
COPY icgd_core ./icgd_core
COPY worker ./worker
COPY service ./service
RUN pip install ".[service,postgres]"

USER icgd
ENV ICGD_STORAGE_DIR=/data
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=20s \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

# The API server; the worker runs the same image with `python -m worker`.
CMD ["uvicorn", "--factory", "service.app:create_app", "--host", "0.0.0.0", "--port", "8000"]
