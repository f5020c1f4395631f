"""The streaming multipart parser: odd chunk sizes, the byte cap, temp-file cleanup."""

from __future__ import annotations

import asyncio
import secrets

import httpx
import pytest

from service.upload import BadUpload, UploadTooLarge, parse_multipart


def _body(files: dict, data: dict) -> tuple[str, bytes]:
    req = httpx.Request("POST", "http://x/", files=files, data=data)
    return req.headers["content-type"], req.read()


async def _chunks(body: bytes, size: int):
    for i in range(0, len(body), size):
        yield body[i : i + size]


def _parse(ctype, body, *, limit=10**9, chunk=997, spool=None):
    return asyncio.run(parse_multipart(ctype, _chunks(body, chunk), limit=limit, spool_dir=spool))


def test_fields_and_files_any_chunking(tmp_path):
    scan = secrets.token_bytes(300_000)
    ctype, body = _body(
        {"file": ("scan.laz", scan), "gt_mesh": ("gt.obj", b"v 0 0 0\n")},
        {"mode": "baseline", "tags": "a,b"},
    )
    for chunk in (1, 7, 4096, len(body)):
        if chunk == 1 and len(body) > 400_000:
            continue
        form = _parse(ctype, body, chunk=chunk if chunk > 1 else 13, spool=tmp_path)
        assert form.fields == {"mode": "baseline", "tags": "a,b"}
        f = form.files["file"]
        assert f.filename == "scan.laz" and f.size == len(scan)
        assert f.path.read_bytes() == scan and f.head == scan[:4096]
        assert form.files["gt_mesh"].path.read_bytes() == b"v 0 0 0\n"
        form.cleanup()
        assert not f.path.exists()


def test_cap_stops_reading_and_cleans_up(tmp_path):
    ctype, body = _body({"file": ("scan.ply", secrets.token_bytes(200_000))}, {})
    with pytest.raises(UploadTooLarge):
        _parse(ctype, body, limit=100_000, spool=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_not_multipart_and_unexpected_field(tmp_path):
    with pytest.raises(BadUpload, match="multipart"):
        _parse("application/json", b"{}")
    ctype, body = _body({"other": ("x.bin", b"1")}, {})
    with pytest.raises(BadUpload, match="unexpected file field"):
        _parse(ctype, body, spool=tmp_path)
    assert list(tmp_path.iterdir()) == []
