"""The BLAS threads of the CLI and of the test session (starship_mj/cli.py one_blas_thread,
tests/blas_threads.py; docs/reliability.md, "BLAS threads"), and the session's command."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import blas_threads
import pytest

from starship_mj import cli

# Prints the process's thread count once NumPy (and with it OpenBLAS, which starts its threads
# when it is loaded) is in; with "rule" the CLI's rule runs first, as the console script runs it.
THREADS_AFTER_NUMPY = """
import sys
if sys.argv[1] == "rule":
    from starship_mj.cli import one_blas_thread
    one_blas_thread()
import numpy
print(next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("Threads:")))
"""


def test_the_test_session_set_the_blas_threads_before_numpy_loaded():
    # Set after NumPy had loaded OpenBLAS, the variables would change nothing, and the suite's
    # BLAS threads would spin against the background quick run again.
    assert not blas_threads.NUMPY_LOADED_FIRST
    for variable in blas_threads.BLAS_THREAD_VARIABLES:
        assert os.environ.get(variable), variable


def _threads_after_numpy(rule: bool, **user: str) -> int:
    env = {k: v for k, v in os.environ.items() if k not in cli.BLAS_THREAD_VARIABLES} | user
    argv = [sys.executable, "-c", THREADS_AFTER_NUMPY, "rule" if rule else "none"]
    return int(subprocess.run(argv, env=env, capture_output=True, text=True, check=True).stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
def test_a_command_runs_one_blas_thread_unless_the_user_chose():
    assert _threads_after_numpy(rule=True) == 1  # the main thread alone
    if (os.cpu_count() or 1) > 1:  # OpenBLAS's own choice is a thread per core ...
        assert _threads_after_numpy(rule=False) > 1
        # ... and a user's own setting stands.
        assert _threads_after_numpy(rule=True, OPENBLAS_NUM_THREADS="2") > 1


ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readmes_test_command():
    """The README's test command and .ci/run's pytest arguments are the same (docs/reliability.md,
    "The test suite"): CI checks what a user runs."""
    readme = (ROOT / "README.md").read_text()
    commands = re.findall(r"\.venv/bin/python -m pytest([^\n`]*)\n", readme)
    assert len(commands) == 1, commands
    ci = re.search(r"^pytest_args=\(([^)]*)\)$", (ROOT / ".ci" / "run").read_text(), re.M)
    assert ci is not None
    assert shlex.split(commands[0]) == shlex.split(ci.group(1))
    # The README's command needs pytest-xdist, which the extra it installs must name.
    assert "-n" in shlex.split(commands[0])
    test_extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]["test"]
    assert any(req.startswith("pytest-xdist") for req in test_extra)
