"""End to end: ``starship-mj run --quick`` writes every promised file, and the report agrees with them."""

from __future__ import annotations

import fnmatch
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from gl_helpers import gl_available
from quick_run import QUICK_RUN_KEY, QuickRun

from starship_mj.report import fmt

JSON_FILES = ("solution.json", "verify.json", "replay_open-loop.json", "replay_tracking.json",
              "replay_mpc.json", "montecarlo.json", "envelope.json",
              "guidance/solution.json", "guidance/montecarlo.json")  # fmt: skip
NPZ_FILES = ("solution.npz", "replay_open-loop.npz", "replay_tracking.npz", "montecarlo_runs.npz")
PLOTS = (
    "states_controls.png",
    "costates.png",
    "hamiltonian.png",
    "verify_states.png",
    "replay_open-loop.png",
    "replay_tracking.png",
    "montecarlo_scatter.png",
    "envelope.png",
    "aero_table.png",
)
VIDEO = ("landing_tracking.mp4", "landing_tracking_poster.png")


@pytest.fixture(scope="module")
def quick_run(request) -> tuple[Path, subprocess.CompletedProcess, bool]:
    """The session's ``run --quick``, started in the background at collection (conftest.py)."""
    run = request.config.stash.get(QUICK_RUN_KEY, None)
    if run is None:  # collected by other means: start it here
        run = QuickRun.start()
        request.addfinalizer(run.close)
    # Without a GL backend the run goes without video; where one is required, that fails here.
    assert gl_available() == run.video
    return run.out, run.result(), run.video


def test_quick_run_succeeds_and_writes_every_file(quick_run):
    out, proc, video = quick_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in JSON_FILES:
        json.loads((out / name).read_text())
    for name in NPZ_FILES:
        with np.load(out / name, allow_pickle=False) as data:
            assert data.files
    for name in PLOTS + (("report.md", "scenario.toml") + (VIDEO if video else ())):
        assert (out / name).stat().st_size > 0, name
    assert "total" in proc.stdout  # the closing summary table


README = Path(__file__).resolve().parents[1] / "README.md"


def _readme_file_patterns() -> list[str]:
    """The names (globs; a folder ends with /) in the first column of the README's
    "What you get" table."""
    text = README.read_text()
    section = text.split("## What you get", 1)[1].split("\n## ", 1)[0]
    patterns = []
    for line in section.splitlines():
        if line.startswith("| `"):
            first = line.strip("|").split("|")[0]
            patterns += re.findall(r"`([^`]+)`", first)
    return patterns


def test_every_file_run_writes_is_in_the_readme_table(quick_run):
    out, proc, _ = quick_run
    assert proc.returncode == 0
    patterns = _readme_file_patterns()
    undocumented = [
        p.name + ("/" if p.is_dir() else "")
        for p in sorted(out.iterdir())
        if not any(fnmatch.fnmatchcase(p.name + ("/" if p.is_dir() else ""), g) for g in patterns)
    ]
    assert not undocumented, f"README.md's file table misses {undocumented}"


def _report_cells(report: str) -> dict[str, list[str]]:
    rows = {}
    for line in report.splitlines():
        if line.startswith("| ") and not line.startswith("| ---"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    return rows


def test_report_numbers_equal_the_json_files(quick_run):
    out, proc, _ = quick_run
    assert proc.returncode == 0
    rows = _report_cells((out / "report.md").read_text())
    sol = json.loads((out / "solution.json").read_text())
    assert rows["final time [s]"][0] == fmt(sol["t_final_s"])
    assert rows["cost J"][0] == fmt(sol["cost"])
    assert rows["IPOPT iterations"][0] == fmt(sol["iterations"])
    assert rows["max abs H(t)"][0] == fmt(sol["hamiltonian_max_abs"])
    ver = json.loads((out / "verify.json").read_text())
    key = "V&V final position error, linear (seed's choice) [m]"
    assert rows[key][0] == fmt(ver["by_interpolation"]["linear"]["final_position_error_m"])
    for mode in ("open-loop", "tracking"):
        rep = json.loads((out / f"replay_{mode}.json").read_text())
        assert rows[mode][0] == fmt(rep["touchdown"])
        assert rows[mode][2] == fmt(rep["touchdown_state"]["v_up_m_s"])
        assert rows[mode][7] == fmt(rep["landed"])
    ol = json.loads((out / "replay_open-loop.json").read_text())["agreement_with_solve_ivp"]
    key = f"MuJoCo vs solve_ivp (open loop, to {fmt(ol['up_to_s'])} s), max position difference [m]"
    assert rows[key][0] == fmt(ol["max_position_difference_m"])
    mc = json.loads((out / "montecarlo.json").read_text())
    for mode in ("open-loop", "tracking"):
        label = f"Monte Carlo landed fraction, {mode} ({fmt(mc['runs'])} runs)"
        assert rows[label][0].startswith(fmt(mc[mode]["landed_fraction"]) + " ")
    env = json.loads((out / "envelope.json").read_text())
    n_feasible = sum(f for row in env["feasible"] for f in row)
    assert rows["starts with a plan"][0] == f"{n_feasible}/{len(env['x']['values']) ** 2}"
    landed = sum(lv for row in env["landed"]["tracking"] for lv in row)
    assert rows["tracking: landed / starts with a plan"][0].startswith(f"{landed}/{n_feasible}")
    assert "![Envelope" in (out / "report.md").read_text()


def test_report_compares_every_mode_from_the_guidance_campaign(quick_run):
    from starship_mj.guidance import MODES

    out, proc, _ = quick_run
    assert proc.returncode == 0
    report = (out / "report.md").read_text()
    rows = _report_cells(report)
    guide = json.loads((out / "guidance" / "montecarlo.json").read_text())
    assert f"## Guidance compared (Monte Carlo, {fmt(guide['runs'])} runs, same draws)" in report
    for mode in MODES:
        assert rows[f"{mode} (campaign)"][0] == fmt(guide[mode]["landed_fraction"])
    assert "(guidance/montecarlo_landed.png)" in report
    replan = json.loads((out / "replay_mpc.json").read_text())["replan"]
    assert rows[fmt(replan["count"])][:2] == [fmt(replan["failures"]), fmt(replan["solve_ms_p50"])]


def test_bad_scenario_stops_run_before_any_work(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle]\nthrottle_min = 0.9\nthrottle_max = 0.5\n")
    out = tmp_path / "study"
    proc = subprocess.run(
        [sys.executable, "-m", "starship_mj", "run", "--scenario", str(bad), "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "vehicle.throttle_min" in proc.stderr
    assert not out.exists()
