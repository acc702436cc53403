"""The envelope: axis parsing, continuation determinism, the document, the command's errors."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from solver_helpers import coarse_scenario

import optimize
from starship_mj.cli import main
from starship_mj.commands.envelope import parse_modes
from starship_mj.envelope import (
    CLEARANCE_APPROACH_ACCEL_M_S2,
    CONFIRMED_VIOLATION,
    NO_PLAN,
    confirmed_violation,
    envelope_document,
    outward,
    parse_axis,
    run_envelope,
    seed_indices,
    validate_grid,
    with_plan_clearance,
    write_envelope,
)
from starship_mj.errors import EnvironmentFailure, ScenarioError
from starship_mj.scenario import default_scenario

# Timing fields differ between runs; everything else must be bit-identical.
TIMING_KEYS = ("solve_s", "solve_cpu_s", "rung_cpu_s", "execution", "versions")
# Enough for the seed's own solve (18 iterations) and a warm re-solve of it, not for a hopeless one.
FEW_ITERATIONS = 40


@pytest.fixture(scope="module")
def base() -> optimize.Solution:
    return optimize.solve(coarse_scenario())


def _comparable(doc: dict) -> dict:
    return {k: v for k, v in doc.items() if k not in TIMING_KEYS}


# ------------------------------------------------------------------------------------------------
# The grid
# ------------------------------------------------------------------------------------------------


def test_parse_axis_values_and_prefix():
    a = parse_axis("initial.altitude_m=300:800:6")
    assert a.key == "altitude_m"
    assert a.values == (300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
    assert parse_axis("v_up_m_s=-120:-120:1").values == (-120.0,)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("altitude_m", "expected KEY=LO:HI:N"),
        ("mass_kg=1:2:3", "not an [initial] key"),
        ("altitude_m=1:2", "expected KEY=LO:HI:N"),
        ("altitude_m=a:2:3", "must be numbers"),
        ("altitude_m=1:2:0", "N must be in"),
        ("altitude_m=1:2:1", "needs LO == HI"),
        ("altitude_m=3:2:4", "LO must be < HI"),
        ("altitude_m=nan:2:4", "finite"),
    ],
)
def test_parse_axis_refuses(text: str, needle: str):
    with pytest.raises(ScenarioError, match=r"^--x: ") as err:
        parse_axis(text, "--x")
    assert needle in str(err.value)


def test_validate_grid_names_the_bad_point():
    s = default_scenario()
    with pytest.raises(ScenarioError, match="both sweep"):
        validate_grid(s, parse_axis("altitude_m=300:500:2"), parse_axis("altitude_m=300:500:2"))
    # A start at 1 m is below the hull's lowest corner for a belly-first vehicle.
    with pytest.raises(ScenarioError, match=r"grid point altitude_m=1, v_up_m_s=-100"):
        validate_grid(s, parse_axis("altitude_m=1:500:2"), parse_axis("v_up_m_s=-100:-50:2"))


def test_seed_indices_and_outward_order():
    s = default_scenario()  # 550 m, -123 m/s
    x, y = parse_axis("altitude_m=300:800:6"), parse_axis("v_up_m_s=-150:-90:5")
    assert seed_indices(s, x, y) == (2, 2)  # 500 m is nearer 550 than 600 (ties: the first)
    assert outward(5, 2) == ([3, 4], [1, 0])
    assert outward(1, 0) == ([], [])


# ------------------------------------------------------------------------------------------------
# The sweep
# ------------------------------------------------------------------------------------------------


def test_sweep_is_deterministic_across_worker_counts(base: optimize.Solution):
    x = parse_axis("altitude_m=500:600:3")
    y = parse_axis("v_up_m_s=-135:-115:3")
    docs = [
        envelope_document(run_envelope(base, x, y, ("tracking",), workers=w, progress=False))
        for w in (1, 2)
    ]
    assert _comparable(docs[0]) == _comparable(docs[1])
    # Continuation really happened: every point but the seed started from a neighbour.
    warm = [w for row in docs[0]["warm_from"] for w in row]
    assert warm.count(None) <= 1
    assert all(docs[0]["feasible"][j][i] for j in range(3) for i in range(3))


def test_seed_inside_low_fast_corner_outside(base: optimize.Solution, tmp_path: Path):
    x = parse_axis("altitude_m=150:550:2")
    y = parse_axis("v_up_m_s=-200:-123:2")
    result = run_envelope(base, x, y, (), workers=1, progress=False)
    doc = write_envelope(result, tmp_path, solution_id="abc")
    assert doc["feasible"][1][1]  # (550 m, -123 m/s): the seed's own start
    # Same plan as the seed's own solve (within the solver's tolerance, which warm and cold
    # starts reach from different sides).
    assert doc["t_final_s"][1][1] == pytest.approx(base.t_final_s, rel=1e-6)
    # 150 m at 200 m/s down would need ~13 g of braking: no plan.
    assert not doc["feasible"][0][0]
    assert doc["t_final_s"][0][0] is None
    # A violation the diagnosis confirmed, and the cold guesses failed as well.
    assert doc["verdict"][0][0] == "infeasible"
    assert confirmed_violation(doc["diagnosis"][0][0])
    rungs = [rung.split(":")[0] for rung in doc["ladder"][0][0]][1:]
    assert rungs == ["elastic from 4 start(s)", "cold guesses"]
    # The file is the document, JSON-clean (null, not NaN).
    on_disk = json.loads((tmp_path / "envelope.json").read_text())
    assert on_disk["solution_id"] == "abc"
    assert (tmp_path / "envelope.png").stat().st_size > 10_000


def test_document_schema(base: optimize.Solution):
    x = parse_axis("altitude_m=540:560:2")
    y = parse_axis("v_up_m_s=-123:-123:1")
    doc = envelope_document(run_envelope(base, x, y, ("open-loop",), workers=1, progress=False))
    assert doc["x"] == {"key": "altitude_m", "values": [540.0, 560.0]}
    assert doc["y"] == {"key": "v_up_m_s", "values": [-123.0]}
    for key in ("feasible", "t_final_s", "cost", "peak_throttle", "peak_gimbal_deg", "verdict"):
        assert np.shape(doc[key]) == (1, 2), key
    assert set(doc["landed"]) == {"open-loop"}
    assert np.shape(doc["landed"]["open-loop"]) == (1, 2)
    assert all(isinstance(v, bool) for v in doc["feasible"][0])
    for i in range(2):
        assert 0.0 < doc["peak_throttle"][0][i] <= 1.0
        assert (
            0.0 <= doc["peak_gimbal_deg"][0][i] <= default_scenario().vehicle.gimbal_max_deg + 1e-9
        )
        assert math.isfinite(doc["t_final_s"][0][i])
        assert doc["outcome"]["open-loop"][0][i] != NO_PLAN
    assert doc["counts"]["points"] == 2
    assert doc["seed_start"] == {"altitude_m": 550.0, "v_up_m_s": -123.0}


@pytest.mark.parametrize(
    ("amount_m_s", "verdict", "last_rung"),
    [
        (9.0, "infeasible", "cold guesses"),  # confirmed: no homotopy
        (0.01, "unsolved", "cold guesses, homotopy"),  # ambiguous: the homotopy too
    ],
)
def test_elastic_diagnosis_decides_the_verdict(
    monkeypatch, amount_m_s: float, verdict: str, last_rung: str
):
    """A confirmed violation and failed cold guesses: "infeasible"; a smaller violation is
    "unsolved" once the homotopy failed too."""
    import concurrent.futures as cf
    import sys
    import types

    calls = []

    class _Diagnosis:  # a stand-in: the real one solves the least-violation problem
        status = "infeasible"
        iterations = 3
        solve_time_s = 0.0
        trajectory = None

        def to_dict(self):
            violation = {"amount": amount_m_s, "unit": "m/s"}
            return {"status": "infeasible", "violations": {"final.v_up": violation}}

    def diagnose(scenario, starts, max_iterations, accept, stop_when_agreed):
        calls.append((scenario.initial.altitude_m, len(starts), stop_when_agreed))
        return _Diagnosis()

    fake = types.ModuleType("optimize.elastic")
    fake.diagnose = diagnose  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "optimize.elastic", fake)
    # Few iterations: the point without a plan gives up quickly (its verdict is the test's).
    base = optimize.solve(coarse_scenario(max_iterations=FEW_ITERATIONS))
    x = parse_axis("altitude_m=150:550:2")
    y = parse_axis("v_up_m_s=-123:-123:1")
    # Threads: the stand-in module exists in this process only (no flights: modes empty).
    with cf.ThreadPoolExecutor(1) as pool:
        doc = envelope_document(run_envelope(base, x, y, (), executor=pool, progress=False))
    assert doc["feasible"] == [[False, True]]
    # Only the point without a plan is diagnosed, from its neighbour's plan and 3 cold guesses,
    # stopping once two of them agree.
    assert calls == [(150.0, 4, True)]
    assert doc["verdict"][0][0] == verdict
    assert doc["diagnosis"][0][0]["violations"]["final.v_up"]["amount"] == amount_m_s
    assert doc["diagnosis"][0][1] is None
    rungs = [rung.split(":")[0] for rung in doc["ladder"][0][0]]
    assert rungs == ["warm from [1, 0]", "elastic from 4 start(s)", last_rung]


class _FakePlan:
    """A stand-in Solution: what the sweep reads of one (flights need none: modes empty)."""

    def __init__(self, at: tuple[int, int]) -> None:
        self.at = at


def _scripted_sweep(
    monkeypatch,
    refuse: dict[tuple[int, int], set[tuple[int, int]]],
    progress: bool = False,
    nx: int = 3,
):
    """An ``nx`` x 2 sweep (seed column nx // 2, seed row 1) with a stand-in solve_point: a warm
    start of point P from neighbour N converges unless N is in ``refuse[P]``; the rest of the
    ladder (warm_rung False) never converges. Returns the document and the calls made."""
    import concurrent.futures as cf

    from starship_mj import envelope

    x = parse_axis(f"altitude_m=450:650:{nx}")
    y = parse_axis("v_up_m_s=-143:-123:2")
    index = {(xv, yv): (i, j) for i, xv in enumerate(x.values) for j, yv in enumerate(y.values)}
    calls = []

    def solve_point(scenario, warm, warm_from, *, full=True, warm_rung=True):
        at = index[(scenario.initial.altitude_m, scenario.initial.v_up_m_s)]
        source = warm.at if warm is not None else None
        rungs: tuple[str, ...] = ()
        if warm is None and not full:  # as solve_point: nothing to continue from
            return envelope.PointResult("unsolved", "not solved"), None
        if warm is not None and warm_rung:
            calls.append((at, source, "warm"))
            if source not in refuse.get(at, set()):
                rung = (f"warm from {list(source)}: Solve_Succeeded",)
                plan = _FakePlan(at)
                return envelope.PointResult("feasible", "ok", warm_from=source, ladder=rung), plan
            rungs = (f"warm from {source}: no",)
            if not full:
                return envelope.PointResult("unsolved", "no", ladder=rungs), None
        calls.append((at, source, "rest of the ladder"))
        rungs += ("elastic from 4 start(s): confirmed", "cold guesses: no")
        return envelope.PointResult("infeasible", "no", ladder=rungs), None

    monkeypatch.setattr(envelope, "solve_point", solve_point)
    monkeypatch.setattr(envelope, "fly_point", lambda solution, scenario, modes: {})
    with cf.ThreadPoolExecutor(1) as pool:
        result = run_envelope(
            _FakePlan((1, 1)),
            x,
            y,
            (),
            scenario=default_scenario(),
            executor=pool,
            progress=progress,
        )
    return envelope_document(result), calls


def test_a_failed_continuation_step_tries_the_other_neighbours_before_the_ladder(monkeypatch):
    # (0, 0)'s chain starts it from (1, 0), which fails; (0, 1) above it has a plan.
    doc, calls = _scripted_sweep(monkeypatch, {(0, 0): {(1, 0)}})
    assert doc["verdict"] == [["feasible"] * 3] * 2
    assert doc["warm_from"][0][0] == [0, 1]
    assert doc["ladder"][0][0] == ["warm from (1, 0): no", "warm from [0, 1]: Solve_Succeeded"]
    assert doc["counts"]["repaired"] == 1
    # No point went further down the ladder, and no warm start was tried twice.
    assert all(kind == "warm" for *_, kind in calls)
    assert len(calls) == len(set(calls))


def test_a_point_no_neighbour_starts_goes_down_the_ladder_once(monkeypatch, capsys):
    doc, calls = _scripted_sweep(monkeypatch, {(0, 0): {(1, 0), (0, 1)}}, progress=True)
    # The progress bar counts the 6 points, then the one point down the rest of the ladder.
    assert "7/7" in capsys.readouterr().err
    assert doc["verdict"][0][0] == "infeasible"
    # Each solved neighbour tried once, then the ladder's rest once, from the first of them in
    # the fixed order (left, right, below, above).
    assert [c for c in calls if c[0] == (0, 0)] == [
        ((0, 0), (1, 0), "warm"),
        ((0, 0), (0, 1), "warm"),
        ((0, 0), (1, 0), "rest of the ladder"),
    ]
    assert [r.split(":")[0] for r in doc["ladder"][0][0]] == [
        "warm from (1, 0)",
        "warm from (0, 1)",
        "elastic from 4 start(s)",
        "cold guesses",
    ]


def test_a_half_row_stops_at_its_first_failed_step(monkeypatch):
    # Row 0 of a 5 x 2 grid, leftward from the seed column 2: (1, 0) fails from (2, 0). Its
    # chain does not start (0, 0) from (2, 0), two columns away (no such step converged on the
    # seed's box, bench/envelope_speed.py): the repair pass starts it from (0, 1) above.
    doc, calls = _scripted_sweep(monkeypatch, {(1, 0): {(2, 0), (0, 0), (1, 1)}}, nx=5)
    assert ((0, 0), (2, 0), "warm") not in calls
    assert [c for c in calls if c[0] == (0, 0)] == [((0, 0), (0, 1), "warm")]
    assert doc["ladder"][0][0] == ["warm from [0, 1]: Solve_Succeeded"]
    assert doc["verdict"][0] == ["feasible", "infeasible", "feasible", "feasible", "feasible"]


def test_confirmed_violation_thresholds():
    at = CONFIRMED_VIOLATION["m"]
    assert confirmed_violation(
        {"status": "infeasible", "violations": {"a": {"amount": at, "unit": "m"}}}
    )
    assert not confirmed_violation(
        {"status": "infeasible", "violations": {"a": {"amount": 0.5 * at, "unit": "m"}}}
    )
    # A diagnosis that did not converge, or a unit without a threshold, confirms nothing.
    big = {"a": {"amount": 1e3, "unit": "m"}}
    assert not confirmed_violation({"status": "Maximum_Iterations_Exceeded", "violations": big})
    assert not confirmed_violation(
        {"status": "infeasible", "violations": {"a": {"amount": 1e3, "unit": "furlong"}}}
    )


def test_mpc_is_flown_through_the_guidance_registry(base: optimize.Solution):
    # The MPC (about a CPU-second a flight) on a 2 x 1 grid: its latency is the campaign's fixed
    # budget, so the outcomes are the same on one worker or two.
    x = parse_axis("altitude_m=540:560:2")
    y = parse_axis("v_up_m_s=-123:-123:1")
    docs = [
        envelope_document(run_envelope(base, x, y, ("mpc",), workers=w, progress=False))
        for w in (1, 2)
    ]
    assert _comparable(docs[0]) == _comparable(docs[1])
    outcomes = docs[0]["outcome"]["mpc"][0]
    assert all(o != NO_PLAN and not o.startswith("error") for o in outcomes), outcomes
    assert docs[0]["counts"]["landed"]["mpc"] == 2  # both starts are within 10 m of the seed's
    assert parse_modes("mpc,tracking") == ("mpc", "tracking")
    assert parse_modes("none") == ()


# ------------------------------------------------------------------------------------------------
# The command
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--x", "altitude_m=1:2", "--y", "v_up_m_s=-1:0:2"], "--x: expected KEY=LO:HI:N"),
        (["--x", "altitude_m=300:500:2", "--y", "foo=1:2:2"], "--y: 'foo' is not an [initial]"),
        (
            ["--x", "altitude_m=300:500:2", "--y", "v_up_m_s=-1:0:2", "--modes", "hover"],
            "--modes: unknown mode 'hover'",
        ),
        (
            ["--x", "altitude_m=300:500:2", "--y", "v_up_m_s=-1:0:2", "--workers", "0"],
            "--workers: must be in [1, ",
        ),
    ],
)
def test_cli_errors_are_one_line(tmp_path: Path, capsys, argv: list[str], needle: str):
    code = main(["envelope", str(tmp_path), *argv])
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_cli_refuses_a_missing_folder(tmp_path: Path, capsys):
    code = main(
        ["envelope", str(tmp_path / "nope"), "--x", "altitude_m=3:5:2", "--y", "v_up_m_s=-1:0:2"]
    )
    assert code == 2
    assert "no such solution folder" in capsys.readouterr().err


def test_plan_clearance_sets_the_outline_and_approach_constraints():
    s = default_scenario()
    assert not s.constraints.ground_clearance  # the seed problem keeps only the CM above ground
    on = with_plan_clearance(s)
    assert on.constraints.ground_clearance
    assert on.constraints.approach_accel_m_s2 == CLEARANCE_APPROACH_ACCEL_M_S2
    # A folder that sets its own approach shape keeps it.
    own = dataclasses.replace(
        s, constraints=dataclasses.replace(on.constraints, approach_accel_m_s2=2.5)
    )
    assert with_plan_clearance(own).constraints.approach_accel_m_s2 == 2.5
    assert with_plan_clearance(on) == on


@pytest.mark.parametrize("fault", [MemoryError, OSError])
def test_a_machine_fault_is_no_point_result(base: optimize.Solution, monkeypatch, fault):
    # Memory running out or the OS failing a call ends the sweep (exit 6); a flight's or a
    # solve's own exception stays that point's recorded "error: ..." (docs/reliability.md).
    import starship_mj.envelope as envelope
    import starship_mj.sim

    def broken(*args, **kwargs):
        raise fault("the machine")

    scenario = base.scenario
    monkeypatch.setattr(starship_mj.sim, "fly", broken)
    with pytest.raises(EnvironmentFailure, match="the machine"):
        envelope.fly_point(base, scenario, ("tracking",))
    monkeypatch.setattr(envelope, "_climb", broken)
    with pytest.raises(EnvironmentFailure, match="the machine"):
        envelope.solve_point(scenario, None, None)

    def bug(*args, **kwargs):
        raise RuntimeError("a numerical breakdown")

    monkeypatch.setattr(starship_mj.sim, "fly", bug)
    assert envelope.fly_point(base, scenario, ("tracking",))["tracking"].startswith("error:")
    monkeypatch.setattr(envelope, "_climb", bug)
    assert envelope.solve_point(scenario, None, None)[0].status.startswith("error:")
