"""``report.md``: the study in one page, built only from the result files in a run folder.

Every number in the report is read from a JSON summary (``solution.json``, ``verify.json``,
``replay_<mode>.json``, ``montecarlo.json``) and printed with :func:`fmt`, so the report and the
files cannot disagree (a test parses both).
"""

from __future__ import annotations

import json
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

from starship_mj.guidance import MODES
from starship_mj.outputs import publish
from starship_mj.results import check_derived, library_versions, read_json

# The seed report's figures (its section VII), quoted beside ours.
SEED_DIDO_SOLVE_S = 50.5
SEED_T_FINAL_S = 8.85
SEED_H_FINAL = -1e-4

# Plots, in reading order: (file name, caption). Files a stage did not write are left out.
# Where ``run`` flies its comparison of every mode (a solution folder of its own) and its figure.
GUIDANCE_FOLDER = "guidance"
GUIDANCE_PLOT = f"{GUIDANCE_FOLDER}/montecarlo_landed.png"
PLOTS = (
    ("states_controls.png", "Optimal states and controls (seed Figure 8)"),
    ("costates.png", "Costates from the NLP multipliers (seed Figure 9)"),
    ("hamiltonian.png", "Hamiltonian along the trajectory (seed Figure 7)"),
    ("verify_states.png", "V&V: collocation vs solve_ivp, errors on a log scale (seed Figure 10)"),
    ("replay_open-loop.png", "MuJoCo open loop vs the optimal trajectory vs solve_ivp"),
    ("replay_tracking.png", "MuJoCo with the tracking layer vs the optimal trajectory"),
    ("montecarlo_scatter.png", "Monte Carlo touchdown scatter (criteria box drawn)"),
    ("montecarlo_histograms.png", "Monte Carlo touchdown histograms"),
    ("montecarlo_landed.png", "Landed fraction with 95% confidence intervals"),
    ("montecarlo_by_effect.png", "Landed fraction with each world effect alone"),
    ("envelope.png", "Envelope: where a plan exists, its t_f and cost, and where each mode lands"),
    ("aero_table.png", "The aerodynamic table used (seed Figure 3)"),
)


def fmt(value: Any, digits: int = 4) -> str:
    """The one number format of the report (tests parse it back)."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def _read(folder: Path, name: str, solution_id: str | None = None) -> dict[str, Any]:
    """A summary of the folder ({} if absent); with ``solution_id``, refuse one derived from
    another solution (a folder that mixes two runs; exit 2)."""
    path = folder / name
    if not path.exists():
        return {}
    doc = read_json(path)
    if solution_id is not None:
        check_derived(doc, name, solution_id)
    return doc


def _row(*cells: Any) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _touchdown_rows(replays: Mapping[str, dict[str, Any]]) -> list[str]:
    rows = [
        _row(
            "mode",
            "touchdown",
            "t [s]",
            "v_up [m/s]",
            "v_north [m/s]",
            "north [m]",
            "pitch [deg]",
            "pitch rate [deg/s]",
            "landed",
            "outcome",
        ),  # fmt: skip
        _row(*["---"] * 10),
    ]
    for mode, doc in replays.items():
        if not doc:
            continue
        st = doc.get("touchdown_state") or {}
        rows.append(
            _row(
                mode,
                fmt(doc.get("touchdown")),
                fmt(doc.get("touchdown_time_s")),
                fmt(st.get("v_up_m_s")),
                fmt(st.get("v_north_m_s")),
                fmt(st.get("north_m")),
                fmt(st.get("pitch_deg")),
                fmt(st.get("pitch_rate_deg_s")),
                fmt(doc.get("landed")),
                fmt(doc.get("outcome")),
            )  # fmt: skip
        )
    return rows


# The world sections (SPEC section 4) as the report lists them.
WORLD_SECTIONS = ("wind", "actuators", "propellant", "sensors")


def _world_rows(scenario: Mapping[str, Any]) -> list[str]:
    """The resolved world sections, one row each (every key and value), or nothing if absent."""
    rows = []
    for section in WORLD_SECTIONS:
        values = scenario.get(section)
        if isinstance(values, Mapping):
            cells = ", ".join(f"{k} = {fmt(v)}" for k, v in values.items())
            rows.append(_row(f"[{section}]", cells))
    if not rows:
        return []
    return ["## The world flown", _row("section", "resolved values"), _row("---", "---"), *rows, ""]


def _by_effect_rows(mc: Mapping[str, Any]) -> list[str]:
    """The per-effect table of ``montecarlo.json`` (``by_effect``), or nothing without one."""
    table = mc.get("by_effect")
    if not isinstance(table, Mapping):
        return []
    # The flown modes: the summary's entries that carry a landed fraction.
    modes = [k for k, v in mc.items() if isinstance(v, Mapping) and "landed_fraction" in v]
    rows = [
        "## Each world effect alone (Monte Carlo)",
        f"The same {fmt(table.get('runs'))} runs flown in the world the plan assumed plus one "
        "effect, at the scenario's level (its own dispersion included); none = the planned "
        "world, all = the whole world.",
        "",
        _row("effect", *(f"{m} landed (95% CI)" for m in modes)),
        _row("---", *["---"] * len(modes)),
    ]
    for name in table.get("effects", []):
        row = table["rows"][name]
        if not row.get("present"):
            rows.append(_row(name, *["not in this world"] * len(modes)))
            continue
        rows.append(
            _row(name, *(f"{fmt(row[m]['landed_fraction'])} {_confidence(row[m])}" for m in modes))
        )
    return [*rows, ""]


def _estimation_rows(replays: Mapping[str, dict[str, Any]]) -> list[str]:
    """Navigation error of each replay that had sensors (``replay_<mode>.json`` ``estimation``):
    RMS and max |estimate - true| per channel, and the filter's own mean 1-sigma."""
    rows = []
    for mode, doc in replays.items():
        est = (doc or {}).get("estimation")
        if not isinstance(est, Mapping) or not isinstance(est.get("channels"), Mapping):
            continue
        for name, ch in est["channels"].items():
            rows.append(
                _row(
                    f"{name} [{ch.get('unit', '')}], {mode}",
                    fmt(ch.get("rms_error")),
                    fmt(ch.get("max_abs_error")),
                    fmt(ch.get("mean_sigma")),
                )  # fmt: skip
            )
    if not rows:
        return []
    return [
        "## Navigation: estimation error in the replays",
        _row("channel, mode", "RMS error", "max abs error", "filter's mean 1-sigma"),
        _row(*["---"] * 4),
        *rows,
        "",
    ]


