"""The viewer's API (``starship-mj serve``, SPEC section 5) against the command line it mirrors.

A real server on a free port in a thread; requests with urllib. Every comparison names both sides:
the API's answer and the CLI's ``solution.json`` / ``replay_<mode>.json`` / stderr line for the same
scenario.
"""

from __future__ import annotations

import http.client
import json
import shutil
import threading
import time
import tomllib
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from viewer_helpers import ViewerThread

from starship_mj import cli
from starship_mj.aero import default_table_path
from starship_mj.errors import EnvironmentFailure
from starship_mj.guidance import MODES, REPLAY_LATENCY
from starship_mj.scenario import (
    FILTERS,
    PRESETS,
    TURBULENCE_LEVELS,
    default_scenario,
    resolve_scenario_arg,
    scenario_to_dict,
    with_world,
    world_to_dict,
)
from starship_mj.viewer.documents import DRAWING_DIGITS, MAX_DRAWN_SAMPLES, drawing_list, drawn_rows
from starship_mj.viewer.session import Limits

# SPEC section 5 target: the API's seed t_final_s equals the CLI's to 1e-9 (same cold solve).
T_FINAL_AGREEMENT_S = 1e-9
# A warm-started answer is the optimum on the previous answer's (switch-aligned) mesh; a cold
# solve aligns the mesh to its own switches. They differ by the discretisation error: 8e-4 s in
# t_f measured for a 20 m shift of the start (docs/viewer.md), bounded here with margin.
WARM_VS_COLD_T_FINAL_S = 5e-3
WARM_VS_COLD_COST = 1e-3
# Drawn arrays carry 7 significant digits: 1e-5 s of a 10 s time axis (docs/viewer.md).
DRAWN_TIME_S = 1e-5
# A re-plan starts from the flown state at its instant (no sensors); the drawn flight is every
# third MuJoCo step, and the control instants (every third step at 50 Hz) are among them, so the
# comparison is exact up to the drawn rounding (7 digits: 1e-4 m of 550 m, 1e-5 m/s of 123 m/s).
REPLAN_START_ATOL = 1e-3


class Server(ViewerThread):
    """A viewer server in a thread, and requests to it."""

    def request(
        self, method: str, route: str, body: Any = None, headers: dict[str, str] | None = None
    ) -> tuple[int, dict[str, str], bytes]:
        data = None if body is None else (body if isinstance(body, bytes) else json.dumps(body))
        req = urllib.request.Request(
            self.url + route,
            data=data.encode() if isinstance(data, str) else data,
            method=method,
            headers={"Content-Type": "application/json", **(headers or {})},
        )
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, dict(r.headers), r.read()
        except urllib.error.HTTPError as exc:
            return exc.code, dict(exc.headers), exc.read()

    def post(self, route: str, body: Any) -> tuple[int, dict[str, Any]]:
        status, _, data = self.request("POST", route, body)
        return status, json.loads(data)


@pytest.fixture
def server() -> Iterator[Server]:
    s = Server()
    yield s
    s.close()


