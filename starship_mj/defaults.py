"""The names, defaults and limits the commands show before any work, in one light module.

``starship-mj verify|montecarlo|envelope --help`` prints these, and a refused argument is checked
against them, before NumPy, SciPy, CasADi or MuJoCo are imported (docs/architecture.md,
"Start-up"). The engines read them from here, so each value is still written once: this module
imports nothing but the standard library.
"""

from __future__ import annotations

import dataclasses
import os

from starship_mj.errors import ScenarioError
from starship_mj.scenario import InitialState

# --- verify (starship_mj.verify) ---------------------------------------------------------------
# Control interpolations the re-propagation can fly; the first is the transcription's own.
INTERPOLATIONS = ("consistent", "linear", "zoh")
# Default pass/fail limits of `starship-mj verify` (collocation at 100 nodes does ~1e-4 m).
DEFAULT_POSITION_TOLERANCE_M = 1e-2
DEFAULT_PITCH_TOLERANCE_DEG = 1e-2

# --- solve (optimize.solve) ----------------------------------------------------------------------
# The NLP solvers `solve --solver` accepts.
SOLVERS = ("ipopt", "fatrop", "riccati")
# The default: the faster one that passes the audit (SPEC; docs/optimize.md, "Which solver is the
# default"): our interior point, its iteration and evaluations in C, 4-5x faster than IPOPT on the
# seed's 100-node solve; IPOPT is its cross-check and its fallback.
DEFAULT_SOLVER = "riccati"

# --- flight modes (starship_mj.sim, starship_mj.montecarlo) ------------------------------------
# The simulator's own control laws (every mode name: starship_mj.guidance.MODES).
SIM_MODES = ("open-loop", "tracking", "pd")
# The modes a campaign flies unless told otherwise (``--modes``).
CAMPAIGN_MODES = ("open-loop", "tracking")

# --- executors (starship_mj.montecarlo, the envelope) -----------------------------------------
# Largest local pool accepted: each worker is a whole Python process with NumPy, SciPy and MuJoCo
# loaded (~125 MB resident, measured), so 256 of them already need ~32 GB.
MAX_WORKERS = 256
# Largest campaign accepted: its per-run tables (draws, touchdowns) stay below ~1 GB.
MAX_RUNS = 1_000_000

# --- envelope (starship_mj.envelope) -----------------------------------------------------------
# The keys an envelope axis may sweep: the fields of the scenario's [initial] section.
INITIAL_KEYS = tuple(f.name for f in dataclasses.fields(InitialState))
# `envelope --clearance on` plans with the whole outline above the ground and the
# terminal-approach shape (docs/envelope.md, "Plan constraints"): without them a low start's plan
# dives the CM to the ground and climbs back, which no flight can follow. 1 m/s^2 is the mild
# shape of docs/optimize.md (a plan ends at ~9 m/s^2 of net deceleration on the seed).
CLEARANCE_APPROACH_ACCEL_M_S2 = 1.0


def check_workers(workers: int) -> None:
    """Raise :class:`ScenarioError` unless ``workers`` is in [1, :data:`MAX_WORKERS`]."""
    if not 1 <= workers <= MAX_WORKERS:
        raise ScenarioError(f"--workers: must be in [1, {MAX_WORKERS}], got {workers}")


def default_workers() -> int:
    """CPU count available to this process."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
