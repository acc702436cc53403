"""``starship-mj replay DIR --mode open-loop|tracking|pd|mpc [--perturb KEY=OFFSET ...]``.

Flies the solution in MuJoCo (:func:`starship_mj.sim.fly`) through the scenario's world (or
``--world FILE``'s) and writes, beside the solution: ``replay_<mode>.json`` (the verdict, SPEC
section 3 and 4 keys: the resolved ``world``, ``propellant_used_kg``, ``max_gimbal_rate_deg_s``,
``estimation``), ``replay_<mode>.npz`` (the sampled flight: ``time_s``, ``qpos``, ``qvel``,
``state``, the flown ``throttle`` and ``gimbal_rad``, ``command``, ``wind_m_s``, ``mass_kg``, and
with sensors ``estimate`` and ``estimate_sigma``) and ``replay_<mode>.png`` (MuJoCo vs the optimal
trajectory vs ``solve_ivp``). The open-loop replay is cross-checked against ``solve_ivp`` flying
the same world (wind, the recorded commands through the actuators, propellant) from the same
initial state.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from starship_mj.commands.checks import check_control_period
from starship_mj.errors import ScenarioError
from starship_mj.guidance import MODES
from starship_mj.layout import OMEGA, PHI, R_NORTH, R_UP, V_NORTH, V_UP
from starship_mj.scenario import InitialState, state_to_initial_keys

if TYPE_CHECKING:  # NumPy loads in run(): --help and refused arguments answer without it
    import numpy as np

# --perturb keys are the scenario's [initial] keys; value index in the seed-ordered state and the
# factor to SI/radians.
_PERTURB_KEYS = {
    "altitude_m": (R_UP, 1.0),
    "north_m": (R_NORTH, 1.0),
    "v_up_m_s": (V_UP, 1.0),
    "v_north_m_s": (V_NORTH, 1.0),
    "pitch_deg": (PHI, math.pi / 180.0),
    "pitch_rate_deg_s": (OMEGA, math.pi / 180.0),
}
assert set(_PERTURB_KEYS) == {f.name for f in dataclasses.fields(InitialState)}
# The largest |offset| --perturb accepts per key: beyond it the flown start leaves the range the
# vehicle and the harness are built for (a 10 km shift, Mach 3, a half turn, a turn per second).
PERTURB_LIMITS = {
    "altitude_m": 10_000.0,
    "north_m": 10_000.0,
    "v_up_m_s": 1_000.0,
    "v_north_m_s": 1_000.0,
    "pitch_deg": 180.0,
    "pitch_rate_deg_s": 360.0,
}
assert set(PERTURB_LIMITS) == set(_PERTURB_KEYS)
# MuJoCo timesteps --timestep accepts (s): above, RK4 misses the contact dynamics; below, a flight
# takes hours (10 kHz is 100x the default rate).
TIMESTEP_RANGE_S = (1e-4, 0.02)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "solution", metavar="DIR", help="solution folder (from `starship-mj solve`)"
    )
    parser.add_argument(
        "--mode", choices=MODES, default="tracking",
        help="open-loop: the optimal controls as they are; tracking: with the tracking layer "
        "(default); pd: a classic PD law; mpc: re-planning with the optimizer (docs/guidance.md)",
    )  # fmt: skip
    parser.add_argument(
        "--perturb", nargs="+", default=[], metavar="KEY=OFFSET",
        help="offsets added to the flown initial state, by [initial] key, e.g. north_m=15 "
        "v_up_m_s=-3 pitch_deg=3 (the reference stays the solution's)",
    )  # fmt: skip
    parser.add_argument(
        "--timestep", type=float, default=None, metavar="S",
        help="MuJoCo RK4 timestep in seconds (default 1/150; must divide the control period)",
    )  # fmt: skip
    parser.add_argument(
        "--world", metavar="FILE", default=None,
        help="a TOML holding any of [wind] [actuators] [propellant] [sensors]: replaces those "
        "sections for this flight (the plan stays the folder's)",
    )  # fmt: skip
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG")


def parse_perturbations(items: list[str]) -> dict[str, float]:
    """``["north_m=15", ...]`` -> ``{"north_m": 15.0}``; a bad key or value is a ScenarioError."""
    out: dict[str, float] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep:
            raise ScenarioError(f"--perturb {item!r}: expected KEY=OFFSET")
        if key not in _PERTURB_KEYS:
            known = ", ".join(_PERTURB_KEYS)
            raise ScenarioError(f"--perturb {key}: unknown key (known: {known})")
        try:
            offset = float(value)
        except ValueError:
            raise ScenarioError(
                f"--perturb {key}: offset must be a number, got {value!r}"
            ) from None
        if not math.isfinite(offset):
            raise ScenarioError(f"--perturb {key}: offset must be finite, got {value!r}")
        out[key] = out.get(key, 0.0) + offset
    for key, offset in out.items():
        if abs(offset) > PERTURB_LIMITS[key]:
            raise ScenarioError(
                f"--perturb {key}: |offset| must be <= {PERTURB_LIMITS[key]:g}, got {offset:g}"
            )
    return out


def perturbed_state(x0: np.ndarray, offsets: dict[str, float]) -> np.ndarray:
    """The seed-ordered state ``x0`` plus the ``[initial]``-keyed offsets (degrees converted)."""
    import numpy as np

    x = np.array(x0, dtype=float)
    for key, offset in offsets.items():
        index, factor = _PERTURB_KEYS[key]
        x[index] += offset * factor
    return x


def solve_ivp_agreement(
    result: Any,
    reference: Any,
    params: Any,
    x0: np.ndarray,
    world: Any = None,
    control_period_s: float | None = None,
    until_plan_end: bool = True,
) -> dict[str, Any]:
    """Max position (m) / pitch (deg) (and mass, kg) difference, MuJoCo vs ``solve_ivp`` in the
    same world (:func:`starship_mj.verify.agreement_with_flight`)."""
    from starship_mj.verify import agreement_with_flight

    return agreement_with_flight(
        result, reference, params, x0.tolist(), world, control_period_s, until_plan_end
    )


def run(args: argparse.Namespace) -> int:
    from starship_mj.guidance import make_controller
    from starship_mj.outputs import check_writable, publish
    from starship_mj.physics import hull_corner_heights
    from starship_mj.results import library_versions, load_solution, write_json, write_npz
    from starship_mj.scenario import with_world, world_to_dict
    from starship_mj.sim import fly
    from starship_mj.sim.flight_world import timing_problem, with_propellant
    from starship_mj.sim.model import DEFAULT_TIMESTEP_S
    from starship_mj.sim.replay import nominal_params
    from starship_mj.verify import cross_checkable, flight_propagation
    from starship_mj.world.actuators import ActuatorModel
    from starship_mj.world.build import build_world

    offsets = parse_perturbations(args.perturb)
    timestep = DEFAULT_TIMESTEP_S if args.timestep is None else args.timestep
    lo, hi = TIMESTEP_RANGE_S
    if not (math.isfinite(timestep) and lo <= timestep <= hi):
        raise ScenarioError(f"--timestep: must be in [{lo:g}, {hi:g}] s, got {args.timestep}")
    folder = load_solution(args.solution)
    # The flight follows the plan's rigid-body states; the world adds the mass if it burns.
    reference, scenario = folder.trajectory.base(), folder.scenario
    flown_scenario = scenario if args.world is None else with_world(scenario, args.world)
    period = 1.0 / scenario.tracking.control_rate_hz
    if args.mode != "open-loop":
        check_control_period(scenario, timestep, "--timestep")
    check_writable(folder.path, "DIR")
    x0 = perturbed_state(reference.state[0], offsets)
    lowest = min(hull_corner_heights(x0, nominal_params(scenario)))
    if lowest < 0.0:
        raise ScenarioError(
            f"--perturb: the flown start puts the hull {-lowest:.3g} m below the ground"
        )
    world = build_world(flown_scenario, reference.time_s, reference.state)
    problem = timing_problem(world, timestep, period)
    if problem is not None:
        raise ScenarioError(f"--timestep: {problem}")
    print(f"replay: flying {folder.path} ({args.mode}, timestep {timestep:.6g} s)", flush=True)
    controller = make_controller(args.mode, reference, scenario)
    result = fly(
        reference,
        scenario,
        args.mode,
        initial_state=x0,
        timestep_s=timestep,
        world=world,
        controller=controller,
    )

    params = with_propellant(nominal_params(scenario), world)
    # solve_ivp re-flies what the engine was given (the plan's controls, or recorded commands).
    replayable = cross_checkable(args.mode, world)
    agreement = None
    if replayable:
        agreement = solve_ivp_agreement(
            result, reference, params, x0, world, period, until_plan_end=args.mode == "open-loop"
        )
    # The plot's solve_ivp line: the cross-check's flight, else the plan's controls in the same
    # wind (and propellant).
    plot_world = world if replayable else dataclasses.replace(world, actuators=ActuatorModel())

    out = Path(folder.path)
    stem = f"replay_{args.mode}"
    doc = {
        "schema_version": 1,
        **result.summary(),
        "agreement_with_solve_ivp": agreement,
        "perturbation": offsets,
        "initial_state": state_to_initial_keys(x0),
        "world": world_to_dict(flown_scenario),
        "world_file": None if args.world is None else str(args.world),
        "criteria_limits": dataclasses.asdict(scenario.touchdown),
        "control_rate_hz": scenario.tracking.control_rate_hz,
        "solution": str(out),
        "solution_id": folder.solution_id,
        "versions": library_versions(),
    }
    with publish(out, stem.replace("_", "-")) as staging:
        write_npz(
            staging / f"{stem}.npz", **result.arrays(), state=result.states, **result.world_arrays()
        )
        if not args.no_plots:
            ivp, sel = flight_propagation(
                result, reference, params, x0.tolist(), plot_world, period,
                until_plan_end=args.mode == "open-loop" or world.actuators.ideal,
            )  # fmt: skip
            t_ivp_end = float(result.arrays()["time_s"][sel][-1])
            _plot(staging / f"{stem}.png", result, reference, (ivp, t_ivp_end), args.mode)
        write_json(staging / f"{stem}.json", doc)
    print(f"replay: {result.outcome}: {result.detail}")
    if agreement is not None:
        print(
            f"replay: MuJoCo vs solve_ivp up to {agreement['up_to_s']:.3f} s: "
            f"{agreement['max_position_difference_m']:.2e} m, "
            f"{agreement['max_pitch_difference_deg']:.2e} deg"
        )
    print(f"replay: wrote {out / (stem + '.json')}")
    return 0


def _plot(path: Path, result: Any, reference: Any, ivp: Any, mode: str) -> None:
    """MuJoCo, solve_ivp (``ivp = (propagation, end time)``) and the plan, per state."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from starship_mj.results import atomic_path

    t = result.time_s
    x = result.states
    propagation, t_ivp_end = ivp
    t_ivp = np.linspace(0.0, t_ivp_end, 600)
    x_ivp = propagation(t_ivp)
    t_ref, x_ref = reference.time_s, reference.state

    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex=True)
    panels = [
        ("altitude (CM), m", R_UP, 1.0),
        ("north, m", R_NORTH, 1.0),
        ("v_up, m/s", V_UP, 1.0),
        ("v_north, m/s", V_NORTH, 1.0),
        ("pitch, deg", PHI, 180.0 / math.pi),
    ]
    for ax, (label, i, f) in zip(axes.flat, panels, strict=False):
        ax.plot(t, x[:, i] * f, "-", lw=1.6, label=f"MuJoCo ({mode})")
        ax.plot(t_ivp, x_ivp[:, i] * f, "--", lw=1.2, label="solve_ivp (same controls, same world)")
        ax.plot(t_ref, x_ref[:, i] * f, "o", ms=2.5, label="optimal (collocation nodes)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    ax = axes.flat[5]
    ax.plot(t, result.throttle, "-", lw=1.4, label="throttle (MuJoCo)")
    ax.plot(t, np.degrees(result.gimbal_rad) / 10.0, "-", lw=1.4, label="gimbal / 10 deg")
    ax.plot(reference.collocation_time_s, reference.control[:, 0], "o", ms=2.5,
            label="optimal throttle")  # fmt: skip
    ax.set_ylabel("control")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time, s")
    if result.touchdown_time_s is not None:
        for ax in axes.flat:
            ax.axvline(result.touchdown_time_s, color="k", lw=0.8, alpha=0.5)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"starship-mj replay ({mode}): {result.outcome}: {result.detail}", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
