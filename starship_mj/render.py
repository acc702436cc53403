"""Headless MP4 animation of a flown trajectory in the MuJoCo scene (``mjcf/scene.xml``).

The renderer does not simulate. For each video frame it sets ``data.qpos`` from a
:class:`FlightRecord` (linear interpolation between samples), runs ``mj_forward`` for the poses and
renders off-screen (EGL, else OSMesa; see :mod:`starship_mj.gl_backend`). On top of MuJoCo's scene
it adds user geoms: the engine plume (length follows throttle, direction follows the gimbaled
thrust), the reference trajectory as a trail and the flown path so far. A Pillow HUD shows time,
altitude, speeds, pitch, throttle and gimbal as bars. Frames stream into ``libx264`` (constant
memory) in a temporary file that is renamed into place only on success, and a poster PNG is
written beside the MP4.

Frame times are exact multiples of the model timestep ``dt`` (1/600 s in the shipped MJCF):
``t_k = t_0 + k * n * dt`` with ``n = max(1, round(1 / (fps * dt)))``; the video's frame rate is
the effective ``1 / (n * dt)`` (exactly 30 or 50 fps with dt = 1/600 s).

``mujoco`` is imported only inside :func:`render_flight`, after the backend probe has set
``MUJOCO_GL``/``PYOPENGL_PLATFORM``.
"""

from __future__ import annotations

import contextlib
import math
import pathlib
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from starship_mj.geometry import VehicleGeometry
from starship_mj.gl_backend import select_backend
from starship_mj.hud import Hud, HudState
from starship_mj.results import atomic_path
from starship_mj.scenario import Vehicle

CAMERAS: tuple[str, ...] = ("tracking", "wide", "pad", "split")
"""Camera choices: the three MJCF cameras, and ``split`` (tracking left, wide right)."""
# The renderer poses the vehicle and never simulates: gravity is only there to build the model.
RENDER_GRAVITY_M_S2 = 9.81
# Trails are drawn this far outside the hull radius, behind the vehicle as the cameras see it (m).
TRAIL_CLEARANCE_M = 1.5
# Trail colours (RGBA): the reference; once a re-plan is in effect, that plan and the reference
# it replaced (faint).
REFERENCE_RGBA = (0.2, 0.85, 1.0, 1.0)
PLAN_IN_EFFECT_RGBA = (0.45, 1.0, 0.35, 1.0)
REFERENCE_REPLACED_RGBA = (0.2, 0.85, 1.0, 0.35)


@dataclass(frozen=True)
class QualityPreset:
    """Render and encode settings of one quality level.

    Attributes
    ----------
    msaa_samples : int
        Multisample anti-aliasing samples of the off-screen buffer (``model.vis.quality.offsamples``).
    shadows : bool
        Shadow mapping from the sun light.
    shadow_size : int
        Shadow map size, pixels.
    reflections : bool
        Mirror reflections on reflective materials (the ground gets ``reflectance`` 0.15).
    x264_preset : str
        libx264 speed preset.
    crf : int
        libx264 constant-rate factor (lower = better, 18 is visually lossless).
    render_scale : float
        GL renders at this fraction of the output size and the frame is upscaled (bilinear)
        before the HUD is drawn; llvmpipe's cost is per pixel, so 0.5 is about 3x faster.
    scale_in_encoder : bool
        With ``render_scale < 1``: draw the HUD at the GL size and let ffmpeg's (C, SIMD) scaler
        upscale the finished frame, instead of Pillow in this process (~12 ms a 720p frame).
        The poster is still composed at full size.
    """

    msaa_samples: int
    shadows: bool
    shadow_size: int
    reflections: bool
    x264_preset: str
    crf: int
    render_scale: float = 1.0
    scale_in_encoder: bool = False


QUALITY: dict[str, QualityPreset] = {
    "fast": QualityPreset(
        0, False, 1024, False, "ultrafast", 24, render_scale=0.5, scale_in_encoder=True
    ),
    "default": QualityPreset(
        0, False, 2048, False, "superfast", 21, render_scale=0.75, scale_in_encoder=True
    ),
    "high": QualityPreset(8, True, 4096, True, "medium", 18),
}
"""Quality levels. ``default`` is the one the CLI uses; bench/render_speed.py measures all three."""


