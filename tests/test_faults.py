"""Fault injection: the CLI in subprocesses under signals, lost workers, full and read-only disks,
foreign folders and hostile inputs (docs/reliability.md). Each test states the contract it checks:
the exit code, previous outputs byte-identical, no worker process left, no temporary file."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from child_processes import alive, descendants, end_group, start_group
from gl_helpers import gl_backend_or_skip

from starship_mj.outputs import MANIFEST, STAGING_PREFIX

# A command that has been sent a signal must be gone within this time (s): it stops "at once",
# i.e. after the solver iteration or flight step in progress, never after the remaining work.
STOP_WITHIN_S = 15.0
# Limit for any one subprocess here (s): a hang is a failure, not a stuck test suite.
SUBPROCESS_TIMEOUT_S = 120.0
# Collocation points of the interrupted solve: long enough (seconds of IPOPT) to be caught mid-run.
SLOW_SOLVE_NODES = "2000"
# Monte Carlo runs of the interrupted campaign: many seconds of work on 2 workers.
SLOW_CAMPAIGN_RUNS = "400"
# An iteration line in each solver's --verbose output, and the line that starts one run of it:
# IPOPT's (iteration number, then the objective; its table's header) and our interior point's
# ("<k> f <objective>"; its iteration 0).
ITERATION = {
    "ipopt": re.compile(r"^\s*\d+r?\s+[-+]?\d"),
    "riccati": re.compile(r"^\s*\d+ f [-+]?\d"),
}
RUN_START = {"ipopt": re.compile(r"^iter\s+objective"), "riccati": re.compile(r"^\s*0 f ")}


def _env(**extra: str) -> dict[str, str]:
    # PYTHONFAULTHANDLER: a command that hangs prints every thread's stack on SIGABRT (finish).
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", **extra}
    return env | {"PYTHONFAULTHANDLER": "1"}


def finish(proc: subprocess.Popen[str]) -> tuple[str, str]:
    """Wait for a started command's stdout and stderr; one that has not ended within
    SUBPROCESS_TIMEOUT_S fails the test with its threads' stacks (SIGABRT, faulthandler), so a
    hang says where it waits."""
    try:
        return proc.communicate(timeout=SUBPROCESS_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        _, err = finish(proc)
        pytest.fail(f"the command did not end within {SUBPROCESS_TIMEOUT_S:g} s:\n{err[-6000:]}")


def cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """Run ``starship-mj ARGS`` in a subprocess to completion."""
    return subprocess.run(
        [sys.executable, "-m", "starship_mj", *args],
        capture_output=True,
        text=True,
        env=env or _env(),
        timeout=SUBPROCESS_TIMEOUT_S,
    )


@pytest.fixture
def main_cli(capsys):
    """Run ``starship-mj ARGS`` in this process (the fast path for checks made before any work);
    returns what :func:`cli` returns."""
    from starship_mj.cli import main

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        code = main(list(args))
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(list(args), code, out, err)

    return run


# The commands started by this module's test now running; _end_started_groups kills what is left.
_STARTED: list[subprocess.Popen[str]] = []


def start(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    """Start ``starship-mj ARGS`` in its own process group (a Ctrl-C can be sent to the group),
    ended with its workers when the test ends or pytest dies (tests/child_processes.py)."""
    proc = start_group(
        [sys.executable, "-m", "starship_mj", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env or _env(),
    )
    _STARTED.append(proc)
    return proc


@pytest.fixture(autouse=True)
def _end_started_groups():
    """A test that fails or is interrupted before its command ends leaves no process behind."""
    yield
    while _STARTED:
        end_group(_STARTED.pop())


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones included) -> its bytes; folders as b"<dir>"."""
    return {
        str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else b"<dir>")
        for p in sorted(folder.rglob("*"))
    }


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("starship-mj ")]


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """A solution folder with earlier verify and Monte Carlo outputs (no plots: fast)."""
    from starship_mj.cli import main

    folder = tmp_path_factory.mktemp("faults") / "sol"
    assert main(["solve", "--out", str(folder), "--no-plots"]) == 0
    assert main(["verify", str(folder), "--no-plot"]) == 0
    campaign = ["--runs", "2", "--workers", "1", "--no-plot", "--no-progress"]
    assert main(["montecarlo", str(folder), *campaign]) == 0
    return folder


@pytest.fixture
def folder(template, tmp_path) -> Path:
    """A private copy of the template folder."""
    copy = tmp_path / "sol"
    shutil.copytree(template, copy)
    return copy


# --------------------------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------------------------


@pytest.fixture
def private_tmpdir(tmp_path, monkeypatch) -> Path:
    """An empty TMPDIR for the commands the test starts (``start`` passes them this process's
    environment): an interrupted command leaves no temporary file there either."""
    folder = tmp_path / "tmpdir"
    folder.mkdir()
    monkeypatch.setenv("TMPDIR", str(folder))
    return folder


