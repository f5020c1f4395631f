"""The ``geola`` entry point lists its commands and runs as a module."""

import importlib.util
import subprocess
import sys

from pipeline.cli import COMMANDS, main


def test_help_lists_every_built_command():
    sub = subprocess.run(
        [sys.executable, "-m", "pipeline", "--help"], capture_output=True, text=True, check=True
    )
    built = [n for n in COMMANDS if importlib.util.find_spec(f"pipeline.cli.{n}") is not None]
    for name in built:
        assert name in sub.stdout


def test_unknown_command_exits_2():
    sub = subprocess.run([sys.executable, "-m", "pipeline", "nope"], capture_output=True, text=True)
    assert sub.returncode == 2


def test_a_file_error_is_a_message_not_a_traceback(tmp_path, capsys):
    """An OSError inside a command (here an output folder that is a file) ends as
    one line on stderr and exit 1."""
    import numpy as np

    cloud = tmp_path / "sphere.xyz"
    pts = np.random.default_rng(0).normal(size=(3000, 3))
    np.savetxt(cloud, 0.4 * pts / np.linalg.norm(pts, axis=1, keepdims=True))
    (tmp_path / "taken").write_text("a file, not a folder")
    out = tmp_path / "taken" / "mesh.ply"
    code = main(["reconstruct", str(cloud), "-o", str(out), "--resolution", "32"])
    err = capsys.readouterr().err
    assert code == 1
    assert "geola reconstruct:" in err and "Traceback" not in err
