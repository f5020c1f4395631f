"""Streaming multipart parsing: request body -> temp files, with a byte cap.

Starlette's form parser reads the whole body before the endpoint runs, so a
size cap could only be enforced after a 50 GB upload had landed on disk. Here
the body is parsed chunk by chunk as it arrives: files go straight to temp
files, small fields to memory, and the running byte count stops the upload
at the cap (413) without reading the rest.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path

from python_multipart.multipart import MultipartParser, parse_options_header

MAX_FIELD_BYTES = 64 * 1024


class UploadTooLarge(Exception):
    def __init__(self, limit: int, seen: int) -> None:
        super().__init__(f"upload exceeds the limit of {limit} bytes (read {seen} so far)")
        self.limit = limit
        self.seen = seen


class BadUpload(ValueError):
    """The body is not the multipart form we expect."""


@dataclass
class SpooledFile:
    field: str
    filename: str
    path: Path
    size: int = 0
    head: bytes = b""  # first bytes, for format sniffing

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


@dataclass
class ParsedForm:
    fields: dict[str, str] = field(default_factory=dict)
    files: dict[str, SpooledFile] = field(default_factory=dict)
    total_bytes: int = 0

    def cleanup(self) -> None:
        for f in self.files.values():
            f.remove()


async def parse_multipart(
    content_type: str,
    chunks: AsyncIterator[bytes],
    *,
    limit: int,
    spool_dir: str | Path | None = None,
    file_fields: tuple[str, ...] = ("file", "gt_mesh"),
) -> ParsedForm:
    """Parse a multipart/form-data body into fields and spooled files.

    Raises UploadTooLarge past ``limit`` body bytes and BadUpload for a body
    that is not multipart or holds an unexpected file field. On any error the
    temp files already written are removed.
    """
    ctype, params = parse_options_header(content_type or "")
    if ctype != b"multipart/form-data" or b"boundary" not in params:
        raise BadUpload("the body must be multipart/form-data with a boundary")
    form = ParsedForm()
    state: dict = {"headers": {}, "hname": b"", "hval": b"", "part": None, "buf": None}

    def on_part_begin() -> None:
        state["headers"] = {}
        state["part"] = None

    def on_header_field(data: bytes, start: int, end: int) -> None:
        state["hname"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        state["hval"] += data[start:end]

    def on_header_end() -> None:
        state["headers"][state["hname"].lower()] = state["hval"]
        state["hname"], state["hval"] = b"", b""

    def on_headers_finished() -> None:
        disp, opts = parse_options_header(state["headers"].get(b"content-disposition", b""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        if b"filename" in opts:
            if name not in file_fields:
                raise BadUpload(f"unexpected file field {name!r}; expected one of {file_fields}")
            if name in form.files:
                raise BadUpload(f"file field {name!r} given twice")
            filename = os.path.basename(opts[b"filename"].decode("utf-8", "replace")) or name
            suffix = Path(filename).suffix[:16]
            fd, tmp = tempfile.mkstemp(prefix="geola-up-", suffix=suffix, dir=spool_dir)
            f = SpooledFile(name, filename, Path(tmp))
            form.files[name] = f
            state["part"] = ("file", f, os.fdopen(fd, "wb"))
        else:
            state["part"] = ("field", name, bytearray())

    def on_part_data(data: bytes, start: int, end: int) -> None:
        kind, target, sink = state["part"]
        piece = data[start:end]
        if kind == "file":
            if len(target.head) < 4096:
                target.head += piece[: 4096 - len(target.head)]
            sink.write(piece)
            target.size += len(piece)
        else:
            sink += piece
            if len(sink) > MAX_FIELD_BYTES:
                raise BadUpload(f"form field {target!r} is longer than {MAX_FIELD_BYTES} bytes")

    def on_part_end() -> None:
        kind, target, sink = state["part"]
        if kind == "file":
            sink.close()
        else:
            form.fields[target] = sink.decode("utf-8", "replace")
        state["part"] = None

    parser = MultipartParser(
        params[b"boundary"],
        {
            "on_part_begin": on_part_begin,
            "on_header_field": on_header_field,
            "on_header_value": on_header_value,
            "on_header_end": on_header_end,
            "on_headers_finished": on_headers_finished,
            "on_part_data": on_part_data,
            "on_part_end": on_part_end,
        },
    )
    try:
        async for chunk in chunks:
            form.total_bytes += len(chunk)
            if form.total_bytes > limit:
                raise UploadTooLarge(limit, form.total_bytes)
            parser.write(chunk)
        parser.finalize()
    except BaseException as exc:
        part = state.get("part")
        if part and part[0] == "file":
            part[2].close()
        form.cleanup()
        if isinstance(exc, UploadTooLarge | BadUpload):
            raise
        if isinstance(exc, Exception) and type(exc).__module__.startswith("python_multipart"):
            raise BadUpload(f"malformed multipart body: {exc}") from exc
        raise
    return form
