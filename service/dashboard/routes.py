"""Routes of the dashboard: the page, its static files, the options it offers and a
dry run of the API's own option checks.

- ``GET /`` the single-page app (``static/index.html``);
- ``/dashboard/static/...`` its scripts, styles and the vendored three.js;
- ``GET /v1/dashboard/config`` (no key needed: nothing secret) what the upload
  form offers, taken from the same sources as the API's checks (the pipeline's
  public options, the mesh formats, the service's defaults and limits, the storage
  backend for the presigned path), the job states and the confidence colour map;
- ``POST /v1/dashboard/validate`` the options of a job checked exactly as
  ``POST /v1/jobs`` checks them (:func:`service.api.options.job_options`): 200 with
  the normalised options or 422 with the pipeline's message, storing nothing.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles

from core.jobs import MESH_FORMATS, JobState
from pipeline.config import MIN_RESOLUTION
from pipeline.meshio import DISTANCE_COLORMAP

from ..api.deps import ServicesDep, TenantDep
from ..api.errors import responses
from ..api.options import PUBLIC, form_schema, from_form, job_options

STATIC = Path(__file__).parent / "static"
VENDOR = STATIC / "vendor"

router = APIRouter(tags=["dashboard"])

_NO_VENDOR = """<!doctype html><meta charset="utf-8"><title>geola dashboard</title>
<p>The dashboard's front-end packages are not built: run
<code>bash scripts/build_dashboard.sh</code> (or <code>scripts/install.sh service</code>),
which vendors three.js from the npm registry into
<code>service/dashboard/static/vendor/</code>. The API itself works: <a href="/docs">/docs</a>.</p>
"""


@router.get("/", include_in_schema=False)
def index() -> Any:
    if not (VENDOR / "three.module.js").is_file():
        return HTMLResponse(_NO_VENDOR, status_code=503)
    return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})


@router.get("/v1/dashboard/config", summary="What the dashboard's upload form offers")
def config(services: ServicesDep) -> dict[str, Any]:
    s = services.settings
    options: dict[str, Any] = {}
    for name, prop in form_schema().items():
        kind = PUBLIC[name].type if name in PUBLIC else None
        entry = dict(prop)
        if isinstance(kind, type) and issubclass(kind, Enum):
            entry["enum"] = [m.value for m in kind]
        options[name] = entry
    options["formats"]["enum"] = list(MESH_FORMATS)
    if "resolution" in options:
        options["resolution"].update(minimum=MIN_RESOLUTION, maximum=s.max_resolution, multipleOf=2)
    return {
        "options": options,
        "defaults": {
            "mode": str(s.default_mode),
            "resolution": s.default_resolution,
            "formats": ["ply", "glb"],
        },
        "max_upload_bytes": s.max_upload_bytes,
        "storage_backend": s.storage_backend,
        "presigned_uploads": bool(services.storage.supports_presign),
        "upload_part_bytes": s.upload_part_bytes,
        "states": [st.value for st in JobState],
        "colormap": [[pos, list(rgb)] for pos, rgb in DISTANCE_COLORMAP],
    }


@router.post(
    "/v1/dashboard/validate",
    summary="Check a job's options as POST /v1/jobs does",
    responses=responses(400),  # 422 (and the rest) in the one error model, not FastAPI's list
)
def validate(body: dict[str, Any], services: ServicesDep, tenant: TenantDep) -> dict[str, Any]:
    return job_options(services.settings, from_form(body))


def mount(app: FastAPI) -> None:
    """Add the dashboard's routes and static files to ``app``."""
    app.include_router(router)
    app.mount("/dashboard/static", StaticFiles(directory=STATIC, check_dir=False), name="dashboard")