@pytest.fixture(scope="module")
def cli_seed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The seed solved and replayed (both modes) by the command line."""
    out = tmp_path_factory.mktemp("cli_seed")
    assert cli.main(["solve", "--out", str(out), "--no-plots"]) == 0
    for mode in ("open-loop", "tracking"):
        assert cli.main(["replay", str(out), "--mode", mode, "--no-plots"]) == 0
    return out


def _cli_error(tmp_path: Path, toml: str, capsys: pytest.CaptureFixture[str]) -> str:
    """The one line ``starship-mj solve --scenario`` prints for a scenario file."""
    path = tmp_path / "bad.toml"
    path.write_text(toml, encoding="utf-8")
    capsys.readouterr()
    assert cli.main(["solve", "--scenario", str(path), "--out", str(tmp_path / "o")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1
    return lines[0]


# -- the routes -------------------------------------------------------------------------------


def test_page_and_static_files(server: Server):
    status, headers, body = server.request("GET", "/")
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    assert b'src="/static/app.js"' in body
    for name, kind in (("app.js", "text/javascript"), ("style.css", "text/css")):
        status, headers, _ = server.request("GET", f"/static/{name}")
        assert status == 200 and headers["Content-Type"].startswith(kind)


@pytest.mark.parametrize("route", ["/static/../session.py", "/static/session.py", "/nothing"])
def test_no_other_file_is_served(server: Server, route: str):
    status, _, body = server.request("GET", route)
    assert status == 404 and "error" in json.loads(body)


def test_presets_come_from_the_library(server: Server):
    status, _, body = server.request("GET", "/api/presets")
    doc = json.loads(body)
    assert status == 200
    assert doc["presets"] == list(PRESETS) and doc["modes"] == list(MODES)
    assert "mpc" in doc["modes"]  # the guidance registry, not only the simulator's own laws
    assert doc["scenarios"]["seed"] == scenario_to_dict(default_scenario())
    assert doc["scenarios"]["realistic"] == scenario_to_dict(resolve_scenario_arg("realistic"))
    assert doc["choices"] == {
        "wind.turbulence": list(TURBULENCE_LEVELS),
        "sensors.filter": list(FILTERS),
    }


def test_seed_solve_equals_the_cli(server: Server, cli_seed: Path):
    status, doc = server.post("/api/solve", scenario_to_dict(default_scenario()))
    cli_doc = json.loads((cli_seed / "solution.json").read_text())
    assert status == 200 and doc["status"] == "optimal"
    assert abs(doc["t_final_s"] - cli_doc["t_final_s"]) <= T_FINAL_AGREEMENT_S
    assert doc["cost"] == pytest.approx(cli_doc["cost"], rel=1e-12, abs=0)
    for key in ("nodes", "iterations", "hamiltonian_max_abs", "audit"):
        assert doc[key] == cli_doc[key], key
    # The resolved scenario is the CLI's but for the server's cap on the solver's CPU time.
    assert doc["scenario"]["solver"].pop("max_cpu_s") == Limits().max_cpu_s
    cli_doc["scenario"]["solver"].pop("max_cpu_s")
    assert doc["scenario"] == cli_doc["scenario"]
    n = doc["nodes"]
    assert len(doc["time_s"]) == n + 1 and len(doc["state"]) == n + 1 and len(doc["control"]) == n


@pytest.mark.parametrize("mode", ["open-loop", "tracking"])
def test_flight_touchdown_equals_replay_bit_for_bit(server: Server, cli_seed: Path, mode: str):
    status, doc = server.post("/api/fly", {"scenario": {}, "mode": mode, "world": {}})
    replay = json.loads((cli_seed / f"replay_{mode}.json").read_text())
    assert status == 200
    assert doc["touchdown_state"] == replay["touchdown_state"]  # JSON floats round-trip exactly
    for key in ("touchdown_time_s", "outcome", "landed", "criteria", "first_contact"):
        assert doc[key] == replay[key], key
    assert doc["agreement_with_solve_ivp"] == replay["agreement_with_solve_ivp"]
    n = len(doc["time_s"])
    assert len(doc["state"]) == n and len(doc["throttle"]) == n and len(doc["gimbal_rad"]) == n


# A world with wind, actuator lags and rate limits, and noisy sensors with the EKF.
WORLD_TOML = """
[wind]
speed_m_s = 8.0
gust_m_s = 3.0
gust_start_s = 4.0
[actuators]
gimbal_rate_max_deg_s = 15.0
gimbal_time_constant_s = 0.05
latency_s = 0.02
[sensors]
altitude_m = 0.5
north_m = 1.0
velocity_m_s = 0.1
pitch_deg = 0.2
pitch_rate_deg_s = 0.1
filter = "ekf"
"""


@pytest.mark.parametrize("mode", ["open-loop", "tracking"])
def test_flight_in_a_world_equals_replay_with_that_world(
    server: Server, cli_seed: Path, tmp_path: Path, mode: str
):
    world_file = tmp_path / "world.toml"
    world_file.write_text(WORLD_TOML, encoding="utf-8")
    folder = tmp_path / "seed"
    shutil.copytree(cli_seed, folder)
    args = ["replay", str(folder), "--mode", mode, "--world", str(world_file), "--no-plots"]
    assert cli.main(args) == 0
    replay = json.loads((folder / f"replay_{mode}.json").read_text())
    world = tomllib.loads(WORLD_TOML)
    status, doc = server.post("/api/fly", {"scenario": {}, "mode": mode, "world": world})
    assert status == 200
    assert doc["touchdown_state"] == replay["touchdown_state"]
    assert doc["world"] == replay["world"]
    for key in ("outcome", "landed", "propellant_used_kg", "max_gimbal_rate_deg_s"):
        assert doc[key] == replay[key], key
    # Both modes are cross-checked here: open loop, and tracked through non-ideal actuators.
    assert doc["agreement_with_solve_ivp"] is not None
    assert doc["agreement_with_solve_ivp"] == replay["agreement_with_solve_ivp"]


def test_world_timing_off_the_step_grid_is_400_with_the_cli_line(
    server: Server, cli_seed: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    world_file = tmp_path / "world.toml"
    world_file.write_text("[actuators]\nlatency_s = 0.005\n", encoding="utf-8")
    folder = tmp_path / "seed"
    shutil.copytree(cli_seed, folder)
    capsys.readouterr()
    assert cli.main(["replay", str(folder), "--world", str(world_file), "--no-plots"]) == 2
    line = capsys.readouterr().err.strip()
    world = {"actuators": {"latency_s": 0.005}}
    status, doc = server.post("/api/fly", {"scenario": {}, "mode": "tracking", "world": world})
    assert status == 400 and doc["error"] == line


def test_fly_reuses_the_plan_it_solved(server: Server):
    body = scenario_to_dict(default_scenario())
    _, plan = server.post("/api/solve", body)
    _, flight = server.post("/api/fly", {"scenario": body, "mode": "tracking"})
    assert flight["viewer"]["cached"] is True
    assert flight["plan"] == {"t_final_s": plan["t_final_s"], "cost": plan["cost"]}


def test_neighbouring_solve_is_warm_started(server: Server):
    seed = scenario_to_dict(default_scenario())
    server.post("/api/solve", seed)
    shifted = {**seed, "initial": {**seed["initial"], "north_m": 20.0}}
    status, warm = server.post("/api/solve", shifted)
    assert status == 200 and warm["viewer"]["warm_started"] is True
    cold = Server()
    try:
        _, reference = cold.post("/api/solve", shifted)
    finally:
        cold.close()
    assert reference["viewer"]["warm_started"] is False
    assert abs(warm["t_final_s"] - reference["t_final_s"]) <= WARM_VS_COLD_T_FINAL_S
    assert warm["cost"] == pytest.approx(reference["cost"], rel=WARM_VS_COLD_COST)


def test_another_state_layout_is_solved_cold(server: Server):
    # The page switches from the seed to the realistic preset, whose plan burns propellant (a
    # 7th state): the seed's answer cannot warm-start it, so it is solved from its own guesses.
    realistic = scenario_to_dict(resolve_scenario_arg("realistic"))
    assert realistic["plan"]["knows_propellant"] is True
    assert server.post("/api/solve", {})[0] == 200
    status, doc = server.post("/api/solve", realistic)
    assert status == 200 and doc["viewer"]["warm_started"] is False
    status, doc = server.post("/api/solve", {"initial": {"north_m": 5.0}})  # and back
    assert status == 200 and doc["viewer"]["warm_started"] is False


def test_world_changes_the_flight_not_the_plan(server: Server):
    _, calm = server.post("/api/fly", {"scenario": {}, "mode": "tracking"})
    world = {"wind": {"speed_m_s": 12.0}}
    status, windy = server.post("/api/fly", {"scenario": {}, "mode": "tracking", "world": world})
    assert status == 200 and windy["viewer"]["cached"] is True
    assert windy["plan"] == calm["plan"]
    assert windy["world"]["wind"]["speed_m_s"] == 12.0
    assert windy["touchdown_state"] != calm["touchdown_state"]


def test_realistic_preset_flies_its_world(server: Server):
    realistic = json.loads(server.request("GET", "/api/presets")[2])["scenarios"]["realistic"]
    status, doc = server.post("/api/fly", {"scenario": realistic, "mode": "tracking"})
    assert status == 200
    assert doc["world"] == world_to_dict(resolve_scenario_arg("realistic"))
    n = len(doc["time_s"])
    assert len(doc["wind_m_s"]) == n and len(doc["estimate"]) == n  # sensors on: an EKF estimate
    assert len({round(w[1], 6) for w in doc["wind_m_s"]}) > 100  # turbulent, not a steady wind


# -- refused requests -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("raw", "toml"),
    [
        ({"vehicle": {"mass_kg": -1}}, "[vehicle]\nmass_kg = -1\n"),
        ({"vehicle": {"throttle_min": 0.9, "throttle_max": 0.5}},
         "[vehicle]\nthrottle_min = 0.9\nthrottle_max = 0.5\n"),
        ({"initial": {"altitud_m": 5}}, "[initial]\naltitud_m = 5\n"),
        ({"initial": {"north_m": "far"}}, '[initial]\nnorth_m = "far"\n'),
        ({"bogus": {}}, "[bogus]\n"),
        ({"wind": {"turbulence": "gale"}}, '[wind]\nturbulence = "gale"\n'),
    ],
)  # fmt: skip
def test_bad_scenario_is_400_with_the_cli_line(
    server: Server,
    raw: dict[str, Any],
    toml: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
):
    status, doc = server.post("/api/solve", raw)
    assert status == 400
    assert doc["error"] == _cli_error(tmp_path, toml, capsys)
    status, doc_fly = server.post("/api/fly", {"scenario": raw})
    assert status == 400 and doc_fly["error"] == doc["error"]


def test_bad_world_is_400_with_the_world_file_line(server: Server, tmp_path: Path):
    path = tmp_path / "world.toml"
    path.write_text("[wind]\nspeed_m_s = 1\n[vehicle]\nmass_kg = 1\n", encoding="utf-8")
    with pytest.raises(Exception) as exc:  # noqa: PT011 (the library's own message is the point)
        with_world(default_scenario(), path)
    world = {"wind": {"speed_m_s": 1}, "vehicle": {"mass_kg": 1}}
    status, doc = server.post("/api/fly", {"scenario": {}, "world": world})
    assert status == 400
    assert doc["error"] == f"starship-mj replay: error: {exc.value}"


def test_mpc_flies_through_the_guidance_registry(server: Server):
    # As `replay --mode mpc`: the MPC re-plans in flight, with the replay's latency model where
    # the scenario says "auto"; a scenario that names one gets it. Whether a measured re-plan is
    # adopted depends on the machine's load (a slow one is discarded), so only the checks that
    # do not read the clock fly the measured latency; the drawing checks fly the budget's.
    status, doc = server.post("/api/fly", {"scenario": {}, "mode": "mpc"})
    assert status == 200, doc
    assert doc["mode"] == "mpc"
    replan = doc["replan"]
    assert replan["latency"] == REPLAY_LATENCY
    assert replan["count"] >= 1 and replan["solve_ms_p50"] > 0.0
    status, doc = server.post(
        "/api/fly", {"scenario": {"mpc": {"latency": "budget"}}, "mode": "mpc"}
    )
    assert status == 200, doc
    replan = doc["replan"]
    assert replan["latency"] == "budget"
    # Every adopted re-plan, for drawing: in order, each taking effect after it was solved, its
    # nodes from that flight time on, starting at the flown state of that instant.
    replans = doc["replans"]
    assert len(replans) == replan["adopted"] > 0
    assert [r["effect_s"] for r in replans] == sorted(r["effect_s"] for r in replans)
    flown_t, flown_x = np.array(doc["time_s"]), np.array(doc["state"])
    for r in replans:
        t, x = np.array(r["time_s"]), np.array(r["state"])
        assert r["effect_s"] >= r["solved_at_s"] and x.shape == (len(t), 6)
        assert abs(t[0] - r["solved_at_s"]) <= DRAWN_TIME_S
        start = np.array([np.interp(r["solved_at_s"], flown_t, flown_x[:, i]) for i in range(6)])
        np.testing.assert_allclose(x[0], start, rtol=0, atol=REPLAN_START_ATOL)
    # Tracking answers carry no replan object: it is the MPC controller's own summary.
    status, doc = server.post("/api/fly", {"scenario": {}, "mode": "tracking"})
    assert status == 200 and "replan" not in doc


def test_bad_mode_and_unknown_key_are_400(server: Server):
    status, doc = server.post("/api/fly", {"scenario": {}, "mode": "autopilot"})
    assert status == 400 and "mode: must be one of" in doc["error"]
    status, doc = server.post("/api/fly", {"scenario": {}, "speed": 1})
    assert status == 400 and "speed: unknown key" in doc["error"]


def test_control_rate_off_the_step_grid_is_400(server: Server):
    # 7 Hz: a control period of 150/7 MuJoCo steps, which the tracking layer cannot hold to.
    status, doc = server.post("/api/fly", {"scenario": {"tracking": {"control_rate_hz": 7.0}}})
    assert status == 400
    assert doc["error"].startswith("starship-mj replay: error: tracking.control_rate_hz:")
    assert server.session.jobs_run == 0


def test_infeasible_start_is_422(server: Server):
    # Less thrust than weight (1.5 MN < 181 t * 9.81 m/s^2 = 1.78 MN): no landing exists. Few
    # iterations: quick to fail, and the diagnosis names the same violations.
    scenario = {"vehicle": {"max_thrust_n": 1.5e6}, "solver": {"max_iterations": 30}}
    status, doc = server.post("/api/solve", scenario)
    assert status == 422
    assert doc["error"].startswith("starship-mj solve: error: IPOPT did not converge")
    # The elastic diagnosis names what cannot be met, with its amount and unit (solve --elastic).
    diagnosis = doc["diagnosis"]
    assert diagnosis["status"] == "infeasible"
    assert diagnosis["violations"], diagnosis
    assert all(v["amount"] > 0 and v["unit"] for v in diagnosis["violations"].values())


@pytest.mark.parametrize("table", ["/etc/passwd", "my_table.csv", str(default_table_path())])
def test_table_path_is_refused(server: Server, table: str):
    status, doc = server.post("/api/solve", {"aero": {"table": table}})
    assert status == 400 and "aero.table: the viewer reads no file on the server" in doc["error"]


def test_table_as_text(server: Server):
    text = default_table_path().read_text(encoding="utf-8")
    status, doc = server.post("/api/solve", {"aero": {"table_csv": text}})
    status_seed, seed = server.post("/api/solve", {})
    assert status == 200 and status_seed == 200
    assert doc["scenario"]["aero"]["table"] == "request"  # no server path in the answer
    # The same coefficients as the default table: the same optimum (the first solve was cold).
    assert abs(doc["t_final_s"] - seed["t_final_s"]) <= WARM_VS_COLD_T_FINAL_S
    bad = text.replace("alpha_deg", "alpha")
    status, doc = server.post("/api/solve", {"aero": {"table_csv": bad}})
    assert status == 400
    assert doc["error"].startswith("starship-mj solve: error: aero.table_csv: missing column")


def test_oversized_body_is_413_unread():
    s = Server(Limits(max_body_bytes=1000, max_table_bytes=500))
    try:
        status, _, body = s.request("POST", "/api/solve", b"{" + b" " * 2000 + b"}")
        assert status == 413 and "larger than the limit of 1000 bytes" in json.loads(body)["error"]
        status, doc = s.post("/api/solve", {"aero": {"table_csv": "x" * 600}})
        assert status == 413 and "aero.table_csv: 600 bytes" in doc["error"]
        assert s.session.jobs_run == 0
    finally:
        s.close()


def test_malformed_requests(server: Server):
    status, _, body = server.request("POST", "/api/solve", b"{not json")
    assert status == 400 and "not valid JSON" in json.loads(body)["error"]
    status, _, body = server.request("POST", "/api/solve", b"{}", {"Content-Type": "text/plain"})
    assert status == 415
    status, _, _ = server.request("GET", "/", headers={"Host": "attacker.example:80"})
    assert status == 421
    conn = http.client.HTTPConnection(server.url.removeprefix("http://"), timeout=10)
    conn.putrequest("POST", "/api/solve")  # no Content-Length
    conn.putheader("Content-Type", "application/json")
    conn.endheaders()
    assert conn.getresponse().status == 411
    conn.close()


def test_a_bug_is_500_with_one_line(server: Server, monkeypatch: pytest.MonkeyPatch):
    def broken(body: Any, gone: Any = None) -> dict[str, Any]:
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(server.session, "solve", broken)
    status, doc = server.post("/api/solve", {})
    assert status == 500
    assert doc["error"] == "internal error (a bug): ZeroDivisionError: division by zero"


# -- one job at a time ------------------------------------------------------------------------


def test_busy_server_answers_503_after_the_wait():
    s = Server(Limits(queue_wait_s=0.2))
    try:
        with s.session._one_job():  # a job holds the slot (the same lock the requests take)
            status, headers, body = s.request("POST", "/api/solve", {})
        assert status == 503 and headers["Retry-After"] == "1"
        assert "busy" in json.loads(body)["error"]
        assert s.post("/api/solve", {})[0] == 200  # free again
    finally:
        s.close()


def test_concurrent_requests_run_one_at_a_time(server: Server):
    bodies = [{"initial": {"north_m": float(d)}} for d in (0, 10, 20, -10)]
    results: list[tuple[int, dict[str, Any]]] = [(0, {})] * len(bodies)

    def post(i: int) -> None:
        results[i] = server.post("/api/fly", {"scenario": bodies[i], "mode": "open-loop"})

    threads = [threading.Thread(target=post, args=(i,)) for i in range(len(bodies))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [r[0] for r in results] == [200] * len(bodies)
    assert server.session.max_concurrent_jobs == 1 and server.session.jobs_run == len(bodies)
    # Each answer is its own request's: the flown start is the request's north.
    assert [r[1]["initial_state"]["north_m"] for r in results] == [0.0, 10.0, 20.0, -10.0]


# -- the envelope (POST /api/envelope) ----------------------------------------------------------

# A 2 x 1 grid next to the seed, flown in one mode: small, the sweep's cost is the test's.
ENVELOPE_X = "altitude_m=540:560:2"
ENVELOPE_Y = "v_up_m_s=-123:-123:1"


def test_envelope_equals_the_cli(server: Server, cli_seed: Path, tmp_path: Path):
    folder = tmp_path / "seed"
    shutil.copytree(cli_seed, folder)
    args = ["envelope", str(folder), "--x", ENVELOPE_X, "--y", ENVELOPE_Y]
    assert cli.main([*args, "--modes", "tracking", "--no-plot", "--no-progress"]) == 0
    cli_doc = json.loads((folder / "envelope.json").read_text())
    body = {"scenario": {}, "x": ENVELOPE_X, "y": ENVELOPE_Y, "modes": ["tracking"]}
    status, doc = server.post("/api/envelope", body)
    assert status == 200, doc
    # The same sweep (the scenario solved cold, the same continuation): the same verdicts,
    # plans and flights, bit for bit.
    for key in ("x", "y", "feasible", "t_final_s", "cost", "landed", "outcome", "verdict"):
        assert doc[key] == cli_doc[key], key
    assert doc["viewer"]["worker_was_running"] is False
    # The worker stays up: the next envelope (the coarse grid, by default) starts at once.
    status, doc = server.post("/api/envelope", {"scenario": {}, "modes": []})
    assert status == 200 and doc["viewer"]["worker_was_running"] is True
    assert len(doc["x"]["values"]) == len(doc["y"]["values"]) == 5  # run's coarse 5 x 5
    assert doc["landed"] == {} and doc["counts"]["feasible"] >= 1


@pytest.mark.parametrize(
    ("body", "cli_args"),
    [
        ({"x": "bogus_m=1:2:3"}, ["--x", "bogus_m=1:2:3", "--y", ENVELOPE_Y]),
        ({"x": ENVELOPE_X, "y": "v_up_m_s=1:0:3"}, ["--x", ENVELOPE_X, "--y", "v_up_m_s=1:0:3"]),
        ({"x": ENVELOPE_X, "y": ENVELOPE_Y, "modes": ["warp"]},
         ["--x", ENVELOPE_X, "--y", ENVELOPE_Y, "--modes", "warp"]),
        ({"x": "altitude_m=-50:100:3", "y": ENVELOPE_Y},
         ["--x", "altitude_m=-50:100:3", "--y", ENVELOPE_Y]),
    ],
)  # fmt: skip
def test_bad_envelope_request_is_400_with_the_cli_line(
    server: Server,
    cli_seed: Path,
    body: dict[str, Any],
    cli_args: list[str],
    capsys: pytest.CaptureFixture[str],
):
    capsys.readouterr()
    assert cli.main(["envelope", str(cli_seed), *cli_args, "--no-progress"]) == 2
    # The CLI's --modes also takes "none"; the API's plans-only is an empty list instead.
    line = capsys.readouterr().err.strip().removesuffix("; or none to fly nothing")
    status, doc = server.post("/api/envelope", {"scenario": {}, **body})
    assert status == 400 and doc["error"] == line
    assert not server.session._envelopes.running  # refused before any work


def test_envelope_world_timing_off_the_step_grid_is_400_with_the_cli_line(
    server: Server, cli_seed: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    world_file = tmp_path / "world.toml"
    world_file.write_text("[actuators]\nlatency_s = 0.005\n", encoding="utf-8")
    capsys.readouterr()
    args = ["--x", ENVELOPE_X, "--y", ENVELOPE_Y, "--world", str(world_file), "--no-progress"]
    assert cli.main(["envelope", str(cli_seed), *args]) == 2
    line = capsys.readouterr().err.strip()
    assert "actuators.latency_s" in line
    body = {"scenario": {"actuators": {"latency_s": 0.005}}, "x": ENVELOPE_X, "y": ENVELOPE_Y}
    status, doc = server.post("/api/envelope", body)
    assert status == 400 and doc["error"] == line
    assert not server.session._envelopes.running  # refused before the sweep, not flown as errors


def test_envelope_bounds(server: Server):
    status, doc = server.post(
        "/api/envelope", {"x": "altitude_m=500:600:8", "y": "v_up_m_s=-130:-115:8"}
    )
    assert status == 400 and "at most 49 points" in doc["error"] and "8 x 8" in doc["error"]
    status, doc = server.post("/api/envelope", {"scenario": {}, "speed": 1})
    assert status == 400 and "speed: unknown key" in doc["error"]
    # One envelope at a time: a second one while the slot is held is answered 503 at once.
    assert server.session._envelopes.try_acquire()
    try:
        status, doc = server.post("/api/envelope", {"x": ENVELOPE_X, "y": ENVELOPE_Y})
    finally:
        server.session._envelopes.release()
    assert status == 503 and "another envelope" in doc["error"]


def test_envelope_over_its_deadline_is_503_and_the_worker_stopped():
    s = Server(Limits(envelope_s=0.2))  # far less than the worker's start alone
    try:
        body = {"x": ENVELOPE_X, "y": ENVELOPE_Y, "modes": ["tracking"]}
        status, doc = s.post("/api/envelope", body)
        assert status == 503 and "did not finish within 0.2 s" in doc["error"]
        assert not s.session._envelopes.running
    finally:
        s.close()


def test_envelope_of_an_infeasible_start_is_422(server: Server):
    # Less thrust than weight (as test_infeasible_start_is_422), few iterations: quick to fail.
    scenario = {"vehicle": {"max_thrust_n": 1.5e6}, "solver": {"max_iterations": 30}}
    status, doc = server.post(
        "/api/envelope", {"scenario": scenario, "x": ENVELOPE_X, "y": ENVELOPE_Y, "modes": []}
    )
    assert status == 422
    assert doc["error"].startswith("starship-mj envelope: error: the scenario's own start has no")


# -- what an answer carries for drawing ---------------------------------------------------------


def test_drawn_samples_keep_the_ends_and_the_bound():
    for n in (1, 2, 599, 600, 601, 1700, 5000):
        rows = drawn_rows(n)
        assert rows[0] == 0 and rows[-1] == n - 1 and len(rows) <= MAX_DRAWN_SAMPLES + 1
        assert np.all(np.diff(rows) > 0)


def test_drawing_lists_round_each_column_to_its_digits():
    rng = np.random.default_rng(0)
    values = np.column_stack([rng.uniform(0, 600, 50), rng.uniform(-1.7, 1.7, 50), np.zeros(50)])
    drawn = np.array(drawing_list(values))
    # Per column: within half a unit of the 7th significant digit of its largest magnitude.
    largest = np.max(np.abs(values), axis=0)
    unit = 10.0 ** (np.floor(np.log10(np.where(largest > 0, largest, 1.0))) - (DRAWING_DIGITS - 1))
    assert np.all(np.abs(drawn - values) <= 0.5 * unit + 1e-12)
    assert np.all(drawn[:, 2] == 0.0)
    assert drawing_list(np.array([1.0, np.nan])) == [1.0, None]


def test_a_request_whose_client_hung_up_is_not_run(server: Server):
    # The page drops a stale flight by aborting its request; one that waited for the job slot
    # meanwhile must not then run (it would delay the next change's solve by a whole flight).
    body = json.dumps({"scenario": {}, "mode": "tracking"}).encode()
    with server.session._one_job():  # a job holds the slot while the client hangs up
        conn = http.client.HTTPConnection(server.url.removeprefix("http://"), timeout=10)
        conn.request("POST", "/api/fly", body, {"Content-Type": "application/json"})
        conn.close()
        time.sleep(0.3)  # the server has read the request and waits for the slot
    deadline = time.monotonic() + 10.0
    while server.session.jobs_dropped == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.session.jobs_dropped == 1
    assert server.session.jobs_run == 1  # only the test's own hold of the slot
    status, doc = server.post("/api/fly", {"scenario": {}, "mode": "tracking"})
    assert status == 200 and server.session.jobs_run == 2  # a live client's request runs


@pytest.mark.parametrize(
    ("fault", "line"),
    [
        (EnvironmentFailure("compiling ekf_step with cc failed (exit 1)"), "starship-mj solve:"),
        (MemoryError(), "starship-mj serve: error: the environment failed POST /api/solve"),
    ],
)
def test_the_machine_failing_a_solve_is_503_not_the_requests_fault(
    server: Server, monkeypatch: pytest.MonkeyPatch, fault: BaseException, line: str
):
    # What the command line exits 6 for is not a bad request (400) nor a bug (500).
    import optimize

    def failing(*args: Any, **kwargs: Any) -> Any:
        raise fault

    monkeypatch.setattr(optimize, "solve", failing)
    status, doc = server.post("/api/solve", {"initial": {"altitude_m": 577.0}})
    assert status == 503, doc
    assert doc["error"].startswith(line), doc