def _confidence(mode_doc: dict[str, Any]) -> str:
    for key in ("landed_fraction_ci95", "confidence_interval_95", "landed_ci95"):
        ci = mode_doc.get(key)
        if isinstance(ci, list | tuple) and len(ci) == 2:
            return f"[{fmt(ci[0])}, {fmt(ci[1])}]"
        if isinstance(ci, dict) and {"low", "high"} <= set(ci):
            return f"[{fmt(ci['low'])}, {fmt(ci['high'])}]"
    return "n/a"


def _guidance_rows(
    mc: Mapping[str, Any], mpc_replay: Mapping[str, Any], figure: str | None = None
) -> list[str]:
    """The controllers compared: one row per mode flown in the Monte Carlo campaign (and its
    landed-fraction ``figure``), and the MPC's re-planning figures from its replay
    (``docs/guidance.md``)."""
    flown = [m for m in MODES if "landed_fraction" in mc.get(m, {})]
    lines: list[str] = []
    if len(flown) > 1:
        lines += [
            f"## Guidance compared (Monte Carlo, {fmt(mc.get('runs'))} runs, same draws)",
            _row(
                "controller",
                "landed",
                "95% CI",
                "failures",
                "p99 abs v_up [m/s]",
                "p99 abs v_north [m/s]",
                "p99 abs pitch [deg]",
            ),  # fmt: skip
            _row(*["---"] * 7),
        ]
        for mode in flown:
            m = mc[mode]
            fails = ", ".join(
                f"{k} {v}" for k, v in (m.get("outcomes") or {}).items() if k != "landed"
            )
            lines.append(
                _row(
                    f"{mode} (campaign)",  # distinct from the touchdown table's mode rows
                    fmt(m["landed_fraction"]),
                    _confidence(m),
                    fails or "none",
                    *(
                        fmt((m.get(k) or {}).get("p99"))
                        for k in ("abs_v_up_m_s", "abs_v_north_m_s", "abs_pitch_deg")
                    ),
                )  # fmt: skip
            )
        lines.append("")
        if figure is not None:
            lines += [f"![landed fraction per controller, 95% intervals]({figure})", ""]
    replan = mpc_replay.get("replan")
    if isinstance(replan, Mapping):
        lines += [
            "## MPC re-planning (replay)",
            _row(
                "re-plans",
                "failures",
                "median [ms]",
                "p99 [ms]",
                "max [ms]",
                "latency",
                "full-throttle retries adopted",
                "thrust-to-mass estimate",
            ),  # fmt: skip
            _row(*["---"] * 8),
            _row(
                fmt(replan.get("count")),
                fmt(replan.get("failures")),
                fmt(replan.get("solve_ms_p50")),
                fmt(replan.get("solve_ms_p99")),
                fmt(replan.get("solve_ms_max")),
                fmt(replan.get("latency")),
                fmt(replan.get("full_throttle")),
                fmt(replan.get("thrust_to_mass_estimate")),
            ),  # fmt: skip
            "",
        ]
    return lines


