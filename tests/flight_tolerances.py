"""What the flight tests share: how closely MuJoCo's flight must agree with ``solve_ivp``'s, and
the propellant-burning world they fly (tests/test_sim.py, test_fast_path.py, test_flight_world.py).
"""

from __future__ import annotations

# MuJoCo RK4 at 1/150 s vs DOP853 at rtol 1e-11, the same controls and the same world: measured
# 2.3e-4 m and 6e-5 deg on the seed flight in still air; the acceptance limits are 1 mm, 1e-3 deg.
AGREEMENT_POSITION_M = 1e-3
AGREEMENT_PITCH_DEG = 1e-3
# The mass integrated beside MuJoCo's RK4 vs DOP853's, m(t) = m0 - int F / (Isp g0) dt: the flow
# varies with the throttle (~1e3 kg/s at full thrust), so 1e-3 kg over 9 s is the positions'
# relative accuracy.
AGREEMENT_MASS_KG = 1e-3
# The specific impulse (s) of the worlds whose engine burns propellant: a sea-level methalox
# engine's figure, so the mass falls by a realistic ~5 % over the landing burn.
ISP_S = 330.0
