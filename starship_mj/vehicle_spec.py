"""The MuJoCo vehicle built from a scenario's geometry with ``mujoco.MjSpec``.

:func:`scene_spec` returns the landing site of ``mjcf/landing_site.xml`` (ground, pad, sky,
lights, the fixed cameras) with a vehicle added: hull tube, nose ogive and aft skirt (the
collision hull), heat shield, flaps, nose tip, six engines, six legs with their feet (which
collide), the tracking camera and three sites, laid out by :class:`VehicleGeometry`
(``docs/vehicle.md``). The body origin is the CM; three joints (``slide_x``, ``slide_z``,
``pitch``) as in ``mjcf/starship.xml``, which is the seed vehicle written out by hand:
``tests/test_vehicle_spec.py`` checks that the seed's build compiles to the same model as
``mjcf/scene.xml``, array by array.

The seed's part sizes are written below as the MJCF writes them (millimetres); other vehicles
scale them. In-plane coordinates and mesh vertices are rounded to the millimetre and positions
along the axis to the micrometre, as a file would write them, which is what makes the seed's build
the file's model bit for bit; the feet plane of any vehicle is then within 1 um of
``-cm_to_gimbal_m``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import mujoco

from starship_mj.geometry import LEG_AZIMUTHS_DEG, SEED_FOOT_HALF_M, VehicleGeometry

# 1/600 s as in mjcf/starship.xml; the flights choose their own step (starship_mj.sim.model).
XML_TIMESTEP_S = 1.0 / 600.0
VEHICLE_BODY = "vehicle"
JOINT_NAMES = ("slide_x", "slide_z", "pitch")

# Materials, in file order: (name, rgba, specular, shininess, reflectance).
_MATERIALS = (
    ("stainless", (0.76, 0.78, 0.80, 1.0), 0.9, 0.7, 0.0),
    ("heat_tile", (0.07, 0.07, 0.08, 1.0), 0.2, 0.2, None),
    ("engine_bell", (0.30, 0.26, 0.24, 1.0), 0.6, 0.5, None),
    ("leg_steel", (0.45, 0.46, 0.48, 1.0), 0.5, 0.4, None),
    ("foot_steel", (0.25, 0.25, 0.27, 1.0), 0.3, 0.3, None),
)
# Contact of the collision geoms (the file's default class "collision"): mass-normalised soft
# contact, time constant 8 ms, damping ratio 3 (over-damped, like a leg shock absorber).
_COLLISION = {
    "contype": 1,
    "conaffinity": 1,
    "condim": 3,
    "friction": (1.0, 0.005, 0.0001),
    "solref": (0.008, 3.0),
    "solimp": (0.95, 0.99, 0.002, 0.5, 2.0),
    "margin": 0.0,
    "priority": 1,
}
_VISUAL = {"contype": 0, "conaffinity": 0}
_GROUP = 2  # every vehicle geom is drawn in group 2
# Rings of the seed's nose ogive (6 rings x 16 points + the tip) and engine bells (2 x 12).
_NOSE_RINGS, _NOSE_POINTS = 6, 16
_BELL_POINTS = 12
# Engine bells (seed, m): (mesh, throat radius, exit radius, length, cluster radius, azimuths deg).
_ENGINES = (
    ("bell_mesh", "engine_sea_level", 0.4, 0.8, 1.3, 1.3, (0.0, 120.0, 240.0)),
    ("rvac_mesh", "engine_vacuum", 0.55, 1.1, 1.1, 3.0, (180.0, 60.0, 300.0)),
)
_ENGINE_THROAT_ABOVE_FEET_M = 1.6
# Heat-shield tiles: 8 cm proud of the steel on the belly (-x) half, 13 points over 180 deg.
_HEAT_SHIELD_PROUD_M, _HEAT_SHIELD_POINTS = 0.08, 13
# Flaps (seed, m): (name, half sizes, x, |y|, z from "nose" (the ogive's base) or "feet", euler).
_FLAPS = (
    ("flap_forward", (0.12, 1.1, 2.6), -1.6, 5.3, ("nose", 0.2), (0.0, 0.12, 0.35)),
    ("flap_aft", (0.12, 1.6, 4.8), -0.9, 5.1, ("feet", 7.5), (0.0, 0.0, 1.1)),
)
# Legs (seed, m): six struts from the skirt (radius 3.9 m, 4.5 m above the soles) to the feet
# (radius 5.0 m); strut radius 0.22 m; feet 0.9 m square, 0.2 m thick, soles on the feet plane.
_STRUT_TOP_RADIUS_M, _STRUT_TOP_ABOVE_FEET_M, _STRUT_RADIUS_M = 3.9, 4.5, 0.22
_STRUT_FOOT_ABOVE_FEET_M = 0.3
_FOOT_HALF_THICKNESS_M = 0.1  # the feet's half side and azimuths: geometry.py
# Aft skirt: 0.2 m inside the hull radius, 0.3 m tall, its base 1.5 m above the soles.
_SKIRT_INSET_M, _SKIRT_HALF_M, _SKIRT_CENTRE_ABOVE_FEET_M = 0.2, 0.15, 1.65
_NOSE_TIP_RADIUS_M, _NOSE_TIP_INSET_M = 0.35, 0.3  # a black sphere just inside the tip
# Tracking camera (seed): 45 m aft-belly, 105 m to the side, 28 m above the soles; its distance
# grows with the vehicle's length so a longer vehicle fills the same part of the frame.
_CAMERA_POS_M = (-45.0, -105.0, 28.0)
_CAMERA_XYAXES = (0.9191, -0.3939, 0.0, 0.0275, 0.0642, 0.9976)
_CAMERA_FOVY_DEG = 45.0
_SITE_SIZE_M = 0.3


def landing_site_path() -> Path:
    """Path of ``mjcf/landing_site.xml`` (robust to ``mjcf`` being seen as a namespace package)."""
    import mjcf

    return Path(next(iter(mjcf.__path__))) / "landing_site.xml"


def _mm(x: float) -> float:
    """Millimetres, as the MJCF writes in-plane coordinates and mesh vertices (no -0.0)."""
    return round(x, 3) + 0.0


def _um(x: float) -> float:
    """Micrometres: positions along the axis (keeps the feet plane on ``-cm_to_gimbal_m``)."""
    return round(x, 6) + 0.0


def _circle_points(radius: float, z: float, angles: Iterable[float]) -> list[float]:
    """Vertices (x, y, z), flattened, on a circle of ``radius`` at height ``z``."""
    out: list[float] = []
    for a in angles:
        out += [_mm(radius * math.cos(a)), _mm(radius * math.sin(a)), z]
    return out


def _ring(radius: float, n: int, z: float) -> list[float]:
    """``n`` vertices evenly around a full circle, the first on +x."""
    return _circle_points(radius, z, (2 * math.pi * k / n for k in range(n)))


def ogive_vertices(radius_m: float, length_m: float) -> list[float]:
    """Tangent ogive of base ``radius_m`` and ``length_m``, base at z = 0: flat (x, y, z) list."""
    rho = (radius_m**2 + length_m**2) / (2 * radius_m)  # radius of the ogive's arc
    out: list[float] = []
    for i in range(_NOSE_RINGS):
        z = length_m * i / _NOSE_RINGS
        out += _ring(math.sqrt(rho * rho - z * z) + radius_m - rho, _NOSE_POINTS, _mm(z))
    return out + [0.0, 0.0, _mm(length_m)]


def bell_vertices(throat_m: float, exit_m: float, length_m: float) -> list[float]:
    """Engine bell: throat ring at z = 0, exit ring ``length_m`` below."""
    return _ring(throat_m, _BELL_POINTS, 0.0) + _ring(exit_m, _BELL_POINTS, _mm(-length_m))


def heat_shield_vertices(radius_m: float, z0_m: float, z1_m: float) -> list[float]:
    """Half-shell on the belly (-x) side from body z0 to z1 (vertices in the body frame).

    Each end is an arc from +y through -x to -y, both ends included.
    """
    n = _HEAT_SHIELD_POINTS
    arc = [math.pi / 2 + math.pi * k / (n - 1) for k in range(n)]
    return _circle_points(radius_m, z0_m, arc) + _circle_points(radius_m, z1_m, arc)


def scene_spec(
    geometry: VehicleGeometry,
    mass_kg: float,
    pitch_inertia_kg_m2: float,
    gravity_m_s2: float,
    timestep_s: float = XML_TIMESTEP_S,
) -> mujoco.MjSpec:
    """The landing site with this vehicle: an uncompiled spec (:func:`compile_scene` compiles it).

    Parameters
    ----------
    geometry : VehicleGeometry
        Length, diameter and the CM's height above the feet (m).
    mass_kg, pitch_inertia_kg_m2 : float
        Rigid-body mass and pitch inertia; the roll inertia is :func:`roll_inertia_kg_m2`.
    gravity_m_s2 : float
        Gravity (m/s^2, acting along world -z).
    timestep_s : float
        RK4 timestep (s).
    """
    spec = mujoco.MjSpec.from_file(str(landing_site_path()))
    spec.modelname = "starship_scene"
    spec.compiler.degree = False
    spec.compiler.autolimits = True
    spec.option.timestep = timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    spec.option.gravity = [0.0, 0.0, -gravity_m_s2]
    spec.option.density = 0.0  # the project applies its own aerodynamics
    spec.option.viscosity = 0.0
    for name, rgba, specular, shininess, reflectance in _MATERIALS:
        mat = spec.add_material(name=name, rgba=list(rgba), specular=specular, shininess=shininess)
        if reflectance is not None:
            mat.reflectance = reflectance
    _add_meshes(spec, geometry)
    body = spec.worldbody.add_body(name=VEHICLE_BODY)
    body.explicitinertial = True
    body.mass = mass_kg
    roll = roll_inertia_kg_m2(mass_kg, pitch_inertia_kg_m2, geometry)
    body.inertia = [pitch_inertia_kg_m2, pitch_inertia_kg_m2, roll]
    for name, axis in zip(JOINT_NAMES, ((1, 0, 0), (0, 0, 1), (0, 1, 0)), strict=True):
        kind = mujoco.mjtJoint.mjJNT_HINGE if name == "pitch" else mujoco.mjtJoint.mjJNT_SLIDE
        body.add_joint(name=name, type=kind, axis=list(axis))
    _add_hull(body, geometry)
    _add_flaps(body, geometry)
    _add_engines(body, geometry)
    _add_legs(body, geometry)
    _add_camera_and_sites(body, geometry)
    return spec


def roll_inertia_kg_m2(
    mass_kg: float, pitch_inertia_kg_m2: float, geometry: VehicleGeometry
) -> float:
    """Inertia about the long axis, which no joint turns: the solid cylinder's ``m r^2 / 2``.

    Capped at twice the pitch inertia: no rigid body has ``I_roll > I_pitch + I_yaw`` (MuJoCo
    refuses such a body), and a user's pitch inertia may be smaller than the cylinder's.
    """
    return min(mass_kg * geometry.radius_m**2 / 2.0, 2.0 * pitch_inertia_kg_m2)


def compile_scene(spec: mujoco.MjSpec) -> mujoco.MjModel:
    """Compile a :func:`scene_spec` and check the joint order the harness relies on."""
    model = spec.compile()
    for i, name in enumerate(JOINT_NAMES):
        if model.joint(i).name != name:
            raise RuntimeError(f"MJCF joint {i} is {model.joint(i).name!r}, expected {name!r}")
    return model


def _add_meshes(spec: mujoco.MjSpec, g: VehicleGeometry) -> None:
    s = g.radial_scale
    meshes = [("nose_mesh", ogive_vertices(g.radius_m, g.nose_length_m))]
    for mesh, _, throat, exit_, length, _, _ in _ENGINES:
        meshes.append((mesh, bell_vertices(throat * s, exit_ * s, length * s)))
    z0, z1 = g.tube_z_m
    shield_r = g.radius_m + _HEAT_SHIELD_PROUD_M * s
    meshes.append(("heat_shield_mesh", heat_shield_vertices(shield_r, _um(z0), _um(z1))))
    for name, vertices in meshes:
        spec.add_mesh(name=name, uservert=vertices)


def _geom(body: Any, name: str, kind: str, attributes: dict[str, Any], **values: Any) -> Any:
    geom = body.add_geom(name=name, type=getattr(mujoco.mjtGeom, f"mjGEOM_{kind.upper()}"))
    geom.group = _GROUP
    for key, value in (attributes | values).items():
        if key == "euler":
            geom.alt.type = mujoco.mjtOrientation.mjORIENTATION_EULER
            geom.alt.euler = list(value)
        else:
            setattr(geom, key, list(value) if isinstance(value, tuple) else value)
    return geom


def _size(*values: float) -> tuple[float, float, float]:
    padded = [*values, 0.0, 0.0][:3]
    return (padded[0], padded[1], padded[2])


def _add_hull(body: Any, g: VehicleGeometry) -> None:
    s, feet = g.radial_scale, g.feet_z_m
    z0, z1 = g.tube_z_m
    half = _um((z1 - z0) / 2.0)
    _geom(body, "hull_tube", "cylinder", _COLLISION, material="stainless",
          size=_size(_mm(g.radius_m), half), pos=(0.0, 0.0, _um((z0 + z1) / 2.0)))  # fmt: skip
    _geom(body, "hull_nose", "mesh", _COLLISION, material="stainless", meshname="nose_mesh",
          pos=(0.0, 0.0, _um(z1)))  # fmt: skip
    _geom(body, "hull_aft_skirt", "cylinder", _COLLISION, material="engine_bell",
          size=_size(_mm(g.radius_m - _SKIRT_INSET_M * s), _um(_SKIRT_HALF_M * s)),
          pos=(0.0, 0.0, _um(feet + _SKIRT_CENTRE_ABOVE_FEET_M * s)))  # fmt: skip
    _geom(body, "heat_shield", "mesh", _VISUAL, material="heat_tile", meshname="heat_shield_mesh")
    _geom(body, "nose_tip", "sphere", _VISUAL, material="heat_tile",
          size=_size(_mm(_NOSE_TIP_RADIUS_M * s)),
          pos=(0.0, 0.0, _um(g.nose_z_m - _NOSE_TIP_INSET_M * s)))  # fmt: skip


def _add_flaps(body: Any, g: VehicleGeometry) -> None:
    s = g.radial_scale
    planes = {"nose": g.tube_z_m[1], "feet": g.feet_z_m}
    for name, half, x, y, (plane, dz), euler in _FLAPS:
        for side, sign in (("left", 1.0), ("right", -1.0)):
            _geom(body, f"{name}_{side}", "box", _VISUAL, material="heat_tile",
                  size=tuple(_mm(h * s) for h in half),
                  pos=(_mm(x * s), _mm(sign * y * s), _um(planes[plane] + dz * s)),
                  euler=(euler[0], euler[1], sign * euler[2]))  # fmt: skip


def _polar(radius: float, azimuth_deg: float) -> tuple[float, float]:
    a = math.radians(azimuth_deg)
    return _mm(radius * math.cos(a)), _mm(radius * math.sin(a))


def _add_engines(body: Any, g: VehicleGeometry) -> None:
    s = g.radial_scale
    z = _um(g.feet_z_m + _ENGINE_THROAT_ABOVE_FEET_M * s)
    for mesh, prefix, _, _, _, cluster, azimuths in _ENGINES:
        for i, azimuth in enumerate(azimuths):
            x, y = _polar(cluster * s, azimuth)
            _geom(body, f"{prefix}_{i}", "mesh", _VISUAL, material="engine_bell", meshname=mesh,
                  pos=(x, y, z))  # fmt: skip


def _add_legs(body: Any, g: VehicleGeometry) -> None:
    s, feet = g.radial_scale, g.feet_z_m
    top_z = _um(feet + _STRUT_TOP_ABOVE_FEET_M * s)
    low_z = _um(feet + _STRUT_FOOT_ABOVE_FEET_M * s)
    foot_z = _um(feet + _FOOT_HALF_THICKNESS_M * s)
    foot_half = _size(
        _mm(SEED_FOOT_HALF_M * s), _mm(SEED_FOOT_HALF_M * s), _um(_FOOT_HALF_THICKNESS_M * s)
    )
    for i, azimuth in enumerate(LEG_AZIMUTHS_DEG):
        top = _polar(_STRUT_TOP_RADIUS_M * s, azimuth)
        foot = _polar(g.footprint_radius_m, azimuth)
        _geom(body, f"leg_strut_{i}", "capsule", _VISUAL, material="leg_steel",
              size=_size(_mm(_STRUT_RADIUS_M * s)),
              fromto=(*top, top_z, *foot, low_z))  # fmt: skip
        _geom(body, f"leg_foot_{i}", "box", _COLLISION, material="foot_steel", size=foot_half,
              pos=(*foot, foot_z), euler=(0.0, 0.0, round(math.radians(azimuth), 4)))  # fmt: skip


def _add_camera_and_sites(body: Any, g: VehicleGeometry) -> None:
    k = g.length_scale
    x, y, z = _CAMERA_POS_M
    camera = body.add_camera(name="tracking", mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM,
                             pos=[_mm(x * k), _mm(y * k), _um(g.feet_z_m + z * k)],
                             fovy=_CAMERA_FOVY_DEG)  # fmt: skip
    camera.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    camera.alt.xyaxes = list(_CAMERA_XYAXES)
    sites: Iterable[tuple[str, float, Sequence[float]]] = (
        ("gimbal_site", g.feet_z_m, (1.0, 0.5, 0.0, 1.0)),
        ("cm_site", 0.0, (0.0, 1.0, 0.0, 1.0)),
        ("nose_site", g.nose_z_m, (0.0, 0.0, 1.0, 1.0)),
    )
    for name, z_site, rgba in sites:
        body.add_site(name=name, pos=[0.0, 0.0, _um(z_site)], rgba=list(rgba), group=4,
                      size=[_SITE_SIZE_M, 0.005, 0.005])  # fmt: skip
