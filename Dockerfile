# One image for the API and the worker (compose picks the command).
# Build: docker build -t geola .            (torch 2.13.0 from PyPI: CUDA-enabled wheel)
#        docker build --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu -t geola:cpu .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# libgomp: torch/scipy OpenMP; libusb: open3d is not installed here (service extra only)
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
ARG TORCH_INDEX_URL=""

# dependencies first (cached layer), then the code
COPY pyproject.toml README.md ./
COPY pipeline ./pipeline
COPY core ./core
COPY service ./service
COPY worker ./worker
RUN pip install ${TORCH_INDEX_URL:+--extra-index-url ${TORCH_INDEX_URL}} ".[service]"

RUN useradd --create-home --uid 10001 geola \
    && mkdir -p /data /spool \
    && chown geola /data /spool
USER geola

# numba keeps its compiled kernels (the CPU shrink) in the user's cache: compiled once
ENV NUMBA_CACHE_DIR=/home/geola/.cache/numba \
    GEOLA_STORAGE_DIR=/data/storage \
    GEOLA_TEMP_DIR=/spool
EXPOSE 8000

CMD ["uvicorn", "service.api.main:app", "--host", "0.0.0.0", "--port", "8000", "--proxy-headers"]
