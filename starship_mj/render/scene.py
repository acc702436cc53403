"""The 3-D scene: the MuJoCo model built for the flown vehicle, the off-screen GL context and its
camera views (:class:`GLScene`), and the user geoms added each frame (:class:`SceneDecor`: the
engine plume, the reference trail, the plan in effect and the flown path).

``mujoco`` is never imported here: the caller passes the module in, after the backend probe.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from starship_mj.geometry import VehicleGeometry
from starship_mj.render.frames import FramePlan
from starship_mj.render.records import FlightRecord
from starship_mj.render.settings import RenderSettings

# The renderer poses the vehicle and never simulates: gravity is only there to build the model.
RENDER_GRAVITY_M_S2 = 9.81


# Trails are drawn this far outside the hull radius, behind the vehicle as the cameras see it (m).
TRAIL_CLEARANCE_M = 1.5


# Trail colours (RGBA): the reference; once a re-plan is in effect, that plan and the reference
# it replaced (faint).
REFERENCE_RGBA = (0.2, 0.85, 1.0, 1.0)


PLAN_IN_EFFECT_RGBA = (0.45, 1.0, 0.35, 1.0)


REFERENCE_REPLACED_RGBA = (0.2, 0.85, 1.0, 0.35)


class SceneDecor:
    """Adds plume and trail user geoms to an ``mjvScene`` after ``mjv_updateScene``."""

    def __init__(self, mujoco: Any, model: Any, record: FlightRecord) -> None:
        self.mj = mujoco
        self.model = model
        self.geometry = record.vehicle.geometry
        # The plume's size follows the engines, which scale with the diameter.
        self.plume_scale = self.geometry.radial_scale
        self.gimbal_site = model.site("gimbal_site").id
        self.mat_eye = np.eye(3).ravel()
        ref = record.reference_qpos
        # Decimate polylines to at most ~160 segments (geoms are cheap, but not free).
        step = max(1, len(ref) // 160)
        self.ref_pts = self._to_world(ref[::step]) if len(ref) else np.zeros((0, 3))
        if len(ref) and step > 1:
            self.ref_pts = np.vstack([self.ref_pts, self._to_world(ref[-1:])])
        self.flown_t = record.time_s
        self.flown_pts = self._to_world(record.qpos)
        self.flown_step = max(1, len(record.time_s) // 200)
        self.plan_t = np.array([p.effect_s for p in record.plans])
        self.plan_pts = [self._to_world(np.asarray(p.qpos, dtype=float)) for p in record.plans]

    def _to_world(self, q: np.ndarray) -> np.ndarray:
        """qpos rows [north, up, pitch] -> world points (x = north, y behind the hull, z = up)."""
        # 1.5 m outside the hull radius: the trails pass just behind the vehicle as seen from the
        # cameras (y = 6 m for the seed's 4.5 m radius).
        behind = self.geometry.radius_m + TRAIL_CLEARANCE_M
        return np.stack([q[:, 0], np.full(len(q), behind), q[:, 1]], axis=1)

    def _geom(self, scene: Any) -> Any | None:
        if scene.ngeom >= scene.maxgeom:
            return None
        g = scene.geoms[scene.ngeom]
        scene.ngeom += 1
        return g

    def _init(self, g: Any, gtype: int, size, pos, mat, rgba, emission: float) -> None:
        self.mj.mjv_initGeom(
            g, gtype, np.asarray(size, float), np.asarray(pos, float), mat, np.asarray(rgba, float)
        )
        g.emission = emission
        g.category = self.mj.mjtCatBit.mjCAT_DECOR
        g.transparent = rgba[3] < 1.0
        g.castshadow = False

    def _polyline(self, scene: Any, pts: np.ndarray, width_px: float, rgba) -> None:
        # GL lines (width in pixels) cost almost nothing on llvmpipe; capsules cost ~10 ms/frame.
        line = self.mj.mjtGeom.mjGEOM_LINE
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        for a, b, ln in zip(pts[:-1], pts[1:], seg, strict=False):
            if ln < 1e-6:
                continue
            g = self._geom(scene)
            if g is None:
                return
            self._init(g, line, (width_px, 0, 0), (0, 0, 0), self.mat_eye, rgba, 1.0)
            self.mj.mjv_connector(g, line, width_px, a, b)

    def add(
        self, scene: Any, data: Any, t: float, throttle: float, gimbal: float, line_px: float
    ) -> None:
        """Append trail and plume geoms for time ``t`` (data must hold the pose at ``t``).

        With plans that took over in flight, the one in effect at ``t`` is drawn bright and the
        reference it replaced faint."""
        current = int(np.searchsorted(self.plan_t, t, side="right")) - 1
        if current >= 0:
            self._polyline(scene, self.ref_pts, line_px, REFERENCE_REPLACED_RGBA)
            self._polyline(scene, self.plan_pts[current], line_px, PLAN_IN_EFFECT_RGBA)
        else:
            self._polyline(scene, self.ref_pts, line_px, REFERENCE_RGBA)
        k = int(np.searchsorted(self.flown_t, t, side="right"))
        if k >= 2:
            pts = self.flown_pts[: k : self.flown_step]
            pts = np.vstack([pts, self.flown_pts[k - 1 : k]])
            self._polyline(scene, pts, line_px, (1.0, 0.55, 0.2, 1.0))
        if throttle > 1e-3:
            self._plume(scene, data, throttle, gimbal)

    def _plume(self, scene: Any, data: Any, throttle: float, gimbal: float) -> None:
        mj = self.mj
        pitch = float(data.qpos[2])
        a = pitch + gimbal
        # Thrust along (north, up) = (sin a, cos a); the exhaust leaves the other way.
        exhaust = np.array([-math.sin(a), 0.0, -math.cos(a)])
        k = self.plume_scale
        origin = data.site_xpos[self.gimbal_site] + 0.3 * k * exhaust
        length = (12.0 + 48.0 * throttle) * k
        # Do not push the plume through the ground: clip at z = 0 and spread a dust cloud there.
        splash = None
        if exhaust[2] < -1e-6:
            to_ground = (origin[2] - 0.2) / -exhaust[2]
            if to_ground < length:
                splash = origin + to_ground * exhaust
                length = max(to_ground, 0.5)
        # Frame with local z along the exhaust.
        z = exhaust
        x = np.array([z[2], 0.0, -z[0]])  # perpendicular in the X-Z plane
        y = np.cross(z, x)
        mat = np.stack([x, y, z], axis=1).ravel()
        ell = mj.mjtGeom.mjGEOM_ELLIPSOID
        layers = (
            # (radius m, length fraction, rgba, emission)
            (3.6, 1.00, (1.0, 0.45, 0.12, 0.28), 0.9),
            (2.4, 0.75, (1.0, 0.70, 0.25, 0.45), 1.0),
            (1.3, 0.45, (1.0, 0.95, 0.80, 0.85), 1.0),
        )
        for radius, frac, rgba, em in layers:
            half = 0.5 * frac * length
            g = self._geom(scene)
            if g is None:
                return
            r = radius * k * (0.6 + 0.4 * throttle)
            # Centre 0.75 half-lengths downstream: the ellipsoid is ~full width at the nozzle
            # exit (its upstream cap hides among the engine bells) and tapers downstream.
            self._init(g, ell, (r, r, half), origin + 0.75 * half * exhaust, mat, rgba, em)
        # Shock diamonds along the core.
        sph = mj.mjtGeom.mjGEOM_SPHERE
        for i in range(1, 4):
            s = i * 0.12 * length
            if s > length:
                break
            g = self._geom(scene)
            if g is None:
                return
            diamond = (0.75 * k, 0, 0)
            self._init(
                g, sph, diamond, origin + s * exhaust, self.mat_eye, (1.0, 0.98, 0.9, 0.9), 1.0
            )
        if splash is not None:
            spread = (6.0 + 14.0 * throttle) * k
            g = self._geom(scene)
            if g is not None:
                pos = np.array([splash[0], splash[1], 0.8 * k])
                dust = (spread, spread, 1.6 * k)
                self._init(g, ell, dust, pos, self.mat_eye, (0.85, 0.78, 0.70, 0.45), 0.3)


def linear_skybox_filter(mujoco: Any, con: Any) -> bool:
    """Sample skybox textures with plain bilinear filtering instead of trilinear mipmapping.

    The skybox is a smooth 32 px gradient that is only ever magnified, so the picture is bit for
    bit the same, but llvmpipe's per-pixel mipmap level selection on a cube map cost about 11 ms
    of a 1280x720 frame (about a third of the GL time). Returns False (and changes nothing) when
    PyOpenGL's GL module cannot be used.
    """
    try:
        from OpenGL import GL
    except Exception:  # noqa: BLE001 - optional speed-up only
        return False
    try:
        for i in range(con.ntexture):
            if int(con.textureType[i]) != int(mujoco.mjtTexture.mjTEXTURE_SKYBOX):
                continue
            GL.glBindTexture(GL.GL_TEXTURE_CUBE_MAP, int(con.texture[i]))
            GL.glTexParameteri(GL.GL_TEXTURE_CUBE_MAP, GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR)
        GL.glBindTexture(GL.GL_TEXTURE_CUBE_MAP, 0)
    except Exception:  # noqa: BLE001 - optional speed-up only
        return False
    return True


def scene_model(mujoco: Any, geometry: VehicleGeometry, settings: RenderSettings) -> Any:
    """The landing scene with the flown vehicle, set up for this quality and frame size.

    Built from the geometry (:mod:`starship_mj.vehicle_spec`) at the MJCF's own 1/600 s step;
    mass and inertia do not matter here (the renderer only poses the vehicle).
    """
    from starship_mj.vehicle_spec import compile_scene, scene_spec

    model = compile_scene(scene_spec(geometry, 1.0, 1.0, RENDER_GRAVITY_M_S2))
    preset = settings.preset
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, settings.width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, settings.height)
    model.vis.quality.offsamples = preset.msaa_samples
    model.vis.quality.shadowsize = preset.shadow_size
    if preset.reflections:
        model.mat_reflectance[model.material("ground_material").id] = 0.15
        model.mat_reflectance[model.material("stainless").id] = 0.0
    return model


class GLScene:
    """The off-screen GL context, MuJoCo's render context and scene, and the camera views."""

    def __init__(self, mujoco: Any, backend: str, model: Any, settings: RenderSettings) -> None:
        if backend == "egl":
            from mujoco.egl import GLContext
        else:
            from mujoco.osmesa import GLContext
        self.mj, self.model = mujoco, model
        self.gw, self.gh = settings.gl_size
        self.line_px = max(1.0, 2.5 * self.gh / 720.0)
        self.ctx: Any = None
        self.con: Any = None
        try:
            self.ctx = GLContext(
                max(settings.width, model.vis.global_.offwidth),
                max(settings.height, model.vis.global_.offheight),
            )
            self.ctx.make_current()
            self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        except BaseException:
            self.free()
            raise
        linear_skybox_filter(mujoco, self.con)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        preset = settings.preset
        self.scene = mujoco.MjvScene(model, maxgeom=2000)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = preset.shadows
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = preset.reflections
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = True
        self.opt = mujoco.MjvOption()
        self.pert = mujoco.MjvPerturb()
        self.full = mujoco.MjrRect(0, 0, self.gw, self.gh)
        self.views = [(self._camera(name), rect) for name, rect in self._rects(settings.camera)]

    def _rects(self, camera: str) -> list[tuple[str, Any]]:
        """(camera name, viewport) of each view: one, or tracking and wide side by side."""
        rect = self.mj.MjrRect
        if camera == "split":
            half = self.gw // 2
            return [
                ("tracking", rect(0, 0, half, self.gh)),
                ("wide", rect(half, 0, self.gw - half, self.gh)),
            ]
        return [(camera, rect(0, 0, self.gw, self.gh))]

    def _camera(self, name: str) -> Any:
        cam = self.mj.MjvCamera()
        cam.type = self.mj.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = self.model.camera(name).id
        return cam

    def draw(self, data: Any, decor: SceneDecor, plan: FramePlan, k: int) -> np.ndarray:
        """Render frame ``k`` of ``plan`` (``data`` posed at it): RGB rows bottom-up, GL size."""
        mj = self.mj
        for cam, rect in self.views:
            mj.mjv_updateScene(
                self.model, data, self.opt, self.pert, cam, mj.mjtCatBit.mjCAT_ALL, self.scene
            )
            decor.add(
                self.scene,
                data,
                float(plan.times[k]),
                float(plan.throttle[k]),
                float(plan.gimbal_rad[k]),
                line_px=self.line_px,
            )
            mj.mjr_render(rect, self.scene, self.con)
        rgb = np.empty((self.gh, self.gw, 3), dtype=np.uint8)
        mj.mjr_readPixels(rgb, None, self.full, self.con)
        return rgb

    def free(self) -> None:
        """Release the render context and the GL context."""
        if self.con is not None:
            self.con.free()
        if self.ctx is not None:
            self.ctx.free()
