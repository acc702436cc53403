"""``starship-mj serve`` as a process: the URL it prints, the host warning, the signals' exit codes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from child_processes import end_group, start_group

# Generous: the process imports CasADi and MuJoCo before it listens (about 2 s on 2 busy cores).
START_TIMEOUT_S = 60.0


@contextmanager
def serving(*args: str) -> Iterator[tuple[subprocess.Popen[str], str]]:
    """A ``serve --port 0`` process and the URL it printed."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = start_group(
        [sys.executable, "-m", "starship_mj", "serve", "--port", "0", "--quiet", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        assert line.startswith("serve: http://"), (line, proc.stderr.read() if proc.stderr else "")
        yield proc, line.split()[1]
    finally:
        end_group(proc)  # the server and any envelope workers it started


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_serves_until_a_signal(sig: signal.Signals, code: int):
    with serving() as (proc, url):
        assert url.startswith("http://127.0.0.1:") and not url.endswith(":0/")
        with urllib.request.urlopen(url + "api/presets", timeout=START_TIMEOUT_S) as r:
            assert "seed" in json.loads(r.read())["presets"]
        proc.send_signal(sig)
        assert proc.wait(timeout=START_TIMEOUT_S) == code
        err = proc.stderr.read() if proc.stderr else ""
        assert "Traceback" not in err and sig.name in err


def test_other_host_warns():
    with serving("--host", "0.0.0.0") as (proc, url):
        assert url.startswith("http://0.0.0.0:")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=START_TIMEOUT_S) == 130
        err = proc.stderr.read() if proc.stderr else ""
        assert "warning: listening on 0.0.0.0" in err and "no authentication" in err


def test_bad_port_is_one_line_exit_2():
    proc = subprocess.run(
        [sys.executable, "-m", "starship_mj", "serve", "--port", "70000"],
        capture_output=True,
        text=True,
        timeout=START_TIMEOUT_S,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "starship-mj serve: error: --port: must be in [0, 65535], got 70000"
    )