@pytest.mark.parametrize("solver", ["riccati", "ipopt"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_mid_solve_stops_it_at_once_and_keeps_the_previous_solution(
    folder, sig, solver, private_tmpdir
):
    before = snapshot(folder)
    proc = start("solve", "--out", str(folder), "--nodes", SLOW_SOLVE_NODES, "--no-plots",
                 "--verbose", "--solver", solver)  # fmt: skip
    assert proc.stdout is not None
    seen = []
    for line in proc.stdout:  # wait until the solver iterates
        seen.append(line)
        if ITERATION[solver].match(line):
            break
    proc.send_signal(sig)
    sent = time.monotonic()
    out, err = finish(proc)
    assert proc.returncode == 128 + sig
    # CasADi swallows the interrupt (the run ends as if IPOPT failed): no other run may follow
    # it (the next initial guess, a refinement pass, riccati's IPOPT fallback).
    lines = [*seen, *out.splitlines()]
    assert sum(1 for line in lines if RUN_START[solver].match(line)) == 1
    assert not any(RUN_START["ipopt"].match(line) for line in lines if solver == "riccati")
    assert time.monotonic() - sent < STOP_WITHIN_S
    assert error_lines(err) == [f"starship-mj solve: interrupted ({signal.Signals(sig).name})"]
    assert snapshot(folder) == before  # untouched, and no staging folder left
    assert sorted(p.name for p in private_tmpdir.iterdir()) == []


@pytest.mark.parametrize(
    ("sig", "to_group"),
    [(signal.SIGINT, True), (signal.SIGTERM, False)],
    ids=["SIGINT-to-group (Ctrl-C)", "SIGTERM-to-process (kill)"],
)
def test_a_signal_mid_campaign_stops_it_reaps_the_workers_and_keeps_outputs(
    folder, sig, to_group, private_tmpdir
):
    before = snapshot(folder)
    proc = start("montecarlo", str(folder), "--runs", SLOW_CAMPAIGN_RUNS, "--workers", "2",
                 "--chunk-size", "1", "--no-plot")  # fmt: skip
    assert proc.stderr is not None
    for line in proc.stderr:  # the progress bar: wait until runs come back from the workers
        if "tracking landed" in line:
            break
    workers = descendants(proc.pid)
    assert len(workers) >= 2
    if to_group:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    sent = time.monotonic()
    _, err = finish(proc)
    assert proc.returncode == 128 + sig
    assert time.monotonic() - sent < STOP_WITHIN_S
    assert error_lines(err) == [f"starship-mj montecarlo: interrupted ({signal.Signals(sig).name})"]
    assert "Traceback" not in err  # workers ignore SIGINT: the parent stops them
    assert alive(workers) == []
    assert snapshot(folder) == before
    assert sorted(p.name for p in private_tmpdir.iterdir()) == []


def test_a_signal_mid_envelope_stops_it_reaps_the_workers_and_keeps_outputs(folder, private_tmpdir):
    before = snapshot(folder)
    proc = start("envelope", str(folder), "--x", "altitude_m=500:600:3", "--y",
                 "v_up_m_s=-135:-110:6", "--workers", "2", "--no-plot")  # fmt: skip
    assert proc.stderr is not None
    for line in proc.stderr:  # the progress bar: wait until rows come back from the workers
        if "feasible" in line:
            break
    workers = descendants(proc.pid)
    assert len(workers) >= 2
    os.killpg(proc.pid, signal.SIGINT)
    sent = time.monotonic()
    _, err = finish(proc)
    assert proc.returncode == 130
    assert time.monotonic() - sent < STOP_WITHIN_S
    assert error_lines(err) == ["starship-mj envelope: interrupted (SIGINT)"]
    assert "Traceback" not in err
    assert alive(workers) == []
    assert snapshot(folder) == before
    assert sorted(p.name for p in private_tmpdir.iterdir()) == []


# A command SIGKILLed mid-work (no cleanup runs) must leave no worker after this time (s): each
# worker polls its parent every interrupts.PARENT_POLL_S = 0.2 s; the rest is slack for a loaded
# machine.
ORPHAN_GONE_S = 10.0
# The commands SIGKILLed mid-work, and the progress-bar text that shows their workers answering.
KILLED_MID_WORK = {
    "montecarlo": (("--runs", SLOW_CAMPAIGN_RUNS, "--chunk-size", "1"), "tracking landed"),
    "envelope": (("--x", "altitude_m=500:600:3", "--y", "v_up_m_s=-135:-110:6"), "feasible"),
}


@pytest.mark.parametrize("command", sorted(KILLED_MID_WORK))
def test_a_sigkilled_command_leaves_no_worker_behind(folder, command):
    args, marker = KILLED_MID_WORK[command]
    proc = start(command, str(folder), *args, "--workers", "2", "--no-plot")
    assert proc.stderr is not None
    for line in proc.stderr:  # the progress bar: wait until the workers answer
        if marker in line:
            break
    workers = descendants(proc.pid)
    assert len(workers) >= 2
    proc.kill()  # SIGKILL: no handler, no cleanup; the workers are re-parented
    proc.wait(timeout=SUBPROCESS_TIMEOUT_S)
    deadline = time.monotonic() + ORPHAN_GONE_S
    while alive(workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = alive(workers)
    if left:  # a failure's orphans: the group id stays theirs while one of them lives
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    assert left == []


def test_pool_workers_outlive_the_thread_that_started_them():
    # The parent watch follows the parent process, not the thread that forked the workers (the
    # kernel's PR_SET_PDEATHSIG would end them with that thread): the viewer's requests start
    # pools from threads that end long before the pool does.
    import concurrent.futures as cf

    from starship_mj import interrupts, montecarlo

    pool = montecarlo._new_pool(1)
    try:
        with cf.ThreadPoolExecutor(1) as starter:  # its thread forks the worker, then ends
            first = starter.submit(lambda: pool.submit(os.getpid).result()).result()
        time.sleep(3 * interrupts.PARENT_POLL_S)  # several polls of the watch
        assert pool.submit(os.getpid).result(timeout=SUBPROCESS_TIMEOUT_S) == first
    finally:
        montecarlo.stop_pool(pool)


def _interrupt_after(proc: subprocess.Popen[str], marker: str, sig: int) -> tuple[str, list[int]]:
    """Send ``sig`` once ``marker`` appears on stdout; returns stderr and the children it had."""
    assert proc.stdout is not None
    for line in proc.stdout:
        if marker in line:
            break
    time.sleep(1.0)  # well inside the work
    children = descendants(proc.pid)
    proc.send_signal(sig)
    sent = time.monotonic()
    _, err = finish(proc)
    assert time.monotonic() - sent < STOP_WITHIN_S
    return err, children


def test_a_signal_mid_flight_stops_the_replay_and_keeps_outputs(folder, private_tmpdir):
    before = snapshot(folder)
    # A 10 kHz flight: several seconds of MuJoCo steps.
    proc = start("replay", str(folder), "--mode", "tracking", "--timestep", "1e-4")
    err, _ = _interrupt_after(proc, "replay: flying", signal.SIGTERM)
    assert proc.returncode == 143, err
    assert error_lines(err) == ["starship-mj replay: interrupted (SIGTERM)"]
    assert snapshot(folder) == before
    assert sorted(p.name for p in private_tmpdir.iterdir()) == []


def test_a_signal_mid_render_stops_the_encoder_and_keeps_outputs(folder, private_tmpdir):
    gl_backend_or_skip()  # CI (STARSHIP_MJ_REQUIRE_GL=1) fails here instead of skipping
    before = snapshot(folder)
    proc = start("render", str(folder), "--width", "640", "--height", "360")
    err, children = _interrupt_after(proc, "render: flying", signal.SIGTERM)
    assert proc.returncode == 143, err
    assert error_lines(err)[-1] == "starship-mj render: interrupted (SIGTERM)"
    assert alive(children) == []  # the ffmpeg encoder too
    assert snapshot(folder) == before
    assert sorted(p.name for p in private_tmpdir.iterdir()) == []


# --------------------------------------------------------------------------------------------
# Lost workers
# --------------------------------------------------------------------------------------------


# A small campaign, one run per chunk on two workers: a lost worker loses whole runs.
CAMPAIGN = ("--runs", "4", "--workers", "2", "--chunk-size", "1", "--no-plot", "--no-progress")


def _runs_table(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "montecarlo_runs.npz", allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def test_a_killed_worker_is_flown_again_and_the_campaign_is_bit_identical(
    main_cli, folder, tmp_path, monkeypatch
):
    # In this process (the workers are its forks): the same code as the CLI's, without paying
    # twice for a fresh interpreter and its engines.
    assert main_cli("montecarlo", str(folder), *CAMPAIGN).returncode == 0
    undisturbed = _runs_table(folder)
    csv = (folder / "montecarlo_runs.csv").read_bytes()
    marker = tmp_path / "killed-one-worker"
    monkeypatch.setenv("STARSHIP_MJ_FAULT_EXIT_ONCE", str(marker))
    result = main_cli("montecarlo", str(folder), *CAMPAIGN)
    assert marker.exists()  # the fault did happen
    assert result.returncode == 0, result.stderr
    assert "lost with a worker" in result.stdout + result.stderr
    retried = _runs_table(folder)
    assert retried.keys() == undisturbed.keys()
    for name, column in undisturbed.items():
        np.testing.assert_array_equal(retried[name], column, err_msg=name)
    assert (folder / "montecarlo_runs.csv").read_bytes() == csv
    doc = json.loads((folder / "montecarlo.json").read_text())
    assert doc["tracking"]["errors"] == 0 and doc["open-loop"]["errors"] == 0
    assert doc["execution"]["reflown_runs"] > 0


def test_workers_lost_beyond_recovery_exit_6_and_publish_nothing(folder, tmp_path):
    before = snapshot(folder)
    # Every chunk kills its worker: the marker is removed again as soon as it appears.
    marker = tmp_path / "kill-every-worker"
    proc = start("montecarlo", str(folder), "--runs", "4", "--workers", "2", "--no-plot",
                 "--no-progress", env=_env(STARSHIP_MJ_FAULT_EXIT_ONCE=str(marker)))  # fmt: skip
    deadline = time.monotonic() + SUBPROCESS_TIMEOUT_S
    while proc.poll() is None and time.monotonic() < deadline:
        marker.unlink(missing_ok=True)
        time.sleep(0.005)
    _, err = finish(proc)
    assert proc.returncode == 6, err
    lines = error_lines(err)
    assert len(lines) == 1 and "lost with their worker" in lines[0]
    assert "Traceback" not in err
    assert snapshot(folder) == before


# The process that imported this file: the test's CLI runs here, its pool workers are forks of it.
_TEST_PROCESS = os.getpid()


def _out_of_memory_in_workers(*args, **kwargs):
    """A flight that the machine fails in every worker process (the nominal one here flies)."""
    from starship_mj.montecarlo import mujoco_flight

    if os.getpid() != _TEST_PROCESS:
        raise MemoryError("injected: cannot allocate 1 GiB")
    return mujoco_flight(*args, **kwargs)


def test_memory_running_out_in_a_worker_is_exit_6_not_a_result(main_cli, folder, monkeypatch):
    from starship_mj import montecarlo

    # The workers are forked from this process and look the flight up by name: they fly this one.
    monkeypatch.setattr(montecarlo, "mujoco_flight", _out_of_memory_in_workers)
    before = snapshot(folder)
    result = main_cli("montecarlo", str(folder), "--runs", "4", "--workers", "2", "--no-plot",
                      "--no-progress")  # fmt: skip
    assert result.returncode == 6, result.stderr
    lines = error_lines(result.stderr)
    assert len(lines) == 1, result.stderr
    assert "the environment failed a flight in mode open-loop (MemoryError: injected" in lines[0]
    assert "lost with" not in result.stderr  # exit 6 at once, not flown again as a lost chunk
    assert snapshot(folder) == before  # nothing half-written, no staging folder left


def test_memory_running_out_in_a_command_is_exit_6_in_one_line(main_cli, folder, monkeypatch):
    from starship_mj.commands import verify

    def out_of_memory(args):
        raise MemoryError

    monkeypatch.setattr(verify, "run", out_of_memory)
    result = main_cli("verify", str(folder))
    assert result.returncode == 6
    assert error_lines(result.stderr) == [
        "starship-mj verify: error: the environment failed the command (MemoryError)"
    ]


@pytest.mark.parametrize(
    "code", [errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.EAGAIN], ids=errno.errorcode.get
)
def test_the_machine_running_out_in_a_command_is_exit_6_in_one_line(
    main_cli, folder, monkeypatch, code
):
    # File descriptors, memory or processes (a pool's fork) run out: the machine's failure.
    from starship_mj.commands import verify

    def out_of_resources(args):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(verify, "run", out_of_resources)
    result = main_cli("verify", str(folder))
    assert result.returncode == 6
    assert error_lines(result.stderr) == [
        f"starship-mj verify: error: the environment failed: {os.strerror(code)}"
    ]


def test_memory_running_out_reading_the_solution_is_exit_6_not_a_corrupt_file(
    main_cli, folder, monkeypatch
):
    from starship_mj import results

    def out_of_memory(*args, **kwargs):
        raise MemoryError("injected: cannot allocate")

    # Every command reads its solution through results.load_solution: its np.load runs out here.
    monkeypatch.setattr(results.np, "load", out_of_memory)
    result = main_cli("verify", str(folder))
    assert result.returncode == 6, result.stderr
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and "corrupt" not in lines[0], result.stderr
    assert "the environment failed reading" in lines[0] and "solution.npz" in lines[0]
    assert "MemoryError: injected" in lines[0]


def test_an_unreachable_scheduler_is_one_line_without_a_hang(folder):
    from starship_mj.montecarlo import SCHEDULER_TIMEOUT_S

    # The same command refused before it connects: its wall time is the start-up (imports) that
    # a loaded machine stretches, which the bound below must not count.
    t0 = time.monotonic()
    refused = cli("montecarlo", str(folder), "--runs", "2", "--scheduler", "bogus://host:1")
    startup_s = time.monotonic() - t0
    assert refused.returncode == 2, refused.stderr
    t0 = time.monotonic()
    result = cli("montecarlo", str(folder), "--runs", "2", "--scheduler", "tcp://127.0.0.1:1")
    assert result.returncode == 6
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and "cannot connect (Connection refused)" in lines[0]
    # A failed distributed.Client hangs in its destructor and prints a traceback at exit.
    assert "Traceback" not in result.stderr and "Exception ignored" not in result.stderr
    # Beyond start-up, no longer than the contract's wait for a scheduler.
    assert time.monotonic() - t0 - startup_s < SCHEDULER_TIMEOUT_S


@pytest.mark.parametrize(
    ("address", "fragment"),
    [("bogus://host:1", "not a scheduler address"), ("tcp://127.0.0.1", "missing port number")],
)
def test_a_malformed_scheduler_address_is_refused(main_cli, folder, address, fragment):
    _refused(main_cli("montecarlo", str(folder), "--runs", "2", "--scheduler", address), fragment)


@pytest.mark.slow
def test_a_lost_dask_scheduler_is_exit_6_not_a_result(folder):
    pytest.importorskip("distributed")
    import socket

    with socket.socket() as sock:  # a free port for the scheduler
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    scheduler = start_group([*dask, "--port", str(port), "--no-dashboard"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    worker = None
    try:
        worker = start_group([sys.executable, "-m", "distributed.cli.dask_worker", address,
                              "--nthreads", "1", "--no-dashboard"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        before = snapshot(folder)
        proc = start("montecarlo", str(folder), "--runs", SLOW_CAMPAIGN_RUNS, "--chunk-size",
                     "2", "--scheduler", address, "--no-plot")  # fmt: skip
        assert proc.stderr is not None
        for line in proc.stderr:
            if "tracking landed" in line:
                break
        scheduler.kill()
        _, err = finish(proc)
        assert proc.returncode == 6, err
        assert "scheduler is gone" in error_lines(err)[-1]
        assert snapshot(folder) == before
    finally:
        for p in (worker, scheduler):
            if p is not None:
                end_group(p)


# --------------------------------------------------------------------------------------------
# Output folders
# --------------------------------------------------------------------------------------------


def test_a_foreign_out_folder_is_refused_and_its_files_survive(main_cli, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "report.md").write_text("my own report")
    (mine / "replay_notes.json").write_text("{}")
    before = snapshot(mine)
    for command in (["solve", "--out", str(mine)], ["run", "--out", str(mine), "--quick"]):
        result = main_cli(*command)
        assert result.returncode == 2
        assert "not a starship-mj folder" in result.stderr
    assert snapshot(mine) == before


@pytest.mark.parametrize("command", ["solve", "run"])
def test_an_empty_out_is_refused(main_cli, tmp_path, command):
    result = main_cli(command, "--out", "")
    assert result.returncode == 2 and "--out: must name a folder" in result.stderr
    assert list(tmp_path.iterdir()) == []


def test_an_out_that_is_a_file_is_refused(main_cli, tmp_path):
    (tmp_path / "f").write_text("x")
    result = main_cli("solve", "--out", str(tmp_path / "f"))
    assert result.returncode == 2 and "is not a folder" in result.stderr


def test_an_output_file_name_taken_by_a_folder_is_refused_before_anything_moves(main_cli, folder):
    (folder / "verify_states.png").mkdir()
    before = snapshot(folder)
    result = main_cli("verify", str(folder))
    _refused(result, "verify_states.png: is a folder, where this stage writes a file")
    assert snapshot(folder) == before
    (folder / "clip.mp4").mkdir()
    _refused(main_cli("render", str(folder), "--out", str(folder / "clip.mp4")), "is a folder")
    _refused(main_cli("render", str(folder), "--out", "new.mp4/"), "--out: must name a file")


def test_a_users_file_under_an_output_name_is_refused_and_survives(main_cli, folder):
    (folder / "verify_states.png").write_bytes(b"my own picture")  # not in the manifest
    before = snapshot(folder)
    _refused(main_cli("verify", str(folder)), "verify_states.png: exists and starship-mj did not")
    assert snapshot(folder) == before


def test_a_manifest_naming_files_outside_the_folder_is_refused_and_they_survive(main_cli, folder):
    outside = folder.parent / "precious.txt"
    outside.write_text("keep me")
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["files"]["../precious.txt"] = "verify"
    (folder / MANIFEST).write_text(json.dumps(manifest))
    for command in (["solve", "--out", str(folder)], ["verify", str(folder)]):
        _refused(main_cli(*command), "corrupt manifest")
    assert outside.read_text() == "keep me"


def test_a_folder_mixing_two_solutions_is_refused(main_cli, folder, tmp_path):
    other = tmp_path / "other"
    assert main_cli("solve", "--out", str(other), "--nodes", "40", "--no-plots").returncode == 0
    shutil.copyfile(other / "solution.npz", folder / "solution.npz")
    result = main_cli("verify", str(folder), "--no-plot")
    assert result.returncode == 2 and "mixes two solutions" in result.stderr


def test_the_report_refuses_a_summary_of_another_solution(folder):
    from starship_mj.errors import SolutionFolderError
    from starship_mj.report import write_report

    doc = json.loads((folder / "verify.json").read_text())
    doc["solution_id"] = "sha256:" + "0" * 64
    (folder / "verify.json").write_text(json.dumps(doc))
    with pytest.raises(SolutionFolderError, match="verify.json: derived from solution"):
        write_report(folder)
    assert not (folder / "report.md").exists()


def test_every_summary_records_the_solution_id_and_the_manifest_lists_the_files(folder):
    manifest = json.loads((folder / MANIFEST).read_text())
    solution = json.loads((folder / "solution.json").read_text())
    assert manifest["solution_id"] == solution["solution_id"]
    for name in ("verify.json", "montecarlo.json"):
        assert json.loads((folder / name).read_text())["solution_id"] == solution["solution_id"]
    listed = set(manifest["files"])
    assert listed == {p.name for p in folder.iterdir() if p.name != MANIFEST}


# A process that stages an output and is then killed outright, as an OOM kill would: it leaves
# its staging folder behind (argv: the output folder).
_KILLED_MID_PUBLISH = """
import os, signal, sys
from starship_mj.outputs import publish
with publish(sys.argv[1], "verify") as staging:
    (staging / "verify.json").write_text("{}")
    os.kill(os.getpid(), signal.SIGKILL)
"""


def _staging_folders(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir() if p.name.startswith(STAGING_PREFIX)}


def test_the_next_run_removes_a_killed_runs_staging_folder_and_no_other(main_cli, folder):
    from starship_mj.outputs import _new_staging, _staging_prefix

    killed = subprocess.run([sys.executable, "-c", _KILLED_MID_PUBLISH, str(folder)], timeout=60)
    assert killed.returncode == -signal.SIGKILL
    leftover = _staging_folders(folder)
    assert len(leftover) == 1  # what SIGKILL leaves: nothing could remove it
    ours = _staging_prefix()[len(STAGING_PREFIX) :]
    machine, pid, started = ours.rstrip("-").split(".")
    # Not provably stale, so kept: a live run's (this process's), another machine's, an older
    # version's (no owner in the name), a dead owner's holding a folder (not shaped like ours).
    live = _new_staging(folder).name
    other_machine = f"{STAGING_PREFIX}{'0' * 12}.1.1-x"
    no_owner = f"{STAGING_PREFIX}abc123"
    not_ours = f"{STAGING_PREFIX}{machine}.{_dead_pid()}.1-y"
    for name in (other_machine, no_owner, not_ours):
        (folder / name).mkdir()
    (folder / not_ours / "sub").mkdir()
    # Stale, so removed: this PID reused by a process started at another time.
    reused = f"{STAGING_PREFIX}{machine}.{pid}.{int(started) - 1}-z"
    (folder / reused).mkdir()
    (folder / reused / "verify.json").write_text("{}")
    result = main_cli("verify", str(folder), "--no-plot")
    assert result.returncode == 0, result.stderr
    assert _staging_folders(folder) == {live, other_machine, no_owner, not_ours}
    assert json.loads((folder / "verify.json").read_text())["passed"] is True


def _dead_pid() -> int:
    """The PID of a process that has ended (and been reaped)."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait(timeout=60)
    return child.pid


# --------------------------------------------------------------------------------------------
# The environment: full and read-only disks
# --------------------------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A 128 kB tmpfs (root only; skipped where mounting is not permitted): room for the
    template folder (~17 pages of 4 kB today), none for a plot (the verify PNG is ~250 kB)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    try:
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=128k", "tmpfs", str(mount)],
                       check=True, capture_output=True, timeout=30)  # fmt: skip
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"cannot mount a tmpfs here ({exc}); needs root")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True, timeout=30)


def _remount_read_only(mount: Path) -> None:
    subprocess.run(["mount", "-o", "remount,ro", str(mount)], check=True, capture_output=True,
                   timeout=30)  # fmt: skip


def test_a_full_disk_is_exit_6_and_leaves_the_previous_outputs(main_cli, template, small_disk):
    folder = small_disk / "sol"
    shutil.copytree(template, folder)  # about 68 kB of the 128 kB
    before = snapshot(folder)
    result = main_cli("verify", str(folder))  # the PNG does not fit
    assert result.returncode == 6, result.stderr
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and "No space left on device" in lines[0]
    assert snapshot(folder) == before


def test_a_full_disk_during_solve_leaves_no_file(main_cli, small_disk):
    result = main_cli("solve", "--out", str(small_disk / "sol"))  # plots included: above 128 kB
    assert result.returncode == 6, result.stderr
    assert "No space left on device" in result.stderr and "Traceback" not in result.stderr
    assert snapshot(small_disk / "sol") == {}


def test_a_read_only_folder_is_exit_6_before_any_work(main_cli, template, small_disk):
    folder = small_disk / "sol"
    shutil.copytree(template, folder, ignore=shutil.ignore_patterns("montecarlo*"))
    before = snapshot(folder)
    _remount_read_only(small_disk)
    for command in (
        ["montecarlo", str(folder), "--runs", "1000", "--no-plot"],
        ["replay", str(folder), "--mode", "open-loop"],
        ["solve", "--out", str(folder)],
    ):
        t0 = time.monotonic()
        result = main_cli(*command)
        assert result.returncode == 6, result.stderr
        assert "Read-only file system" in result.stderr and "Traceback" not in result.stderr
        assert time.monotonic() - t0 < STOP_WITHIN_S  # refused up front, not after the work
    assert snapshot(folder) == before


# --------------------------------------------------------------------------------------------
# Validation gaps: one line, exit 2, before any work
# --------------------------------------------------------------------------------------------


def _refused(result: subprocess.CompletedProcess[str], fragment: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and fragment in lines[0], result.stderr
    assert "Traceback" not in result.stderr


def test_a_control_rate_that_does_not_divide_the_timestep_is_refused_up_front(
    main_cli, folder, tmp_path
):
    scenario = tmp_path / "rate.toml"
    scenario.write_text("[tracking]\ncontrol_rate_hz = 7.0\n")
    _refused(main_cli("montecarlo", str(folder), "--runs", "4", "--scenario", str(scenario)),
             "does not divide the control period")  # fmt: skip
    _refused(main_cli("run", "--scenario", str(scenario), "--out", str(tmp_path / "r")),
             "does not divide the control period")  # fmt: skip
    assert not (tmp_path / "r").exists()
    scenario.write_text("[tracking]\ncontrol_rate_hz = 1e-300\n")  # "divides" a 1e300 s period
    _refused(main_cli("montecarlo", str(folder), "--runs", "4", "--scenario", str(scenario)),
             "tracking.control_rate_hz: must be >= 1 Hz")  # fmt: skip


@pytest.mark.parametrize(
    ("world", "fragment"),
    [
        ("[sensors]\nrate_hz = 7.0\naltitude_m = 1.0\n", "sensors.rate_hz"),
        ("[actuators]\nlatency_s = 0.005\n", "actuators.latency_s"),
    ],
)
def test_a_world_timing_that_does_not_fit_the_timestep_is_refused_up_front(
    main_cli, folder, tmp_path, world, fragment
):
    # Before, every run failed alike after the work and montecarlo.json reported 0 % landed.
    path = tmp_path / "world.toml"
    path.write_text(world)
    before = snapshot(folder)
    _refused(main_cli("montecarlo", str(folder), "--runs", "2", "--world", str(path)), fragment)
    grid = ("--x", "altitude_m=500:600:2", "--y", "v_up_m_s=-130:-120:2")
    _refused(main_cli("envelope", str(folder), *grid, "--world", str(path)), fragment)
    assert snapshot(folder) == before
    _refused(main_cli("run", "--scenario", str(path), "--out", str(tmp_path / "r")), fragment)
    assert not (tmp_path / "r").exists()
    # A gyro-bias dispersion makes every run measure (at the sensors' rate), perfect sensors too.
    path.write_text("[sensors]\nrate_hz = 7.0\n")
    dispersed = tmp_path / "dispersed.toml"
    dispersed.write_text("[dispersions]\ngyro_bias_deg_s = 0.02\n")
    args = ("montecarlo", str(folder), "--runs", "2", "--world", str(path))
    _refused(main_cli(*args, "--scenario", str(dispersed)), "sensors.rate_hz")


@pytest.mark.parametrize(
    ("perturb", "fragment"),
    [
        ("pitch_deg=1000", "--perturb pitch_deg: |offset| must be <= 180"),
        ("v_up_m_s=-1e9", "--perturb v_up_m_s: |offset| must be <= 1000"),
        ("altitude_m=1e300", "--perturb altitude_m: |offset| must be <= 10000"),
        ("north_m=inf", "--perturb north_m: offset must be finite"),
    ],
)
def test_perturbations_outside_the_physical_range_are_refused(main_cli, folder, perturb, fragment):
    _refused(main_cli("replay", str(folder), "--perturb", perturb), fragment)


@pytest.mark.parametrize("timestep", ["1e-9", "0.5", "nan"])
def test_timesteps_outside_a_sane_range_are_refused(main_cli, folder, timestep):
    _refused(main_cli("replay", str(folder), "--timestep", timestep), "--timestep: must be in")


def test_special_and_oversized_input_files_are_refused_without_reading_them(main_cli, tmp_path):
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    big = tmp_path / "big.toml"
    big.write_text("# padding\n" * 200_000)  # 2 MB of comments
    for path in (fifo, Path("/dev/zero"), tmp_path):
        _refused(main_cli("solve", "--scenario", str(path), "--out", "x"), "not a regular file")
    _refused(main_cli("solve", "--scenario", str(big), "--out", "x"), "larger than the limit")
    table = tmp_path / "t.toml"
    table.write_text('[aero]\ntable = "/dev/zero"\n')
    _refused(main_cli("solve", "--scenario", str(table), "--out", "x"), "not a regular file")


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("a = " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply"),
        ("[solver]\nnodes = 1" + "0" * 30 + "\n", "solver.nodes: integer outside the 64-bit"),
        ("[vehicle]\nmass_kg = " + "9" * 5000 + "\n", "not valid TOML"),
    ],
    ids=["deep nesting", "huge integer", "5000-digit integer"],
)
def test_over_deep_nesting_and_huge_integers_are_refused(main_cli, tmp_path, text, fragment):
    path = tmp_path / "s.toml"
    path.write_text(text)
    _refused(main_cli("solve", "--scenario", str(path), "--out", "x"), fragment)


@pytest.mark.parametrize("workers", ["0", "100000"])
def test_a_worker_count_out_of_bounds_is_refused(main_cli, folder, workers):
    _refused(main_cli("montecarlo", str(folder), "--runs", "2", "--workers", workers),
             "--workers: must be in [1, 256]")  # fmt: skip


@pytest.mark.parametrize("runs", ["0", "10000000"])
def test_run_refuses_runs_out_of_bounds_before_any_work(main_cli, tmp_path, runs):
    _refused(main_cli("run", "--runs", runs, "--out", str(tmp_path / "r")), "--runs: must be in")
    assert not (tmp_path / "r").exists()


def test_a_warning_reaches_the_user_as_one_line(main_cli, tmp_path):
    from starship_mj import aero

    table = aero.cylinder_table()
    table[10, 3] += 0.5  # a spike the smooth fit cannot follow: the aero module warns
    aero.write_table(table, tmp_path / "spiky.csv")
    (tmp_path / "s.toml").write_text('[aero]\ntable = "spiky.csv"\n[solver]\nnodes = 20\n')
    result = main_cli("solve", "--scenario", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"),
                 "--no-plots")  # fmt: skip
    warned = [line for line in result.stderr.splitlines() if "deviates from the table" in line]
    assert len(warned) == 1 and warned[0].startswith("starship-mj solve: warning: ")
    assert "warnings.warn" not in result.stderr  # no source line under it


@pytest.mark.parametrize(
    ("err", "code", "fragment"),
    [
        (errno.ENOENT, 2, "cannot read (No such file or directory)"),
        (errno.EACCES, 2, "cannot read (Permission denied)"),
        (errno.EIO, 6, "the environment failed reading scenario file"),
        (errno.EMFILE, 6, "the environment failed reading scenario file"),
    ],
)
def test_an_input_the_machine_cannot_read_is_exit_6_a_wrong_path_exit_2(
    main_cli, tmp_path, monkeypatch, err, code, fragment
):
    """Only a path that is wrong (missing, not ours to read) is the user's mistake; an I/O error
    or file descriptors running out while opening or reading it is the machine's."""
    from starship_mj import inputs

    scenario = tmp_path / "s.toml"
    scenario.write_text('name = "x"\n')
    real_open = inputs.os.open

    def failing_open(path, *args, **kwargs):
        if Path(path) == scenario:
            raise OSError(err, os.strerror(err), str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(inputs.os, "open", failing_open)
    result = main_cli("solve", "--scenario", str(scenario), "--out", str(tmp_path / "out"))
    assert result.returncode == code, result.stderr
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and fragment in lines[0], result.stderr
    assert not (tmp_path / "out").exists()


def test_an_io_error_while_reading_an_input_is_exit_6(main_cli, tmp_path, monkeypatch):
    from starship_mj import inputs

    scenario = tmp_path / "s.toml"
    scenario.write_text('name = "x"\n')
    real_fdopen = inputs.os.fdopen

    class FailingRead:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def read(self, n):
            raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(inputs.os, "fdopen", lambda fd, mode: FailingRead(real_fdopen(fd, mode)))
    result = main_cli("solve", "--scenario", str(scenario), "--out", str(tmp_path / "out"))
    assert result.returncode == 6, result.stderr
    assert "the environment failed reading scenario file" in error_lines(result.stderr)[0]


# The grace the test gives the interrupted exit: short, so the test is quick; the timeout it waits
# is SUBPROCESS_TIMEOUT_S, far beyond it.
TEST_SHUTDOWN_GRACE_S = 0.5


def test_an_interrupted_command_exits_even_if_the_interpreter_exit_would_hang():
    # A non-daemon thread that never ends stands in for what CPython's exit joins without a
    # timeout (a pool's manager thread, a non-daemon child): without the grace timer the process
    # would wait for it forever after printing that it was interrupted.
    script = (
        "import signal, sys, threading\n"
        "from starship_mj import cli\n"
        "from starship_mj.errors import Interrupted\n"
        f"cli.SHUTDOWN_GRACE_S = {TEST_SHUTDOWN_GRACE_S}\n"
        "threading.Thread(target=threading.Event().wait).start()\n"
        "sys.exit(cli._interrupted('starship-mj test', Interrupted(signal.SIGTERM)))\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
        start_new_session=True,
    )
    _, err = finish(proc)
    assert proc.returncode == 128 + signal.SIGTERM
    assert error_lines(err) == ["starship-mj test: interrupted (SIGTERM)"]
