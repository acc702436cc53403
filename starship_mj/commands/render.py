"""``starship-mj render DIR``: fly a solution in MuJoCo and render the flight to an MP4 + poster."""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from starship_mj.commands.checks import check_control_period
from starship_mj.errors import ScenarioError
from starship_mj.guidance import MODES
from starship_mj.outputs import check_writable, publish
from starship_mj.results import load_solution, write_json

if TYPE_CHECKING:
    from starship_mj.render import FlightRecord, PlanTrail
    from starship_mj.scenario import Vehicle
    from starship_mj.sim.replay import FlightResult
    from starship_mj.trajectory import Trajectory

CAMERAS = ("tracking", "wide", "pad", "split")
QUALITIES = ("fast", "default", "high")
# The video ends this long after the first leg contact (the replay itself settles for longer).
AFTER_TOUCHDOWN_S = 2.0
# Points along each re-plan's trail (a smooth curve at video size; ~120 line geoms a frame).
PLAN_TRAIL_SAMPLES = 120


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", type=Path, metavar="DIR", help="solution folder (from solve)")
    p.add_argument("--mode", choices=MODES, default="tracking", help="which replay to render")
    p.add_argument(
        "--camera", choices=CAMERAS, default="tracking", help="camera (default tracking)"
    )
    p.add_argument("--width", type=int, default=1280, help="frame width in pixels (even)")
    p.add_argument("--height", type=int, default=720, help="frame height in pixels (even)")
    p.add_argument("--fps", type=float, default=30.0, help="frames per second of video")
    p.add_argument("--quality", choices=QUALITIES, default="default", help="MSAA/shadow preset")
    p.add_argument("--gl", choices=("egl", "osmesa"), help="force an off-screen GL backend")
    p.add_argument("--out", metavar="FILE", help="MP4 path (default DIR/landing_<mode>.mp4)")


def run(args: argparse.Namespace) -> int:
    for name in ("width", "height"):
        value = getattr(args, name)
        if value < 16 or value > 3840 or value % 2:
            raise ScenarioError(
                f"--{name}: must be an even number of pixels in [16, 3840], got {value}"
            )
    if not 1 <= args.fps <= 240:
        raise ScenarioError(f"--fps: must be in [1, 240], got {args.fps}")
    if args.out is not None and args.out.endswith(("/", os.sep)):
        raise ScenarioError(f"--out: must name a file, got the folder {args.out}")
    out = Path(args.out) if args.out is not None else args.folder / f"landing_{args.mode}.mp4"
    if out.suffix.lower() != ".mp4":
        raise ScenarioError(f"--out: must end in .mp4, got {out}")
    if out.is_dir():
        raise ScenarioError(f"--out: {out} is a folder, not a file")
    folder = load_solution(args.folder)
    if not out.parent.is_dir():
        raise ScenarioError(f"--out: {out.parent} is not an existing folder")
    in_folder = out.parent.resolve() == folder.path.resolve()
    check_writable(out.parent, "--out")

    # Choose the GL backend before anything imports mujoco (the replay does).
    from starship_mj.gl_backend import select_backend

    backend = select_backend(args.gl)
    from starship_mj.guidance import make_controller
    from starship_mj.sim.model import DEFAULT_TIMESTEP_S

    if args.mode != "open-loop":
        check_control_period(folder.scenario, DEFAULT_TIMESTEP_S, "tracking.control_rate_hz")
    from starship_mj.render import RenderSettings, render_flight
    from starship_mj.sim.replay import fly

    print(f"render: flying the {args.mode} replay in MuJoCo", flush=True)
    reference = folder.trajectory.base()  # the flight's rigid-body states (the world adds mass)
    controller = make_controller(args.mode, reference, folder.scenario)
    flight = fly(reference, folder.scenario, args.mode, controller=controller)
    record = flight_record(
        flight,
        reference,
        folder.scenario.vehicle,
        folder.scenario.propellant.dry_mass_kg,
        plans=plan_trails(getattr(controller, "plan_history", ())),
    )
    settings = RenderSettings(
        camera=args.camera, width=args.width, height=args.height, fps=args.fps,
        quality=args.quality, gl=backend, title=f"{folder.scenario.name}: {args.mode}",
    )  # fmt: skip
    # Inside the solution folder the video, poster and summary are published as one set; a
    # user-named file elsewhere is written in place (each file atomically).
    with publish(out.parent, f"render-{args.mode}") if in_folder else nullcontext() as staging:
        where = out if staging is None else staging / out.name
        result = render_flight(_until(record, AFTER_TOUCHDOWN_S), where, settings)
        summary = {
            "mode": args.mode, "mp4": result.mp4_path.name, "poster": result.poster_path.name,
            "frames": result.frames, "fps": result.fps, "frame_period_s": result.frame_period_s,
            "width": result.width, "height": result.height, "camera": result.camera,
            "quality": result.quality, "gl_backend": result.backend, "wall_s": result.wall_s,
            "render_fps": result.render_fps, "solution_id": folder.solution_id,
        }  # fmt: skip
        write_json(where.with_name(out.stem + "_render.json"), summary)
    print(f"render: {result.frames} frames at {result.render_fps:.1f} frames/s; wrote {out} "
          f"and {out.with_name(result.poster_path.name)}")  # fmt: skip
    return 0


