# The strategist service: FastAPI on uvicorn, flight logs on a volume.
FROM python:3.11-slim

# gcc: the NLP's per-segment derivatives are compiled once and cached (without a
# compiler they run in CasADi's interpreter, same numbers, several times slower).
# One BLAS thread: the solver's linear algebra is small; threads only contend with
# the telemetry ingestion on a 2-core chase-car box.
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    STRATEGIST_LOG_DIR=/data/logs STRATEGIST_CACHE=/data/cache \
    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY strategist ./strategist
COPY telemetry ./telemetry
COPY service ./service
COPY configs ./configs
RUN pip install --no-cache-dir . && useradd --create-home --uid 10001 strategist \
    && mkdir -p /data/logs /data/cache && chown -R strategist /data
USER strategist
VOLUME ["/data"]
EXPOSE 8000
# Tokens come from the environment: STRATEGIST_WRITE_TOKEN, STRATEGIST_READ_TOKEN.
HEALTHCHECK --interval=30s --timeout=5s CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"
CMD ["strategist", "serve", "--host", "0.0.0.0", "--port", "8000"]
