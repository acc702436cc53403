"""The MuJoCo model of the flown vehicle: MJCF + the scenario's mass, inertia and gravity.

``mjcf/scene.xml`` (the vehicle plus the ground) is the geometry. The physical numbers come from the
scenario (or a dispersed :class:`~starship_mj.physics.VehicleParams`) at load time and override the
file: body mass, pitch inertia, gravity; fluid density/viscosity are forced to zero because the
project applies its own aerodynamics through the force callback. The file is compiled once per
process; each flight gets an edited copy (:func:`load_model`, :func:`dispersed_copy`). The integrator is RK4 and the
timestep must divide the tracking layer's control period exactly.

Coordinates: ``qpos = (north, up, pitch)`` (joints ``slide_x``, ``slide_z``, ``pitch``), the pitch
hinge about world +Y so that its angle is the SPEC's ``phi``; the seed-ordered state is
``x = (r_up, r_north, v_up, v_north, phi, omega)``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from starship_mj.physics import VehicleParams

# 1/150 s: divides the 1/50 s control period (3 steps) and the 1/30 s video frame period (5 steps)
# exactly; RK4 at this step stays within ~0.25 mm / 1e-4 deg of DOP853 over the seed flight
# (tests/test_sim.py asserts 1 mm / 1e-3 deg) at ~1500 steps for a 10 s flight, which is what
# makes the replay ~150x faster than real time (bench/replay_speed.py). The MJCF's own 1/600 s is
# 4x the cost for no visible gain.
DEFAULT_TIMESTEP_S = 1.0 / 150.0
# Distance from the CM to the farthest collision point (nose tip 30 m, hull radius 4.5 m, plus
# the feet 20 m aft at 5 m radius): below this altitude contacts are possible, above it collision
# detection is switched off to save ~2 us per step.
CONTACT_RADIUS_M = 31.0
JOINT_NAMES = ("slide_x", "slide_z", "pitch")
VEHICLE_BODY = "vehicle"
FOOT_PREFIX = "leg_foot_"
HULL_PREFIX = "hull"
GROUND_GEOM = "ground"


def scene_xml_path() -> Path:
    """Path of ``mjcf/scene.xml`` (robust to ``mjcf`` being seen as a namespace package)."""
    import mjcf

    scene_path = getattr(mjcf, "scene_path", None)
    if scene_path is not None:
        return Path(scene_path())
    return Path(next(iter(mjcf.__path__))) / "scene.xml"


def timestep_divides(period_s: float, timestep_s: float) -> bool:
    """True when ``period_s`` is an integer multiple of ``timestep_s`` (to 1e-9 relative)."""
    ratio = period_s / timestep_s
    return round(ratio) >= 1 and abs(ratio - round(ratio)) < 1e-9 * max(1.0, ratio)


@dataclass(frozen=True)
class GeomIndex:
    """Geom ids used to classify contacts (from the compiled model)."""

    ground: int
    feet: frozenset[int]
    hull: frozenset[int]


def load_model(
    params: VehicleParams,
    timestep_s: float = DEFAULT_TIMESTEP_S,
    cm_offset_m: float = 0.0,
) -> mujoco.MjModel:
    """The scene with the flown vehicle's numbers: a fresh model, owned by the caller.

    The MJCF is compiled once per (gravity, timestep) and process (:func:`_base_model`); each call
    edits a copy of that compiled model (:func:`dispersed_copy`: ~0.5 ms instead of a ~15-30 ms
    recompile per dispersed vehicle). ``tests/test_sim.py`` checks that the edited model equals a
    freshly compiled one (:func:`compile_model`), array by array, and flies identically.

    Parameters
    ----------
    params : VehicleParams
        Mass (kg), pitch inertia (kg m^2) and gravity (m/s^2) override the MJCF's values.
    timestep_s : float
        RK4 timestep (s).
    cm_offset_m : float
        Centre of mass displacement along the long axis, towards the nose (m). The body origin
        stays at the CM (so ``qpos`` is still the CM), the geometry moves ``-cm_offset_m`` along
        the body axis: feet end up ``l_cm + cm_offset_m`` below the CM.
    """
    base = _base_model(float(params.gravity_m_s2), float(timestep_s))
    return dispersed_copy(
        base, float(params.mass_kg), float(params.pitch_inertia_kg_m2), float(cm_offset_m)
    )


@functools.lru_cache(maxsize=8)
def _base_model(gravity: float, timestep_s: float) -> mujoco.MjModel:
    """The MJCF as compiled with its own mass and inertia (never handed out: copied)."""
    spec = mujoco.MjSpec.from_file(str(scene_xml_path()))
    body = spec.body(VEHICLE_BODY)
    inertia = body.inertia
    return compile_model(float(body.mass), float(inertia[0]), gravity, timestep_s, 0.0)


def dispersed_copy(
    base: mujoco.MjModel, mass_kg: float, inertia_kg_m2: float, cm_offset_m: float
) -> mujoco.MjModel:
    """A copy of a compiled model with another vehicle mass, pitch inertia and CM offset.

    What the compiler would have produced from the edited MJCF: body mass and inertia; every
    geom, site and camera of the vehicle (MuJoCo has already turned ``fromto`` capsules into
    ``pos``/``quat``) and the vehicle's bounding-volume tree shifted by ``-cm_offset_m`` along the
    body axis; then ``mj_setConst`` recomputes the derived constants (subtree mass, ``dof_M0``,
    inverse weights, ``dof_length``, camera reference positions) and the mean mass/inertia
    statistics are set as the compiler sets them.
    """
    model = base.__copy__()
    bid = model.body(VEHICLE_BODY).id
    model.body_mass[bid] = mass_kg
    model.body_inertia[bid, 0] = inertia_kg_m2
    model.body_inertia[bid, 1] = inertia_kg_m2
    if cm_offset_m:
        model.geom_pos[model.geom_bodyid == bid, 2] -= cm_offset_m
        sites = model.site_bodyid == bid
        model.site_pos[sites, 2] -= cm_offset_m
        # A site at the body origin is flagged "same frame as the body"; moved, it is not.
        moved = sites & (model.site_sameframe == int(mujoco.mjtSameFrame.mjSAMEFRAME_BODY))
        model.site_sameframe[moved] = int(mujoco.mjtSameFrame.mjSAMEFRAME_BODYROT)
        model.cam_pos[model.cam_bodyid == bid, 2] -= cm_offset_m
        adr, num = int(model.body_bvhadr[bid]), int(model.body_bvhnum[bid])
        model.bvh_aabb[adr : adr + num, 2] -= cm_offset_m  # node centres, body frame
    mujoco.mj_setConst(model, mujoco.MjData(model))
    model.stat.meanmass = float(np.mean(model.body_mass[1:]))
    model.stat.meaninertia = float(np.mean(model.dof_M0))
    return model


def compile_model(
    mass_kg: float, inertia_kg_m2: float, gravity: float, timestep_s: float, cm_offset_m: float
) -> mujoco.MjModel:
    """Compile the scene from the MJCF with these numbers (the reference for :func:`load_model`)."""
    spec = mujoco.MjSpec.from_file(str(scene_xml_path()))
    spec.option.timestep = timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    spec.option.gravity = [0.0, 0.0, -gravity]
    spec.option.density = 0.0
    spec.option.viscosity = 0.0
    body = spec.body(VEHICLE_BODY)
    body.explicitinertial = True
    body.mass = mass_kg
    body.ipos = [0.0, 0.0, 0.0]
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    # Pitch is about body y; x gets the same value (axisymmetric); roll (z) keeps the file's.
    roll = float(body.inertia[2])
    body.inertia = [inertia_kg_m2, inertia_kg_m2, roll]
    if cm_offset_m:
        for element in (*body.geoms, *body.sites, *body.cameras):
            fromto = getattr(element, "fromto", None)
            if fromto is not None and not np.isnan(fromto[0]):  # capsules given by end points
                ends = list(fromto)
                ends[2] -= cm_offset_m
                ends[5] -= cm_offset_m
                element.fromto = ends
            else:
                pos = list(element.pos)
                pos[2] -= cm_offset_m
                element.pos = pos
    model = spec.compile()
    for i, name in enumerate(JOINT_NAMES):
        if model.joint(i).name != name:  # the MJCF contract (mjcf/starship.xml)
            raise RuntimeError(f"MJCF joint {i} is {model.joint(i).name!r}, expected {name!r}")
    return model


def geom_index(model: mujoco.MjModel) -> GeomIndex:
    """Ground, feet and hull geom ids of a model from :func:`load_model`."""
    names = [model.geom(i).name for i in range(model.ngeom)]
    return GeomIndex(
        ground=names.index(GROUND_GEOM),
        feet=frozenset(i for i, n in enumerate(names) if n.startswith(FOOT_PREFIX)),
        hull=frozenset(i for i, n in enumerate(names) if n.startswith(HULL_PREFIX)),
    )


def state_to_qpos_qvel(x: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Seed-ordered state (6,) -> ``qpos`` (3,) = (north, up, phi), ``qvel`` (3,)."""
    return (np.array([x[1], x[0], x[4]], dtype=float), np.array([x[3], x[2], x[5]], dtype=float))


