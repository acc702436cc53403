"""MuJoCo flight (starship_mj.sim): model, force callback, open loop vs solve_ivp, touchdown.

Cross-checks name both sides: MuJoCo (RK4, force callback) vs solve_ivp (DOP853, the same
control polynomials, starship_mj.verify.propagate) vs the physics module's derivative.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import mujoco
import numpy as np
import pytest
from flight_tolerances import AGREEMENT_PITCH_DEG, AGREEMENT_POSITION_M

from starship_mj.geometry import VehicleGeometry
from starship_mj.physics import params_from_scenario, rhs
from starship_mj.scenario import default_scenario
from starship_mj.sim import design_tracking, fly
from starship_mj.sim.callback import force_callback
from starship_mj.sim.model import (
    DEFAULT_TIMESTEP_S,
    JOINT_NAMES,
    geom_index,
    load_model,
    state_to_qpos_qvel,
)
from starship_mj.sim.replay import stage_feedforward

# mj_forward's qacc vs physics.rhs: the same floating-point formula, divided by the same mass;
# only summation order differs (~1e-15 relative).
ACCELERATION_RTOL = 1e-9
# The terminal law aims at 0.75 m/s; 1 m/s is half the 2 m/s criterion, the "gentle" margin.
GENTLE_TOUCHDOWN_M_S = 1.0
SEED_GEOMETRY = VehicleGeometry()  # 50 m x 9 m, CM 20 m above the feet
# SPEC section 3's perturbed start used throughout the issue.
PERTURBED = {"north_m": 15.0, "v_up_m_s": -3.0, "pitch_deg": 3.0}


@pytest.fixture(scope="module")
def scenario():
    return default_scenario()


@pytest.fixture(scope="module")
def params(scenario):
    return params_from_scenario(scenario)


@pytest.fixture(scope="module")
def reference(seed_solution):
    return seed_solution.trajectory  # the default scenario's plan, solved once per session


@pytest.fixture(scope="module")
def gains(reference, scenario, params):
    return design_tracking(reference, scenario, params)


@pytest.fixture(scope="module")
def perturbed_x0(reference):
    x0 = reference.state[0].copy()
    x0[1] += PERTURBED["north_m"]
    x0[2] += PERTURBED["v_up_m_s"]
    x0[4] += math.radians(PERTURBED["pitch_deg"])
    return x0


@pytest.fixture(scope="module")
def flights(reference, scenario, gains, perturbed_x0):
    out = {}
    for mode in ("open-loop", "tracking"):
        out[mode, "nominal"] = fly(reference, scenario, mode, gains=gains)
        out[mode, "perturbed"] = fly(
            reference, scenario, mode, gains=gains, initial_state=perturbed_x0
        )
    return out


# --- compiled model ------------------------------------------------------------------------------


def test_compiled_model_takes_mass_inertia_gravity_from_the_scenario(scenario):
    changed = dataclasses.replace(
        scenario,
        vehicle=dataclasses.replace(scenario.vehicle, mass_kg=150e3, pitch_inertia_kg_m2=3.1e7),
        environment=dataclasses.replace(scenario.environment, gravity_m_s2=9.7),
    )
    for sc in (scenario, changed):
        p = params_from_scenario(sc)
        model = load_model(sc.vehicle.geometry, p)
        body = model.body("vehicle").id
        assert model.body_mass[body] == sc.vehicle.mass_kg
        assert model.body_inertia[body][1] == sc.vehicle.pitch_inertia_kg_m2  # pitch about +Y
        np.testing.assert_array_equal(model.body_ipos[body], 0.0)  # origin at the CM
        np.testing.assert_array_equal(model.opt.gravity, [0.0, 0.0, -sc.environment.gravity_m_s2])
        assert model.opt.density == 0.0 and model.opt.viscosity == 0.0
        assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
        assert model.opt.timestep == DEFAULT_TIMESTEP_S
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        full_m = np.zeros((3, 3))
        mujoco.mj_fullM(model, data, full_m)
        np.testing.assert_allclose(
            full_m,
            np.diag([sc.vehicle.mass_kg, sc.vehicle.mass_kg, sc.vehicle.pitch_inertia_kg_m2]),
        )


def test_timestep_divides_control_and_video_periods():
    for period in (1 / 50, 1 / 30):
        ratio = period / DEFAULT_TIMESTEP_S
        assert abs(ratio - round(ratio)) < 1e-9


def test_joint_order_axes_and_dimensions(params):
    from starship_mj.sim.model import compile_model

    # The whole scene: load_model (the flights' scene) has no sites; it is checked against
    # compile_model(visual=False) array by array, and flies exactly as the whole scene (below).
    model = compile_model(
        SEED_GEOMETRY, params.mass_kg, params.pitch_inertia_kg_m2, params.gravity_m_s2,
        DEFAULT_TIMESTEP_S, 0.0,
    )  # fmt: skip
    assert model.nq == 3 and model.nv == 3
    assert tuple(model.joint(i).name for i in range(model.njnt)) == JOINT_NAMES
    slide, hinge = mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE
    assert [int(t) for t in model.jnt_type] == [slide, slide, hinge]
    np.testing.assert_array_equal(model.jnt_axis, [[1, 0, 0], [0, 0, 1], [0, 1, 0]])
    data = mujoco.MjData(model)
    # Upright at r_up = l_cm: every foot sole on the ground plane z = 0.
    data.qpos[:] = [0.0, params.cm_to_gimbal_m, 0.0]
    mujoco.mj_forward(model, data)
    geoms = geom_index(model)
    assert len(geoms.feet) == 6 and len(geoms.hull) >= 1
    for g in geoms.feet:
        sole = data.geom_xpos[g][2] - model.geom_size[g][2]
        assert sole == pytest.approx(0.0, abs=1e-9)
    # Nose tip 30 m above the CM (50 m long), hull radius 4.5 m (9 m diameter).
    nose = model.site("nose_site").id
    assert data.site_xpos[nose][2] - params.cm_to_gimbal_m == pytest.approx(30.0)
    tube = model.geom("hull_tube").id
    assert model.geom_size[tube][0] == pytest.approx(4.5)
    # Positive pitch moves the nose north (SPEC: nose along (cos phi, sin phi) in (up, north)).
    data.qpos[2] = 0.3
    mujoco.mj_forward(model, data)
    d = data.site_xpos[nose] - data.xpos[model.body("vehicle").id]
    np.testing.assert_allclose([d[0], d[2]], [30 * math.sin(0.3), 30 * math.cos(0.3)], atol=1e-9)


# --- force callback ------------------------------------------------------------------------------


def test_mj_forward_accelerations_equal_the_physics_derivative(params):
    model = load_model(SEED_GEOMETRY, params)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(7)
    u = [0.0, 0.0]
    with force_callback(model, data, params, lambda t, x: (u[0], u[1])) as sim:
        for _ in range(25):
            x = np.array([rng.uniform(60, 600), rng.uniform(-100, 100), rng.uniform(-130, 5),
                          rng.uniform(-30, 30), rng.uniform(-math.pi, math.pi),
                          rng.uniform(-1.0, 1.0)])  # fmt: skip
            u[:] = [rng.uniform(0.15, 1.0), rng.uniform(-0.2094, 0.2094)]
            data.qpos[:], data.qvel[:] = state_to_qpos_qvel(x)
            sim.forward()
            xdot = rhs(x, u, params)
            np.testing.assert_allclose(
                data.qacc, [xdot[3], xdot[2], xdot[5]], rtol=ACCELERATION_RTOL, atol=1e-12
            )


def test_callback_is_restored_after_a_replay_and_after_an_exception(reference, scenario, params):
    assert mujoco.get_mjcb_control() is None
    fly(reference, scenario, "open-loop", record=False)
    assert mujoco.get_mjcb_control() is None

    calls = []

    def previous(m, d):
        calls.append(1)

    mujoco.set_mjcb_control(previous)
    try:
        fly(reference, scenario, "open-loop", record=False)
        assert mujoco.get_mjcb_control() is previous
        model = load_model(SEED_GEOMETRY, params)
        data = mujoco.MjData(model)

        def broken(t, x):
            raise ZeroDivisionError("inside the callback")

        with pytest.raises(ZeroDivisionError, match="inside the callback"):
            with force_callback(model, data, params, broken) as sim:
                sim.step()
        assert mujoco.get_mjcb_control() is previous
        # Another MjData in the same process is passed on to the previous callback.
        with force_callback(model, data, params, lambda t, x: (0.5, 0.0)):
            other = mujoco.MjData(model)
            mujoco.mj_forward(model, other)
        assert calls
    finally:
        mujoco.set_mjcb_control(None)


def test_a_replay_that_raises_leaves_no_callback(reference, scenario, monkeypatch):
    import starship_mj.sim.replay as replay_module

    # The stage control is evaluated inside the (generated) callback: feed it a bad table.
    monkeypatch.setattr(
        replay_module, "_stage_feedforward_tables", lambda ref, dt: (["x"], ["x"], None, None)
    )
    with pytest.raises(TypeError, match="can't multiply"):
        fly(reference, scenario, "tracking", record=False, native=False)
    assert mujoco.get_mjcb_control() is None
    # The native path copies the table into C before it installs anything.
    with pytest.raises(ValueError, match="could not convert"):
        fly(reference, scenario, "tracking", record=False, native=True)
    assert mujoco.get_mjcb_control() is None


def test_an_unstable_flight_raises_instead_of_restarting(
    reference, scenario, params, tmp_path, monkeypatch
):
    # A NaN thrust: MuJoCo resets mjData to qpos = 0 and carries on; the flight must say so.
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to ./MUJOCO_LOG.TXT
    broken = dataclasses.replace(params, max_thrust_n=float("nan"))
    with pytest.raises(RuntimeError, match="unstable"):
        fly(reference, scenario, "open-loop", flown_params=broken, record=False)
    assert mujoco.get_mjcb_control() is None


def test_stage_feedforward_is_the_control_polynomial_away_from_segment_bounds(reference):
    dt = DEFAULT_TIMESTEP_S
    thr, gim = stage_feedforward(reference, dt)
    n = thr.size // 3
    t = (np.arange(n)[:, None] * dt + np.array([0, 0.5, 1.0]) * dt).ravel()
    bounds = reference.segment_bounds_s
    step_start = np.repeat(np.arange(n) * dt, 3)
    inside = np.searchsorted(bounds, step_start, "right") == np.searchsorted(
        bounds, step_start + dt, "left"
    )
    expected = reference.control_at(t[inside])
    np.testing.assert_allclose(thr[inside], expected[:, 0], atol=1e-12)
    np.testing.assert_allclose(gim[inside], expected[:, 1], atol=1e-12)


# --- flights -------------------------------------------------------------------------------------


def test_open_loop_mujoco_matches_solve_ivp(flights, reference, params):
    """MuJoCo (RK4 + callback) vs solve_ivp (DOP853), same controls, up to the first contact."""
    from starship_mj.commands.replay import solve_ivp_agreement

    for case in ("nominal", "perturbed"):
        result = flights["open-loop", case]
        agreement = solve_ivp_agreement(result, reference, params, result.states[0])
        assert agreement["max_position_difference_m"] <= AGREEMENT_POSITION_M, case
        assert agreement["max_pitch_difference_deg"] <= AGREEMENT_PITCH_DEG, case
        assert agreement["up_to_s"] > 0.6 * reference.t_final_s


def test_identical_runs_are_bit_identical(reference, scenario, gains, flights):
    again = fly(reference, scenario, "tracking", gains=gains)
    first = flights["tracking", "nominal"]
    for name in ("time_s", "qpos", "qvel", "throttle", "gimbal_rad"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))


def test_every_recorded_value_is_finite(flights):
    for result in flights.values():
        for name in ("time_s", "qpos", "qvel", "throttle", "gimbal_rad"):
            assert np.all(np.isfinite(getattr(result, name))), name
        assert math.isfinite(result.max_position_deviation_m)


def test_nominal_flight_lands_in_both_modes(flights, scenario):
    for mode in ("open-loop", "tracking"):
        r = flights[mode, "nominal"]
        assert r.outcome == "landed", (mode, r.detail)
        assert r.touchdown and r.landed and r.upright_after_settling and all(r.criteria.values())
        td = r.touchdown_state
        assert abs(td.v_up_m_s) <= scenario.touchdown.max_v_up_m_s
        assert abs(td.pitch_deg) <= scenario.touchdown.max_pitch_deg


def test_perturbed_start_lands_with_tracking_but_not_open_loop(flights):
    tracked = flights["tracking", "perturbed"]
    assert tracked.landed, tracked.detail
    # The terminal descent law keeps the touchdown gentle (docs/tracking.md).
    assert abs(tracked.touchdown_state.v_up_m_s) < GENTLE_TOUCHDOWN_M_S
    open_loop = flights["open-loop", "perturbed"]
    assert not open_loop.landed, open_loop.detail
    assert open_loop.outcome != "landed"


def test_tracking_switches_to_the_terminal_law_before_t_f(flights, reference):
    for case in ("nominal", "perturbed"):
        r = flights["tracking", case]
        assert r.terminal_phase_start_s is not None
        assert r.terminal_phase_start_s < reference.t_final_s


def test_no_touchdown_within_the_time_limit_is_reported(reference, scenario):
    r = fly(reference, scenario, "open-loop", time_limit_s=3.0, record=False)
    assert r.outcome == "no_touchdown" and not r.touchdown and not r.landed


def test_flight_record_conversion(flights, reference, scenario):
    from starship_mj.commands.render import flight_record

    record = flight_record(flights["tracking", "nominal"], reference, scenario.vehicle)
    assert record.qpos.shape[1] == 3 and record.reference_qpos.shape[1] == 3
    assert record.vehicle.geometry == SEED_GEOMETRY
    assert record.touchdown_time_s == flights["tracking", "nominal"].touchdown_time_s


# --- command line --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def solution_dir(tmp_path_factory, reference, scenario):
    from starship_mj.results import save_solution
    from starship_mj.scenario import scenario_to_dict

    folder = tmp_path_factory.mktemp("solution")
    save_solution(folder, reference, {"status": "optimal", "scenario": scenario_to_dict(scenario)})
    return folder


def test_replay_command_writes_the_spec_keys(solution_dir):
    from starship_mj.cli import main

    assert main(["replay", str(solution_dir), "--mode", "open-loop", "--no-plots"]) == 0
    doc = json.loads((solution_dir / "replay_open-loop.json").read_text())
    for key in ("mode", "touchdown", "touchdown_time_s", "touchdown_state", "landed",
                "max_position_deviation_m", "agreement_with_solve_ivp", "outcome"):  # fmt: skip
        assert key in doc, key
    assert set(doc["touchdown_state"]) >= {
        "v_up_m_s", "v_north_m_s", "north_m", "pitch_deg", "pitch_rate_deg_s"
    }  # fmt: skip
    assert doc["mode"] == "open-loop" and doc["landed"] is True
    assert doc["agreement_with_solve_ivp"]["max_position_difference_m"] <= AGREEMENT_POSITION_M
    with np.load(solution_dir / "replay_open-loop.npz", allow_pickle=False) as npz:
        assert {"time_s", "qpos", "qvel", "throttle", "gimbal_rad"} <= set(npz.files)


@pytest.mark.parametrize("bad", ["speed=3", "north_m=abc", "north_m", "pitch_deg=nan"])
def test_replay_command_rejects_bad_perturbations(solution_dir, bad, capsys):
    from starship_mj.cli import main

    assert main(["replay", str(solution_dir), "--perturb", bad]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--perturb" in err


# --- speed-ups that must not change the physics ---------------------------------------------------


def test_float_wrench_is_bit_identical_to_the_physics_wrench(params):
    from starship_mj.aero import AeroModel
    from starship_mj.physics import FLOAT_OPS, shifted_cm_wrench, wrench
    from starship_mj.sim.callback import float_wrench

    rng = np.random.default_rng(7)
    k = 4  # a user table with several harmonics in every column
    busy = AeroModel(rng.normal(size=(3, k + 1)), np.c_[np.zeros(3), rng.normal(size=(3, k))],
                     0.0, "random")  # fmt: skip
    for p in (params, dataclasses.replace(params, aero=busy, cm_to_gimbal_m=21.3)):
        for offset in (0.0, 0.83):
            w = float_wrench(p, offset)
            for _ in range(200):
                x = tuple(float(v) for v in rng.normal(size=6) * [100, 100, 60, 60, 3, 1])
                u = (float(rng.uniform(0.15, 1.0)), float(rng.uniform(-0.21, 0.21)))
                expected = shifted_cm_wrench(x, u, p, offset, FLOAT_OPS)
                assert w(x[2], x[3], x[4], *u) == expected
            assert w(0.0, 0.0, 0.0, 0.5, 0.0) == wrench((0, 0, 0.0, 0.0, 0.0, 0), (0.5, 0.0), p)[:3]


@pytest.mark.parametrize(
    ("geometry", "mass_scale", "offset"),
    [
        (SEED_GEOMETRY, 1.0, 0.0),
        (SEED_GEOMETRY, 1.04, 1.2),
        (SEED_GEOMETRY, 0.95, -1.4),
        (VehicleGeometry(40.0, 7.2, 15.0), 0.8, 0.7),  # another vehicle, built from its geometry
    ],
)
def test_edited_model_equals_a_freshly_compiled_one(params, geometry, mass_scale, offset):
    from starship_mj.sim.callback import force_callback
    from starship_mj.sim.model import compile_model

    p = dataclasses.replace(
        params,
        mass_kg=params.mass_kg * mass_scale,
        pitch_inertia_kg_m2=params.pitch_inertia_kg_m2 * mass_scale,
    )
    edited = load_model(geometry, p, DEFAULT_TIMESTEP_S, offset)
    fresh = compile_model(
        geometry, p.mass_kg, p.pitch_inertia_kg_m2, p.gravity_m_s2, DEFAULT_TIMESTEP_S, offset,
        visual=False,
    )  # fmt: skip
    body = fresh.body("vehicle").id
    assert edited.body_mass[body] == fresh.body_mass[body] == p.mass_kg
    np.testing.assert_array_equal(edited.body_inertia, fresh.body_inertia)
    compared = 0
    for name in dir(fresh):
        value = getattr(fresh, name, None)
        if (
            name.startswith("_")
            or not isinstance(value, np.ndarray)
            or value.dtype.kind not in "fiub"
        ):
            continue
        mine = getattr(edited, name)
        assert mine.shape == value.shape, name
        # fromto capsules: the compiler shifts the end points, the edit the centre (round-off).
        np.testing.assert_allclose(mine, value, rtol=0, atol=1e-12, err_msg=name)
        compared += 1
    assert compared > 100
    for sub in ("opt", "stat"):
        for name in dir(getattr(fresh, sub)):
            value = getattr(getattr(fresh, sub), name)
            if not name.startswith("_") and isinstance(value, float | int | np.ndarray):
                np.testing.assert_array_equal(getattr(getattr(edited, sub), name), value, name)

    # A short flight on each: thrust, aero, a hard touchdown on the legs and settling contacts.
    def run(model):
        data = mujoco.MjData(model)
        data.qpos[:] = (0.3, geometry.cm_to_gimbal_m + 1.5 + offset, 0.05)
        data.qvel[:] = (0.5, -3.0, 0.02)
        out = []
        with force_callback(model, data, p, lambda t, x: (0.2, 0.01), offset) as sim:
            for _ in range(300):
                sim.step()
                out.append(np.r_[data.qpos, data.qvel, data.ncon])
        return np.array(out)

    a, b = run(edited), run(fresh)
    assert a[:, -1].max() > 0  # the contacts were exercised
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_early_end_of_settling_keeps_the_verdict(reference, scenario, gains, perturbed_x0):
    for mode, x0 in (("tracking", None), ("open-loop", perturbed_x0), ("tracking", perturbed_x0)):
        full = fly(reference, scenario, mode, gains=gains, initial_state=x0, record=False,
                   stop_when_decided=False)  # fmt: skip
        short = fly(reference, scenario, mode, gains=gains, initial_state=x0, record=False)
        assert short.n_steps < full.n_steps, mode
        assert (short.outcome, short.upright_after_settling, short.touchdown_state) == (
            full.outcome, full.upright_after_settling, full.touchdown_state)  # fmt: skip


def test_terminal_law_measures_the_flown_legs_height(reference, scenario, gains):
    # CM 1.3 m towards the nose: the legs hang 1.3 m lower than the nominal l_cm says. The radar
    # altimeter sees it; the nominal-l_cm height would still command ~k * 1.3 m/s at contact.
    r = fly(reference, scenario, "tracking", gains=gains, cm_offset_m=1.3, record=False)
    assert r.landed, r.detail
    assert abs(r.touchdown_state.v_up_m_s) < GENTLE_TOUCHDOWN_M_S


def test_terminal_profile_aims_at_a_requested_touchdown_speed(scenario):
    from starship_mj.sim.tracking import TOUCHDOWN_SPEED_M_S, terminal_touchdown_speed_m_s

    assert terminal_touchdown_speed_m_s(scenario) == TOUCHDOWN_SPEED_M_S  # [final] v_up = 0
    faster = dataclasses.replace(scenario, final=dataclasses.replace(scenario.final, v_up_m_s=-1.2))
    assert terminal_touchdown_speed_m_s(faster) == 1.2


def test_a_lent_flight_model_flies_as_a_fresh_copy(seed_solution):
    """A case's flights share one model (sim.model.flight_model): the second gets the first's
    back with its options set again (the settling phase switched the integrator), and flies
    exactly as on a fresh copy."""
    from starship_mj.sim import model as model_module

    ref, scenario = seed_solution.trajectory, seed_solution.scenario
    first = fly(ref, scenario, "tracking")
    lent = model_module._SCRATCH.lent.model
    assert lent.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST  # left by settling
    again = fly(ref, scenario, "tracking")
    assert model_module._SCRATCH.lent.model is lent
    model_module._SCRATCH.lent = None  # the next flight copies afresh
    fresh = fly(ref, scenario, "tracking")
    assert model_module._SCRATCH.lent.model is not lent
    for flight in (again, fresh):
        for name in ("time_s", "qpos", "qvel", "throttle", "gimbal_rad"):
            np.testing.assert_array_equal(getattr(flight, name), getattr(first, name), name)


def _model_bytes(model: mujoco.MjModel) -> dict[str, bytes]:
    """Every array of a model and every field of its options and statistics, as bytes."""
    out = {}
    for name in dir(model):
        value = getattr(model, name, None)
        if not name.startswith("_") and isinstance(value, np.ndarray):
            out[name] = value.tobytes()
    for sub in ("opt", "stat"):
        for name in dir(getattr(model, sub)):
            value = getattr(getattr(model, sub), name)
            if not name.startswith("_") and isinstance(value, float | int | np.ndarray):
                out[f"{sub}.{name}"] = np.asarray(value).tobytes()
    return out


def test_the_thread_model_edited_in_place_equals_a_fresh_edit_after_any_vehicles(params):
    """sim.model.flight_model edits one model per thread in place, vehicle after vehicle: after
    each edit (a CM offset, none, a flight's toggled options) it holds exactly the bytes of
    dispersed_copy's new model for that vehicle."""
    from starship_mj.sim import model as model_module

    model_module._SCRATCH.lent = None
    base = model_module._base_model(SEED_GEOMETRY, params.gravity_m_s2, DEFAULT_TIMESTEP_S)
    vehicles = [(1.0, 1.0, 0.0), (1.04, 0.97, 1.2), (0.95, 1.02, -1.4), (0.95, 1.02, -1.4),
                (1.0, 1.0, 0.0), (1.01, 1.03, 0.3)]  # fmt: skip
    first = None
    for mass_scale, inertia_scale, offset in vehicles:
        p = dataclasses.replace(
            params,
            mass_kg=params.mass_kg * mass_scale,
            pitch_inertia_kg_m2=params.pitch_inertia_kg_m2 * inertia_scale,
        )
        lent = model_module.flight_model(SEED_GEOMETRY, p, DEFAULT_TIMESTEP_S, offset)
        first = lent if first is None else first
        assert lent is first  # one model, edited in place
        fresh = model_module.dispersed_copy(
            base, SEED_GEOMETRY, p.mass_kg, p.pitch_inertia_kg_m2, offset
        )
        mine, theirs = _model_bytes(lent), _model_bytes(fresh)
        assert mine.keys() == theirs.keys() and len(mine) > 100
        differ = [name for name in theirs if mine[name] != theirs[name]]
        assert not differ, (mass_scale, offset, differ)
        # What a flight leaves behind: the options it toggles (reset by the next call).
        lent.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        lent.opt.disableflags = 0


def test_flights_without_the_visual_geoms_equal_flights_with_them(seed_solution, monkeypatch):
    """Flights use the scene without its visual geoms (sim.model.compile_model, visual=False):
    every recorded array equals a flight's on the whole scene, bit for bit, through the
    touchdown and a full settling on contacts (landed, tipped over, CM offsets both ways)."""
    from starship_mj.sim import model as model_module

    ref, scenario = seed_solution.trajectory, seed_solution.scenario
    p = params_from_scenario(scenario)
    cases = [("tracking", None, 0.0), ("open-loop", PERTURBED, 0.9), ("tracking", PERTURBED, -1.1)]

    def flights() -> list[Any]:
        model_module._SCRATCH.lent = None
        out = []
        for mode, start, offset in cases:
            x0 = None
            if start is not None:
                x0 = np.array(ref.state[0], dtype=float)
                x0[1] += start["north_m"]
                x0[2] += start["v_up_m_s"]
                x0[4] += math.radians(start["pitch_deg"])
            r = fly(ref, scenario, mode, initial_state=x0, flown_params=p, cm_offset_m=offset,
                    stop_when_decided=False)  # fmt: skip
            out.append(r)
        return out

    lean = flights()
    lent = model_module._SCRATCH.lent.model
    assert lent.ngeom < 20 and lent.nsite == lent.ncam == lent.nlight == 0  # collisions alone
    compile_model = model_module.compile_model

    def whole(*args: Any, visual: bool = True) -> Any:  # the base model with every geom
        return compile_model(*args, visual=True)

    monkeypatch.setattr(model_module, "compile_model", whole)
    model_module._base_model.cache_clear()
    try:
        full = flights()
        assert model_module._SCRATCH.lent.model.ngeom > 30
    finally:
        model_module._base_model.cache_clear()
        model_module._SCRATCH.lent = None
    assert {r.outcome for r in lean} >= {"landed", "tipped_over"}
    for a, b in zip(lean, full, strict=True):
        assert (a.outcome, a.n_steps, a.upright_after_settling) == (
            b.outcome, b.n_steps, b.upright_after_settling)  # fmt: skip
        for name in ("qpos", "qvel", "throttle", "gimbal_rad"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