def plan_trails(
    history: Sequence[Any], n_samples: int = PLAN_TRAIL_SAMPLES
) -> tuple[PlanTrail, ...]:
    """An MPC's adopted re-plans (``plan_history``: :class:`starship_mj.guidance.mpc.PlanRecord`)
    as trails for the video: each plan's path at ``n_samples`` times, in flight order."""
    from starship_mj.render import PlanTrail

    trails = []
    for record in history:
        tr = record.trajectory
        x = tr.state_at(np.linspace(0.0, tr.t_final_s, n_samples))
        trails.append(PlanTrail(float(record.effect_s), np.stack([x[:, 1], x[:, 0], x[:, 4]], -1)))
    return tuple(trails)


def flight_record(
    flight: FlightResult,
    reference: Trajectory,
    vehicle: Vehicle,
    dry_mass_kg: float = 0.0,
    n_reference: int = 400,
    plans: tuple[PlanTrail, ...] = (),
) -> FlightRecord:
    """What the renderer needs from a MuJoCo flight of this vehicle, with the reference as a trail
    and, for an MPC, the ``plans`` that took over in flight (:func:`plan_trails`).

    The world's side (wind, commanded gimbal, mass) comes along when the flight met anything of
    it, so the HUD shows it; a first-stage flight keeps the first stage's HUD.
    """
    from starship_mj.render import FlightRecord, FlightWorldRecord

    a = flight.arrays()
    w = flight.world_arrays()
    world = None
    met_world = (
        np.any(w["wind_m_s"] != 0.0)
        or np.any(w["mass_kg"] != w["mass_kg"][0])
        or np.any(w["command"][:, 1] != a["gimbal_rad"])
    )
    if met_world:
        world = FlightWorldRecord(w["wind_m_s"], w["command"][:, 1], w["mass_kg"], dry_mass_kg)
    ref_t = np.linspace(0.0, reference.t_final_s, n_reference)
    ref_x = reference.state_at(ref_t)
    return FlightRecord(
        time_s=a["time_s"],
        qpos=a["qpos"],
        throttle=a["throttle"],
        gimbal_rad=a["gimbal_rad"],
        # qpos order is (north, up, pitch); states are (up, north, v_up, v_north, pitch, rate).
        reference_qpos=np.stack([ref_x[:, 1], ref_x[:, 0], ref_x[:, 4]], -1),
        reference_time_s=ref_t,
        touchdown_time_s=flight.touchdown_time_s,
        vehicle=vehicle,
        world=world,
        plans=plans,
    )


def _until(record: FlightRecord, after_touchdown_s: float) -> FlightRecord:
    """The record cut ``after_touchdown_s`` after touchdown (unchanged without a touchdown)."""
    if record.touchdown_time_s is None:
        return record
    keep = record.time_s <= record.touchdown_time_s + after_touchdown_s
    return dataclasses.replace(
        record,
        time_s=record.time_s[keep],
        qpos=record.qpos[keep],
        throttle=record.throttle[keep],
        gimbal_rad=record.gimbal_rad[keep],
        qvel=None if record.qvel is None else record.qvel[keep],
        world=None
        if record.world is None
        else dataclasses.replace(
            record.world,
            wind_m_s=record.world.wind_m_s[keep],
            gimbal_command_rad=record.world.gimbal_command_rad[keep],
            mass_kg=record.world.mass_kg[keep],
        ),
    )
