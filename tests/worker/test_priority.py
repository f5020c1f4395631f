"""The worker lowers its autogroup's priority only when it leads its own session."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SNIPPET = (
    "import sys; from pathlib import Path; from worker.priority import lower_priority; "
    "print(lower_priority(3, autogroup=Path(sys.argv[1])))"
)


def _run(tmp_path: Path, *, new_session: bool) -> tuple[str, str]:
    ag = tmp_path / "autogroup"
    ag.write_text("/autogroup-1 nice 0\n")
    out = subprocess.run(
        [sys.executable, "-c", SNIPPET, str(ag)],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
        start_new_session=new_session,
    ).stdout
    return out, ag.read_text()


def test_session_leader_sets_its_autogroup_nice(tmp_path):
    out, ag = _run(tmp_path, new_session=True)
    assert "'autogroup': True" in out and ag.strip() == "3"


def test_process_sharing_a_session_leaves_the_autogroup(tmp_path):
    out, ag = _run(tmp_path, new_session=False)  # an API in the same session keeps its share
    assert "'autogroup': False" in out and ag.startswith("/autogroup-1")
