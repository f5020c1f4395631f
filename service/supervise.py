"""Supervision of ``geola serve``'s children: a child that dies is restarted with backoff.

Each child is a name and a start function (returning a ``subprocess.Popen`` or an
object with ``.proc`` and ``.stop()``, such as :class:`service.stack.SeaweedS3`).
A child that exits is logged and started again after ``backoff * 2**n`` seconds
(capped at ``max_backoff``; ``n`` counts its restarts, reset once it has run
``stable_s`` seconds); after ``max_restarts`` restarts without such a stable run
:meth:`Supervisor.watch` raises :class:`ChildFailed` naming it, and ``geola
serve`` exits non-zero. The children's pids are written to ``state_file``
(JSON) on every change, for operators and tests.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ChildFailed(RuntimeError):
    def __init__(self, name: str, code: int | None, restarts: int) -> None:
        super().__init__(f"{name} exited with code {code} after {restarts} restart(s); giving up")
        self.name = name


def _proc(handle: Any):
    return getattr(handle, "proc", handle)


def _log(msg: str) -> None:
    print(f"geola serve: {msg}", file=sys.stderr, flush=True)


@dataclass
class Child:
    name: str
    start: Callable[[], Any]
    handle: Any = None
    restarts: int = 0
    started_at: float = 0.0
    restart_at: float | None = None  # when a dead child is due to start again
    last_code: int | None = None

    @property
    def pid(self) -> int | None:
        return _proc(self.handle).pid if self.handle is not None else None


@dataclass
class Supervisor:
    max_restarts: int = 5
    backoff: float = 1.0
    max_backoff: float = 30.0
    stable_s: float = 60.0
    state_file: Path | None = None
    info: dict = field(default_factory=dict)  # written into the state file beside the pids
    children: list[Child] = field(default_factory=list)

    def add(self, name: str, start: Callable[[], Any]) -> Any:
        """Start a child now (an exception here is a start-up failure: nothing is retried)."""
        child = Child(name, start)
        self.children.append(child)
        self._start(child)
        return child.handle

    def _start(self, child: Child) -> None:
        child.handle = child.start()
        child.started_at = time.monotonic()
        child.restart_at = None
        self._write_state()

    def _write_state(self) -> None:
        if self.state_file is None:
            return
        state = {
            **self.info,
            "pid": os.getpid(),
            "children": {c.name: {"pid": c.pid, "restarts": c.restarts} for c in self.children},
        }
        tmp = self.state_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(state))
        tmp.replace(self.state_file)

    def check(self) -> None:
        """One pass: notice dead children, restart those that are due; ChildFailed past the cap."""
        now = time.monotonic()
        for child in self.children:
            if child.restart_at is None:
                code = _proc(child.handle).poll()
                if code is None:
                    continue
                _kill_group(_proc(child.handle).pid)  # what the dead leader left running
                if now - child.started_at >= self.stable_s:
                    child.restarts = 0
                child.last_code = code
                if child.restarts >= self.max_restarts:
                    raise ChildFailed(child.name, code, child.restarts)
                delay = min(self.max_backoff, self.backoff * 2**child.restarts)
                child.restart_at = now + delay
                _log(
                    f"{child.name} (pid {child.pid}) exited with code {code}; restarting in "
                    f"{delay:.0f} s (restart {child.restarts + 1} of {self.max_restarts})"
                )
            elif now >= child.restart_at:
                child.restarts += 1
                try:
                    self._start(child)
                except Exception as exc:  # counts as a failed restart: backoff again
                    _log(f"{child.name}: restart failed: {exc}")
                    if child.restarts >= self.max_restarts:
                        raise ChildFailed(child.name, child.last_code, child.restarts) from exc
                    child.restart_at = now + min(self.max_backoff, self.backoff * 2**child.restarts)
                    continue
                _log(f"{child.name} restarted (pid {child.pid})")

    def watch(self, poll: float = 0.5) -> None:
        """Check forever (until ChildFailed or an interrupt)."""
        while True:
            self.check()
            time.sleep(poll)

    def stop_all(self) -> None:
        """Stop every child, last started first."""
        from .stack import stop

        for child in reversed(self.children):
            try:
                h = child.handle
                h.stop() if hasattr(h, "stop") else stop(h)
            except Exception as exc:  # keep stopping the rest
                _log(f"stopping {child.name}: {exc}")
        self.children.clear()
        if self.state_file is not None:
            self.state_file.unlink(missing_ok=True)


def _kill_group(pid: int) -> None:
    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
