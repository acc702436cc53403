"""The shared compile-and-cache core (starship_mj/cbuild.py): content-hashed, atomic, and the
environment's failure when the compiler is missing or fails."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from starship_mj import cbuild
from starship_mj.errors import EnvironmentFailure

pytestmark = pytest.mark.usefixtures("c_compiler")  # conftest: skip, or fail in CI

SOURCE = "double twice(double x) { return 2.0 * x; }\n"


def test_one_text_builds_once_and_another_text_builds_another(tmp_path, monkeypatch):
    first = cbuild.build(SOURCE, "twice", tmp_path)
    built = first.stat().st_mtime_ns

    def no_compiler(*args, **kwargs):
        raise AssertionError("compiled again")

    monkeypatch.setattr(cbuild, "_compile", no_compiler)
    assert cbuild.build(SOURCE, "twice", tmp_path) == first  # from the disk cache
    assert first.stat().st_mtime_ns == built
    monkeypatch.undo()
    other = cbuild.build(SOURCE.replace("2.0", "3.0"), "twice", tmp_path)
    keyed = cbuild.build(SOURCE, "twice", tmp_path, key=("another version",))
    assert len({first, other, keyed}) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        p.name for p in (first, other, keyed)
    )  # no temporary left beside the libraries


def test_a_failing_compile_names_the_compilers_last_line_and_leaves_nothing(tmp_path):
    with pytest.raises(EnvironmentFailure, match=r"failed \(exit 1\): .*error"):
        cbuild.build("this is not C;\n", "broken", tmp_path)
    assert not list(tmp_path.iterdir())


def test_no_compiler_is_the_environments_failure(tmp_path, monkeypatch):
    monkeypatch.setattr(cbuild.shutil, "which", lambda _name: None)
    with pytest.raises(EnvironmentFailure, match="needs a C compiler"):
        cbuild.build(SOURCE, "twice", tmp_path)


def test_a_compiled_casadi_function_is_its_virtual_machine_bit_for_bit(tmp_path):
    """No fast-math, no FMA contraction: the C does the VM's IEEE operations in its order."""
    x = ca.SX.sym("x", 3)
    A = ca.SX.sym("A", 3, 3)
    y = ca.solve(A + 4 * ca.SX.eye(3), ca.sin(x) * ca.exp(-x[0]) + ca.sqrt(x * x + 1))
    f = ca.Function("mixed", [x, A], [y, ca.mtimes(A, A.T) @ x])
    compiled = cbuild.casadi_external(f, tmp_path)
    rng = np.random.default_rng(0)
    for _ in range(50):
        args = (rng.normal(size=3), rng.normal(size=(3, 3)))
        for want, got in zip(f(*args), compiled(*args), strict=True):
            assert np.array_equal(np.asarray(want), np.asarray(got))


def test_the_flags_reach_the_compiler_and_the_key(tmp_path):
    """A caller's flags (build's cflags) compile the library and are part of its name."""
    import ctypes

    source = "double scaled(double x) { return SCALE * x; }\n"
    libs = [
        cbuild.build(source, "scaled", tmp_path, cflags=(*cbuild.CFLAGS, f"-DSCALE={s}"))
        for s in (2.0, 3.0)
    ]
    assert libs[0] != libs[1]
    for lib, scale in zip(libs, (2.0, 3.0), strict=True):
        fun = ctypes.CDLL(str(lib)).scaled
        fun.restype, fun.argtypes = ctypes.c_double, [ctypes.c_double]
        assert fun(1.5) == scale * 1.5


def test_a_cache_folder_that_cannot_be_made_is_the_environments_failure(tmp_path):
    """$STARSHIP_MJ_NLP_CACHE (or the native cache) under a file, say: one line, exit 6, not the
    OS error's traceback."""
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(EnvironmentFailure, match=r"^cannot build twice-\w+\.so in .*a_file/sub: "):
        cbuild.build(SOURCE, "twice", blocker / "sub")


def _loads(library):
    import ctypes

    fun = ctypes.CDLL(str(library)).twice
    fun.restype, fun.argtypes = ctypes.c_double, [ctypes.c_double]
    return fun(1.25) == 2.5


