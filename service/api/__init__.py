"""The HTTP API (FastAPI): routes under /v1, health at /healthz and /readyz."""
