"""Storage in a local directory: the embedded default, no servers needed."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .base import NotFound, ObjectInfo, Storage, StorageError, check_key


class LocalStorage(Storage):
    """Objects are files under ``root``; writes go to a temp file then ``os.replace``.

    The atomic rename is what lets the worker rewrite a job record while the
    API reads it without ever seeing half a JSON document.
    """

    name = "local"

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def _atomic_write(self, key: str, writer) -> int:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as f:
                writer(f)
            size = os.path.getsize(tmp)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return size

    def put_bytes(self, key: str, data: bytes, *, content_type: str | None = None) -> None:
        self._atomic_write(key, lambda f: f.write(data))

    def put_file(self, key: str, path: str | Path, *, content_type: str | None = None) -> int:
        def copy(f):
            with open(path, "rb") as src:
                shutil.copyfileobj(src, f, 1 << 20)

        return self._atomic_write(key, copy)

    def get_bytes(self, key: str) -> bytes:
        try:
            return self._path(key).read_bytes()
        except (FileNotFoundError, IsADirectoryError):
            raise NotFound(key) from None

    def get_file(self, key: str, path: str | Path) -> int:
        src = self._path(key)
        if not src.is_file():
            raise NotFound(key)
        shutil.copyfile(src, path)
        return os.path.getsize(path)

    def iter_bytes(self, key: str, *, chunk_size: int = 1 << 20) -> Iterator[bytes]:
        try:
            f = open(self._path(key), "rb")  # noqa: SIM115 (closed by the generator)
        except (FileNotFoundError, IsADirectoryError):
            raise NotFound(key) from None

        def gen() -> Iterator[bytes]:
            with f:
                while chunk := f.read(chunk_size):
                    yield chunk

        return gen()

    def head(self, key: str) -> ObjectInfo | None:
        path = self._path(key)
        return ObjectInfo(key, path.stat().st_size) if path.is_file() else None

    def list(self, prefix: str) -> Iterator[ObjectInfo]:
        base = self.root
        out = []
        start = self._path(prefix.rstrip("/")) if prefix.strip("/") else base
        search = start if start.is_dir() else start.parent
        if not search.is_dir():
            return iter(())
        for dirpath, _dirs, files in os.walk(search):
            for name in files:
                if name.startswith(".tmp-"):
                    continue
                p = Path(dirpath) / name
                key = p.relative_to(base).as_posix()
                if key.startswith(prefix):
                    out.append(ObjectInfo(key, p.stat().st_size))
        out.sort(key=lambda o: o.key)
        return iter(out)

    def list_dirs(self, prefix: str, *, start_after: str | None = None) -> Iterator[str]:
        if prefix and not prefix.endswith("/"):
            raise ValueError("list_dirs needs a prefix ending in /")
        folder = self._path(prefix.rstrip("/")) if prefix else self.root
        if not folder.is_dir():
            return iter(())
        names = sorted(e.name + "/" for e in os.scandir(folder) if e.is_dir())
        if start_after is not None:
            after = start_after.rstrip("/") + "/"
            names = [n for n in names if n > after]
        return iter(names)

    def delete(self, key: str) -> None:
        path = self._path(key)
        path.unlink(missing_ok=True)
        # prune empty parent folders so list_dirs does not show deleted jobs
        parent = path.parent
        while parent != self.root and parent.is_dir():
            try:
                parent.rmdir()
            except OSError:
                break
            parent = parent.parent

    def check(self) -> dict:
        probe = self.root / ".ready-probe"
        try:
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as exc:
            raise StorageError(f"local storage {self.root} is not writable: {exc}") from exc
        return {"backend": "local", "root": str(self.root)}
