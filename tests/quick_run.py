"""One ``starship-mj run --quick`` for the whole test session, started in the background.

The quick run is the suite's longest piece of work (about 30 CPU seconds: every stage of the
study) and the tests that read its folder (tests/test_run.py) need nothing else from the session.
So conftest.py starts it as soon as those tests are collected, in its own process, and it runs on
the second core while the rest of the suite runs on the first; the tests wait for it when they
get to it. The same command, the same folder, the same checks: only the wall time changes.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest
from child_processes import end_group, start_group

from starship_mj import gl_backend

# Limit for the whole quick run (s): a hang is a failure, not a stuck test suite.
QUICK_RUN_TIMEOUT_S = 600.0


@dataclass
class QuickRun:
    """A running (or finished) ``run --quick``: its output folder and its process."""

    out: Path
    video: bool  # whether it renders (an off-screen GL backend works here)
    process: subprocess.Popen[bytes]
    _root: Path

    @classmethod
    def start(cls) -> QuickRun:
        """Start ``run --quick`` into a fresh folder (stdout and stderr go to files there: no
        pipe can fill up while nobody reads it)."""
        root = Path(tempfile.mkdtemp(prefix="starship-mj-quick-run-"))
        out = root / "study"
        # Probed in subprocesses only: selecting a backend here would set MUJOCO_GL for every
        # test collected after this. Without one the run goes without video (and the test
        # fails where GL is required: gl_helpers).
        video = any(gl_backend.probe_backend(name) is None for name in gl_backend.BACKENDS)
        cmd = [sys.executable, "-m", "starship_mj", "run", "--quick", "--out", str(out)]
        if not video:
            cmd.append("--no-video")
        with (root / "stdout").open("wb") as stdout, (root / "stderr").open("wb") as stderr:
            process = start_group(cmd, stdout=stdout, stderr=stderr)
        return cls(out, video, process, root)

    def result(self) -> subprocess.CompletedProcess[str]:
        """Wait for the run to end; its exit code and output."""
        try:
            self.process.wait(timeout=QUICK_RUN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            end_group(self.process)
            pytest.fail(f"run --quick did not end within {QUICK_RUN_TIMEOUT_S:g} s")
        stdout = (self._root / "stdout").read_text(errors="replace")
        stderr = (self._root / "stderr").read_text(errors="replace")
        return subprocess.CompletedProcess(
            self.process.args, self.process.returncode, stdout, stderr
        )

    def close(self) -> None:
        """Stop the run if it still runs, and remove its folder."""
        end_group(self.process)
        shutil.rmtree(self._root, ignore_errors=True)


# Where conftest.py keeps the session's run.
QUICK_RUN_KEY = pytest.StashKey[QuickRun]()
