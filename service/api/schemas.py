"""Request and response bodies of the API (what /docs shows)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from core.jobs import JobRecord, JobState, WebhookAttempt
from core.webhooks import public_record

from .options import JobOptions, MeshFormat


class ArtifactPublic(BaseModel):
    name: str
    kind: str
    bytes: int
    url: str | None = None


class InputPublic(BaseModel):
    filename: str
    format: str | None = None
    bytes: int
    points: int | None = None


class JobPublic(BaseModel):
    """A job as a client sees it: no storage keys, no tenant."""

    id: str
    name: str | None
    tags: list[str]
    state: JobState = Field(
        description="queued, running, succeeded, degraded (a mesh whose self-check failed: "
        "downloadable, reasons in warnings), failed, cancelled"
    )
    stage: str | None
    progress: float = Field(description="percent, 0-100")
    options: dict[str, Any]
    formats: list[str]
    input: InputPublic
    gt: InputPublic | None
    timings: dict[str, float] = Field(
        description="seconds: upload, validate, queue_wait, fetch, read, patch, udf, extract, total, metrics, store, wall"
    )
    counts: dict[str, int]
    metrics: dict[str, Any] = Field(
        description="quality: mesh stats, input_to_mesh distance, gt scores (cd, f1, nc), "
        "self_check (coverage, precision, tolerance, spacing, points_checked, status, reasons)"
    )
    error: str | None
    warnings: list[str] = Field(
        default_factory=list, description="why a degraded result is degraded (self-check reasons)"
    )
    created_at: str
    started_at: str | None
    finished_at: str | None
    updated_at: str
    attempts: int
    cancel_requested: bool
    artifacts: list[ArtifactPublic]

    callback_url: str | None = Field(
        default=None, description="the webhook URL given at submission (POSTed at every end)"
    )
    webhooks: list[WebhookAttempt] = Field(
        default_factory=list,
        description="delivery attempts of the webhook: attempt, at, state, status, error, seconds",
    )
    expires_at: str | None = Field(
        default=None, description="when the job, its input and outputs are deleted (retention)"
    )
    request_id: str | None = Field(
        default=None, description="X-Request-ID of the request that created the job"
    )

    @classmethod
    def of(cls, rec: JobRecord, *, live: dict | None = None, base: str = "") -> JobPublic:
        data = public_record(rec, base=base)
        if live and rec.state == JobState.RUNNING:
            data["stage"] = live.get("stage", data["stage"])
            data["progress"] = round(100.0 * float(live.get("progress", 0.0)), 1)
        return cls(**data)


class JobList(BaseModel):
    items: list[JobPublic]
    next_cursor: str | None = Field(
        description="pass as ?cursor= for the next page; null at the end"
    )


class UploadCreate(JobOptions):
    """A presigned upload: the scan's name and size, and the job's options."""

    filename: str = Field(description="the scan's file name (its suffix helps the format sniffing)")
    size: int = Field(gt=0, description="total bytes the client will upload")


class UploadPart(BaseModel):
    part_number: int
    url: str


class UploadCreated(BaseModel):
    upload_id: str
    part_size: int
    parts: list[UploadPart]
    expires_in: int
    complete_url: str


class DownloadRequest(BaseModel):
    """Job ids or a tag (at least one of them)."""

    model_config = {
        "json_schema_extra": {
            "anyOf": [
                {"required": ["ids"], "properties": {"ids": {"minItems": 1}}},
                {"required": ["tag"], "properties": {"tag": {"type": "string", "minLength": 1}}},
            ]
        }
    }

    ids: list[str] = Field(
        default_factory=list, description="job ids (all must be yours and succeeded or degraded)"
    )
    tag: str | None = Field(
        default=None, description="or: every succeeded or degraded job with this tag"
    )
    formats: list[MeshFormat] = Field(default_factory=lambda: ["ply"])
    include_report: bool = True
