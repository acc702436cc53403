"""Monte Carlo campaigns: dispersions, determinism across executors, failures, the CLI.

Real MuJoCo flights throughout (about 0.2 s each); campaigns are kept to a few runs so the file
stays well under a minute.
"""

from __future__ import annotations

import csv
import errno
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from starship_mj import montecarlo as mc
from starship_mj.cli import main
from starship_mj.errors import EnvironmentFailure, ScenarioError, environment_fault
from starship_mj.physics import params_from_scenario
from starship_mj.results import load_solution, save_solution

# Draws per dispersion for the statistical checks: the sample std of 4000 truncated normals is
# within ~2.5 % of its expectation (0.986 sigma for 3-sigma truncation) at 99.9 % confidence.
N_STAT_DRAWS = 4000
TRUNCATED_STD_FACTOR = 0.9866  # std of N(0,1) truncated at +-3 (Johnson & Kotz, ch. 13)
STD_REL_TOL = 0.03


@pytest.fixture(scope="module")
def solution_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from optimize import solve
    from starship_mj.scenario import default_scenario

    sol = solve(default_scenario())
    assert sol.success
    folder = tmp_path_factory.mktemp("mc_solution")
    save_solution(folder, sol.trajectory, sol.summary(), sol.extra_arrays())
    return folder


@pytest.fixture(scope="module")
def solution(solution_dir: Path):  # type: ignore[no-untyped-def]
    return load_solution(solution_dir)


# ---------------------------------------------------------------- dispersions


def test_draws_are_truncated_gaussians_with_the_scenario_sigmas(seed_scenario) -> None:
    disp = seed_scenario.dispersions
    draws = mc.draw_dispersions(disp, seed=7, runs=N_STAT_DRAWS)
    sigma = mc.sigma_vector(disp)
    assert draws.shape == (N_STAT_DRAWS, len(mc.DRAW_NAMES))
    assert np.all(np.abs(draws) <= mc.TRUNCATION_SIGMA * sigma + 1e-12)
    std = draws.std(axis=0) / sigma
    np.testing.assert_allclose(std, TRUNCATED_STD_FACTOR, rtol=STD_REL_TOL)
    # The three aero columns are independent draws with the same sigma.
    k = [mc.DRAW_NAMES.index(f"aero_{c}_fraction") for c in ("cx", "cz", "cm")]
    assert abs(np.corrcoef(draws[:, k].T)[0, 1]) < 0.1
    assert sigma[k[0]] == disp.aero_fraction


def test_run_i_draws_depend_only_on_seed_and_i(seed_scenario) -> None:
    disp = seed_scenario.dispersions
    ten = mc.draw_dispersions(disp, seed=3, runs=10)
    np.testing.assert_array_equal(mc.draw_dispersions(disp, seed=3, runs=4), ten[:4])
    assert not np.array_equal(mc.draw_dispersions(disp, seed=4, runs=4), ten[:4])
    over = mc.draw_dispersions(disp, seed=3, runs=10, overrides={2: {"mass_fraction": 0.5}})
    assert over[2, mc.DRAW_NAMES.index("mass_fraction")] == 0.5
    np.testing.assert_array_equal(np.delete(over, 2, 0), np.delete(ten, 2, 0))
    with pytest.raises(ScenarioError, match="unknown draw"):
        mc.draw_dispersions(disp, seed=3, runs=10, overrides={0: {"thrust": 2.0}})


def test_dispersed_case_applies_every_draw(seed_scenario) -> None:
    params = params_from_scenario(seed_scenario)
    draw = np.arange(1, len(mc.DRAW_NAMES) + 1) * 0.01
    x0, flown, cm = mc.dispersed_case(seed_scenario.initial_state(), params, draw)
    nominal = np.array(seed_scenario.initial_state())
    d = dict(zip(mc.DRAW_NAMES, draw, strict=True))
    np.testing.assert_allclose(
        x0 - nominal,
        [0.01, 0.02, 0.03, 0.04, math.radians(0.05), math.radians(0.06)],
        rtol=1e-12,
    )
    assert flown.max_thrust_n == pytest.approx(params.max_thrust_n * (1 + d["max_thrust_fraction"]))
    assert flown.mass_kg == pytest.approx(params.mass_kg * (1 + d["mass_fraction"]))
    assert flown.pitch_inertia_kg_m2 == pytest.approx(
        params.pitch_inertia_kg_m2 * (1 + d["mass_fraction"])
    )
    np.testing.assert_allclose(
        flown.aero.coefficients_deg(np.array([45.0]))[:, 0]
        / params.aero.coefficients_deg(np.array([45.0]))[:, 0],
        [1 + d["aero_cx_fraction"], 1 + d["aero_cz_fraction"], 1 + d["aero_cm_fraction"]],
    )
    assert cm == d["cm_offset_m"]
    assert flown.cm_to_gimbal_m == params.cm_to_gimbal_m  # the flight adds the offset


