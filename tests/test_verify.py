"""solve_ivp re-propagation of the optimal controls (collocation vs solve_ivp, DOP853)."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from starship_mj.cli import main
from starship_mj.results import save_solution
from starship_mj.verify import INTERPOLATIONS, propagate, state_errors, verify_solution

# Re-propagation targets at 100 nodes with the transcription's own control interpolant: a tenth
# of `starship-mj verify`'s default tolerances (starship_mj/verify.py).
FINAL_POSITION_TARGET_M = 1e-3
FINAL_PITCH_TARGET_DEG = 1e-3


@pytest.fixture(scope="module")
def verified(seed_solution, seed_params):
    return verify_solution(seed_solution.trajectory, seed_params)


def test_consistent_interpolant_meets_the_target(verified):
    doc, _ = verified
    assert doc["interpolation"] == "consistent"
    assert doc["final_position_error_m"] <= FINAL_POSITION_TARGET_M
    assert doc["final_pitch_error_deg"] <= FINAL_PITCH_TARGET_DEG
    assert set(doc["final_state_error"]) == {"r_up", "r_north", "v_up", "v_north", "phi", "omega"}


def test_seed_linear_interpolation_is_measurably_worse_and_zoh_worse_still(verified):
    by = verified[0]["by_interpolation"]
    for key in ("max_position_error_m", "max_pitch_error_deg", "final_position_error_m"):
        # "Measurably": at least ten times worse, in the order the interpolants' accuracy predicts.
        assert 10 * by["consistent"][key] < by["linear"][key] < by["zoh"][key], key


def test_propagation_is_independent_of_the_integrator_tolerance(seed_solution, seed_params):
    # If a looser DOP853 gives the same answer to << 1 mm, the errors above are the transcription's.
    tight = propagate(seed_solution.trajectory, seed_params)
    loose = propagate(seed_solution.trajectory, seed_params, rtol=1e-9, atol=1e-8)
    t = seed_solution.trajectory.time_s
    assert np.max(np.abs(tight(t)[:, :2] - loose(t)[:, :2])) < 1e-5


def test_propagation_of_a_known_ballistic_flight_is_exact(seed_solution, seed_params):
    # No air, zero throttle: a parabola and constant pitch rate, known in closed form.
    import dataclasses

    p = dataclasses.replace(seed_params, air_density_kg_m3=0.0, max_thrust_n=0.0)
    x0 = np.array([550.0, 3.0, -20.0, 4.0, -1.0, 0.3])
    prop = propagate(seed_solution.trajectory, p, x0=x0, interpolation="zoh")
    t = seed_solution.trajectory.t_final_s
    expected = [550 - 20 * t - 0.5 * p.gravity_m_s2 * t**2, 3 + 4 * t, -20 - p.gravity_m_s2 * t,
                4.0, -1 + 0.3 * t, 0.3]  # fmt: skip
    np.testing.assert_allclose(prop(t), expected, rtol=1e-9, atol=1e-8)


def test_unknown_interpolation_is_rejected(seed_solution, seed_params):
    with pytest.raises(ValueError, match="interpolation must be one of"):
        propagate(seed_solution.trajectory, seed_params, interpolation="spline")


def _write_folder(solution, folder: Path) -> Path:
    save_solution(folder, solution.trajectory, solution.summary(), solution.extra_arrays())
    return folder


def _cli(capsys, *args: str) -> subprocess.CompletedProcess[str]:
    """``starship-mj ARGS`` in this process: the command's own code and exit code, without a
    fresh interpreter importing the engines again (``python -m starship_mj``: test_packaging)."""
    code = main(list(args))
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(list(args), code, out, err)


def test_cli_writes_verify_json_and_fails_with_exit_4_on_tight_tolerance(
    seed_solution, tmp_path, capsys
):
    folder = _write_folder(seed_solution, tmp_path / "sol")
    ok = _cli(capsys, "verify", str(folder))
    assert ok.returncode == 0, ok.stderr
    doc = json.loads((folder / "verify.json").read_text())
    for key in ("interpolation", "final_state_error", "max_position_error_m",
                "max_velocity_error_m_s", "max_pitch_error_deg"):  # fmt: skip
        assert key in doc
    assert set(doc["by_interpolation"]) == set(INTERPOLATIONS)
    assert (folder / "verify_states.png").stat().st_size > 10_000
    strict = _cli(capsys, "verify", str(folder), "--tolerance", "1e-9",
                  "--interpolation", "consistent", "--no-plot")  # fmt: skip
    assert strict.returncode == 4
    assert len(strict.stderr.strip().splitlines()) == 1 and "exceeds tolerance" in strict.stderr
    assert json.loads((folder / "verify.json").read_text())["passed"] is False


def test_cli_rejects_a_corrupt_solution_folder(seed_solution, tmp_path, capsys):
    folder = _write_folder(seed_solution, tmp_path / "sol")
    (folder / "solution.npz").write_bytes(b"not a zip")
    proc = _cli(capsys, "verify", str(folder))
    assert proc.returncode == 2 and "corrupt" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_state_errors_report_pitch_in_degrees(seed_solution, seed_params):
    prop = propagate(seed_solution.trajectory, seed_params, interpolation="linear")
    figs = state_errors(seed_solution.trajectory, prop)
    assert figs["final_pitch_error_deg"] == pytest.approx(
        abs(math.degrees(figs["final_state_error"]["phi"]))
    )
