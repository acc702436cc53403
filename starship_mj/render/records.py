"""What the renderer animates: a flown trajectory (:class:`FlightRecord`), the world's side of it
(:class:`FlightWorldRecord`) and the plans that took over in flight (:class:`PlanTrail`); and a
synthetic record for tests and benchmarks."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from starship_mj.scenario import Vehicle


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
            wind_m_s=interp_rows(times, time_s, self.wind_m_s),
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


def interp_rows(t: np.ndarray, tp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column of ``fp`` (len(tp), k) at times ``t``."""
    if fp.ndim == 1:
        return np.interp(t, tp, fp)
    return np.stack([np.interp(t, tp, fp[:, j]) for j in range(fp.shape[1])], axis=1)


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