# ---------------------------------------------------------------- determinism


def _outcomes(result: mc.CampaignResult) -> dict[str, list[mc.Touchdown]]:
    return result.touchdowns


# A campaign flown on every executor: run 0 with twice the thrust never comes down under tracking,
# so NaN fields must compare equal after a round trip through pickling.
EXECUTOR_RUNS, EXECUTOR_SEED = 6, 11
EXECUTOR_KW = {
    "seed": EXECUTOR_SEED,
    "progress": False,
    "nominal": False,
    "overrides": {0: {"max_thrust_fraction": 1.0}},
}


@pytest.fixture(scope="module")
def one_worker_campaign(solution) -> mc.CampaignResult:
    """The reference the executors are compared with: one local worker."""
    ref = mc.run_campaign(
        solution.trajectory, solution.scenario, EXECUTOR_RUNS, workers=1, **EXECUTOR_KW
    )
    assert ref.executor.startswith("local process pool, 1")
    assert ref.touchdowns["tracking"][0].outcome == "no_touchdown"
    assert all(td.touchdown for m in mc.MODES for td in ref.touchdowns[m][1:])
    return ref


def _dask_campaign(solution, processes: bool) -> mc.CampaignResult:
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=processes, dashboard_address=None
    ) as cluster:
        return mc.run_campaign(
            solution.trajectory,
            solution.scenario,
            EXECUTOR_RUNS,
            scheduler=cluster,
            chunk_size=2,
            **EXECUTOR_KW,
        )


def _assert_identical(other: mc.CampaignResult, ref: mc.CampaignResult, name: str) -> None:
    np.testing.assert_array_equal(other.draws, ref.draws, err_msg=name)
    assert _outcomes(other) == _outcomes(ref), name  # bit-identical per-run results


def test_identical_results_across_worker_counts_and_executors(
    solution, one_worker_campaign
) -> None:
    # Two pool processes (the results pickled back) and Dask's threads in this process (the
    # flights serialised by the MuJoCo callback lock); Dask's worker processes: the slow test.
    pool = mc.run_campaign(
        solution.trajectory, solution.scenario, EXECUTOR_RUNS, workers=2, chunk_size=2,
        **EXECUTOR_KW,
    )  # fmt: skip
    _assert_identical(pool, one_worker_campaign, "pool-2")
    threads = _dask_campaign(solution, processes=False)
    assert threads.executor.startswith("Dask cluster")
    _assert_identical(threads, one_worker_campaign, "dask-threads")


@pytest.mark.slow
def test_identical_results_on_dask_worker_processes(solution, one_worker_campaign) -> None:
    # Each Dask worker process starts Python and its engines afresh: seconds, hence slow.
    _assert_identical(
        _dask_campaign(solution, processes=True), one_worker_campaign, "dask-processes"
    )


# ---------------------------------------------------------------- failures


def test_a_run_that_blows_up_is_recorded_and_the_others_complete(solution, tmp_path) -> None:
    # Thrust x 1e300: the state overflows to inf/NaN within a step.
    result = mc.run_campaign(
        solution.trajectory,
        solution.scenario,
        3,
        seed=5,
        workers=2,
        chunk_size=3,
        progress=False,
        nominal=False,
        overrides={1: {"max_thrust_fraction": 1e300}},
    )
    for mode in mc.MODES:
        tds = result.touchdowns[mode]
        assert tds[1].outcome.startswith("error: ") and not tds[1].landed
        assert all(not td.outcome.startswith("error") and td.touchdown for td in tds[::2])
    doc = mc.write_campaign(result, tmp_path, plots=False)
    assert doc["tracking"]["errors"] == 1
    assert doc["tracking"]["abs_v_up_m_s"]["n"] == 2  # the failed run is not a data point
    json.loads((tmp_path / "montecarlo.json").read_text())  # strict JSON: NaN written as null


