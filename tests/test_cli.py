"""The ``geola`` entry point lists its commands and runs as a module."""

import importlib.util
import subprocess
import sys

from pipeline.cli import COMMANDS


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
