"""``geola serve``: the whole service stack on this machine, for trying it without docker.

The sub-command is registered by ``pipeline/cli/serve.py``, which imports this
module only when the command runs (the library never imports the service).

Starts what is missing (Redis, and SeaweedFS when the S3 backend is asked for
without an endpoint), one Celery worker per GPU (CUDA_VISIBLE_DEVICES) or one
CPU worker, and the API; prints the URL and an API key; restarts a child that
dies, with backoff (:mod:`service.supervise`), or exits non-zero naming it after
``GEOLA_SERVE_MAX_RESTARTS``; stops everything it started on Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from .supervise import ChildFailed, Supervisor


def _gpus() -> list[str]:
    """GPU indices from nvidia-smi (CUDA is never touched here: workers fork later)."""
    if os.environ.get("CUDA_VISIBLE_DEVICES") == "":
        return []
    exe = shutil.which("nvidia-smi")
    if not exe:
        return []
    try:
        out = subprocess.run([exe, "-L"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.TimeoutExpired):
        return []
    return [str(i) for i, line in enumerate(out.splitlines()) if line.startswith("GPU ")]


def _seaweed_credentials(folder: Path) -> tuple[str, str]:
    """Keys kept beside the SeaweedFS data so a restart reuses the same identity."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "credentials.json"
    if path.exists():
        c = json.loads(path.read_text())
    else:
        c = {"access_key": "geola" + secrets.token_hex(4), "secret_key": secrets.token_hex(20)}
        path.write_text(json.dumps(c))
        path.chmod(0o600)
    return c["access_key"], c["secret_key"]


def run(args: argparse.Namespace) -> int:
    import httpx

    from . import stack

    data = args.data_dir.resolve()
    logs = data / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env: dict[str, str] = {}
    if args.storage:
        env["GEOLA_STORAGE_BACKEND"] = args.storage
    if args.redis_url:
        env["GEOLA_REDIS_URL"] = args.redis_url
    os.environ.update(env)

    from core.config import get_settings

    get_settings.cache_clear()
    settings = get_settings()
    sup = Supervisor(max_restarts=settings.serve_max_restarts, state_file=data / "serve.json")

    signal.signal(signal.SIGTERM, _interrupt)
    try:
        redis_url = settings.redis_url
        if not stack.redis_ping(redis_url):
            sup.add("redis", lambda: stack.ensure_redis(redis_url, log=logs / "redis.log"))
            print(f"started redis-server for {redis_url}")
        if settings.storage_backend == "local":
            if "GEOLA_STORAGE_DIR" not in os.environ:
                env["GEOLA_STORAGE_DIR"] = str(data / "storage")
        elif not settings.s3_endpoint_url:
            ak, sk = _seaweed_credentials(data / "seaweed")
            port = stack.free_port()
            sw = sup.add(
                "seaweedfs",
                lambda: stack.start_seaweed(
                    data / "seaweed", access_key=ak, secret_key=sk, s3_port=port,
                    log=logs / "seaweed.log",
                ),
            )  # fmt: skip
            env.update(
                GEOLA_S3_ENDPOINT_URL=sw.endpoint, GEOLA_S3_ACCESS_KEY=ak, GEOLA_S3_SECRET_KEY=sk
            )
            print(f"started SeaweedFS: S3 at {sw.endpoint} (data in {data / 'seaweed'})")
        os.environ.update(env)
        get_settings.cache_clear()
        settings = get_settings()

        sup.info["env"] = {  # for `geola keys --data-dir` (no secrets here)
            "GEOLA_STORAGE_BACKEND": settings.storage_backend,
            "GEOLA_STORAGE_DIR": str(settings.storage_dir.resolve()),
            "GEOLA_S3_BUCKET": settings.s3_bucket,
            **(
                {"GEOLA_S3_ENDPOINT_URL": settings.s3_endpoint_url}
                if settings.s3_endpoint_url
                else {}
            ),
        }
        key = _ensure_key(settings, args.tenant)

        queues = [settings.queue_gpu, settings.queue_cpu]
        gpus = _gpus() if args.workers == "auto" else []
        n_cpu = (0 if gpus else 1) if args.workers == "auto" else int(args.workers)
        for i, gpu in enumerate(gpus):
            sup.add(
                f"worker-gpu{gpu}",
                lambda i=i, gpu=gpu: stack.start_worker(
                    env, queues=queues if i == 0 else [settings.queue_gpu], name=f"gpu{gpu}@%h",
                    log=logs / f"worker-gpu{gpu}.log",
                    extra_env={"CUDA_VISIBLE_DEVICES": gpu, "GEOLA_DEVICE": "cuda"},
                ),
            )  # fmt: skip
        for i in range(n_cpu):
            sup.add(
                f"worker-cpu{i}",
                lambda i=i: stack.start_worker(
                    env, queues=queues, name=f"cpu{i}@%h", log=logs / f"worker-cpu{i}.log",
                    extra_env={"CUDA_VISIBLE_DEVICES": "", "GEOLA_DEVICE": "cpu"},
                ),
            )  # fmt: skip
        n_workers = len(gpus) + n_cpu
        sup.add(
            "api",
            lambda: stack.start_api(env, host=args.host, port=args.port, log=logs / "api.log"),
        )
        url = f"http://{args.host}:{args.port}"
        kinds = f"{len(gpus)} GPU + {n_cpu} CPU" if gpus else f"{n_cpu} CPU"
        print(f"API: {url}  (docs {url}/docs)   workers: {kinds}   logs: {logs}")
        if key:
            print(f"API key for tenant {args.tenant!r} (shown once): {key}")
        if args.check:
            deadline = time.monotonic() + 120
            body: dict = {}
            while time.monotonic() < deadline:
                try:
                    body = httpx.get(url + "/readyz", timeout=10).json()
                    if body.get("status") == "ready" and body["workers"]["count"] >= min(
                        1, n_workers
                    ):
                        break
                except httpx.HTTPError:
                    pass
                time.sleep(1)
            print(json.dumps(body))
            return 0 if body.get("status") == "ready" else 1
        print("Ctrl-C stops everything started here; a child that dies is restarted.", flush=True)
        sup.watch()
    except ChildFailed as exc:
        print(f"geola serve: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        sup.stop_all()
    return 0


def _interrupt(*_args) -> None:
    """SIGTERM stops the stack like Ctrl-C does."""
    raise KeyboardInterrupt


def _ensure_key(settings, tenant: str) -> str | None:
    """A new key for ``tenant`` when neither the settings nor the registry hold any."""
    from core.storage import make_storage

    from .keys import KeyRegistry

    if settings.api_keys:
        return None
    reg = KeyRegistry(make_storage(settings), {})
    if reg.entries():
        return None
    return reg.create(tenant, label="geola serve")
