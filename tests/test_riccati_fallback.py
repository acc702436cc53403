"""The default solver where its C cannot be built: IPOPT solves in its place, and says why.

Our interior point exists only in C (optimize/ipm_loop.c, the stage functions compiled). Without
a compiler (tests/test_ipm_c.py), and here with a compiler that fails or is killed, or a compile
cache that cannot be written or is full, ``solve`` hands the problem to IPOPT before any solve
(``solver_settings.fallback_from``: ``riccati: <why>``), as the flights fly their Python path. An
interrupt during the compile stays an interrupt (docs/optimize.md, "Which solver is the
default").
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_plan import SEED

import optimize
from optimize import compiled, ipm_c, riccati, riccati_nlp, stage_eval

pytestmark = pytest.mark.usefixtures("c_compiler")  # conftest: skip, or fail in CI

# The seed on a small mesh: a quick solve for each way the build can fail.
QUICK_NODES = 40
# How long the interrupt test waits for its fake compiler to start (s; imports come first).
COMPILER_START_S = 60.0
FAILING_CC = '#!/bin/sh\necho "fakecc: error: stdlib.h: No such file" >&2\nexit 1\n'
KILLED_CC = "#!/bin/sh\nkill -9 $$\n"
# A compiler that starts (its pid in $PID_FILE) and takes its time: the interrupt test's.
SLOW_CC = '#!/bin/sh\necho $$ > "$PID_FILE"\nexec sleep 30\n'


def _script(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text)
    path.chmod(0o755)
    return path


@contextlib.contextmanager
def _mounted(target: Path, *how: str) -> Iterator[None]:
    """``mount *how target`` for the block (skipped where this process may not mount)."""
    target.mkdir(parents=True, exist_ok=True)
    if shutil.which("mount") is None or shutil.which("umount") is None:
        pytest.skip("no mount command here")
    for step in how:
        done = subprocess.run(["mount", *step.split(), str(target)], capture_output=True)
        if done.returncode != 0:
            if step is not how[0]:  # the first step mounted: undo it before skipping
                subprocess.run(["umount", str(target)], check=True)
            pytest.skip(f"cannot mount here: {done.stderr.decode().strip()}")
    try:
        yield
    finally:
        subprocess.run(["umount", str(target)], check=True)


def _fresh_libraries() -> None:
    """Forget every compiled library this process loaded, so the next solve builds (or finds)
    them again in the cache the environment names now."""
    ipm_c._library.cache_clear()
    stage_eval._library.cache_clear()
    riccati._library.cache_clear()
    riccati_nlp.clear_cache()


@pytest.fixture
def fresh_build(monkeypatch: pytest.MonkeyPatch) -> Iterator[pytest.MonkeyPatch]:
    """The libraries forgotten before and after the test (later tests load the real cache's)."""
    _fresh_libraries()
    yield monkeypatch
    monkeypatch.undo()
    _fresh_libraries()


def _how_it_fails(kind: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Any:
    """Set up one way the build fails; returns a context to solve in and the reason's start."""
    cache = tmp_path / "cache"
    monkeypatch.setenv(compiled.CACHE_ENV, str(cache))
    if kind == "failing compiler":
        monkeypatch.setenv("CC", str(_script(tmp_path, "fakecc", FAILING_CC)))
        return contextlib.nullcontext(), "riccati: compiling ipm_loop-"
    if kind == "killed compiler":
        monkeypatch.setenv("CC", str(_script(tmp_path, "fakecc", KILLED_CC)))
        return contextlib.nullcontext(), "riccati: compiling ipm_loop-"
    if kind == "cache under a file":
        (tmp_path / "a_file").write_text("not a folder")
        monkeypatch.setenv(compiled.CACHE_ENV, str(tmp_path / "a_file" / "cache"))
        return contextlib.nullcontext(), "riccati: cannot build ipm_loop-"
    if kind == "read-only cache":
        return _mounted(cache, f"--bind {tmp_path}", "-o remount,ro,bind"), "riccati: cannot build"
    assert kind == "full cache"
    return _mounted(cache, "-t tmpfs -o size=16k tmpfs"), "riccati: cannot build"


@pytest.mark.parametrize(
    "kind",
    ["failing compiler", "killed compiler", "cache under a file", "read-only cache", "full cache"],
)
def test_where_the_c_cannot_be_built_ipopt_solves_in_riccatis_place(
    kind: str, tmp_path: Path, fresh_build: pytest.MonkeyPatch
) -> None:
    """The same solution as IPOPT's own solve, the reason recorded, nothing left in the cache."""
    place, reason = _how_it_fails(kind, tmp_path, fresh_build)
    with place:
        sol = optimize.solve(SEED, nodes=QUICK_NODES, solver="riccati")
        left = sorted(p.name for p in Path(os.environ[compiled.CACHE_ENV]).glob("*"))
    fresh_build.undo()
    ref = optimize.solve(SEED, nodes=QUICK_NODES, solver="ipopt")
    assert sol.solver == "ipopt" and sol.success
    assert sol.solver_settings["fallback_from"].startswith(reason), sol.solver_settings
    assert sol.t_final_s == ref.t_final_s and sol.cost == ref.cost
    assert not [name for name in left if name.endswith(".so") or name.startswith(".build-")]


def test_without_the_fallback_a_failing_build_is_the_environments_failure(
    tmp_path: Path, fresh_build: pytest.MonkeyPatch
) -> None:
    """``fatrop_fallback=False`` asks for our solver alone: its build's failure is exit 6."""
    from starship_mj.errors import EnvironmentFailure

    _how_it_fails("failing compiler", tmp_path, fresh_build)
    with pytest.raises(EnvironmentFailure, match="fakecc: error"):
        optimize.solve(SEED, nodes=QUICK_NODES, solver="riccati", fatrop_fallback=False)


def _cli(tmp_path: Path, cc: Path, **env: str) -> subprocess.Popen:
    """``starship-mj solve`` in a fresh process on an empty compile cache with ``cc``."""
    environ = {**os.environ, compiled.CACHE_ENV: str(tmp_path / "cache"), "CC": str(cc), **env}
    command = [sys.executable, "-m", "starship_mj", "solve", "--nodes", str(QUICK_NODES)]
    return subprocess.Popen(
        [*command, "--out", str(tmp_path / "out")],
        env=environ,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_the_command_says_in_one_line_that_ipopt_solved_it(tmp_path: Path) -> None:
    """Exit 0, the solution written, and one line saying why IPOPT solved it."""
    run = _cli(tmp_path, _script(tmp_path, "fakecc", FAILING_CC))
    out, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    said = [line for line in (out + err).splitlines() if "IPOPT solved it after riccati" in line]
    assert len(said) == 1 and "fakecc: error: stdlib.h" in said[0], out + err
    assert json.loads((tmp_path / "out" / "solution.json").read_text())["solver"] == "ipopt"


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupt_during_the_compile_stays_an_interrupt(tmp_path: Path, signum: int) -> None:
    """Not a failed build, not IPOPT's turn: exit 130 / 143, no solution, the compiler gone."""
    pid_file = tmp_path / "cc.pid"
    run = _cli(tmp_path, _script(tmp_path, "slowcc", SLOW_CC), PID_FILE=str(pid_file))
    deadline = time.monotonic() + COMPILER_START_S
    while not (pid_file.exists() and pid_file.read_text().strip()):
        assert time.monotonic() < deadline and run.poll() is None, run.communicate()
        time.sleep(0.05)
    run.send_signal(signum)
    out, err = run.communicate(timeout=60)
    assert run.returncode == 128 + signum, out + err
    assert "IPOPT solved it" not in out + err
    assert not (tmp_path / "out" / "solution.json").exists()
    compiler = int(pid_file.read_text())
    with pytest.raises(ProcessLookupError):
        for _ in range(100):  # killed with the interrupt; reaped within moments
            os.kill(compiler, 0)
            if Path(f"/proc/{compiler}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                raise ProcessLookupError
            time.sleep(0.05)