@dataclass(frozen=True)
class FlightWorldRecord:
    """The world's side of a flown trajectory, per sample of its :class:`FlightRecord`.

    ``wind_m_s`` (n, 2) the air velocity (up, north) at the CM, ``gimbal_command_rad`` (n,) the
    controller's gimbal before the actuators, ``mass_kg`` (n,) the flown mass (constant without
    propellant flow), ``dry_mass_kg`` the engine-out mass (0: none).
    """

    wind_m_s: np.ndarray
    gimbal_command_rad: np.ndarray
    mass_kg: np.ndarray
    dry_mass_kg: float = 0.0

    def at(self, times: np.ndarray, time_s: np.ndarray) -> FlightWorldRecord:
        """The record interpolated (linearly) at ``times`` from its sample times ``time_s``."""
        return FlightWorldRecord(
            wind_m_s=_interp_rows(times, time_s, self.wind_m_s),
            gimbal_command_rad=np.interp(times, time_s, self.gimbal_command_rad),
            mass_kg=np.interp(times, time_s, self.mass_kg),
            dry_mass_kg=self.dry_mass_kg,
        )

    def hud_values(self, k: int) -> dict[str, float | None]:
        """The :class:`~starship_mj.hud.HudState` world fields at row ``k``."""
        m0, m = float(self.mass_kg[0]), float(self.mass_kg[k])
        burning = bool(np.any(self.mass_kg != m0))
        fraction = None
        if self.dry_mass_kg > 0.0 and burning:
            fraction = (m - self.dry_mass_kg) / (m0 - self.dry_mass_kg)
        return {
            "wind_up_m_s": float(self.wind_m_s[k, 0]),
            "wind_north_m_s": float(self.wind_m_s[k, 1]),
            "gimbal_command_rad": float(self.gimbal_command_rad[k]),
            "propellant_used_kg": m0 - m if burning else None,
            "propellant_fraction": fraction,
        }


@dataclass(frozen=True)
class PlanTrail:
    """A plan that took over in flight (an MPC's re-plan): drawn from ``effect_s`` until the
    next one takes over.

    ``effect_s`` the flight time it took effect (s); ``qpos`` (m, 3) the plan's path as
    ``[north_m, altitude_m (CM), pitch_rad]``, in flight order.
    """

    effect_s: float
    qpos: np.ndarray


