"""A job's options, derived from the pipeline's configuration and checked once, here.

:class:`JobOptions` is shared by ``POST /v1/jobs`` (multipart form) and
``POST /v1/uploads`` (JSON, :class:`~service.api.schemas.UploadCreate`). Its
reconstruction fields are the pipeline's public options
(:data:`pipeline.config.OPTIONS` entries with ``public=True``: mode and
resolution today), each checked by building a
:class:`~pipeline.config.ReconstructConfig` from it, so the client gets the
pipeline's own message and anything the API accepts the pipeline runs. The
service-only fields (formats, name, tags, and the tiling options voxel and
tile_meshes, checked with :func:`pipeline.config.check_voxel`) follow.
:func:`job_options` adds the service's defaults and limits
(``GEOLA_DEFAULT_*``, ``GEOLA_MAX_RESOLUTION``).
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import Enum
from typing import Any, Literal

from fastapi import HTTPException
from pydantic import BaseModel, Field, ValidationError, create_model, field_validator

from core.config import Settings
from core.jobs import MESH_FORMATS
from core.webhooks import check_callback_url
from pipeline.config import (
    AUTO,
    OPTIONS,
    ConfigError,
    Mode,
    ReconstructConfig,
    check_resolution,
    check_voxel,
)

#: The pipeline options a client may set (flat name -> Option).
PUBLIC = {name: opt for name, opt in OPTIONS.items() if opt.public}
MeshFormat = Literal[MESH_FORMATS]  # type: ignore[valid-type]


def check_public(name: str, value: Any) -> Any:
    """``value`` of pipeline option ``name`` as the pipeline normalises it (None:
    the service's default); ConfigError with the pipeline's message otherwise."""
    if value is None or (isinstance(value, str) and value.strip() == ""):
        return None
    return ReconstructConfig.from_flat({name: value}).to_flat()[name]


def _split(value: Any) -> Any:
    if isinstance(value, str):
        return [v.strip() for v in value.split(",") if v.strip()]
    return value


def _strings(value: Any) -> bool:
    """A list of strings (anything else is left to pydantic's type check: a 422, not a 500)."""
    return isinstance(value, list) and all(isinstance(v, str) for v in value)


class _ServiceOptions(BaseModel):
    """The service-only fields of a job."""

    formats: list[MeshFormat] = Field(
        default_factory=lambda: ["ply"], description="mesh formats to store: ply, obj, glb"
    )
    name: str | None = Field(default=None, description="at most 200 characters")
    tags: list[str] = Field(default_factory=list, description="at most 32, of 64 characters")
    voxel: float | Literal["auto"] | None = Field(
        default=None, description="tiled job: voxel size in metres (finite, > 0) or 'auto'"
    )
    tile_meshes: bool = Field(default=False, description="tiled job: also store each tile's mesh")
    callback_url: str | None = Field(
        default=None,
        description="webhook: POSTed the signed job record on every terminal state "
        "(http or https, at most 2048 characters)",
    )

    @field_validator("formats", mode="before")
    @classmethod
    def _formats(cls, value: Any) -> Any:
        value = _split(value) or ["ply"]
        if not _strings(value):
            return value
        formats = list(dict.fromkeys(f.lower() for f in value))
        bad = [f for f in formats if f not in MESH_FORMATS]
        if bad:
            raise ValueError(f"unknown mesh format(s) {bad}; allowed: {list(MESH_FORMATS)}")
        return formats

    @field_validator("tags", mode="before")
    @classmethod
    def _tags(cls, value: Any) -> Any:
        value = _split(value) or []
        if not _strings(value):
            return value
        tags = list(dict.fromkeys(value))
        if len(tags) > 32 or any(len(t) > 64 for t in tags):
            raise ValueError("at most 32 tags of at most 64 characters")
        return tags

    @field_validator("name", mode="before")
    @classmethod
    def _name(cls, value: Any) -> Any:
        if value is not None and len(str(value)) > 200:
            raise ValueError("name is longer than 200 characters")
        return value or None

    @field_validator("voxel", mode="before")
    @classmethod
    def _voxel(cls, value: Any) -> Any:
        return check_voxel(value)

    @field_validator("callback_url", mode="before")
    @classmethod
    def _callback(cls, value: Any) -> Any:
        return check_callback_url(value)


def _public_fields() -> dict[str, Any]:
    fields: dict[str, Any] = {}
    for name, opt in PUBLIC.items():
        help_ = f"{opt.help} (default: the service's)"
        fields[name] = (opt.type | None, Field(default=None, description=help_))
    return fields


def _public_validator(cls, value: Any, info) -> Any:
    return check_public(info.field_name, value)


JobOptions = create_model(
    "JobOptions",
    __base__=_ServiceOptions,
    __doc__="A job's options: the pipeline's public options, then the service's own.",
    __validators__={
        "_public": field_validator(*PUBLIC, mode="before")(classmethod(_public_validator))
    },
    **_public_fields(),
)


def _message(exc: ValidationError) -> str:
    """The checks' own messages (pydantic prefixes a ValueError's with 'Value error, ')."""
    out = []
    for e in exc.errors():
        msg = str(e.get("msg", "")).removeprefix("Value error, ")
        where = ".".join(str(p) for p in e.get("loc", ()))
        out.append(msg if where and where in msg else f"{where}: {msg}" if where else msg)
    return "; ".join(out)


def from_form(fields: Mapping[str, str]) -> BaseModel:
    """JobOptions from multipart form fields (comma lists, 'true'/'1'/'yes'/'on');
    422 naming the bad value."""
    raw: dict[str, Any] = {k: fields.get(k) for k in JobOptions.model_fields if k in fields}
    if "tile_meshes" in raw:
        raw["tile_meshes"] = str(raw["tile_meshes"]).strip().lower() in ("1", "true", "yes", "on")
    try:
        return JobOptions.model_validate(raw)
    except ValidationError as exc:
        raise HTTPException(422, _message(exc)) from None


def job_options(settings: Settings, options: BaseModel) -> dict[str, Any]:
    """The options a job record keeps: the service's defaults filled in, the
    resolution within ``GEOLA_MAX_RESOLUTION``, and the whole reconstruction part
    checked by building the pipeline's config from it (422 with its message)."""
    flat = {name: getattr(options, name) for name in PUBLIC}
    flat = {k: (v.value if isinstance(v, Mode) else v) for k, v in flat.items() if v is not None}
    flat.setdefault("mode", Mode(settings.default_mode).value)
    flat.setdefault("resolution", settings.default_resolution)
    try:
        flat["resolution"] = check_resolution(
            flat["resolution"], maximum=settings.max_resolution, allow_auto=True
        )
        if (
            flat["resolution"] == AUTO
            and settings.max_resolution < OPTIONS["max_resolution"].default
        ):
            flat["max_resolution"] = settings.max_resolution  # the grid "auto" picks obeys the cap
        ReconstructConfig.from_flat(flat)
    except ConfigError as exc:
        raise HTTPException(422, str(exc)) from None
    return flat | {
        "formats": list(options.formats),
        "name": options.name,
        "tags": list(options.tags),
        "voxel": options.voxel,
        "tile_meshes": bool(options.tile_meshes),
        "callback_url": options.callback_url,
    }


def form_schema() -> dict[str, Any]:
    """The OpenAPI properties of the option fields of ``POST /v1/jobs``'s form
    (every form value is a string: lists are comma lists)."""
    props: dict[str, Any] = {}
    for name, spec in JobOptions.model_json_schema()["properties"].items():
        prop: dict[str, Any] = {"type": "string", "description": spec.get("description", "")}
        kind = PUBLIC[name].type if name in PUBLIC else None
        if isinstance(kind, type) and issubclass(kind, Enum):
            prop["enum"] = [m.value for m in kind]
        elif kind is int:
            prop["type"] = "integer"
        elif name == "resolution":  # an even integer or "auto" (the data's grid)
            del prop["type"]
            prop["anyOf"] = [{"type": "integer"}, {"type": "string", "enum": [AUTO]}]
        elif name == "tile_meshes":
            prop["type"] = "boolean"
        elif name in ("formats", "tags"):
            prop["description"] = f"comma list: {prop['description']}"
        props[name] = prop
    return props
