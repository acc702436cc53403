"""An on-board estimate of the flown vehicle's thrust-to-mass ratio (for the MPC's re-plans).

A vehicle a few percent heavier or weaker than the plan's model brakes less than every plan
expects: minimum-effort re-plans on the nominal model brake as late as the nominal vehicle
could, then turn infeasible (``docs/guidance.md``, "Thrust-to-mass estimate"). The controller
knows what it asked the engine for and sees its vertical velocity, so it can measure how much
the engine actually delivers.

The velocity change since the start, less gravity, is regressed on what the model predicts
from the engine and from the aerodynamics separately, in both axes (the belly-flop points the
engine north: only the north axis sees it before the flip)::

    Y(t) = v(t) - v(0) + g t e_up  =  eta * X_T(t) + alpha * X_A(t)

with ``X_T = integral of the model's thrust acceleration`` at the flown controls and the known
mass, ``X_A`` the same for the aerodynamic force (in the plan's steady wind). The navigation
filter's north-acceleration bias is not subtracted: that bias absorbs every unmodelled north
acceleration, the engine's shortfall during the belly-flop included, which is this regression's
signal. ``eta`` is the
flown thrust-to-mass ratio over the model's; ``alpha`` absorbs the aerodynamic dispersion, which
would otherwise be read as thrust. Least squares over every control instant with a Gaussian prior
``(1, 1)``: cumulative regressors make a constant estimation offset of ``v_up`` fade as ``X_T``
grows, and the prior keeps the estimate at the model until the data says otherwise.
"""

from __future__ import annotations

import math

from starship_mj.layout import PHI, R_UP, V_NORTH, V_UP
from starship_mj.physics import VehicleParams
from starship_mj.scenario import Wind
from starship_mj.sim.callback import float_wrench
from starship_mj.world.wind import steady_wind_north_m_s

# Prior 1-sigma of eta (the thrust and mass dispersions together are a few percent; a wide
# prior lets the data move it within the first second of thrust).
ETA_PRIOR_SIGMA = 0.05
# Prior 1-sigma of alpha (the aerodynamic coefficients are dispersed by ~10 % per column).
ALPHA_PRIOR_SIGMA = 0.15
# 1-sigma of Y per instant (m/s): the velocity estimate's error plus unmodelled gusts, inflated
# because successive instants' errors are correlated (a filter's estimate, turbulence).
Y_SIGMA_M_S = 0.3
# The estimate is kept within these bounds (a reading outside them is a fault, not a vehicle).
ETA_BOUNDS = (0.85, 1.15)


class ThrustToMassEstimate:
    """Least-squares ``eta`` (flown over modelled thrust-to-mass) from the seen vertical motion.

    Parameters
    ----------
    params : VehicleParams
        The model's vehicle (the plan's nominal one).
    wind : Wind or None
        The plan's steady wind (its aerodynamic force is the model's); None in still air.
    """

    def __init__(self, params: VehicleParams, wind: Wind | None = None) -> None:
        self.params = params
        self.wind = wind
        self._wrench = float_wrench(params, wind=wind is not None)
        self.reset()

    def reset(self) -> None:
        """No observation yet: ``eta`` is the prior's 1."""
        self._prev: tuple[float, tuple[float, ...]] | None = None
        self._v0_m_s = (0.0, 0.0)  # (up, north)
        self._t0_s = 0.0
        self._x_t = [0.0, 0.0]  # the regressors (m/s), (up, north)
        self._x_a = [0.0, 0.0]

        w_eta, w_alpha = 1.0 / ETA_PRIOR_SIGMA**2, 1.0 / ALPHA_PRIOR_SIGMA**2
        # Normal equations scaled by Y_SIGMA^2: S theta = b, S = sum X X' + prior.
        s2 = Y_SIGMA_M_S**2
        self._s = [w_eta * s2, 0.0, w_alpha * s2]  # S11, S12, S22
        self._b = [w_eta * s2, w_alpha * s2]
        self.eta = 1.0
        self.alpha = 1.0

    def _accels(
        self, x: tuple[float, ...], control: tuple[float, float], mass_kg: float
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        """The model's thrust and aero accelerations ``((up, north), (up, north))`` (m/s^2)."""
        v_up, v_north, phi = x[V_UP], x[V_NORTH], x[PHI]
        if self.wind is None:
            total = self._wrench(v_up, v_north, phi, control[0], control[1])
            aero = self._wrench(v_up, v_north, phi, 0.0, 0.0)
        else:
            w_n = steady_wind_north_m_s(x[R_UP], self.wind)
            total = self._wrench(v_up, v_north, phi, control[0], control[1], 0.0, w_n)
            aero = self._wrench(v_up, v_north, phi, 0.0, 0.0, 0.0, w_n)
        thrust = ((total[0] - aero[0]) / mass_kg, (total[1] - aero[1]) / mass_kg)
        return thrust, (aero[0] / mass_kg, aero[1] / mass_kg)

    def observe(
        self, t_s: float, x: tuple[float, ...], control: tuple[float, float], mass_kg: float
    ) -> None:
        """One control instant: the seen state ``x`` at ``t_s`` (s) after ``control`` (the flown
        ``(throttle, gimbal_rad)`` since the previous instant) at the known ``mass_kg``."""
        if self._prev is None:
            self._prev = (t_s, x)
            self._v0_m_s, self._t0_s = (x[V_UP], x[V_NORTH]), t_s
            return
        t_prev, x_prev = self._prev
        dt = t_s - t_prev
        a_t0, a_a0 = self._accels(x_prev, control, mass_kg)
        a_t1, a_a1 = self._accels(x, control, mass_kg)
        self._prev = (t_s, x)
        ys = (
            x[V_UP] - self._v0_m_s[0] + self.params.gravity_m_s2 * (t_s - self._t0_s),
            x[V_NORTH] - self._v0_m_s[1],
        )
        s, b = self._s, self._b
        for axis in range(2):
            self._x_t[axis] += 0.5 * (a_t0[axis] + a_t1[axis]) * dt
            self._x_a[axis] += 0.5 * (a_a0[axis] + a_a1[axis]) * dt
            xt, xa, y = self._x_t[axis], self._x_a[axis], ys[axis]
            s[0] += xt * xt
            s[1] += xt * xa
            s[2] += xa * xa
            b[0] += xt * y
            b[1] += xa * y
        det = s[0] * s[2] - s[1] * s[1]
        if det <= 0.0 or not math.isfinite(det):
            return
        eta = (s[2] * b[0] - s[1] * b[1]) / det
        self.alpha = (s[0] * b[1] - s[1] * b[0]) / det
        self.eta = min(max(eta, ETA_BOUNDS[0]), ETA_BOUNDS[1])