def qpos_qvel_to_state(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """``qpos/qvel`` arrays (..., 3) -> seed-ordered states (..., 6)."""
    qpos = np.asarray(qpos, dtype=float)
    qvel = np.asarray(qvel, dtype=float)
    return np.stack(
        [qpos[..., 1], qpos[..., 0], qvel[..., 1], qvel[..., 0], qpos[..., 2], qvel[..., 2]], -1
    )


def vehicle_height_bound_m(up_m: float) -> float:
    """A lower bound of the clearance between any collision geom and the ground (m)."""
    return up_m - CONTACT_RADIUS_M


def profile_points(
    model: mujoco.MjModel, geom_ids: Sequence[int]
) -> tuple[tuple[float, float], ...]:
    """Pitch-plane outline of some vehicle geoms: ``(x_body, z_body)`` points (m).

    The corners of each geom's bounding box (exact for the box feet, a bound for the rest), in
    the vehicle body frame, reduced to the vertices of their convex hull in the body's x-z plane
    (the pitch plane). Over all attitudes, the lowest world point of those geoms is
    ``up + min(-x sin(phi) + z cos(phi))`` over the returned points (:func:`lowest_point_m`).
    """
    corners = []
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    for g in geom_ids:
        centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        mat = np.empty(9)
        mujoco.mju_quat2Mat(mat, model.geom_quat[g])
        local = centre + signs * half
        corners.append(model.geom_pos[g] + local @ mat.reshape(3, 3).T)
    pts = np.unique(np.concatenate(corners)[:, [0, 2]], axis=0)
    if len(pts) >= 3:
        import scipy.spatial

        pts = pts[scipy.spatial.ConvexHull(pts).vertices]
    return tuple((float(x), float(z)) for x, z in pts)


def lowest_point_m(up_m: float, phi: float, points: Sequence[tuple[float, float]]) -> float:
    """World altitude (m) of the lowest of ``points`` (from :func:`profile_points`)."""
    s, c = math.sin(phi), math.cos(phi)
    return up_m + min(z * c - x * s for x, z in points)
