"""The controller interface every flight mode implements, and the laws ``fly`` builds itself.

A :class:`Controller` is what :func:`starship_mj.sim.fly` calls at every control instant
(``[tracking] control_rate_hz``) with the state the controller sees and the radar altimeter's
leg height; it answers ``(feedforward_weight, throttle, gimbal_rad)``: with weight 1 the command
is the reference's control (at every RK4 stage, :func:`starship_mj.sim.replay.stage_feedforward`)
plus this correction, with weight 0 the command itself. ``fly`` saturates the sum to the
scenario's bounds when :attr:`Controller.saturate` is set.

The laws (``docs/guidance.md``): ``open-loop`` (the trivial controller: weight 1, no correction,
no saturation), ``tracking`` (:class:`~starship_mj.sim.tracking.TrackingController`), ``pd``
(:class:`~starship_mj.sim.pd.PDController`); every closed-loop law ends with the same terminal
descent law (:class:`~starship_mj.sim.tracking.TerminalDescent`). ``mpc`` re-plans with the
optimizer, so it lives above both engines (:mod:`starship_mj.guidance`), which also holds the
registry of every mode.
"""

from __future__ import annotations

from typing import Any, Protocol

from starship_mj.defaults import SIM_MODES  # the modes fly builds without help
from starship_mj.scenario import Scenario
from starship_mj.sim.pd import PDController, design_pd
from starship_mj.sim.tracking import TrackingController, TrackingGains
from starship_mj.trajectory import Trajectory


class Controller(Protocol):
    """The control law of one flight (one object per flight: it may keep state)."""

    # Saturate the command to the scenario's throttle and gimbal bounds at every RK4 stage.
    saturate: bool

    @property
    def terminal_since_s(self) -> float | None:
        """When the terminal descent law took over (s), or None."""
        ...

    def reset(self, reference: Trajectory) -> None:
        """Ready to fly ``reference`` from its first state."""
        ...

    def update(
        self, t: float, x: tuple[float, ...], height_m: float | None
    ) -> tuple[float, float, float]:
        """``(feedforward_weight, throttle, gimbal_rad)`` at control instant ``t`` (s).

        ``x`` is the seed-ordered state the controller sees, ``height_m`` the leg height (m).
        """
        ...

    def summary(self) -> dict[str, Any]:
        """Extra keys for ``replay_<mode>.json`` (e.g. the MPC's ``replan``)."""
        ...


class OpenLoopController:
    """The trivial controller: the reference's controls, unsaturated; the plan's end cuts the
    engine (the feedforward is 0 past ``t_f``)."""

    saturate = False
    terminal_since_s = None
    # Its update is the same at every instant: a flight that navigates on nothing and issues no
    # actuator commands need not stop at the control instants to call it again.
    constant_command = True

    def reset(self, reference: Trajectory) -> None:
        """Nothing to reset."""

    def update(
        self, t: float, x: tuple[float, ...], height_m: float | None
    ) -> tuple[float, float, float]:
        """Weight 1, no correction: exactly the feedforward."""
        return 1.0, 0.0, 0.0

    def summary(self) -> dict[str, Any]:
        """No extra keys."""
        return {}


def sim_controller(
    mode: str, reference: Trajectory, scenario: Scenario, gains: TrackingGains | None
) -> Controller:
    """The controller of a :data:`SIM_MODES` mode (``gains``: the nominal tracking design, which
    holds the shared terminal law's parameters; required unless ``open-loop``)."""
    if mode == "open-loop":
        return OpenLoopController()
    if gains is None:
        raise ValueError(f"mode {mode!r} needs the tracking design (gains)")
    if mode == "tracking":
        return TrackingController(gains)
    if mode == "pd":
        return PDController(design_pd(scenario, gains, reference))
    raise ValueError(f"mode must be one of {SIM_MODES} here, got {mode!r}")


def needs_gains(mode: str) -> bool:
    """Whether ``mode``'s controller is built on the nominal tracking design."""
    return mode != "open-loop"


__all__ = [
    "SIM_MODES",
    "Controller",
    "OpenLoopController",
    "needs_gains",
    "sim_controller",
]
