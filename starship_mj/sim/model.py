"""The MuJoCo model of the flown vehicle, built from the scenario's geometry and numbers.

:mod:`starship_mj.vehicle_spec` builds the scene (the landing site plus the vehicle laid out by
the scenario's ``length_m``, ``diameter_m`` and ``cm_to_gimbal_m``) with ``mujoco.MjSpec``; the
mass, pitch inertia and gravity come from the scenario (or a dispersed
:class:`~starship_mj.physics.VehicleParams`); fluid density/viscosity are zero because the
project applies its own aerodynamics through the force callback. Each geometry is compiled once
per process; each flight gets an edited copy (:func:`load_model`, :func:`dispersed_copy`). The
integrator is RK4 and the timestep must divide the tracking layer's control period exactly.
:func:`vehicle_outline` derives, from the compiled collision geoms, the constants a flight needs:
the feet's and the hull's outline, the contact radius and the static tip-over angle.

Coordinates: ``qpos = (north, up, pitch)`` (joints ``slide_x``, ``slide_z``, ``pitch``), the pitch
hinge about world +Y so that its angle is the SPEC's ``phi``; the seed-ordered state is
``x = (r_up, r_north, v_up, v_north, phi, omega)``.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from starship_mj.fingerprint import ContentCache
from starship_mj.geometry import VehicleGeometry
from starship_mj.physics import FLOAT_OPS, Ops, VehicleParams
from starship_mj.vehicle_spec import (
    JOINT_NAMES,
    VEHICLE_BODY,
    compile_scene,
    roll_inertia_kg_m2,
    scene_spec,
)

# 1/150 s: divides the 1/50 s control period (3 steps) and the 1/30 s video frame period (5 steps)
# exactly; RK4 at this step stays within ~0.25 mm / 1e-4 deg of DOP853 over the seed flight
# (tests/test_sim.py asserts 1 mm / 1e-3 deg) at ~1500 steps for a 10 s flight, which is what
# makes the replay ~150x faster than real time (bench/replay_speed.py). The MJCF's own 1/600 s is
# 4x the cost for no visible gain.
DEFAULT_TIMESTEP_S = 1.0 / 150.0
FOOT_PREFIX = "leg_foot_"
HULL_PREFIX = "hull"
GROUND_GEOM = "ground"
# Outline points within this of the lowest one lie on the feet plane (the soles' corners).
SOLE_PLANE_TOL_M = 1e-6
__all__ = ["JOINT_NAMES", "VEHICLE_BODY"]  # re-exported: the harness's MJCF contract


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
    geometry: VehicleGeometry,
    params: VehicleParams,
    timestep_s: float = DEFAULT_TIMESTEP_S,
    cm_offset_m: float = 0.0,
) -> mujoco.MjModel:
    """The scene with the flown vehicle, its collision geoms alone (what a flight needs:
    :func:`compile_model`'s ``visual=False``): a fresh model, owned by the caller.

    Each geometry is built and compiled once per (gravity, timestep) and process
    (:func:`_base_model`); each call edits a copy of that compiled model (:func:`dispersed_copy`:
    ~0.5 ms instead of a ~15-30 ms build per dispersed vehicle). ``tests/test_sim.py`` checks
    that the edited model equals a freshly built one (:func:`compile_model`), array by array, and
    flies identically.

    Parameters
    ----------
    geometry : VehicleGeometry
        The nominal vehicle's length, diameter and CM height above the feet (m).
    params : VehicleParams
        Mass (kg), pitch inertia (kg m^2) and gravity (m/s^2) of the flown vehicle.
    timestep_s : float
        RK4 timestep (s).
    cm_offset_m : float
        Centre of mass displacement along the long axis, towards the nose (m). The body origin
        stays at the CM (so ``qpos`` is still the CM), the geometry moves ``-cm_offset_m`` along
        the body axis: feet end up ``cm_to_gimbal_m + cm_offset_m`` below the CM.
    """
    dispersed = _dispersed_for(geometry, params, timestep_s, cm_offset_m)
    return dispersed.__copy__()  # the caller's own (a flight toggles its options)


def _dispersed_for(
    geometry: VehicleGeometry, params: VehicleParams, timestep_s: float, cm_offset_m: float
) -> mujoco.MjModel:
    """:func:`_dispersed_model` of the flown vehicle's numbers."""
    return _dispersed_model(
        geometry,
        float(params.gravity_m_s2),
        float(timestep_s),
        float(params.mass_kg),
        float(params.pitch_inertia_kg_m2),
        float(cm_offset_m),
    )


def flight_model(
    geometry: VehicleGeometry,
    params: VehicleParams,
    timestep_s: float = DEFAULT_TIMESTEP_S,
    cm_offset_m: float = 0.0,
) -> mujoco.MjModel:
    """:func:`load_model`'s model for one flight on this thread: one model object, lent to
    every flight and edited in place, instead of copies.

    A campaign flies thousands of dispersed vehicles of one geometry: the thread's model is
    brought back to the base model's values in the fields :func:`dispersed_copy` edits, edited
    for this vehicle and given ``mj_setConst`` again (two ~0.35 ms copies saved per case); a
    flight of the same vehicle (the case's other modes) only gets every option (``model.opt``,
    which a flight toggles) set again from the base. ``tests/test_sim.py`` checks that the
    model equals :func:`dispersed_copy`'s, array by array, after any sequence of vehicles.
    Valid until the next call on this thread; the flight may change ``model.opt`` only.
    """
    gravity, dt = float(params.gravity_m_s2), float(timestep_s)
    base = _base_model(geometry, gravity, dt)
    vehicle = (float(params.mass_kg), float(params.pitch_inertia_kg_m2), float(cm_offset_m))
    lent: _Lent | None = getattr(_SCRATCH, "lent", None)
    if lent is None or lent.base is not base:
        model = dispersed_copy(base, geometry, *vehicle)
    else:
        model = lent.model
        for name in _option_names(base.opt):
            setattr(model.opt, name, getattr(base.opt, name))
        if lent.vehicle != vehicle:
            for name in _EDITED_FIELDS:
                np.copyto(getattr(model, name), getattr(base, name))
            _edit_vehicle(model, geometry, *vehicle)
    _SCRATCH.lent = _Lent(base, vehicle, model)
    return model


@dataclass(frozen=True)
class _Lent:
    """This thread's flight model (:func:`flight_model`): made from ``base`` for ``vehicle``
    (mass kg, pitch inertia kg m^2, CM offset m)."""

    base: mujoco.MjModel
    vehicle: tuple[float, float, float]
    model: mujoco.MjModel


def _option_names(option: mujoco.MjOption) -> tuple[str, ...]:
    """The settable fields of an ``MjOption`` (every one a flight could change)."""
    if not _OPTION_NAMES:
        kind = type(option)
        names = (n for n in dir(kind) if not n.startswith("_"))
        _OPTION_NAMES.extend(n for n in names if isinstance(getattr(kind, n, None), property))
    return tuple(_OPTION_NAMES)


_OPTION_NAMES: list[str] = []


# load_model's dispersed vehicles, edited once and copied for each caller (a copy is ~0.35 ms,
# the edit and mj_setConst as much again).
@functools.lru_cache(maxsize=4)
def _dispersed_model(
    geometry: VehicleGeometry,
    gravity: float,
    timestep_s: float,
    mass_kg: float,
    inertia_kg_m2: float,
    cm_offset_m: float,
) -> mujoco.MjModel:
    """:func:`dispersed_copy` of the base model (never handed out: copied)."""
    base = _base_model(geometry, gravity, timestep_s)
    return dispersed_copy(base, geometry, mass_kg, inertia_kg_m2, cm_offset_m)


@functools.lru_cache(maxsize=8)
def _base_model(geometry: VehicleGeometry, gravity: float, timestep_s: float) -> mujoco.MjModel:
    """The built scene without its visual geoms (never handed out: copied). Unit mass and
    inertia are placeholders: :func:`dispersed_copy` sets the real ones, bit for bit as a build
    with them would."""
    return compile_model(geometry, 1.0, 1.0, gravity, timestep_s, 0.0, visual=False)


def dispersed_copy(
    base: mujoco.MjModel,
    geometry: VehicleGeometry,
    mass_kg: float,
    inertia_kg_m2: float,
    cm_offset_m: float,
) -> mujoco.MjModel:
    """A copy of a compiled model with another vehicle mass, pitch inertia and CM offset.

    What the compiler would have produced from the edited spec: body mass and inertia (roll by
    :func:`~starship_mj.vehicle_spec.roll_inertia_kg_m2`); every geom, site and camera of the
    vehicle (MuJoCo has already turned ``fromto`` capsules into ``pos``/``quat``) and the
    vehicle's bounding-volume tree shifted by ``-cm_offset_m`` along the body axis; then
    ``mj_setConst`` recomputes the derived constants (subtree mass, ``dof_M0``, inverse weights,
    ``dof_length``, camera reference positions) and the mean mass/inertia statistics are set as
    the compiler sets them.
    """
    model = base.__copy__()
    _edit_vehicle(model, geometry, mass_kg, inertia_kg_m2, cm_offset_m)
    return model


# What :func:`_edit_vehicle` changes in a copy of the base model (besides what ``mj_setConst``
# and the statistics recompute): :func:`flight_model` restores these from the base.
_EDITED_FIELDS = ("body_mass", "body_inertia", "geom_pos", "site_pos", "site_sameframe",
                  "cam_pos", "bvh_aabb")  # fmt: skip


def _edit_vehicle(
    model: mujoco.MjModel,
    geometry: VehicleGeometry,
    mass_kg: float,
    inertia_kg_m2: float,
    cm_offset_m: float,
) -> None:
    """:func:`dispersed_copy`'s edit, in place, of a model holding the base model's values."""
    bid = model.body(VEHICLE_BODY).id
    model.body_mass[bid] = mass_kg
    model.body_inertia[bid] = (
        inertia_kg_m2,
        inertia_kg_m2,
        roll_inertia_kg_m2(mass_kg, inertia_kg_m2, geometry),
    )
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
    mujoco.mj_setConst(model, fresh_data(model))
    model.stat.meanmass = float(np.mean(model.body_mass[1:]))
    model.stat.meaninertia = float(np.mean(model.dof_M0))


_SCRATCH = threading.local()


def fresh_data(model: mujoco.MjModel) -> mujoco.MjData:
    """``mujoco.MjData(model)``, reusing this thread's previous one for a model of equal sizes.

    A new MjData costs ~2 ms (its 13 MB arena), a flight ~10 ms; ``mj_resetData`` (what the
    constructor itself runs after allocating) costs ~4 us and leaves the reused one equal to a
    new one. The data's layout depends on the model's sizes only, which are the key. Valid until
    the next call on this thread.
    """
    if getattr(_SCRATCH, "sized", None) is model:  # a model's sizes are fixed when it is made
        key = _SCRATCH.sized_key
    else:
        names = getattr(_SCRATCH, "size_names", None)
        if names is None:
            names = _SCRATCH.size_names = tuple(
                n for n in dir(model) if n.startswith("n") and isinstance(getattr(model, n), int)
            )
        key = _SCRATCH.sized_key = tuple(getattr(model, n) for n in names)
        _SCRATCH.sized = model
    data = getattr(_SCRATCH, "data", None)
    if data is None or _SCRATCH.key != key:
        data = _SCRATCH.data = mujoco.MjData(model)
        _SCRATCH.key = key
        return data
    mujoco.mj_resetData(model, data)
    return data


def compile_model(
    geometry: VehicleGeometry,
    mass_kg: float,
    inertia_kg_m2: float,
    gravity: float,
    timestep_s: float,
    cm_offset_m: float,
    visual: bool = True,
) -> mujoco.MjModel:
    """Build and compile the scene with these numbers (the reference for :func:`load_model`).

    The CM offset moves every element of the vehicle body ``-cm_offset_m`` along its axis in the
    spec, before compiling. ``visual=False``: without what only drawing uses, as flights use
    it: the geoms that collide with nothing (``contype = conaffinity = 0``), the sites, cameras
    and lights. They change nothing a flight computes (the body's inertia is explicit, they make
    no contact, a flight has no sensors), yet MuJoCo places every one of them at each of RK4's
    four stages: 28 of the seed vehicle's 38 geoms and 8 others, ~25 % of a step
    (``tests/test_sim.py`` flies both models: the same arrays, bit for bit, settling included).
    """
    spec = scene_spec(geometry, mass_kg, inertia_kg_m2, gravity, timestep_s)
    if not visual:
        drawn = [g for g in spec.geoms if g.contype == 0 and g.conaffinity == 0]
        for element in (*drawn, *spec.sites, *spec.cameras, *spec.lights):
            spec.delete(element)
    if cm_offset_m:
        body = spec.body(VEHICLE_BODY)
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
    return compile_scene(spec)


def geom_index(model: mujoco.MjModel) -> GeomIndex:
    """Ground, feet and hull geom ids of a model from :func:`load_model` (this thread's last
    answer again for the same model object: its names are fixed when it is compiled, and a
    campaign flies one lent model, :func:`flight_model`)."""
    known = getattr(_SCRATCH, "geoms", None)
    if known is not None and known[0] is model:
        index: GeomIndex = known[1]
        return index
    index = _geom_index(model)
    _SCRATCH.geoms = (model, index)
    return index


def _geom_index(model: mujoco.MjModel) -> GeomIndex:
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


def profile_points(
    model: mujoco.MjModel, geom_ids: Sequence[int]
) -> tuple[tuple[float, float], ...]:
    """Pitch-plane outline of some vehicle geoms: ``(x_body, z_body)`` points (m).

    The corners of each geom's bounding box (exact for the box feet, a bound for the rest), in
    the vehicle body frame, reduced to the vertices of their convex hull in the body's x-z plane
    (the pitch plane). Over all attitudes, the lowest world point of those geoms is
    ``up + min(-x sin(phi) + z cos(phi))`` over the returned points (:func:`lowest_point_m`).
    """
    corners = [model.geom_pos[g] + _turned_box(model.geom_aabb[g], model.geom_quat[g])
               for g in geom_ids]  # fmt: skip
    pts = np.unique(np.concatenate(corners)[:, [0, 2]], axis=0)
    if len(pts) >= 3:
        import scipy.spatial

        pts = pts[scipy.spatial.ConvexHull(pts).vertices]
    return tuple((float(x), float(z)) for x, z in pts)


_BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)