@dataclass(frozen=True)
class FlightRecord:
    """A flown trajectory to animate (what the replay records), plus the optimal reference.

    Attributes
    ----------
    time_s : numpy.ndarray, shape (n,)
        Sample times, s, strictly increasing.
    qpos : numpy.ndarray, shape (n, 3)
        MuJoCo generalised positions ``[north_m, altitude_m (CM), pitch_rad]``.
    throttle : numpy.ndarray, shape (n,)
        Throttle fraction, 0 = engine off.
    gimbal_rad : numpy.ndarray, shape (n,)
        Gimbal angle, rad (thrust along ``pitch + gimbal``).
    reference_qpos : numpy.ndarray, shape (m, 3)
        The optimal trajectory in the same coordinates (drawn as a trail); may have m = 0.
    reference_time_s : numpy.ndarray, shape (m,)
        Times of ``reference_qpos``, s.
    touchdown_time_s : float or None
        Time the first leg touched the ground, if it did.
    qvel : numpy.ndarray, shape (n, 3), optional
        ``[v_north, v_up, pitch_rate]``; when absent the HUD differentiates ``qpos``.
    vehicle : starship_mj.scenario.Vehicle
        The flown vehicle (default the seed's): the scene shows its geometry, the HUD its throttle
        floor and gimbal range.
    world : FlightWorldRecord, optional
        What the world did (wind, commanded gimbal, mass); the HUD shows it. None: the first
        stage's HUD.
    plans : tuple of PlanTrail
        The plans that took over in flight, by ``effect_s`` (an MPC's re-plans; empty for the
        other modes): each frame draws the one in effect beside the reference.
    """

    time_s: np.ndarray
    qpos: np.ndarray
    throttle: np.ndarray
    gimbal_rad: np.ndarray
    reference_qpos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    reference_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    touchdown_time_s: float | None = None
    qvel: np.ndarray | None = None
    vehicle: Vehicle = field(default_factory=Vehicle)
    world: FlightWorldRecord | None = None
    plans: tuple[PlanTrail, ...] = ()

    def __post_init__(self) -> None:
        def arr(name: str, shape: tuple[int | None, ...]) -> np.ndarray:
            a = np.asarray(getattr(self, name), dtype=float)
            ok = a.ndim == len(shape) and all(
                s is None or s == d for s, d in zip(shape, a.shape, strict=True)
            )
            if not ok:
                raise ValueError(f"FlightRecord.{name}: expected shape {shape}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"FlightRecord.{name}: contains NaN or inf")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
            return a

        t = arr("time_s", (None,))
        n = t.shape[0]
        if n < 1:
            raise ValueError("FlightRecord.time_s: needs at least one sample")
        if n > 1 and not np.all(np.diff(t) > 0):
            raise ValueError("FlightRecord.time_s: must be strictly increasing")
        arr("qpos", (n, 3))
        arr("throttle", (n,))
        arr("gimbal_rad", (n,))
        m = np.asarray(self.reference_time_s).shape[0] if np.ndim(self.reference_time_s) else -1
        arr("reference_time_s", (None,))
        arr("reference_qpos", (m, 3))
        if self.qvel is not None:
            arr("qvel", (n, 3))
        if self.world is not None and self.world.wind_m_s.shape[0] != n:
            raise ValueError(f"FlightRecord.world: expected {n} samples")
        if self.touchdown_time_s is not None:
            object.__setattr__(self, "touchdown_time_s", float(self.touchdown_time_s))
        effects = [p.effect_s for p in self.plans]
        if any(b < a for a, b in zip(effects, effects[1:], strict=False)):
            raise ValueError("FlightRecord.plans: must be in order of effect_s")
        for p in self.plans:
            q = np.asarray(p.qpos, dtype=float)
            if q.ndim != 2 or q.shape[1] != 3 or not np.all(np.isfinite(q)):
                raise ValueError(f"FlightRecord.plans: qpos must be finite (m, 3), got {q.shape}")

    def velocities(self) -> np.ndarray:
        """Return ``qvel`` (n, 3), differentiated from ``qpos`` when not recorded."""
        if self.qvel is not None:
            return self.qvel
        if self.time_s.shape[0] < 2:
            return np.zeros_like(self.qpos)
        return np.gradient(self.qpos, self.time_s, axis=0)


@dataclass(frozen=True)
class RenderResult:
    """What :func:`render_flight` wrote and how fast.

    Attributes
    ----------
    mp4_path, poster_path : pathlib.Path
        The video and its poster image.
    frames : int
        Frames in the video (including the hold at the end).
    fps : float
        Effective frame rate (``1 / (n * dt)``), frames per second of video.
    frame_period_s : float
        Simulation time between frames, s (a multiple of the model timestep).
    width, height : int
        Frame size, pixels.
    camera, quality, backend : str
        Settings used (``backend`` is ``"egl"`` or ``"osmesa"``).
    wall_s : float
        Wall-clock time of the whole render, s.
    render_fps : float
        Frames produced per wall-clock second, end to end (render + HUD + encode).
    """

    mp4_path: pathlib.Path
    poster_path: pathlib.Path
    frames: int
    fps: float
    frame_period_s: float
    width: int
    height: int
    camera: str
    quality: str
    backend: str
    wall_s: float
    render_fps: float


def frame_times(t0: float, t1: float, fps: float, dt: float) -> tuple[np.ndarray, float]:
    """Frame times on the simulation grid.

    Parameters
    ----------
    t0, t1 : float
        First and last time of the record, s.
    fps : float
        Requested frames per second.
    dt : float
        Simulation timestep, s.

    Returns
    -------
    times : numpy.ndarray, shape (k,)
        ``t0 + i * n * dt`` for ``i = 0 ..`` while ``<= t1`` (n = max(1, round(1/(fps dt)))).
    period : float
        ``n * dt``, s; the effective frame rate is ``1 / period``.
    """
    if fps <= 0 or dt <= 0:
        raise ValueError("fps and dt must be positive")
    n = max(1, round(1.0 / (fps * dt)))
    period = n * dt
    count = int(math.floor((t1 - t0) / period + 1e-9)) + 1
    return t0 + period * np.arange(count), period


def _interp_rows(t: np.ndarray, tp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column of ``fp`` (len(tp), k) at times ``t``."""
    if fp.ndim == 1:
        return np.interp(t, tp, fp)
    return np.stack([np.interp(t, tp, fp[:, j]) for j in range(fp.shape[1])], axis=1)


def _poster_index(times: np.ndarray, qpos_f: np.ndarray, thr_f: np.ndarray) -> int:
    """Pick a telling frame: mid-flip (pitch nearest -45 deg) with the engine lit, else the middle."""
    lit = thr_f > 0.05
    if np.any(lit):
        score = np.abs(qpos_f[:, 2] + math.pi / 4) + np.where(lit, 0.0, 10.0)
        return int(np.argmin(score))
    return len(times) // 2


class _SceneDecor:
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


@dataclass(frozen=True)
class _FrameSink:
    """Where finished frames go: the encoder, the progress bar and the poster.

    ``hud`` draws on the frames as encoded; ``poster_hud`` is set when they go to the encoder at
    GL size (ffmpeg upscales them): the poster then gets its own full-size composition.
    """

    writer: Any
    bar: Any
    hud: Hud
    poster: pathlib.Path
    poster_k: int
    n_hold: int
    size: tuple[int, int]  # output (width, height)
    poster_hud: Hud | None = None


class _Finisher:
    """Background thread: flip, HUD, poster and encode, overlapped with GL rendering.

    A bounded queue keeps memory constant (at most ``depth`` frames in flight). The ffmpeg pipe
    write and most Pillow/NumPy work release the GIL, so on two cores this overlaps with
    ``mjr_render``/``mjr_readPixels`` in the main thread.
    """

    def __init__(self, sink: _FrameSink, depth: int = 3) -> None:
        self.size = sink.size
        self.writer, self.hud, self.bar = sink.writer, sink.hud, sink.bar
        self.poster_hud = sink.poster_hud
        self.poster, self.poster_k, self.n_hold = sink.poster, sink.poster_k, sink.n_hold
        self.queue: queue.Queue[tuple[int, np.ndarray, HudState] | None] = queue.Queue(depth)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="render-finisher", daemon=True)
        self.thread.start()

    def put(self, k: int, rgb: np.ndarray, state: HudState) -> None:
        """Hand over frame ``k`` (bottom-up rows, as read from GL)."""
        while True:
            if self.error is not None:
                raise RuntimeError("frame encoding failed") from self.error
            try:
                self.queue.put((k, rgb, state), timeout=0.5)
                return
            except queue.Full:
                continue

    def _run(self) -> None:
        from PIL import Image

        frame = None
        try:
            while True:
                item = self.queue.get()
                if item is None:
                    break
                k, rgb, state = item
                frame = np.ascontiguousarray(rgb[::-1])
                if self.poster_hud is not None:
                    if k == self.poster_k:
                        full = np.array(
                            Image.fromarray(frame).resize(self.size, Image.Resampling.BILINEAR)
                        )
                        self.poster_hud.draw(full, state)
                        Image.fromarray(full).save(self.poster)
                    self.hud.draw(frame, state)
                    self.writer.append_data(frame)
                    self.bar.update(1)
                    continue
                if frame.shape[:2] != self.size[::-1]:
                    frame = np.array(
                        Image.fromarray(frame).resize(self.size, Image.Resampling.BILINEAR)
                    )
                self.hud.draw(frame, state)
                self.writer.append_data(frame)
                if k == self.poster_k:
                    Image.fromarray(frame).save(self.poster)
                self.bar.update(1)
            if frame is not None:
                for _ in range(self.n_hold):
                    self.writer.append_data(frame)
                    self.bar.update(1)
            self.writer.close()
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            self.error = exc
            while True:  # drain so the producer never blocks
                try:
                    if self.queue.get_nowait() is None:
                        break
                except queue.Empty:
                    break

    def finish(self) -> None:
        """Flush, close the writer and join; re-raise a worker error."""
        if self.thread.is_alive():
            while self.thread.is_alive():
                try:
                    self.queue.put(None, timeout=0.5)
                    break
                except queue.Full:
                    continue
            self.thread.join()
        if self.error is not None:
            raise RuntimeError(f"frame encoding failed: {self.error}") from self.error


def _linear_skybox_filter(mujoco: Any, con: Any) -> bool:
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


def _open_writer(
    path: pathlib.Path, fps: float, preset: QualityPreset, scale_to: tuple[int, int] | None = None
) -> Any:
    """Streaming H.264 writer; ``scale_to`` = (width, height) makes ffmpeg upscale the frames."""
    import imageio.v2 as imageio

    scale = [] if scale_to is None else ["-vf", f"scale={scale_to[0]}:{scale_to[1]}:flags=bilinear"]

    return imageio.get_writer(
        str(path),
        format="FFMPEG",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        macro_block_size=2,
        quality=None,
        ffmpeg_log_level="error",
        ffmpeg_params=[
            "-preset",
            preset.x264_preset,
            "-crf",
            str(preset.crf),
            "-movflags",
            "+faststart",
            *scale,
        ],
    )


@dataclass(frozen=True)
class RenderSettings:
    """How to render a flight.

    Attributes
    ----------
    camera : {"tracking", "wide", "pad", "split"}
        Follow the vehicle (default), fixed view of the whole descent, low view near the pad, or
        tracking and wide side by side.
    width, height : int
        Frame size, pixels; both must be even (yuv420p), at most 1920 x 1080 unless the model's
        off-screen buffer is larger.
    fps : float
        Requested frame rate; the effective rate keeps frame times on the timestep grid
        (see :func:`frame_times`).
    quality : {"fast", "default", "high"}
        See :data:`QUALITY`.
    gl : {"egl", "osmesa"}, optional
        Force a GL backend instead of probing EGL then OSMesa.
    progress : bool
        Show a tqdm progress bar (frames/s) on stderr.
    hold_s : float
        Seconds of still frames appended after the last sample.
    title : str, optional
        Caption shown in the top-right corner (default: the camera name).
    """

    camera: str = "tracking"
    width: int = 1280
    height: int = 720
    fps: float = 30.0
    quality: str = "default"
    gl: str | None = None
    progress: bool = True
    hold_s: float = 1.0
    title: str | None = None

    def check(self) -> None:
        """Raise ValueError for a bad camera, quality, size or fps."""
        if self.camera not in CAMERAS:
            raise ValueError(f"camera must be one of {', '.join(CAMERAS)}; got {self.camera!r}")
        if self.quality not in QUALITY:
            raise ValueError(f"quality must be one of {', '.join(QUALITY)}; got {self.quality!r}")
        w, h = self.width, self.height
        if w <= 0 or h <= 0 or w % 2 or h % 2:
            raise ValueError(f"width and height must be positive and even; got {w}x{h}")
        if not self.fps > 0:
            raise ValueError(f"fps must be positive; got {self.fps}")

    @property
    def preset(self) -> QualityPreset:
        """The quality level's render and encode settings."""
        return QUALITY[self.quality]

    @property
    def gl_size(self) -> tuple[int, int]:
        """GL render size: the output size times the preset's render scale, kept even."""
        scale = self.preset.render_scale
        return (
            max(2, 2 * round(self.width * scale / 2)),
            max(2, 2 * round(self.height * scale / 2)),
        )

    @property
    def encoder_scales(self) -> bool:
        """True when frames go to ffmpeg at GL size and ffmpeg upscales them."""
        return self.preset.scale_in_encoder and self.gl_size != (self.width, self.height)


@dataclass(frozen=True)
class _FramePlan:
    """Every video frame's time and the record's values at it (linear interpolation).

    ``times`` (k,), ``qpos``/``qvel`` (k, 3), ``throttle``/``gimbal_rad`` (k,); ``period`` the
    simulation time between frames (s), ``n_hold`` still frames after the last one,
    ``poster_k`` the frame that becomes the poster.
    """

    times: np.ndarray
    period: float
    n_hold: int
    qpos: np.ndarray
    qvel: np.ndarray
    throttle: np.ndarray
    gimbal_rad: np.ndarray
    poster_k: int
    touchdown_time_s: float | None
    world: FlightWorldRecord | None = None

    @property
    def fps(self) -> float:
        """The effective frame rate (frames per second of video)."""
        return 1.0 / self.period

    @property
    def frames(self) -> int:
        """Frames in the video, including the hold at the end."""
        return len(self.times) + self.n_hold

    def hud_state(self, k: int) -> HudState:
        """What the HUD shows on frame ``k``."""
        t, td = float(self.times[k]), self.touchdown_time_s
        return HudState(
            time_s=t,
            altitude_m=float(self.qpos[k, 1]),
            v_up_m_s=float(self.qvel[k, 1]),
            v_north_m_s=float(self.qvel[k, 0]),
            pitch_rad=float(self.qpos[k, 2]),
            throttle=float(self.throttle[k]),
            gimbal_rad=float(self.gimbal_rad[k]),
            touched_down=td is not None and t >= td,
            **({} if self.world is None else self.world.hud_values(k)),  # type: ignore[arg-type]
        )


def _plan_frames(flight: FlightRecord, settings: RenderSettings, dt: float) -> _FramePlan:
    """Frame times on the model's timestep grid and the record interpolated at them."""
    times, period = frame_times(float(flight.time_s[0]), float(flight.time_s[-1]), settings.fps, dt)
    qpos_f = _interp_rows(times, flight.time_s, flight.qpos)
    thr_f = np.interp(times, flight.time_s, flight.throttle)
    return _FramePlan(
        times=times,
        period=period,
        n_hold=max(0, int(round(settings.hold_s * (1.0 / period)))),
        qpos=qpos_f,
        qvel=_interp_rows(times, flight.time_s, flight.velocities()),
        throttle=thr_f,
        gimbal_rad=np.interp(times, flight.time_s, flight.gimbal_rad),
        poster_k=_poster_index(times, qpos_f, thr_f),
        touchdown_time_s=flight.touchdown_time_s,
        world=None if flight.world is None else flight.world.at(times, flight.time_s),
    )


def _scene_model(mujoco: Any, geometry: VehicleGeometry, settings: RenderSettings) -> Any:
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


def _huds(flight: FlightRecord, settings: RenderSettings) -> tuple[Hud, Hud | None]:
    """The HUD of the encoded frames and, when the encoder upscales, the poster's own."""
    title = (
        settings.title if settings.title is not None else f"starship-mj | {settings.camera} camera"
    )

    def make_hud(w: int, h: int) -> Hud:
        return Hud(
            w,
            h,
            altitude_max_m=float(max(np.max(flight.qpos[:, 1]), 1.0)),
            speed_max_m_s=float(max(np.max(np.abs(flight.velocities()[:, :2])), 1.0)),
            throttle_min=flight.vehicle.throttle_min,
            gimbal_max_rad=math.radians(flight.vehicle.gimbal_max_deg),
            title=title,
            world=flight.world is not None,
            wind_max_m_s=20.0
            if flight.world is None
            else float(max(np.max(np.abs(flight.world.wind_m_s)), 1.0)),
        )

    if settings.encoder_scales:
        return make_hud(*settings.gl_size), make_hud(settings.width, settings.height)
    return make_hud(settings.width, settings.height), None


class _GLScene:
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
        _linear_skybox_filter(mujoco, self.con)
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

    def draw(self, data: Any, decor: _SceneDecor, plan: _FramePlan, k: int) -> np.ndarray:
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


def _close_quietly(writer: Any) -> None:
    """Close a writer on the way out (a no-op once the finisher closed it); keep the first error."""
    try:
        writer.close()
    except Exception:  # noqa: BLE001 - already failing, or already closed
        pass


def _encode(
    mujoco: Any,
    gl_scene: _GLScene,
    flight: FlightRecord,
    plan: _FramePlan,
    settings: RenderSettings,
    tmp_mp4: pathlib.Path,
    tmp_poster: pathlib.Path,
    out_name: str,
) -> None:
    """Render every frame of ``plan`` and stream it, with the HUD, into ``tmp_mp4``."""
    from tqdm import tqdm

    model = gl_scene.model
    hud, poster_hud = _huds(flight, settings)
    with contextlib.ExitStack() as stack:
        writer = _open_writer(
            tmp_mp4,
            plan.fps,
            settings.preset,
            scale_to=(settings.width, settings.height) if settings.encoder_scales else None,
        )
        stack.callback(_close_quietly, writer)
        bar = tqdm(
            total=plan.frames,
            unit="frame",
            desc=f"render {out_name}",
            disable=not settings.progress,
            leave=False,
        )
        stack.callback(bar.close)
        size = (settings.width, settings.height)
        sink = _FrameSink(
            writer, bar, hud, tmp_poster, plan.poster_k, plan.n_hold, size, poster_hud
        )
        finisher = _Finisher(sink)
        decor = _SceneDecor(mujoco, model, flight)
        data = mujoco.MjData(model)
        try:
            for k in range(len(plan.times)):
                data.qpos[:] = plan.qpos[k]
                data.qvel[:] = 0.0
                mujoco.mj_forward(model, data)
                finisher.put(k, gl_scene.draw(data, decor, plan, k), plan.hud_state(k))
        finally:
            finisher.finish()  # re-raises an error of the worker thread


def render_flight(
    flight: FlightRecord,
    out_mp4: pathlib.Path | str,
    settings: RenderSettings | None = None,
) -> RenderResult:
    """Render ``flight`` to an H.264 MP4 and a poster PNG (``<stem>_poster.png``).

    Stages: check the settings, build the scene with the flown vehicle, plan the frames, open the
    GL scene, render and encode into temporary files, move them into place.

    Parameters
    ----------
    flight : FlightRecord
        The trajectory and controls to show, and the vehicle.
    out_mp4 : path
        Output video. Written to a temporary file in the same folder, renamed on success.
    settings : RenderSettings, optional
        Camera, size, frame rate, quality, GL backend, progress, hold, title (default
        ``RenderSettings()``).

    Returns
    -------
    RenderResult

    Raises
    ------
    RenderBackendError
        No working off-screen GL backend.
    ValueError
        Bad camera, quality, size or fps.
    """
    settings = RenderSettings() if settings is None else settings
    settings.check()
    out_mp4 = pathlib.Path(out_mp4)
    out_mp4.parent.mkdir(parents=True, exist_ok=True)
    poster = out_mp4.with_name(out_mp4.stem + "_poster.png")
    wall0 = time.perf_counter()

    backend = select_backend(settings.gl)  # sets MUJOCO_GL / PYOPENGL_PLATFORM before mujoco
    import mujoco

    model = _scene_model(mujoco, flight.vehicle.geometry, settings)
    plan = _plan_frames(flight, settings, float(model.opt.timestep))
    # Both files are rendered into temporary files beside them and renamed only if all succeeds.
    with atomic_path(out_mp4) as tmp_mp4, atomic_path(poster) as tmp_poster:
        gl_scene = _GLScene(mujoco, backend, model, settings)
        try:
            _encode(mujoco, gl_scene, flight, plan, settings, tmp_mp4, tmp_poster, out_mp4.name)
        finally:
            gl_scene.free()
    wall = time.perf_counter() - wall0
    return RenderResult(
        mp4_path=out_mp4,
        poster_path=poster,
        frames=plan.frames,
        fps=plan.fps,
        frame_period_s=plan.period,
        width=settings.width,
        height=settings.height,
        camera=settings.camera,
        quality=settings.quality,
        backend=backend,
        wall_s=wall,
        render_fps=plan.frames / wall if wall > 0 else float("nan"),
    )


def synthetic_flight(duration_s: float = 9.0, dt: float = 1.0 / 600.0) -> FlightRecord:
    """A plausible belly-flop-and-landing record for tests and benchmarks (no solver needed).

    Falls horizontally from 550 m at -123 m/s, flips upright with the engine lit and lands at
    the pad with the CM at 20 m. Smooth closed-form curves, not a solution of the dynamics.

    Parameters
    ----------
    duration_s : float
        Flight time, s.
    dt : float
        Sample period, s.

    Returns
    -------
    FlightRecord
    """
    from scipy.interpolate import CubicHermiteSpline  # here: only tests and benchmarks need it

    t = np.arange(0.0, duration_s + 0.5 * dt, dt)
    s = t / duration_s
    # Altitude: cubic Hermite from 550 m @ -123 m/s to 20 m @ 0 m/s.
    alt = CubicHermiteSpline([0.0, duration_s], [550.0, 20.0], [-123.0, 0.0])(t)
    alt = np.maximum(alt, 20.0)
    north = 60.0 * np.sin(np.pi * s) * (1 - s)
    flip = 1.0 / (1.0 + np.exp(-(s - 0.45) * 14.0))
    pitch = -np.pi / 2 * (1 - flip) + 0.12 * np.sin(np.pi * flip) * np.exp(
        -(((s - 0.6) / 0.2) ** 2)
    )
    throttle = np.where(s > 0.25, 0.45 + 0.55 * np.exp(-(((s - 0.5) / 0.18) ** 2)), 0.0)
    gimbal = np.radians(12.0) * np.sin(2 * np.pi * (s - 0.25) / 0.75) * (s > 0.25)
    ref = np.stack([north * 0.9, alt, pitch], axis=1)[::30]
    return FlightRecord(
        time_s=t,
        qpos=np.stack([north, alt, pitch], axis=1),
        throttle=throttle,
        gimbal_rad=gimbal,
        reference_qpos=ref,
        reference_time_s=t[::30],
        touchdown_time_s=float(duration_s),
    )