def _guidance_campaign(folder: Path) -> dict[str, Any]:
    """``guidance/montecarlo.json`` (``run``'s comparison of every mode), checked against its
    own solution; {} when absent."""
    sub = folder / GUIDANCE_FOLDER
    sid = _read(sub, "solution.json").get("solution_id")
    return _read(sub, "montecarlo.json", sid) if sid is not None else {}


def _envelope_lines(env: Mapping[str, Any]) -> list[str]:
    """The envelope section: the grid, how much of it has a plan, and the landed share per mode."""
    if not env:
        return []
    x, y, counts = env["x"], env["y"], env.get("counts", {})
    feasible = counts.get("feasible", 0)
    lines = [
        "## Envelope (grid of starts)",
        f"{len(x['values'])} x {len(y['values'])} starts over {x['key']} "
        f"{fmt(min(x['values']))}..{fmt(max(x['values']))} and {y['key']} "
        f"{fmt(min(y['values']))}..{fmt(max(y['values']))}, each solved warm from a solved "
        "neighbour and flown in MuJoCo.",
        "",
        _row("figure", "value"),
        _row("---", "---"),
        _row("starts with a plan", f"{fmt(feasible)}/{fmt(counts.get('points'))}"),
    ]
    for verdict, n in (counts.get("verdicts") or {}).items():
        lines.append(_row(f"verdict {verdict}", fmt(n)))
    for mode, n in (counts.get("landed") or {}).items():
        share = f" = {fmt(n / feasible)}" if feasible else ""
        lines.append(
            _row(f"{mode}: landed / starts with a plan", f"{fmt(n)}/{fmt(feasible)}{share}")
        )
    return [*lines, ""]


