"""MuJoCo flight of a solved trajectory: open loop or with a tracking layer, down to touchdown.

The pieces, one concept per module:

:mod:`~starship_mj.sim.model`
    The scene with the scenario's vehicle (built by :mod:`starship_mj.vehicle_spec`), with mass,
    pitch inertia and gravity taken from the scenario; the constants derived from its collision
    outline; conversion between MuJoCo's ``qpos/qvel`` and the seed-ordered state.
:mod:`~starship_mj.sim.callback`
    The force callback (``mujoco.set_mjcb_control``) that writes the ONE physics' wrench into
    ``qfrc_applied`` at every RK4 stage, installed by a context manager that always restores the
    previous callback and re-raises what the callback raised.
:mod:`~starship_mj.sim.native`
    The same force callback, stepping loop and settling loop in C (generated from the traced
    physics, compiled once and cached), installed as a C function pointer: bit-identical to the
    Python path, which stays the reference and the fallback (``docs/architecture.md``).
:mod:`~starship_mj.sim.tracking`
    The tracking layer's gain design: time-varying discrete LQR along the reference, then a
    terminal descent-rate law tied to height above the ground (``docs/tracking.md``).
:mod:`~starship_mj.sim.replay`
    :func:`fly`: one flight to touchdown, settling, and the verdict (:class:`FlightResult`).
"""

from starship_mj.sim.replay import MODES, FlightResult, TouchdownState, fly
from starship_mj.sim.tracking import TrackingGains, design_tracking

__all__ = ["MODES", "FlightResult", "TouchdownState", "TrackingGains", "design_tracking", "fly"]