@pytest.mark.parametrize(
    "damage",
    [
        pytest.param(lambda data: b"", id="empty"),  # a crash before its data reached the disk
        pytest.param(lambda data: data[: len(data) // 2], id="cut-in-half"),
        pytest.param(lambda data: b"#!/bin/sh\n", id="not-a-library"),
    ],
)
def test_a_cached_library_that_is_not_whole_is_built_again(tmp_path, damage):
    """A cached file cut short (a crash between the rename and the data reaching the disk, a
    truncated copy of the cache) would make every later load fail (a traceback, for good): it
    is compiled again, atomically, over the damaged one."""
    library = cbuild.build(SOURCE, "twice", tmp_path)
    library.write_bytes(damage(library.read_bytes()))
    again = cbuild.build(SOURCE, "twice", tmp_path)
    assert again == library
    assert _loads(again)
    assert sorted(p.name for p in tmp_path.iterdir()) == [library.name]  # no temporary left


def test_a_whole_cached_library_is_not_built_again(tmp_path, monkeypatch):
    """The check reads the file's header only: a good library is never recompiled."""
    library = cbuild.build(SOURCE, "twice", tmp_path)
    monkeypatch.setattr(cbuild, "_compile", pytest.fail)
    assert cbuild.build(SOURCE, "twice", tmp_path) == library


def test_the_machine_is_part_of_the_key(tmp_path, monkeypatch):
    """A cache shared by machines of two architectures (one home on a cluster) keeps one
    library per architecture, instead of each loading the other's."""
    here = cbuild.library_path(SOURCE, "twice", tmp_path)
    monkeypatch.setattr(cbuild.platform, "machine", lambda: "another-cpu")
    assert cbuild.library_path(SOURCE, "twice", tmp_path) != here


def test_the_library_reaches_the_disk_before_its_name_does(tmp_path, monkeypatch):
    """The compiled file is fsynced before the rename that publishes it: else a crash can
    leave the name pointing at an empty file."""
    events: list[str] = []
    real_fsync, real_replace = cbuild.os.fsync, cbuild.os.replace

    def fsync(fd):
        events.append("fsync")
        real_fsync(fd)

    def replace(src, dst):
        events.append("replace")
        real_replace(src, dst)

    monkeypatch.setattr(cbuild.os, "fsync", fsync)
    monkeypatch.setattr(cbuild.os, "replace", replace)
    cbuild.build(SOURCE, "twice", tmp_path)
    assert events == ["fsync", "replace"]


# A compiler driver whose pass (as gcc's cc1) writes a temporary file in $TMPDIR and runs on in
# a child process; the pass writes its pid once its temporary exists.
FAKE_CC = """#!/bin/sh
sh -c 'echo partial > "${TMPDIR:-/tmp}/pass.s"; echo $$ > "%s"; exec sleep 30' &
wait
"""
PASS_GONE_S = 5.0  # a killed process is reaped within milliseconds; generous on a loaded box


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"  # a zombie has ended (its parent has not reaped it yet)


def _assert_gone(pid: int, message: str) -> None:
    """Wait up to PASS_GONE_S for process ``pid`` to end; kill it (not left behind by the test
    either) and fail with ``message`` if it does not."""
    deadline = time.monotonic() + PASS_GONE_S
    while _running(pid) and time.monotonic() < deadline:
        time.sleep(0.01)
    running = _running(pid)
    if running:
        os.kill(pid, signal.SIGKILL)
    assert not running, message


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_compile_leaves_no_pass_running_and_no_temporary(
    tmp_path, monkeypatch, signum
):
    """SIGINT / SIGTERM during a compile (the signal reaches this process only, as `kill`
    sends it): the compiler's passes are ended with it and their temporary files go with the
    build folder, none left in the system's temporary folder (SPEC: no temporary file left
    behind, no process left running). The signal comes the moment the pass has started (it
    caught subprocess.Popen still waiting for the exec: the compiler ran on)."""
    import threading

    from starship_mj import interrupts
    from starship_mj.errors import Interrupted

    pid_file, system_tmp, cache = tmp_path / "pass.pid", tmp_path / "tmp", tmp_path / "cache"
    system_tmp.mkdir()
    fake = tmp_path / "fakecc"
    fake.write_text(FAKE_CC % pid_file)
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    monkeypatch.setenv("TMPDIR", str(system_tmp))

    def interrupt() -> None:  # the user's signal once the pass is at work
        deadline = time.monotonic() + PASS_GONE_S
        while not pid_file.exists() or not pid_file.read_text().strip():
            if time.monotonic() > deadline:
                return  # the fake compiler's pass never started: build returns, the test fails
            time.sleep(0.001)
        os.kill(os.getpid(), signum)

    sender = threading.Thread(target=interrupt)
    monkeypatch.setattr(interrupts, "_received", None)  # restored after: later checks pass
    with interrupts.handled(), pytest.raises(Interrupted):
        sender.start()
        cbuild.build(SOURCE, "twice", cache)
    sender.join()
    pid = int(pid_file.read_text())
    _assert_gone(pid, "the compiler's pass runs on after the interrupt")
    assert not list(system_tmp.iterdir()), "a compiler temporary left behind"
    assert not list(cache.iterdir())


def test_two_processes_building_one_text_at_once_end_with_one_whole_library(tmp_path):
    """Two workers' first flights (or solves) compile the same library at the same moment: both
    get a loadable library, there is one file, and no temporary is left (each builds in its
    own folder and renames atomically over the other's identical file)."""
    import subprocess
    import sys

    script = (
        "import sys; from pathlib import Path; from starship_mj import cbuild; "
        "print(cbuild.build(sys.argv[1], 'twice', Path(sys.argv[2])))"
    )
    # Each compile starts late (a slow compiler), so the two overlap whatever the scheduling.
    runs = [
        subprocess.Popen(
            [sys.executable, "-c", script, SOURCE, str(tmp_path)],
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "CC": str(_slow_compiler(tmp_path))},
        )
        for _ in range(2)
    ]
    paths = {run.communicate(timeout=120)[0].strip() for run in runs}
    assert all(run.returncode == 0 for run in runs)
    assert len(paths) == 1
    (library,) = paths
    assert _loads(library)
    assert [p.name for p in tmp_path.iterdir() if p.name != "slowcc"] == [Path(library).name]


def _slow_compiler(folder: Path) -> Path:
    """cc, half a second late: two builds started together are compiling at once."""
    import shutil

    cc = folder / "slowcc"
    cc.write_text(f'#!/bin/sh\nsleep 0.5\nexec {shutil.which("cc") or shutil.which("gcc")} "$@"\n')
    cc.chmod(0o755)
    return cc


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_a_signal_during_the_spawn_itself_still_ends_the_compiler(tmp_path, monkeypatch):
    """The signal lands while the compiler is being spawned (here: sent to this thread from
    inside the spawn call, right after the child exists). subprocess.Popen raised it from its constructor, before
    the process id reached the code that kills the compiler's group: the compiler ran on. Held
    back during the spawn, it is raised once the id is known."""
    import threading

    from starship_mj import interrupts
    from starship_mj.errors import Interrupted

    pid_file, cache = tmp_path / "pass.pid", tmp_path / "cache"
    fake = tmp_path / "fakecc"
    fake.write_text(FAKE_CC % pid_file)
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    spawn, spawned = cbuild.os.posix_spawn, []

    def spawn_then_signal(*args, **kwargs):
        spawned.append(spawn(*args, **kwargs))
        # To this thread: one to the process may go to another of pytest's threads, and its
        # handler then runs here at once (the window _run_compiler's docstring leaves open).
        signal.pthread_kill(threading.main_thread().ident, signal.SIGTERM)
        return spawned[-1]

    monkeypatch.setattr(cbuild.os, "posix_spawn", spawn_then_signal)
    monkeypatch.setattr(interrupts, "_received", None)  # restored after: later checks pass
    with interrupts.handled(), pytest.raises(Interrupted):
        cbuild.build(SOURCE, "twice", cache)
    (pid,) = spawned
    _assert_gone(pid, "the compiler runs on after the interrupt")
    assert not list(cache.iterdir())