def test_an_exception_in_the_flight_becomes_that_runs_outcome(solution) -> None:
    result = mc.run_campaign(
        solution.trajectory,
        solution.scenario,
        2,
        seed=5,
        workers=1,
        progress=False,
        nominal=False,
        overrides={0: {"mass_fraction": -1.0}},  # zero mass: MuJoCo refuses
    )
    assert all(result.touchdowns[m][0].outcome.startswith("error: ") for m in mc.MODES)
    assert all(result.touchdowns[m][1].touchdown for m in mc.MODES)


# The machine's failures injected into the workers' flights (module level: a worker process finds
# a flight function by its module and name).
ENVIRONMENT_FAULTS = {
    "MemoryError": MemoryError("injected: cannot allocate"),
    "OSError": OSError(errno.EMFILE, "Too many open files"),
}


def _flight_failed_by_the_machine(*_: object, fault: str, **__: object) -> mc.Touchdown:
    raise ENVIRONMENT_FAULTS[fault]


@pytest.mark.parametrize("fault", sorted(ENVIRONMENT_FAULTS))
def test_the_environment_failing_a_flight_stops_the_campaign_instead_of_a_result(
    solution, fault
) -> None:
    with pytest.raises(
        EnvironmentFailure, match=f"the environment failed a flight in mode .* \\({fault}"
    ):
        mc.run_campaign(
            solution.trajectory,
            solution.scenario,
            2,
            workers=2,
            progress=False,
            nominal=False,
            flight=_flight_failed_by_the_machine,
            flight_options={"fault": fault},
        )


def test_environment_faults_and_flight_outcomes_are_told_apart() -> None:
    # The rule (docs/reliability.md): memory and the operating system are the machine's; MuJoCo's
    # instability check, arithmetic, a singular filter matrix are the flight's own outcomes.
    for exc in (MemoryError(), OSError(errno.ENOSPC, "No space left"), ConnectionResetError()):
        assert isinstance(environment_fault(exc, "a flight"), EnvironmentFailure), exc
    flight_outcomes = (
        RuntimeError("MuJoCo flagged an unstable simulation at t = 1.0 s"),
        FloatingPointError("overflow"),
        ZeroDivisionError(),
        np.linalg.LinAlgError("Singular matrix"),
        ValueError("mass must be positive"),
    )
    for exc in flight_outcomes:
        assert environment_fault(exc, "a flight") is None, exc
    assert str(environment_fault(MemoryError(), "a flight")) == (
        "the environment failed a flight (MemoryError)"
    )


# ---------------------------------------------------------------- the CLI


