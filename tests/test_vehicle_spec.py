"""The MuJoCo vehicle built from the geometry (starship_mj.vehicle_spec) vs the hand-written MJCF,
and the constants derived from it (starship_mj.sim.model.vehicle_outline)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from mjcf import scene_path
from starship_mj.geometry import VehicleGeometry, min_length_m
from starship_mj.sim.model import vehicle_outline
from starship_mj.vehicle_spec import compile_scene, ogive_vertices, scene_spec

SEED_MASS_KG, SEED_INERTIA_KG_M2, SEED_GRAVITY_M_S2 = 181000.0, 3.7708e7, 9.81
# Positions along the axis are written to the micrometre (starship_mj.vehicle_spec): the feet
# plane and the nose tip are that close to -cm_to_gimbal_m and length_m - cm_to_gimbal_m.
AXIAL_ROUNDING_M = 1e-6
# In-plane coordinates and mesh vertices are written to the millimetre.
PLANAR_ROUNDING_M = 1e-3
# Closed forms of the outline evaluated with the same numbers: only round-off between them.
CLOSED_FORM_TOL = 1e-9
SHORT = VehicleGeometry(length_m=40.0, diameter_m=7.2, cm_to_gimbal_m=15.0)
LONG = VehicleGeometry(length_m=60.0, diameter_m=9.0, cm_to_gimbal_m=24.0)


def _numeric_arrays(obj: object) -> dict[str, np.ndarray]:
    """Every public numeric array attribute of an MjModel (or one of its option structs)."""
    out = {}
    for name in dir(obj):
        if name.startswith("_"):
            continue
        value = getattr(obj, name, None)
        if isinstance(value, int | float) and not isinstance(value, bool):
            value = np.asarray(value)
        if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
            out[name] = value
    return out


def _structs(model: mujoco.MjModel) -> dict[str, dict[str, np.ndarray]]:
    """opt, stat and the visual settings (vis.global_, vis.quality, ...) as numeric arrays."""
    out = {"opt": _numeric_arrays(model.opt), "stat": _numeric_arrays(model.stat)}
    for name in dir(model.vis):
        part = getattr(model.vis, name)
        if not name.startswith("_") and not isinstance(part, type):  # instances, not classes
            out[f"vis.{name}"] = _numeric_arrays(part)
    return out


def test_the_seed_build_is_the_mjcf_model_in_every_numeric_array():
    from_xml = mujoco.MjModel.from_xml_path(str(scene_path()))
    built = compile_scene(
        scene_spec(VehicleGeometry(), SEED_MASS_KG, SEED_INERTIA_KG_M2, SEED_GRAVITY_M_S2)
    )
    expected, got = _numeric_arrays(from_xml), _numeric_arrays(built)
    assert len(expected) > 400 and expected.keys() == got.keys()
    for name, value in expected.items():  # nothing excluded: bit for bit, names included
        np.testing.assert_array_equal(got[name], value, err_msg=name)
    assert bytes(built.names) == bytes(from_xml.names)
    for struct, fields in _structs(from_xml).items():
        mine = _structs(built)[struct]
        assert fields and mine.keys() == fields.keys(), struct
        for name, value in fields.items():
            np.testing.assert_array_equal(mine[name], value, err_msg=f"{struct}.{name}")


def _vehicle_geoms(model: mujoco.MjModel, prefix: str) -> list[int]:
    body = model.body("vehicle").id
    return [
        g
        for g in range(model.ngeom)
        if model.geom_bodyid[g] == body and model.geom(g).name.startswith(prefix)
    ]


@pytest.mark.parametrize("geometry", [SHORT, LONG], ids=["short", "long"])
def test_a_built_vehicle_has_its_own_feet_nose_and_radius(geometry: VehicleGeometry):
    model = compile_scene(scene_spec(geometry, 1e5, 2e7, 9.81))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # qpos = 0: body frame = world frame
    feet = _vehicle_geoms(model, "leg_foot_")
    soles = [data.geom_xpos[g][2] - model.geom_size[g][2] for g in feet]
    np.testing.assert_allclose(soles, -geometry.cm_to_gimbal_m, atol=2 * AXIAL_ROUNDING_M)
    centres = np.hypot(data.geom_xpos[feet, 0], data.geom_xpos[feet, 1])
    np.testing.assert_allclose(centres, geometry.footprint_radius_m, atol=PLANAR_ROUNDING_M)
    nose = data.site_xpos[model.site("nose_site").id][2]
    assert nose == pytest.approx(geometry.nose_z_m, abs=AXIAL_ROUNDING_M)
    gimbal = data.site_xpos[model.site("gimbal_site").id][2]
    assert gimbal == pytest.approx(geometry.feet_z_m, abs=AXIAL_ROUNDING_M)
    tube = model.geom("hull_tube").id
    assert model.geom_size[tube][0] == pytest.approx(geometry.radius_m, abs=PLANAR_ROUNDING_M)
    # The hull spans exactly the vehicle: lowest collision point on the feet plane, the nose
    # mesh's top on the nose tip.
    outline = vehicle_outline(model)
    assert outline.feet_depth_m == pytest.approx(geometry.cm_to_gimbal_m, abs=2 * AXIAL_ROUNDING_M)
    assert max(z for _, z in outline.hull_points) == pytest.approx(
        geometry.nose_z_m, abs=PLANAR_ROUNDING_M + AXIAL_ROUNDING_M
    )
    assert model.body_mass[1] == 1e5 and model.body_inertia[1][1] == 2e7


def test_the_nose_is_a_tangent_ogive():
    # Tangent ogive of base radius R and length L: r(z) = sqrt(rho^2 - z^2) + R - rho with
    # rho = (R^2 + L^2) / (2 R); r(0) = R, r(L) = 0, dr/dz = 0 at the base (tangent to the tube).
    radius, length = 3.6, 7.2
    vertices = np.reshape(ogive_vertices(radius, length), (-1, 3))
    rho = (radius**2 + length**2) / (2 * radius)
    rings = vertices[:-1]
    r = np.hypot(rings[:, 0], rings[:, 1])
    expected = np.sqrt(rho**2 - rings[:, 2] ** 2) + radius - rho
    np.testing.assert_allclose(r, expected, atol=PLANAR_ROUNDING_M)
    np.testing.assert_array_equal(vertices[-1], [0.0, 0.0, length])


def test_the_seed_outline_gives_the_closed_form_contact_radius_and_tip_over_angle():
    outline = vehicle_outline(
        compile_scene(
            scene_spec(VehicleGeometry(), SEED_MASS_KG, SEED_INERTIA_KG_M2, SEED_GRAVITY_M_S2)
        )
    )
    # mjcf/starship.xml: feet centred at |x| = 4.330 m (four) and 0 (two), 0.45 m half-size boxes
    # yawed by their azimuth (written to 0.1 mrad); a sole's outer corner in the pitch plane is
    # 0.45 (|cos| + |sin|) further out, 20 m below the CM.
    feet = ((4.330, 0.5236), (0.0, 1.5708), (4.330, 2.6180), (4.330, 3.6652), (0.0, 4.7124),
            (4.330, 5.7596))  # fmt: skip
    pivot = max(x + 0.45 * (abs(math.cos(y)) + abs(math.sin(y))) for x, y in feet)
    assert outline.pivot_m == pytest.approx(pivot, abs=CLOSED_FORM_TOL)
    assert outline.feet_depth_m == pytest.approx(20.0, abs=CLOSED_FORM_TOL)
    assert outline.tip_over_deg == pytest.approx(math.degrees(math.atan(pivot / 20.0)), abs=1e-9)
    # The farthest collision point: the nose's bounding-box corner, radius 4.5 m at 30 m.
    assert outline.contact_radius_m == pytest.approx(math.hypot(4.5, 30.0), abs=CLOSED_FORM_TOL)
    assert outline.tip_over_lift_m == pytest.approx(math.hypot(20.0, pivot) - 20.0, abs=1e-9)


def test_the_derived_constants_scale_with_the_vehicle():
    seed, short = (
        vehicle_outline(compile_scene(scene_spec(g, 1e5, 2e7, 9.81)))
        for g in (VehicleGeometry(), SHORT)
    )
    # SHORT is the seed at 0.8 scale across (7.2 / 9) with its CM 15 m above the feet.
    assert short.pivot_m == pytest.approx(0.8 * seed.pivot_m, abs=2 * PLANAR_ROUNDING_M)
    assert short.feet_depth_m == pytest.approx(15.0, abs=2 * AXIAL_ROUNDING_M)
    assert short.tip_over_deg == pytest.approx(
        math.degrees(math.atan(short.pivot_m / 15.0)), abs=1e-9
    )
    nose_corner = math.hypot(SHORT.radius_m, SHORT.nose_z_m)
    assert short.contact_radius_m == pytest.approx(nose_corner, abs=2 * PLANAR_ROUNDING_M)


def test_the_tracking_camera_distance_follows_the_length():
    seed, long = (compile_scene(scene_spec(g, 1e5, 2e7, 9.81)) for g in (VehicleGeometry(), LONG))
    cam = seed.camera("tracking").id
    # Horizontal offsets scale with the length; the height is 28 m (seed) above the soles.
    np.testing.assert_allclose(long.cam_pos[cam][:2], 1.2 * seed.cam_pos[cam][:2], atol=1e-3)
    assert long.cam_pos[cam][2] == pytest.approx(-24.0 + 1.2 * 28.0, abs=1e-6)


def test_min_length_leaves_room_for_the_engine_section_nose_and_a_tube():
    for diameter in (4.0, 9.0, 12.0):
        g = VehicleGeometry(min_length_m(diameter), diameter, 0.4 * min_length_m(diameter))
        z0, z1 = g.tube_z_m
        assert z1 - z0 == pytest.approx(0.5 * diameter)  # MIN_TUBE_DIAMETERS of tube left


def test_every_valid_geometry_builds_with_feet_and_nose_in_place():
    """Random hulls across the range validation accepts (fixed seed): each compiles, its feet are
    the lowest collision points on the feet plane and the nose tip is the farthest ahead."""
    rng = np.random.default_rng(12)
    for _ in range(25):
        diameter = float(rng.uniform(1.0, 20.0))
        length = float(min_length_m(diameter) * rng.uniform(1.0, 8.0))
        cm = float(length * rng.uniform(0.02, 0.98))
        g = VehicleGeometry(length, diameter, cm)
        outline = vehicle_outline(compile_scene(scene_spec(g, 1e5, 1e7, 9.81)))
        assert outline.feet_depth_m == pytest.approx(cm, abs=2 * AXIAL_ROUNDING_M), g
        top = max(z for _, z in outline.hull_points)
        assert top == pytest.approx(g.nose_z_m, abs=PLANAR_ROUNDING_M + AXIAL_ROUNDING_M), g
        assert outline.contact_radius_m >= max(cm, length - cm)
        assert 0.0 < outline.tip_over_deg < 90.0


def test_the_geometry_rectangle_is_the_physics_one():
    """Scenario validation (geometry.lowest_corner_m) and the optimizer's ground-clearance
    constraint (physics.hull_corner_heights) see the same hull rectangle."""
    import dataclasses

    from starship_mj.physics import hull_corner_heights, params_from_scenario
    from starship_mj.scenario import default_scenario

    seed = default_scenario()
    rng = np.random.default_rng(3)
    for g in (VehicleGeometry(), SHORT, LONG):
        vehicle = dataclasses.replace(
            seed.vehicle,
            length_m=g.length_m,
            diameter_m=g.diameter_m,
            cm_to_gimbal_m=g.cm_to_gimbal_m,
        )
        params = params_from_scenario(dataclasses.replace(seed, vehicle=vehicle))
        for _ in range(20):
            up, phi = float(rng.uniform(0, 100)), float(rng.uniform(-math.pi, math.pi))
            physics = min(hull_corner_heights((up, 0.0, 0.0, 0.0, phi, 0.0), params))
            assert g.lowest_corner_m(up, phi) == pytest.approx(physics, abs=CLOSED_FORM_TOL)
