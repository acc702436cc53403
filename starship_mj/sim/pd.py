"""The ``pd`` mode: classic cascaded PD loops around the reference, then the shared terminal law.

Three loops (``docs/guidance.md`` has the tuning rationale), each a second-order closed loop of
bandwidth ``w`` and damping ``z`` (``kp = w^2``, ``kd = 2 z w``) on the nominal vehicle:

* **vertical** (throttle): ``a_up = -kp (up - up_ref) - kd (v_up - v_up_ref)``, as a throttle
  correction ``cos^2(phi_ref) m a_up / (F_max cos(phi))`` (the thrust's vertical share; ``cos``
  floored at 0.2);
* **lateral** (outer loop, pitch command): ``a_north = -kp (north - north_ref) - kd (v_north -
  v_north_ref)`` becomes a pitch offset ``a_north m / T`` (thrust ``T`` tilted by ``phi``
  accelerates ``(T / m) phi`` north; ``T`` is the reference's thrust, up to 3 g in the braking
  burn, where a fixed ``a_north / g`` triples the outer loop's gain and makes it ring against
  the attitude loop), weighted by ``cos^2(phi_ref)`` like the vertical loop (in the belly flop
  the aerodynamics, not the thrust, move the vehicle) and bounded by
  ``[pd] max_pitch_command_deg``;
* **attitude** (inner loop, gimbal): ``phi'' = -b delta`` with ``b = l_cm T / I``, gain-scheduled
  on the reference's thrust ``T = throttle_ref F_max`` (floored at the minimum throttle):
  ``delta = (kp (phi - phi_ref - offset) + kd (omega - omega_ref)) / b``.

The corrections add to the reference's controls (feedforward weight 1) and the sum is saturated
to the scenario's bounds. Below the switch height the terminal descent law takes over, the same
object every closed-loop mode uses (:class:`~starship_mj.sim.tracking.TerminalDescent`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from starship_mj.physics import PHI
from starship_mj.scenario import Scenario
from starship_mj.sim.tracking import HandoverController, TrackingGains, leg_height_m
from starship_mj.trajectory import Trajectory

# cos(phi) floor of the throttle correction: near horizontal the thrust has no vertical share and
# the correction would grow without bound (the same floor as the terminal law's inversion).
COS_FLOOR = 0.2


@dataclass(frozen=True)
class PDGains:
    """The PD law's numbers (nominal vehicle; plain floats and lists, picklable).

    ``reference`` rows are the reference state at the control instants ``i * T_c`` (seed order),
    ``thrust_n`` the reference thrust there (N), floored at the minimum throttle.
    """

    control_period_s: float
    reference: list[list[float]]
    thrust_n: list[float]
    kp_up: float
    kd_up: float
    kp_north: float
    kd_north: float
    kp_pitch: float
    kd_pitch: float
    max_pitch_offset_rad: float
    # cos^2 of the reference pitch at each control instant: the share of the translational loops
    # (thrust steers the vehicle only once it points down; in the belly flop the aero does).
    authority: list[float]
    mass_kg: float
    max_thrust_n: float
    gravity_m_s2: float
    arm_over_inertia: float  # l_cm / I (1/(kg m))
    terminal: TrackingGains


def _pd_pair(bandwidth_rad_s: float, damping: float) -> tuple[float, float]:
    """``(kp, kd)`` of the closed loop ``s^2 + 2 z w s + w^2``."""
    return bandwidth_rad_s**2, 2.0 * damping * bandwidth_rad_s


def design_pd(scenario: Scenario, gains: TrackingGains, reference: Trajectory) -> PDGains:
    """The PD law along ``reference``, at the control instants of its tracking design ``gains``
    (whose nominal vehicle and terminal-law parameters it shares)."""
    c = scenario.pd
    p = gains.nominal
    kp_up, kd_up = _pd_pair(c.vertical_bandwidth_rad_s, c.vertical_damping)
    kp_n, kd_n = _pd_pair(c.lateral_bandwidth_rad_s, c.lateral_damping)
    kp_a, kd_a = _pd_pair(c.attitude_bandwidth_rad_s, c.attitude_damping)
    return PDGains(
        control_period_s=gains.control_period_s,
        reference=gains.reference_state.tolist(),
        thrust_n=_reference_thrust_n(gains, reference, scenario.vehicle.throttle_min),
        kp_up=kp_up,
        kd_up=kd_up,
        kp_north=kp_n,
        kd_north=kd_n,
        kp_pitch=kp_a,
        kd_pitch=kd_a,
        max_pitch_offset_rad=math.radians(c.max_pitch_command_deg),
        authority=(np.cos(gains.reference_state[:, PHI]) ** 2).tolist(),
        mass_kg=p.mass_kg,
        max_thrust_n=p.max_thrust_n,
        gravity_m_s2=p.gravity_m_s2,
        arm_over_inertia=p.cm_to_gimbal_m / p.pitch_inertia_kg_m2,
        terminal=gains,
    )


def _reference_thrust_n(
    gains: TrackingGains, reference: Trajectory, throttle_min: float
) -> list[float]:
    thr = np.maximum(reference.control_at(gains.sample_time_s)[:, 0], throttle_min)
    return (thr * gains.nominal.max_thrust_n).tolist()


class PDController(HandoverController):
    """The online PD law (a :class:`starship_mj.sim.controller.Controller`)."""

    def __init__(self, gains: PDGains):
        # Behind known actuators: the lag-inverse feedforward, and the terminal law's hover LQR
        # on the augmented plant (docs/guidance.md, "pd").
        super().__init__(gains.terminal)
        self.g = gains
        self._n = len(gains.reference)
        aware = gains.terminal.actuator_aware
        if aware is not None:
            self._command_ref = aware.command_reference.tolist()

    def update(
        self, t: float, x: tuple[float, ...], height_m: float | None = None
    ) -> tuple[float, float, float]:
        """``(1, throttle correction, gimbal correction)``, or the terminal law's command."""
        g = self.g
        height = leg_height_m(g.terminal, x, height_m)
        if self.terminal.due(t, height):
            return (0.0, *self.terminal.command(x, height, t))
        i = min(int(t / g.control_period_s + 1e-6), self._n - 1)
        up_r, north_r, v_up_r, v_north_r, phi_r, omega_r = g.reference[i]
        up, north, v_up, v_north, phi, omega = x[:6]
        a_up = -g.kp_up * (up - up_r) - g.kd_up * (v_up - v_up_r)
        share = g.authority[i]
        d_thr = share * g.mass_kg * a_up / (g.max_thrust_n * max(math.cos(phi), COS_FLOOR))
        a_north = -g.kp_north * (north - north_r) - g.kd_north * (v_north - v_north_r)
        # Thrust tilted by phi accelerates (T / m) phi north: T is the reference's thrust here.
        offset = share * a_north * g.mass_kg / g.thrust_n[i]
        offset = min(max(offset, -g.max_pitch_offset_rad), g.max_pitch_offset_rad)
        b = g.arm_over_inertia * g.thrust_n[i]  # phi'' per radian of gimbal (1/s^2)
        d_gim = (g.kp_pitch * (phi - phi_r - offset) + g.kd_pitch * (omega - omega_r)) / b
        if self.memory is not None:
            return 0.0, *self._behind_actuators(t, i, d_thr, d_gim)
        return 1.0, d_thr, d_gim

    def _behind_actuators(
        self, t: float, i: int, d_thr: float, d_gim: float
    ) -> tuple[float, float]:
        """The whole command: the lag-inverse feedforward plus the PD correction, saturated and
        recorded in the memory."""
        memory, g = self.memory, self.g.terminal
        assert memory is not None
        c_thr, c_gim = self._command_ref[i]
        out = g.saturated(c_thr + d_thr, c_gim + d_gim)
        memory.issue(t, out)
        return out