def _turned_box(aabb: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """The 8 corners of a geom's bounding box (``aabb``: centre, half sizes in the geom frame)
    turned by the geom's ``quat`` into the body frame, before the geom's position is added:
    shape (8, 3). Remembered by content: a CM offset moves the geoms, never turns or resizes
    them, so every dispersed vehicle of a geometry reuses its boxes."""
    key = aabb.tobytes() + quat.tobytes()
    return _TURNED_BOXES.get(key, lambda: _turn_box(aabb, quat))


def _turn_box(aabb: np.ndarray, quat: np.ndarray) -> np.ndarray:
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, quat)
    local = aabb[:3] + _BOX_SIGNS * aabb[3:]
    turned = local @ mat.reshape(3, 3).T
    turned.flags.writeable = False
    return turned


_TURNED_BOXES: ContentCache[np.ndarray] = ContentCache(256)


def lowest_point_m(
    up_m: Any, phi: Any, points: Sequence[tuple[Any, Any]], ops: Ops = FLOAT_OPS
) -> Any:
    """World altitude (m) of the lowest of ``points`` (from :func:`profile_points`).

    On the physics' backend: the native flight's C is this function traced for the outline's
    number of points (``starship_mj/sim/native.py``).
    """
    s, c = ops.sin(phi), ops.cos(phi)
    heights = [z * c - x * s for x, z in points]  # a list: ~2x cheaper than a generator
    if ops is FLOAT_OPS:  # min of the list is the fold of Python's min, in one call
        return up_m + min(heights)
    return up_m + functools.reduce(ops.fmin, heights)


