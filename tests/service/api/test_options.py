"""Job options are checked once, at the API, with the pipeline's own rules: what the
API accepts the pipeline runs, and a refused request leaves no record behind."""

from __future__ import annotations

import pytest

from tests.paths import SCANS

from .helpers import submit


def _counts(client, service_storage) -> tuple[int, int]:
    jobs = client.get("/v1/jobs", params={"limit": 200}).json()["items"]
    return len(jobs), len(list(service_storage.list("uploads/alpha/")))


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"resolution": 17}, "resolution must be an even integer >= 8"),
        ({"resolution": 1024}, "resolution must be at most 512"),
        ({"voxel": "inf"}, "voxel must be a finite positive length"),
        ({"voxel": "-1"}, "voxel must be a finite positive length"),
        ({"voxel": "nan"}, "voxel must be a finite positive length"),
        ({"mode": "fast"}, "mode must be one of adaptive, baseline"),
    ],
)
def test_jobs_refuse_what_the_pipeline_would_refuse(client, service_storage, fields, message):
    before = _counts(client, service_storage)
    r = submit(client, SCANS / "laspy_simple.las", **fields)
    assert r.status_code == 422, r.text
    assert message in r.json()["detail"]
    assert _counts(client, service_storage) == before  # nothing saved, nothing queued


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"resolution": 17}, "resolution must be an even integer >= 8"),
        ({"voxel": "Infinity"}, "voxel must be a finite positive length"),
        ({"voxel": -1}, "voxel must be a finite positive length"),
        ({"voxel": "nan"}, "voxel must be a finite positive length"),
        ({"mode": "fast"}, "mode must be one of adaptive, baseline"),
    ],
)
def test_uploads_refuse_what_the_pipeline_would_refuse(client, service_storage, fields, message):
    before = _counts(client, service_storage)
    body = {"filename": "scan.las", "size": 1000} | fields
    r = client.post("/v1/uploads", json=body)
    assert r.status_code == 422, r.text
    assert message in str(r.json()["detail"])
    assert _counts(client, service_storage) == before


def test_form_schema_follows_the_pipeline_options(client):
    from pipeline.config import OPTIONS, Mode

    schema = client.get("/openapi.json").json()
    form = schema["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["multipart/form-data"]
    props = form["schema"]["properties"]
    assert props["mode"]["enum"] == [m.value for m in Mode]
    assert {"type": "integer"} in props["resolution"]["anyOf"]  # or "auto": the data's grid
    assert {"type": "string", "enum": ["auto"]} in props["resolution"]["anyOf"]
    assert OPTIONS["resolution"].help in props["resolution"]["description"]
    upload = schema["components"]["schemas"]["UploadCreate"]["properties"]
    assert {"mode", "resolution", "formats", "voxel", "tile_meshes"} <= set(upload)


def test_uploads_refuse_a_literal_nan(client, service_storage):
    """Python's JSON parser reads NaN and Infinity literals: still a 422 naming the value."""
    before = _counts(client, service_storage)
    for literal in ("NaN", "Infinity", "-Infinity"):
        body = '{"filename": "scan.las", "size": 1000, "voxel": ' + literal + "}"
        r = client.post("/v1/uploads", content=body, headers={"Content-Type": "application/json"})
        assert r.status_code == 422, r.text
        assert "voxel must be a finite positive length" in r.text
    assert _counts(client, service_storage) == before
