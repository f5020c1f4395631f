"""Lower the worker's CPU priority so the API stays responsive beside it.

On Linux with autogroup scheduling (the default on desktop and most cloud
kernels), ``nice`` only orders processes *within* one session: a worker started
in its own session (``setsid``, a container's init, ``start_new_session=True``)
competes with the API as an equal whatever its nice value. The kernel's knob
for that is the session's autogroup nice, ``/proc/self/autogroup``. It is set
only when this process leads its own session, so an API sharing the session
(``geola serve`` started from one shell) is never slowed with it.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger("geola.worker")

AUTOGROUP = Path("/proc/self/autogroup")


def lower_priority(nice: int, *, autogroup: Path = AUTOGROUP) -> dict[str, int | bool]:
    """``os.nice(nice)`` for this process (inherited by the pool it forks), and the
    same nice for its autogroup when it leads its session. Returns what was applied."""
    applied: dict[str, int | bool] = {"nice": os.nice(nice), "autogroup": False}
    if os.getsid(0) == os.getpid() and autogroup.exists():
        try:
            autogroup.write_text(f"{max(-20, min(19, nice))}\n")
            applied["autogroup"] = True
        except OSError as exc:  # no permission or no autogroup support: nice alone
            log.info("could not lower the autogroup priority (%s); nice %d only", exc, nice)
    return applied