@dataclass(frozen=True)
class VehicleOutline:
    """What a flight needs to know of the flown vehicle's shape, from its collision geoms.

    Attributes
    ----------
    foot_points, hull_points : tuple of (x_body, z_body)
        Pitch-plane outline (:func:`profile_points`) of the feet, and of the feet and hull.
    contact_radius_m : float
        Farthest point of the collision outline from the CM (m): below this altitude contacts
        are possible; above it the flight switches collision detection off.
    feet_depth_m : float
        Feet plane (the soles) below the CM (m).
    pivot_m : float
        Outermost sole point from the axis in the pitch plane (m): the edge the vehicle tips
        over.
    """

    foot_points: tuple[tuple[float, float], ...]
    hull_points: tuple[tuple[float, float], ...]
    contact_radius_m: float
    feet_depth_m: float
    pivot_m: float

    @property
    def tip_over_deg(self) -> float:
        """Static tip-over angle (deg): the pitch that puts the CM over the pivot edge.

        ``atan(pivot_m / feet_depth_m)``; a vehicle that pitches past it while settling, engine
        off, falls over (13.9 deg for the seed: feet edge 4.94 m out, CM 20 m above the soles).
        """
        return math.degrees(math.atan2(self.pivot_m, self.feet_depth_m))

    @property
    def tip_over_lift_m(self) -> float:
        """How far tipping onto the pivot edge lifts the CM (m): the tip-over energy barrier
        per unit mass and gravity."""
        return math.hypot(self.feet_depth_m, self.pivot_m) - self.feet_depth_m


def vehicle_outline(model: mujoco.MjModel) -> VehicleOutline:
    """The :class:`VehicleOutline` of a model from :func:`load_model` (cached by the content of
    the geoms it reads: every mode of a campaign case flies the same vehicle)."""
    arrays = (model.geom_aabb, model.geom_pos, model.geom_quat, model.name_geomadr)
    key = b"".join(np.ascontiguousarray(a).tobytes() for a in arrays) + bytes(model.names)
    return _OUTLINES.get(key, lambda: _vehicle_outline(model))


_OUTLINES: ContentCache[VehicleOutline] = ContentCache(4)


def _vehicle_outline(model: mujoco.MjModel) -> VehicleOutline:
    geoms = geom_index(model)
    feet = profile_points(model, sorted(geoms.feet))
    hull = profile_points(model, sorted(geoms.feet | geoms.hull))
    depth = -min(z for _, z in feet)
    sole = [abs(x) for x, z in feet if abs(z + depth) < SOLE_PLANE_TOL_M]
    return VehicleOutline(
        foot_points=feet,
        hull_points=hull,
        contact_radius_m=max(math.hypot(x, z) for x, z in hull),
        feet_depth_m=depth,
        pivot_m=max(sole),
    )
