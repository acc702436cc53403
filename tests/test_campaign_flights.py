"""Campaigns in the world beyond the plan, flown: world draws deterministic across workers,
``--dispersion-scale 0`` = the nominal flight, the by-effect table, the CLI flags.

Real MuJoCo flights; the realistic world's flights cost ~0.2 s each (the EKF), so campaigns are
a few runs and run in this process where the executor does not matter.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from starship_mj import campaign_world as cw
from starship_mj import montecarlo as mc
from starship_mj.cli import main
from starship_mj.montecarlo_plots import BY_EFFECT_PLOT
from starship_mj.results import save_solution
from starship_mj.scenario import resolve_scenario_arg

QUIET = {"progress": False}


@pytest.fixture(scope="module")
def realistic():  # type: ignore[no-untyped-def]
    return resolve_scenario_arg("realistic")


@pytest.fixture(scope="module")
def solution_dir(tmp_path_factory: pytest.TempPathFactory, seed_solution) -> Path:  # type: ignore[no-untyped-def]
    folder = tmp_path_factory.mktemp("campaign_solution")
    sol = seed_solution
    save_solution(folder, sol.trajectory, sol.summary(), sol.extra_arrays())
    return folder


def _in_process(**kw):  # type: ignore[no-untyped-def]
    return {"executor": cf.ThreadPoolExecutor(1), "workers": 1, **QUIET, **kw}


def test_a_calm_world_built_per_run_flies_as_the_first_stage(seed_solution) -> None:
    # Every campaign run now flies a World built from its world draws; in the seed's calm, ideal
    # world that must change nothing: each run equals the same vehicle flown with no world given.
    ref, scenario = seed_solution.trajectory, seed_solution.scenario
    result = mc.run_campaign(ref, scenario, 2, seed=4, nominal=False, **_in_process())
    ctx = mc._context(mc.make_payload(ref, scenario))
    for i in range(2):
        for mode in mc.MODES:
            assert mc.fly_case(ctx, result.draws[i], mode) == result.touchdowns[mode][i]


def test_world_draws_fly_identically_across_worker_counts(seed_solution, realistic) -> None:
    ref = seed_solution.trajectory
    kw = {"seed": 9, "nominal": False, **QUIET}
    one = mc.run_campaign(ref, realistic, 3, workers=1, **kw)
    two = mc.run_campaign(ref, realistic, 3, workers=2, chunk_size=1, **kw)
    np.testing.assert_array_equal(two.world_draws, one.world_draws)
    np.testing.assert_array_equal(two.draws, one.draws)
    assert two.touchdowns == one.touchdowns
    # The world draws are the campaign's own stream, recorded per run.
    expected = cw.draw_world(realistic.dispersions, 9, 3, mc.TRUNCATION_SIGMA)
    np.testing.assert_array_equal(one.world_draws, expected)
    table = mc.run_table(one)
    for j, name in enumerate(cw.WORLD_DRAW_NAMES):
        np.testing.assert_array_equal(table[f"world_{name}"], expected[:, j])


def test_dispersion_scale_zero_flies_the_nominal_case_in_every_run(seed_solution, realistic):  # type: ignore[no-untyped-def]
    ref = seed_solution.trajectory
    result = mc.run_campaign(ref, realistic, 2, seed=1, dispersion_scale=0.0, **_in_process())
    assert not result.world_seeds_dispersed
    assert np.all(result.draws == 0) and np.all(result.world_draws[:, :4] == 0)
    assert np.all(result.world_draws[:, 4:] == realistic.wind.seed)
    for mode in mc.MODES:
        assert all(td == result.nominal[mode] for td in result.touchdowns[mode]), mode
    # ... and a dispersed campaign of the same seed does not (the draws have an effect).
    dispersed = mc.run_campaign(ref, realistic, 2, seed=1, nominal=False, **_in_process())
    assert dispersed.touchdowns["tracking"] != result.touchdowns["tracking"]


def test_by_effect_has_a_row_per_effect_and_none_is_the_first_stage(seed_solution) -> None:
    ref, seed = seed_solution.trajectory, seed_solution.scenario
    # The seed problem with a gust and slow actuators: two effects present, four absent.
    world = dataclasses.replace(seed.wind, gust_m_s=6.0, gust_start_s=4.0)
    actuators = dataclasses.replace(seed.actuators, gimbal_rate_max_deg_s=30.0, latency_s=0.02)
    scenario = dataclasses.replace(seed, wind=world, actuators=actuators)
    runs, kw = 2, {"seed": 3}
    main_result = mc.run_campaign(ref, scenario, runs, nominal=False, **_in_process(**kw))
    table = mc.by_effect(ref, scenario, runs, main=main_result, **_in_process(**kw))
    assert table["effects"] == ["none", *cw.EFFECTS, "all"] and table["runs"] == runs
    rows = table["rows"]
    present = {name: rows[name]["present"] for name in table["effects"]}
    assert present == {
        "none": True,
        "wind": False,
        "turbulence": False,
        "gust": True,
        "actuators": True,
        "propellant": False,
        "sensors": False,
        "all": True,
    }
    assert rows["gust"]["effects"] == ["gust"] and rows["all"]["effects"] == list(cw.EFFECTS)
    for name, row in rows.items():
        if not row["present"]:
            assert set(row) == {"present", "effects"}, name
            continue
        for mode in mc.MODES:
            m = row[mode]
            assert sum(m["outcomes"].values()) == runs, (name, mode)
            lo, hi = m["landed_fraction_ci95"]
            assert 0 <= lo <= m["landed_fraction"] <= hi <= 1
    # "all" is the campaign itself, "none" the same runs in the first stage's world.
    assert rows["all"]["tracking"] == mc._landed_only(mc.mode_summary(main_result, "tracking"))
    first_stage = mc.run_campaign(ref, seed, runs, nominal=False, **_in_process(**kw))
    for mode in mc.MODES:
        assert rows["none"][mode] == mc._landed_only(mc.mode_summary(first_stage, mode))


def test_cli_by_effect_with_a_world_file(solution_dir, tmp_path, capsys) -> None:
    world = tmp_path / "gusty.toml"
    world.write_text("[wind]\ngust_m_s = 6.0\ngust_start_s = 4.0\n")
    argv = ["montecarlo", str(solution_dir), "--runs", "2", "--workers", "1", "--no-progress"]
    assert main([*argv, "--world", str(world), "--by-effect"]) == 0
    out = capsys.readouterr().out
    assert "effect       gust: landed" in out and "effect       wind: not in this world" in out
    doc = json.loads((solution_dir / "montecarlo.json").read_text())
    assert doc["scenario"]["wind"]["gust_m_s"] == 6.0
    assert doc["by_effect"]["rows"]["gust"]["present"]
    assert doc["dispersions"]["dispersion_scale"] == 1.0
    assert (solution_dir / BY_EFFECT_PLOT).stat().st_size > 0
    assert BY_EFFECT_PLOT in doc.get("plots", [])


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--dispersion-scale", "-1"], "--dispersion-scale: must be a finite number >= 0"),
        (["--dispersion-scale", "nan"], "--dispersion-scale: must be a finite number >= 0"),
        (["--dispersion-scale", "inf"], "--dispersion-scale: must be a finite number >= 0"),
        (["--dispersion-scale", "4"], "dispersions.aero_fraction: must be < 1/3"),
        (["--world", "missing.toml"], "world file missing.toml: cannot read"),
        (["--world", "vehicle.toml"], "vehicle: not a world section"),
        (["--world", "negative.toml"], "actuators.latency_s: must be >= 0"),
    ],
)
def test_bad_world_flags_exit_2_with_one_line(solution_dir, capsys, extra, message) -> None:
    # (The test runs in its own temporary folder: conftest.)
    Path("vehicle.toml").write_text("[vehicle]\nmass_kg = 1.0\n")
    Path("negative.toml").write_text("[actuators]\nlatency_s = -0.1\n")
    before = (solution_dir / "solution.json").stat().st_mtime_ns
    assert main(["montecarlo", str(solution_dir), "--runs", "2", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err, err
    assert (solution_dir / "solution.json").stat().st_mtime_ns == before


def test_report_shows_the_world_the_effects_and_the_estimation(tmp_path, realistic) -> None:
    from starship_mj.report import build_report, fmt
    from starship_mj.scenario import scenario_to_dict

    scenario = scenario_to_dict(realistic)
    mode_doc = {"landed": 9, "landed_fraction": 0.9, "landed_fraction_ci95": [0.6, 0.98]}
    rows = {
        "none": {"present": True, "effects": [], "open-loop": mode_doc, "tracking": mode_doc},
        "gust": {"present": False, "effects": ["gust"]},
        "sensors": {
            "present": True,
            "effects": ["sensors"],
            "open-loop": {**mode_doc, "landed_fraction": 0.0, "landed_fraction_ci95": [0, 0.3]},
            "tracking": {**mode_doc, "landed_fraction": 0.7, "landed_fraction_ci95": [0.4, 0.9]},
        },
    }
    mc_doc = {
        "runs": 10,
        "open-loop": mode_doc,
        "tracking": mode_doc,
        "scenario": scenario,
        "by_effect": {"effects": ["none", "gust", "sensors"], "runs": 10, "rows": rows},
    }
    channels = {"r_up": {"unit": "m", "rms_error": 0.05, "max_abs_error": 0.2, "mean_sigma": 0.07}}
    replay = {"mode": "tracking", "estimation": {"samples": 500, "channels": channels}}
    for name, doc in (("montecarlo.json", mc_doc), ("replay_tracking.json", replay)):
        (tmp_path / name).write_text(json.dumps(doc))
    (tmp_path / "solution.json").write_text(json.dumps({"scenario": scenario}))
    report = build_report(tmp_path)
    cells = {}
    for line in report.splitlines():
        if line.startswith("| ") and not line.startswith("| ---"):
            c = [x.strip() for x in line.strip("|").split("|")]
            cells[c[0]] = c[1:]
    assert cells["[wind]"][0].startswith("speed_m_s = 8, reference_height_m = 10,")
    assert "filter = ekf" in cells["[sensors]"][0]
    assert cells["sensors"] == ["0 [0, 0.3]", "0.7 [0.4, 0.9]"]
    assert cells["gust"] == ["not in this world"] * 2
    assert cells["r_up [m], tracking"] == [fmt(0.05), fmt(0.2), fmt(0.07)]


@pytest.mark.slow
def test_run_realistic_end_to_end(tmp_path) -> None:
    import subprocess
    import sys

    out = tmp_path / "study"
    # 4 runs: the by-effect table flies them in 7 worlds (each present effect, none, all).
    cmd = [sys.executable, "-m", "starship_mj", "run", "--scenario", "realistic", "--quick"]
    cmd += ["--runs", "4"]
    proc = subprocess.run(
        [*cmd, "--no-video", "--out", str(out)], capture_output=True, text=True, timeout=900
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads((out / "montecarlo.json").read_text())
    assert doc["scenario"]["sensors"]["filter"] == "ekf"
    assert doc["by_effect"]["rows"]["all"]["tracking"]["landed"] == doc["tracking"]["landed"]
    replay = json.loads((out / "replay_tracking.json").read_text())
    assert replay["estimation"]["channels"]
    report = (out / "report.md").read_text()
    for heading in ("## The world flown", "## Each world effect alone", "## Navigation"):
        assert heading in report, heading
    assert (out / BY_EFFECT_PLOT).stat().st_size > 0
