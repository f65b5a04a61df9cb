"""The command line as the tests run it: ``python -m microcal.cli`` in a
subprocess that imports the microcal under test, whatever the working
folder (``tests/conftest.py`` puts this folder on ``sys.path``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import microcal


def cli_env(**extra) -> dict:
    """This process's environment with the microcal under test first on
    ``PYTHONPATH`` and ``extra`` set (as strings)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(Path(microcal.__file__).resolve().parents[1]),
                                         env.get("PYTHONPATH", "")])
    env.update({k: str(v) for k, v in extra.items()})
    return env


def cli_command(*args) -> list:
    """The argument list of ``microcal ARGS`` (each argument as a string)."""
    return [sys.executable, "-m", "microcal.cli", *map(str, args)]


def run_cli(*args, timeout: float = 300, cwd=None, **env) -> subprocess.CompletedProcess:
    """``microcal ARGS`` run to its end, its output captured as text;
    ``env``: variables to set for it."""
    return subprocess.run(cli_command(*args), capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env=cli_env(**env))
