"""The service temp directory: every temp file of the API and the workers lives here.

Layout: ``<root>/<kind>-<host>-<pid>-<start>/`` per process (``kind`` is ``api``
or ``worker``; ``start`` is the process start time from ``/proc/<pid>/stat``, so
a recycled pid is not mistaken for the owner; ``host`` keeps containers that
share a volume, each with its own pid namespace, off each other's folders). The root is ``GEOLA_TEMP_DIR``, by
default ``<system temp>/geola-<uid>``. A process that ends normally removes its
own folder (``atexit``); one that is SIGKILLed leaves it, and the next API or
worker start-up (and each worker reaper pass) removes every folder whose owner
is no longer alive (:func:`sweep`).
"""

from __future__ import annotations

import atexit
import os
import shutil
import socket
import tempfile
from pathlib import Path

_KINDS = ("api", "worker")
_mine: dict[Path, Path] = {}  # root -> this process's folder


def temp_root(configured: str | Path | None = None) -> Path:
    """``configured`` (GEOLA_TEMP_DIR) or ``<system temp>/geola-<uid>``, created 0700."""
    root = Path(configured) if configured else Path(tempfile.gettempdir()) / f"geola-{os.getuid()}"
    root.mkdir(parents=True, exist_ok=True, mode=0o700)
    return root


def _start_time(pid: int) -> str | None:
    """Start time of ``pid`` in clock ticks since boot (field 22 of /proc/pid/stat)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def _host() -> str:
    return socket.gethostname().replace("/", "_") or "host"


def _owner(entry: Path) -> tuple[str, str, int, str] | None:
    """(kind, host, pid, start) of a folder named by :func:`process_dir`, else None."""
    kind, _, rest = entry.name.partition("-")
    host, _, tail = rest.rpartition("-")
    host, _, pid = host.rpartition("-")
    if kind not in _KINDS or not host or not pid.isdigit():
        return None
    return kind, host, int(pid), tail


def process_dir(configured: str | Path | None = None, kind: str = "api") -> Path:
    """This process's folder under the root (made on first use; a forked child gets its own)."""
    root = temp_root(configured)
    pid = os.getpid()
    mine = _mine.get(root)
    if mine is not None and _owner(mine)[2] == pid and mine.is_dir():
        return mine
    path = root / f"{kind}-{_host()}-{pid}-{_start_time(pid) or 0}"
    path.mkdir(mode=0o700, exist_ok=True)
    if not _mine:
        atexit.register(_remove_mine)
    _mine[root] = path
    return path


def _remove_mine() -> None:
    for path in _mine.values():
        if _owner(path)[2] == os.getpid():
            shutil.rmtree(path, ignore_errors=True)


def sweep(configured: str | Path | None = None) -> list[Path]:
    """Remove the folders of processes that are gone (SIGKILLed, crashed); returns them.

    Entries with other names, or of another host, are left alone."""
    root = temp_root(configured)
    removed = []
    for entry in root.iterdir():
        owner = _owner(entry)
        if owner is None or owner[1] != _host() or _start_time(owner[2]) == owner[3]:
            continue
        shutil.rmtree(entry, ignore_errors=True)
        if not entry.exists():
            removed.append(entry)
    return removed
