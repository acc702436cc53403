"""The video's frames: their times on the model's timestep grid (:func:`frame_times`), the
record interpolated at them (:class:`FramePlan`) and the poster frame."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from starship_mj.hud import HudState
from starship_mj.render.records import FlightRecord, FlightWorldRecord, interp_rows
from starship_mj.render.settings import RenderSettings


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


def poster_index(times: np.ndarray, qpos_f: np.ndarray, thr_f: np.ndarray) -> int:
    """Pick a telling frame: mid-flip (pitch nearest -45 deg) with the engine lit, else the middle."""
    lit = thr_f > 0.05
    if np.any(lit):
        score = np.abs(qpos_f[:, 2] + math.pi / 4) + np.where(lit, 0.0, 10.0)
        return int(np.argmin(score))
    return len(times) // 2


@dataclass(frozen=True)
class FramePlan:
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


def plan_frames(flight: FlightRecord, settings: RenderSettings, dt: float) -> FramePlan:
    """Frame times on the model's timestep grid and the record interpolated at them."""
    times, period = frame_times(float(flight.time_s[0]), float(flight.time_s[-1]), settings.fps, dt)
    qpos_f = interp_rows(times, flight.time_s, flight.qpos)
    thr_f = np.interp(times, flight.time_s, flight.throttle)
    return FramePlan(
        times=times,
        period=period,
        n_hold=max(0, int(round(settings.hold_s * (1.0 / period)))),
        qpos=qpos_f,
        qvel=interp_rows(times, flight.time_s, flight.velocities()),
        throttle=thr_f,
        gimbal_rad=np.interp(times, flight.time_s, flight.gimbal_rad),
        poster_k=poster_index(times, qpos_f, thr_f),
        touchdown_time_s=flight.touchdown_time_s,
        world=None if flight.world is None else flight.world.at(times, flight.time_s),
    )