def test_cli_small_campaign_writes_every_file(solution_dir, capsys) -> None:
    runs = 20
    assert (
        main(
            [
                "montecarlo",
                str(solution_dir),
                "--runs",
                str(runs),
                "--seed",
                "2",
                "--workers",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "tracking: landed" in out and "cases/s" in out
    for name in mc.OUTPUT_FILES:
        assert (solution_dir / name).stat().st_size > 0, name
    doc = json.loads((solution_dir / "montecarlo.json").read_text())
    for key in ("runs", "seed", "dispersions", "criteria", "wall_s", *mc.MODES):
        assert key in doc, key
    assert doc["runs"] == runs and doc["seed"] == 2
    assert doc["dispersions"]["aero_fraction"] == 0.10
    for mode in mc.MODES:
        m = doc[mode]
        lo, hi = m["landed_fraction_ci95"]
        assert 0 <= lo <= m["landed_fraction"] <= hi <= 1
        assert sum(m["outcomes"].values()) == runs
        for stat in (
            "abs_v_up_m_s",
            "abs_v_north_m_s",
            "abs_north_miss_m",
            "abs_pitch_deg",
            "abs_pitch_rate_deg_s",
        ):
            assert {"mean", "std", "p99"} <= set(m[stat]), stat
    with (solution_dir / "montecarlo_runs.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == runs and "tracking_v_up_m_s" in rows[0] and "draw_mass_fraction" in rows[0]
    with np.load(solution_dir / "montecarlo_runs.npz", allow_pickle=False) as npz:
        assert npz["draw_altitude_m"].shape == (runs,)
        landed = npz["tracking_landed"]
        outcome_3 = str(npz["tracking_outcome"][3])
    assert int(landed.sum()) == doc["tracking"]["landed"]
    assert rows[3]["tracking_outcome"] == outcome_3


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--runs", "0"], "--runs: must be >= 1"),
        (["--runs", "5", "--workers", "0"], "--workers: must be in [1, 256]"),
        (["--runs", "5", "--seed", "-1"], "--seed: must be >= 0"),
        (["--runs", "5", "--modes", "tracking,hover"], "--modes: unknown mode 'hover'"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(solution_dir, capsys, extra, message) -> None:
    assert main(["montecarlo", str(solution_dir), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_missing_solution_folder_exits_2(tmp_path, capsys) -> None:
    assert main(["montecarlo", str(tmp_path / "nope"), "--runs", "2"]) == 2
    assert "no such solution folder" in capsys.readouterr().err


def test_missing_dask_is_a_clear_error(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(ScenarioError, match=r"pip install 'starship-mj\[cluster\]'"):
        with mc.open_executor(scheduler="tcp://127.0.0.1:1"):
            pass


def test_scenario_file_replaces_the_dispersions(solution_dir, tmp_path, capsys) -> None:
    toml = tmp_path / "narrow.toml"
    toml.write_text("[dispersions]\naltitude_m = 0.0\nmass_fraction = 0.001\n")
    out = tmp_path / "copy"
    out.mkdir()
    for name in ("solution.json", "solution.npz"):
        (out / name).write_bytes((solution_dir / name).read_bytes())
    assert (
        main(
            [
                "montecarlo",
                str(out),
                "--runs",
                "2",
                "--workers",
                "1",
                "--no-plot",
                "--no-progress",
                "--scenario",
                str(toml),
            ]
        )
        == 0
    )
    doc = json.loads((out / "montecarlo.json").read_text())
    assert doc["dispersions"]["altitude_m"] == 0.0 and doc["dispersions"]["north_m"] == 5.0
    with np.load(out / "montecarlo_runs.npz") as npz:
        assert np.all(npz["draw_altitude_m"] == 0.0)


@pytest.mark.slow  # ~45 s on the loaded 2-core machine (MPC flights in worker processes)
def test_mpc_campaigns_are_identical_across_worker_counts(solution) -> None:
    """With the budget latency (the campaign default) an MPC campaign does not depend on the
    machine's speed: 1 worker and 2 workers in chunks of 1 give the same touchdowns."""
    kw = {"seed": 3, "progress": False, "nominal": False, "modes": ("pd", "mpc")}
    one = mc.run_campaign(solution.trajectory, solution.scenario, 2, workers=1, **kw)
    two = mc.run_campaign(solution.trajectory, solution.scenario, 2, workers=2, chunk_size=1, **kw)
    assert one.modes == two.modes == ("pd", "mpc")
    assert one.touchdowns == two.touchdowns
    doc = mc.campaign_summary(one)
    assert {"pd", "mpc"} <= set(doc) and "tracking" not in doc


# Pools a test stops: the pool's manager thread finishes only a few milliseconds after the
# workers are reaped (without the wait, half of the stopped pools still had it running).
STOPPED_POOLS = 5


def test_a_stopped_pool_leaves_no_manager_thread_for_the_exit_hook() -> None:
    """After :func:`montecarlo.stop_pool` (an interrupt's path) the pool's manager thread has
    ended: the interpreter's exit hook then finds its wake-up pipe closed, instead of writing to
    it while the thread closes it (an ``OSError: Bad file descriptor`` traceback at exit)."""
    import time

    for _ in range(STOPPED_POOLS):
        pool = mc._new_pool(2)
        running = [pool.submit(time.sleep, 30.0) for _ in range(2)]
        time.sleep(0.2)  # the workers have started and are busy
        manager = pool._executor_manager_thread
        assert manager is not None and manager.is_alive()
        mc.stop_pool(pool)
        assert not manager.is_alive()
        assert all(f.done() for f in running)