def build_report(
    folder: str | Path,
    stage_times: Mapping[str, float] | None = None,
    also_present: Collection[str] = (),
    wall_s: float | None = None,
) -> str:
    """The markdown text of the report for a run folder (``also_present``: plots about to be
    published beside it; ``wall_s``: the run's wall time, where stages ran at once)."""
    folder = Path(folder)
    sol = _read(folder, "solution.json")
    sid = sol.get("solution_id")
    ver = _read(folder, "verify.json", sid)
    replays = {m: _read(folder, f"replay_{m}.json", sid) for m in ("open-loop", "tracking")}
    mc = _read(folder, "montecarlo.json", sid)
    guidance = _guidance_campaign(folder)
    scenario = sol.get("scenario", {})
    lines = [f"# starship-mj study: {scenario.get('name', folder.name)}", ""]

    poster = next(iter(sorted(folder.glob("*poster*.png"))), None)
    video = next(iter(sorted(folder.glob("*.mp4"))), None)
    if poster is not None:
        img = f"![landing]({poster.name})"
        lines += [f"[{img}]({video.name})" if video else img, ""]
        if video:
            lines += [f"Video of the landing: [{video.name}]({video.name})", ""]

    lines += [
        "## The problem",
        "A Starship-like vehicle (50 m x 9 m, 181 t) falls belly-first at 123 m/s, 550 m above the "
        "pad. One gimbaled engine (throttle 15-100 %, gimbal +-12 deg) and the aerodynamics must "
        "flip it upright and land it on its legs at rest, minimising the integral of "
        "throttle^2 + gimbal^2 with the final time free (the seed report's problem, solved there "
        "with DIDO). We solve it with CasADi + IPOPT, check it against Pontryagin and solve_ivp, "
        "then fly it in MuJoCo open loop, with a tracking layer, and under dispersions.",
        "",
        "## Our figures beside the seed's",
        _row("figure", "starship-mj", "seed (DIDO)"),
        _row("---", "---", "---"),
        _row("status", fmt(sol.get("status")), "solved"),
        _row("final time [s]", fmt(sol.get("t_final_s")), fmt(SEED_T_FINAL_S)),
        _row("cost J", fmt(sol.get("cost")), "n/a"),
        _row("nodes", fmt(sol.get("nodes")), "100"),
        _row("IPOPT iterations", fmt(sol.get("iterations")), "n/a"),
    ]
    solve_s = sol.get("solve_time_s")
    build_s = sol.get("build_time_s")
    lines.append(_row("solve time [s]", fmt(solve_s), fmt(SEED_DIDO_SOLVE_S)))
    if isinstance(solve_s, float) and solve_s > 0:
        total = solve_s + (build_s if isinstance(build_s, float) else 0.0)
        lines.append(
            _row("speed-up vs DIDO (build + solve)", f"{fmt(SEED_DIDO_SOLVE_S / total, 3)}x", "1x")
        )
    lines.append(_row("max abs H(t)", fmt(sol.get("hamiltonian_max_abs")), "~1e-4 (at t_f only)"))
    audit = sol.get("audit", {})
    for key, label in (
        (
            "costate_residual_relative",
            "costate ODE residual vs exact AD, relative (max over states)",
        ),
        ("seed_adjoint_discrepancy_relative", "seed's hand adjoints vs exact AD, relative (max)"),
        ("stationarity_max_abs", "stationarity residual dH/du + mu (max over controls)"),
    ):
        values = audit.get(key)
        if isinstance(values, dict) and values:
            lines.append(_row(label, fmt(max(values.values())), "n/a"))
    if "kkt_sign_violations" in audit:
        lines.append(_row("KKT sign violations at control bounds", fmt(audit["kkt_sign_violations"]),
                          "n/a"))  # fmt: skip
    by = ver.get("by_interpolation", {})
    for name, label in (("consistent", "transcription's interpolant"),
                        ("linear", "linear (seed's choice)"), ("zoh", "zero-order hold")):  # fmt: skip
        if name in by:
            f = by[name]
            lines.append(
                _row(
                    f"V&V final position error, {label} [m]",
                    fmt(f["final_position_error_m"]),
                    'visible ("close enough")' if name == "linear" else "n/a",
                )  # fmt: skip
            )
    ol = replays["open-loop"].get("agreement_with_solve_ivp") or {}
    if ol:
        for key, label in (
            ("max_position_difference_m", "max position difference [m]"),
            ("max_pitch_difference_deg", "max pitch difference [deg]"),
            ("max_velocity_difference_m_s", "max velocity difference [m/s]"),
        ):
            if key in ol:
                lines.append(
                    _row(
                        f"MuJoCo vs solve_ivp (open loop, to {fmt(ol.get('up_to_s'))} s), {label}",
                        fmt(ol[key]),
                        "n/a",
                    )  # fmt: skip
                )
    for mode in MODES:
        m = mc.get(mode, {})
        if "landed_fraction" in m:
            lines.append(
                _row(
                    f"Monte Carlo landed fraction, {mode} ({fmt(mc.get('runs'))} runs)",
                    f"{fmt(m['landed_fraction'])} (95% CI {_confidence(m)})",
                    "n/a",
                )  # fmt: skip
            )
    lines += ["", "## Touchdown in MuJoCo (first leg contact)", *_touchdown_rows(replays), ""]
    figure = GUIDANCE_PLOT if guidance and (folder / GUIDANCE_PLOT).exists() else None
    lines += _guidance_rows(guidance or mc, _read(folder, "replay_mpc.json", sid), figure)
    lines += _world_rows(mc.get("scenario") or scenario)
    lines += _estimation_rows(replays)
    lines += _by_effect_rows(mc)
    lines += _envelope_lines(_read(folder, "envelope.json", sid))

    lines += ["## Plots", ""]
    for name, caption in PLOTS:
        if (folder / name).exists() or name in also_present:
            lines += [f"### {caption}", f"![{caption}]({name})", ""]
    known = {n for n, _ in PLOTS}
    for extra in sorted(folder.glob("*.png")):
        if extra.name not in known and "poster" not in extra.name:
            lines += [f"### {extra.stem}", f"![{extra.stem}]({extra.name})", ""]

    if stage_times:
        lines += ["## Stage times", _row("stage", "seconds"), _row("---", "---")]
        lines += [_row(k, fmt(v, 3)) for k, v in stage_times.items()]
        total = sum(stage_times.values()) if wall_s is None else wall_s  # stages may overlap
        lines += [_row("total (wall)", fmt(total, 3)), ""]

    lines += ["## Resolved scenario", "```json", json.dumps(scenario, indent=2), "```", ""]
    versions = sol.get("versions") or library_versions()
    lines += ["## Library versions", _row("library", "version"), _row("---", "---")]
    lines += [_row(k, v) for k, v in versions.items()]
    return "\n".join(lines) + "\n"


def write_report(
    folder: str | Path,
    stage_times: Mapping[str, float] | None = None,
    wall_s: float | None = None,
) -> Path:
    """Write ``report.md`` (atomically) into the run folder and a copy of the aero plot."""
    folder = Path(folder)
    with publish(folder, "report") as staging:
        if (folder / "solution.json").exists():
            from starship_mj.aero import default_table_path, load_aero_model, read_table
            from starship_mj.plots import plot_aero_table
            from starship_mj.results import load_solution

            user_table = load_solution(folder).scenario.aero_table_path()
            table = read_table(user_table or default_table_path())
            plot_aero_table(load_aero_model(user_table), staging / "aero_table.png", table)
        text = build_report(folder, stage_times, [p.name for p in staging.iterdir()], wall_s)
        (staging / "report.md").write_text(text, encoding="utf-8")
    return folder / "report.md"
