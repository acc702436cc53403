"""Headless MP4 animation of a flown trajectory in the MuJoCo scene (``mjcf/scene.xml``).

The renderer does not simulate. For each video frame it sets ``data.qpos`` from a
:class:`FlightRecord` (linear interpolation between samples), runs ``mj_forward`` for the poses and
renders off-screen (EGL, else OSMesa; see :mod:`starship_mj.gl_backend`). On top of MuJoCo's scene
it adds user geoms: the engine plume (length follows throttle, direction follows the gimbaled
thrust), the reference trajectory as a trail (with an MPC, the plan in effect beside it) and the
flown path so far. A Pillow HUD shows time,
altitude, speeds, pitch, throttle and gimbal as bars. Frames stream into ``libx264`` (constant
memory) in a temporary file that is renamed into place only on success, and a poster PNG is
written beside the MP4.

Frame times are exact multiples of the model timestep ``dt`` (1/600 s in the shipped MJCF):
``t_k = t_0 + k * n * dt`` with ``n = max(1, round(1 / (fps * dt)))``; the video's frame rate is
the effective ``1 / (n * dt)`` (exactly 30 or 50 fps with dt = 1/600 s).

``mujoco`` is imported only inside :func:`render_flight`, after the backend probe has set
``MUJOCO_GL``/``PYOPENGL_PLATFORM``.

The parts, by what they do: :mod:`~starship_mj.render.records` (what is animated),
:mod:`~starship_mj.render.settings` (cameras, quality), :mod:`~starship_mj.render.frames` (frame
times and the record at them), :mod:`~starship_mj.render.scene` (model, GL context, user geoms),
:mod:`~starship_mj.render.encoding` (HUD overlay and H.264); this module runs them
(:func:`render_flight`).
"""

from __future__ import annotations

import contextlib
import math
import pathlib
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from starship_mj.gl_backend import select_backend
from starship_mj.hud import Hud
from starship_mj.render.encoding import Finisher, FrameSink, close_quietly, open_writer
from starship_mj.render.frames import FramePlan, frame_times, plan_frames
from starship_mj.render.records import FlightRecord, FlightWorldRecord, PlanTrail, synthetic_flight
from starship_mj.render.scene import GLScene, SceneDecor, scene_model
from starship_mj.render.settings import CAMERAS, QUALITY, QualityPreset, RenderSettings
from starship_mj.results import atomic_path

__all__ = [
    "CAMERAS",
    "QUALITY",
    "FlightRecord",
    "FlightWorldRecord",
    "PlanTrail",
    "QualityPreset",
    "RenderResult",
    "RenderSettings",
    "frame_times",
    "render_flight",
    "synthetic_flight",
]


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
            landing_altitude_m=flight.vehicle.cm_to_gimbal_m,
        )

    if settings.encoder_scales:
        return make_hud(*settings.gl_size), make_hud(settings.width, settings.height)
    return make_hud(settings.width, settings.height), None


def _encode(
    mujoco: Any,
    gl_scene: GLScene,
    flight: FlightRecord,
    plan: FramePlan,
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
        writer = open_writer(
            tmp_mp4,
            plan.fps,
            settings.preset,
            scale_to=(settings.width, settings.height) if settings.encoder_scales else None,
        )
        stack.callback(close_quietly, writer)
        bar = tqdm(
            total=plan.frames,
            unit="frame",
            desc=f"render {out_name}",
            disable=not settings.progress,
            leave=False,
        )
        stack.callback(bar.close)
        size = (settings.width, settings.height)
        sink = FrameSink(writer, bar, hud, tmp_poster, plan.poster_k, plan.n_hold, size, poster_hud)
        finisher = Finisher(sink)
        decor = SceneDecor(mujoco, model, flight)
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

    model = scene_model(mujoco, flight.vehicle.geometry, settings)
    plan = plan_frames(flight, settings, float(model.opt.timestep))
    # Both files are rendered into temporary files beside them and renamed only if all succeeds.
    with atomic_path(out_mp4) as tmp_mp4, atomic_path(poster) as tmp_poster:
        gl_scene = GLScene(mujoco, backend, model, settings)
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
