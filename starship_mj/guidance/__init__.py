"""Guidance: every flight mode by name, and the laws that need the optimizer on board.

:data:`MODES` is the one registry of mode names (``replay --mode``, ``montecarlo --modes``,
``render --mode``, the envelope and the report read it); :func:`make_controller` builds the
:class:`~starship_mj.sim.controller.Controller` of a mode for one flight. ``open-loop``,
``tracking`` and ``pd`` are the simulator's own laws (:mod:`starship_mj.sim.controller`);
``mpc`` re-plans with the optimizer (:mod:`starship_mj.guidance.mpc`), which is why this package
sits above both engines. ``docs/guidance.md`` compares them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the engines load lazily: the CLI reads MODES before it parses arguments
    from starship_mj.physics import VehicleParams
    from starship_mj.scenario import Scenario
    from starship_mj.sim.controller import Controller
    from starship_mj.trajectory import Trajectory

# Every flight mode; the first three are the simulator's own (sim.controller.SIM_MODES).
MODES = ("open-loop", "tracking", "pd", "mpc")
# The MPC's latency model where the scenario says "auto" (SPEC: measured for a replay, a fixed
# budget for campaigns, which must be bit-identical whatever the executor).
REPLAY_LATENCY = "measured"
CAMPAIGN_LATENCY = "budget"


def check_modes(text: str) -> tuple[str, ...]:
    """The modes of a comma-separated ``--modes`` list (ValueError naming the bad one)."""
    modes = tuple(m.strip() for m in text.split(",") if m.strip())
    if not modes:
        raise ValueError(f"--modes: no mode given (modes: {', '.join(MODES)})")
    for m in modes:
        if m not in MODES:
            raise ValueError(f"--modes: unknown mode {m!r} (modes: {', '.join(MODES)})")
    if len(set(modes)) != len(modes):
        raise ValueError(f"--modes: a mode is listed twice in {text!r}")
    return modes


def make_controller(
    mode: str,
    reference: Trajectory,
    scenario: Scenario,
    *,
    nominal: VehicleParams | None = None,
    latency_default: str = REPLAY_LATENCY,
) -> Controller:
    """A fresh controller of ``mode`` for one flight of ``reference`` (designs are cached by
    content: a campaign designs once per process)."""
    from starship_mj.sim.controller import SIM_MODES, needs_gains, sim_controller
    from starship_mj.sim.replay import nominal_params, tracking_gains

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    nominal = nominal_params(scenario) if nominal is None else nominal
    gains = tracking_gains(reference, scenario, nominal) if needs_gains(mode) else None
    if mode in SIM_MODES:
        return sim_controller(mode, reference, scenario, gains)
    from starship_mj.guidance.mpc import MPCController, design_mpc

    assert gains is not None
    return MPCController(design_mpc(scenario, nominal, gains, latency_default))


__all__ = ["CAMPAIGN_LATENCY", "MODES", "REPLAY_LATENCY", "check_modes", "make_controller"]
