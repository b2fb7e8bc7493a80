# syntax=docker/dockerfile:1
# Point-cloud completion service. Build:  docker build -t pcserve .   Run:  docker run -p 8000:8000 pcserve
# Stage 1 builds the project wheel and takes the wheels of the `serve` extra (wheels only: nothing is compiled);
# stage 2 installs only those (no torch, no compiler) and runs uvicorn as a non-root user.
# Both stages use the same base, pinned to its Debian release (bookworm; plain `python:3.11-slim` moved to trixie in
# 2025), so the wheels taken in the first match the second's Python and glibc; append the digest
# (python:3.11-slim-bookworm@sha256:...) in both FROM lines where the registry can be asked for it.

FROM python:3.11-slim-bookworm AS builder
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY model_core/ model_core/
COPY service/ service/
RUN pip wheel --only-binary=:all: --wheel-dir /wheels ".[serve]"

FROM python:3.11-slim-bookworm AS runtime
# the container listens on 8000 (CMD and HEALTHCHECK); publish it elsewhere with -p, e.g. -p 9000:8000
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PCS_MODEL_DIR=/app/models
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin pcs
COPY --from=builder /wheels /wheels
RUN pip install --no-index --find-links /wheels "pointcloud-service[serve]" && rm -rf /wheels
WORKDIR /app
COPY models/ /app/models/
# (owned by root: the service user reads the models and cannot change them)
USER pcs
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v2/health/ready', timeout=4)"]
# graceful shutdown 60 s = PCS_BODY_TIMEOUT_S + PCS_REQUEST_TIMEOUT_S (defaults): a request in flight at SIGTERM
# finishes; stop the container with more than that (docker stop -t 70, Kubernetes terminationGracePeriodSeconds 70)
CMD ["uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000", "--no-access-log", "--timeout-graceful-shutdown", "60"]
