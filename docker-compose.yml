# The service stack: api, worker (GPU), worker-cpu (profile "cpu"), redis, seaweedfs (S3).
#   GPU host:   docker compose up -d
#   no GPU:     docker compose --profile cpu up -d redis seaweedfs api worker-cpu
# Secrets come from the environment or an .env file beside this one:
#   GEOLA_S3_ACCESS_KEY, GEOLA_S3_SECRET_KEY   (SeaweedFS identity, any random strings)
#   GEOLA_API_KEYS  JSON {"<sha256 of key>": "<tenant>"}  (python -m service.keys hash KEY)
# Only the API (8000) and the S3 gateway (8333, for presigned URLs) are published.
name: geola

x-geola-env: &geola-env
  GEOLA_STORAGE_BACKEND: s3
  GEOLA_S3_ENDPOINT_URL: http://seaweedfs:8333
  GEOLA_S3_PUBLIC_ENDPOINT_URL: ${GEOLA_S3_PUBLIC_ENDPOINT_URL:-http://localhost:8333}
  GEOLA_S3_BUCKET: geola
  GEOLA_S3_ACCESS_KEY: ${GEOLA_S3_ACCESS_KEY:?set GEOLA_S3_ACCESS_KEY}
  GEOLA_S3_SECRET_KEY: ${GEOLA_S3_SECRET_KEY:?set GEOLA_S3_SECRET_KEY}
  GEOLA_REDIS_URL: redis://redis:6379/0
  GEOLA_API_KEYS: ${GEOLA_API_KEYS:-}
  GEOLA_MAX_UPLOAD_BYTES: ${GEOLA_MAX_UPLOAD_BYTES:-2147483648}
  GEOLA_VISIBILITY_TIMEOUT_S: "21600"
  GEOLA_JOB_TIME_LIMIT_S: "10800"

x-worker: &worker
  build: .
  image: geola:latest
  restart: unless-stopped
  stop_grace_period: 60s
  depends_on:
    redis:
      condition: service_healthy
    seaweedfs:
      condition: service_healthy
  volumes:
    - spool:/spool
  healthcheck:
    test: ["CMD-SHELL", "celery -A worker.app inspect ping -d \"w@$$HOSTNAME\" --timeout 5 || exit 1"]
    interval: 30s
    timeout: 15s
    retries: 3
    start_period: 60s

services:
  redis:
    image: redis:7.2-alpine
    command: ["redis-server", "--appendonly", "yes"]
    restart: unless-stopped
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  seaweedfs:
    image: chrislusf/seaweedfs:4.48
    restart: unless-stopped
    environment:
      S3_ACCESS_KEY: ${GEOLA_S3_ACCESS_KEY:?set GEOLA_S3_ACCESS_KEY}
      S3_SECRET_KEY: ${GEOLA_S3_SECRET_KEY:?set GEOLA_S3_SECRET_KEY}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        printf '{"identities":[{"name":"geola","credentials":[{"accessKey":"%s","secretKey":"%s"}],"actions":["Admin","Read","Write","List","Tagging"]}]}'
        "$$S3_ACCESS_KEY" "$$S3_SECRET_KEY" > /tmp/s3.json &&
        exec weed mini -dir=/data -s3.config=/tmp/s3.json -admin.ui=false -webdav=false
        -s3.port.iceberg=0 -s3.port.lance=0 -master.telemetry=false
    ports:
      - "8333:8333"
    volumes:
      - seaweed-data:/data
    healthcheck:
      test: ["CMD-SHELL", "nc -z 127.0.0.1 8333 || exit 1"]
      interval: 5s
      timeout: 3s
      retries: 20

  api:
    build: .
    image: geola:latest
    restart: unless-stopped
    environment:
      <<: *geola-env
    command: ["uvicorn", "service.api.main:app", "--host", "0.0.0.0", "--port", "8000", "--proxy-headers"]
    ports:
      - "8000:8000"
    volumes:
      - spool:/spool
    depends_on:
      redis:
        condition: service_healthy
      seaweedfs:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/readyz', timeout=5)"]
      interval: 10s
      timeout: 8s
      retries: 5
      start_period: 20s

  # one worker process per GPU: copy this service per GPU with its own device_ids
  worker:
    <<: *worker
    environment:
      <<: *geola-env
      GEOLA_DEVICE: cuda
    command: ["celery", "-A", "worker.app", "worker", "-Q", "gpu,cpu", "-c", "1", "-n", "w@%h", "--max-tasks-per-child", "50"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["0"]
              capabilities: [gpu]

  worker-cpu:
    <<: *worker
    profiles: ["cpu"]
    environment:
      <<: *geola-env
      GEOLA_DEVICE: cpu
      CUDA_VISIBLE_DEVICES: ""
    command: ["celery", "-A", "worker.app", "worker", "-Q", "gpu,cpu", "-c", "1", "-n", "w@%h", "--max-tasks-per-child", "50"]

volumes:
  redis-data:
  seaweed-data:
  spool:
