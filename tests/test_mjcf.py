"""The MJCF vehicle and scene: structure, naming, geometry and a passive landing on the legs."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from mjcf import landing_site_path, scene_path, vehicle_path

FEET_PLANE_TOL_M = 0.03  # feet soles on body z = -20 "within a few cm" (the brief)
NOSE_TOL_M = 0.05  # nose tip at body z = +30; the mesh tip vertex is exact, allow rounding
SETTLE_PENETRATION_MAX_M = 0.1  # the brief: no sinking deeper than 0.1 m
L_CM_M = 20.0  # SPEC: gimbal / feet plane l_cm below the centre of mass

NAMED_TAGS = ("body", "geom", "joint", "site", "camera", "light", "material", "texture", "mesh")


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(scene_path()))


def test_scene_compiles_with_three_dofs(model: mujoco.MjModel) -> None:
    assert model.nq == 3 and model.nv == 3
    assert model.body("vehicle").id == 1


def test_joint_names_order_types_axes(model: mujoco.MjModel) -> None:
    names = [model.joint(i).name for i in range(model.njnt)]
    assert names == ["slide_x", "slide_z", "pitch"]
    slide, hinge = mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE
    assert list(model.jnt_type) == [slide, slide, hinge]
    np.testing.assert_array_equal(model.jnt_axis, [[1, 0, 0], [0, 0, 1], [0, 1, 0]])
    assert list(model.jnt_qposadr) == [0, 1, 2]


def test_pitch_convention_matches_spec(model: mujoco.MjModel) -> None:
    """Hinge angle theta puts the nose at world (X, Z) = (sin theta, cos theta) from the CM."""
    data = mujoco.MjData(model)
    for theta in (0.0, -math.pi / 2, 0.3):
        data.qpos[:] = [5.0, 100.0, theta]
        mujoco.mj_kinematics(model, data)
        nose = data.site_xpos[model.site("nose_site").id]
        np.testing.assert_allclose(
            nose, [5.0 + 30 * math.sin(theta), 0.0, 100.0 + 30 * math.cos(theta)], atol=1e-9
        )


@pytest.mark.parametrize(
    "path", [scene_path(), landing_site_path(), vehicle_path()], ids=["scene", "site", "vehicle"]
)
def test_every_element_named_snake_case(path) -> None:
    root = ET.parse(path).getroot()
    in_defaults = {id(el) for d in root.iter("default") for el in d.iter()}
    for tag in NAMED_TAGS:
        for el in root.iter(tag):
            if id(el) in in_defaults:  # <default> templates are not model elements
                continue
            name = el.get("name")
            assert name, f"{path.name}: <{tag}> without a name: {ET.tostring(el)[:80]!r}"
            assert name == name.lower() and " " not in name and "-" not in name, name


def test_option_density_viscosity_timestep(model: mujoco.MjModel) -> None:
    assert model.opt.density == 0.0 and model.opt.viscosity == 0.0
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert model.opt.timestep == pytest.approx(1.0 / 600.0, rel=1e-12)
    np.testing.assert_allclose(model.opt.gravity, [0, 0, -9.81])
    assert model.camera("tracking").id >= 0 and model.camera("wide").id >= 0


def test_inertial_matches_seed(model: mujoco.MjModel) -> None:
    body = model.body("vehicle").id
    assert model.body_mass[body] == pytest.approx(181000.0)
    assert model.body_inertia[body][1] == pytest.approx(3.7708e7)
    np.testing.assert_allclose(model.body_ipos[body], 0.0)


def _world_z_extent(model: mujoco.MjModel, data: mujoco.MjData, gid: int) -> tuple[float, float]:
    """Lowest and highest world z of geom ``gid`` (boxes and meshes by their corners/vertices)."""
    pos, mat = data.geom_xpos[gid], data.geom_xmat[gid].reshape(3, 3)
    if model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_MESH:
        mid = model.geom_dataid[gid]
        start, count = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        pts = model.mesh_vert[start : start + count] @ mat.T + pos
        return float(pts[:, 2].min()), float(pts[:, 2].max())
    if model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_BOX:
        half = model.geom_size[gid]
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        pts = (corners * half) @ mat.T + pos
        return float(pts[:, 2].min()), float(pts[:, 2].max())
    if model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_CYLINDER:
        radius, half = model.geom_size[gid][:2]
        az = abs(mat[2, 2])  # z component of the cylinder axis
        ext = az * half + radius * math.sqrt(max(0.0, 1.0 - az * az))
        return float(pos[2] - ext), float(pos[2] + ext)
    r = model.geom_rbound[gid]  # spheres (exact) and anything else (conservative)
    return float(pos[2] - r), float(pos[2] + r)


def test_feet_lowest_nose_highest(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # qpos = 0: body frame = world frame
    body = model.body("vehicle").id
    vehicle = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body]
    feet = [g for g in vehicle if model.geom(g).name.startswith("leg_foot")]
    hull = [g for g in vehicle if model.geom(g).name.startswith("hull")]
    assert len(feet) >= 4 and len(hull) >= 1
    feet_low = [_world_z_extent(model, data, g)[0] for g in feet]
    np.testing.assert_allclose(feet_low, -L_CM_M, atol=FEET_PLANE_TOL_M)
    others_low = [
        _world_z_extent(model, data, g)[0]
        for g in vehicle
        if g not in feet and model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE
    ]
    assert min(others_low) > -L_CM_M + 0.1, "something hangs below the feet"
    top = max(_world_z_extent(model, data, g)[1] for g in hull)
    assert top == pytest.approx(30.0, abs=NOSE_TOL_M)
    # Only feet and hull collide; everything else on the vehicle is visual.
    for g in vehicle:
        collides = model.geom_contype[g] or model.geom_conaffinity[g]
        name = model.geom(g).name
        assert bool(collides) == (name.startswith("leg_foot") or name.startswith("hull")), name


def test_upright_drop_settles_on_legs(model: mujoco.MjModel) -> None:
    """Dropped upright from 1 m with no applied force: rests on the feet, no tip-over."""
    data = mujoco.MjData(model)
    data.qpos[:] = [0.0, L_CM_M + 1.0, 0.0]
    ground = model.geom("ground").id
    min_alt = np.inf
    for _ in range(int(3.0 / model.opt.timestep)):
        data.qfrc_applied[:] = 0.0
        mujoco.mj_step(model, data)
        min_alt = min(min_alt, data.qpos[1])
    assert L_CM_M - min_alt < SETTLE_PENETRATION_MAX_M
    assert abs(data.qpos[1] - L_CM_M) < 0.01
    assert abs(data.qpos[2]) < 1e-3 and np.all(np.abs(data.qvel) < 1e-3)
    touching = set()
    for c in data.contact[: data.ncon]:
        other = c.geom2 if c.geom1 == ground else c.geom1
        touching.add(model.geom(other).name)
    assert touching and all(n.startswith("leg_foot") for n in touching), touching


def test_five_m_s_touchdown_does_not_bounce(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    data.qpos[:] = [0.0, L_CM_M + 1e-3, 0.0]
    data.qvel[:] = [0.0, -5.0, 0.0]
    alts = []
    for _ in range(int(1.5 / model.opt.timestep)):
        mujoco.mj_step(model, data)
        alts.append(data.qpos[1])
    alts = np.array(alts)
    assert L_CM_M - alts.min() < SETTLE_PENETRATION_MAX_M
    assert alts[np.argmin(alts) :].max() < L_CM_M + 0.01, "lifted off after touchdown"
