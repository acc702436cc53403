"""Scenarios: frozen dataclasses loaded from TOML, validated in one place.

Every key is optional and defaults to the seed problem (SPEC section 1). The TOML layout is SPEC
section 3, plus the project's own tables ``[touchdown]``, ``[dispersions]`` and ``[tracking]``.
Units are in the key names; angles in the file are degrees, the physics works in radians.

Use :func:`load_scenario` for a file and :func:`default_scenario` for the seed. Variants are made
with :func:`dataclasses.replace` (or :func:`scenario_from_dict` on a modified :func:`scenario_to_dict`),
never by mutation.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from starship_mj.errors import ScenarioError
from starship_mj.geometry import VehicleGeometry, min_length_m
from starship_mj.inputs import MAX_SCENARIO_BYTES, read_regular_file

# Scenarios shipped inside the package (``starship_mj/data/presets/<name>.toml``).
PRESETS = ("seed", "realistic")
# Largest |value| of any real-valued key (SI units). Finite is not enough: 1e300 overflows a
# float in the geometry check (an inertia bound is mass * length^2) and 1e308 in the solver's
# scaling (a power of two above the altitude), a traceback instead of one line. No quantity of
# this problem comes near it: the largest default, the pitch inertia, is 3.8e7 kg m^2.
MAX_MAGNITUDE = 1e12


@dataclass(frozen=True)
class Vehicle:
    mass_kg: float = 181000.0
    pitch_inertia_kg_m2: float = 3.7708e7
    length_m: float = 50.0
    diameter_m: float = 9.0
    cm_to_gimbal_m: float = 20.0
    max_thrust_n: float = 6.7e6
    throttle_min: float = 0.15
    throttle_max: float = 1.0
    gimbal_max_deg: float = 12.0

    @property
    def geometry(self) -> VehicleGeometry:
        """The hull's shape (length, diameter, CM height above the feet), for the MuJoCo model."""
        return VehicleGeometry(self.length_m, self.diameter_m, self.cm_to_gimbal_m)


@dataclass(frozen=True)
class Environment:
    gravity_m_s2: float = 9.81
    air_density_kg_m3: float = 1.225


@dataclass(frozen=True)
class Aero:
    # "default" or a CSV path; relative paths are resolved against the scenario file's folder.
    table: str = "default"


@dataclass(frozen=True)
class InitialState:
    altitude_m: float = 550.0
    north_m: float = 0.0
    v_up_m_s: float = -123.0
    v_north_m_s: float = 0.0
    pitch_deg: float = -90.0
    pitch_rate_deg_s: float = 0.0


@dataclass(frozen=True)
class FinalState:
    # None means "cm_to_gimbal_m": the CM ends l_cm above ground, i.e. the legs on the ground.
    altitude_m: float | None = None
    north_m: float = 0.0
    v_up_m_s: float = 0.0
    v_north_m_s: float = 0.0
    pitch_deg: float = 0.0
    pitch_rate_deg_s: float = 0.0


@dataclass(frozen=True)
class Cost:
    throttle_weight: float = 1.0
    gimbal_weight: float = 1.0
    # 0 = off; else J adds 1/2 w integral (north - final north)^2 dt: plans stay near the pad.
    pad_distance_weight_per_m2: float = 0.0


@dataclass(frozen=True)
class Solver:
    nodes: int = 100  # total number of collocation points
    max_iterations: int = 500
    max_cpu_s: float = 30.0
    tolerance: float = 1e-8


@dataclass(frozen=True)
class Constraints:
    ground_clearance: bool = False
    glide_slope_deg: float = 0.0
    # 0 = off; else (with ground_clearance) the outline's corners stay 1/2 k tau^2 above the
    # ground at time-to-go tau: the plan comes down onto the pad instead of skimming the ground.
    approach_accel_m_s2: float = 0.0


@dataclass(frozen=True)
class Touchdown:
    """Criteria that decide ``landed``, measured at the first leg contact (SPEC section 3)."""

    max_v_up_m_s: float = 2.0
    max_v_north_m_s: float = 1.0
    max_pitch_deg: float = 5.0
    max_pitch_rate_deg_s: float = 5.0
    max_north_miss_m: float = 10.0


@dataclass(frozen=True)
class Dispersions:
    """1-sigma Gaussian dispersions of the flown vehicle (truncated at 3 sigma)."""

    altitude_m: float = 5.0
    north_m: float = 5.0
    v_up_m_s: float = 2.0
    v_north_m_s: float = 2.0
    pitch_deg: float = 1.0
    pitch_rate_deg_s: float = 0.5
    max_thrust_fraction: float = 0.01
    mass_fraction: float = 0.02
    aero_fraction: float = 0.10
    cm_offset_m: float = 0.5
    # The world's dispersions (docs/world.md); 0 = not dispersed, which keeps every draw above.
    wind_speed_m_s: float = 0.0
    gyro_bias_deg_s: float = 0.0
    isp_fraction: float = 0.0
    gust_start_s: float = 0.0  # timing of the discrete gust (s): added to [wind] gust_start_s


@dataclass(frozen=True)
class Tracking:
    control_rate_hz: float = 50.0


@dataclass(frozen=True)
class PD:
    """The ``pd`` mode's gains as loop bandwidths and damping ratios (``docs/guidance.md``)."""

    attitude_bandwidth_rad_s: float = 1.8  # pitch loop on the gimbal
    attitude_damping: float = 1.0
    lateral_bandwidth_rad_s: float = 0.4  # north loop on the pitch command (outer loop)
    lateral_damping: float = 1.2
    vertical_bandwidth_rad_s: float = 0.5  # altitude loop on the throttle
    vertical_damping: float = 0.9
    max_pitch_command_deg: float = 10.0  # bound of the lateral loop's pitch offset


MPC_LATENCY = ("auto", "measured", "budget")


@dataclass(frozen=True)
class MPC:
    """The ``mpc`` mode's re-planning (``docs/guidance.md``)."""

    replan_hz: float = 10.0
    # "measured": a plan takes effect after the re-solve's wall time; "budget": after budget_ms,
    # whatever the wall time (bit-identical campaigns); "auto": measured in replay, budget in
    # montecarlo and envelope.
    latency: str = "auto"
    budget_ms: float = 50.0
    nodes: int = 20  # collocation points of each re-plan (one fixed mesh: one built solver)
    # IPOPT iterations per re-plan (warm re-solves take 3-12): bounds a re-solve without a
    # clock, so "budget" campaigns stay deterministic; a re-plan that needs more keeps the old plan.
    max_iterations: int = 20
    # IPOPT's tolerance for a re-plan (the first plan keeps [solver] tolerance): a plan is
    # replaced 0.1 s later, and 1e-8 took twice the iterations of 1e-6 in the realistic world
    # (docs/guidance.md, "Re-plan speed").
    tolerance: float = 1e-6
    # The on-board problem's own plan constraints and cost (docs/optimize.md "Path constraints"):
    # the feet and hull above the ground, the terminal-approach shape, the pad-distance cost.
    ground_clearance: bool = True
    approach_accel_m_s2: float = 1.0
    pad_distance_weight_per_m2: float = 1e-3
    # Re-plan (and end the descent) with the thrust-to-mass ratio the flight measures, not the
    # model's (docs/guidance.md, "Thrust-to-mass estimate").
    thrust_estimate: bool = True
    # Plans without a mass state also re-plan with the aerodynamic scale the estimate reads
    # (docs/guidance.md, "Thrust-to-mass estimate").
    aero_estimate: bool = True
    # Re-plan with every NLP function compiled to C (0.77x the CPU of a realistic re-plan) where
    # a flight design has one re-planner: plans with a mass state (the others have one per
    # thrust-to-mass step, each a new library to compile). docs/guidance.md, "Re-plan speed".
    compiled: bool = True
    # Throttle the re-plans leave to the feedback (a share of full throttle): a minimum-effort
    # plan rides the limit where the braking is hardest. A re-plan that cannot land within it is
    # made again at full throttle (docs/guidance.md, "Margin and fallback").
    throttle_margin: float = 0.05
    # The re-plans' hand-over cost (docs/guidance.md, "Hand-over"): near the ground a plan pays
    # for lateral speed and for sinking faster than the terminal law's descent profile (plus
    # handover_sink_margin_m_s), weighted by exp(-height / handover_height_m); 0 = no term.
    handover_lateral_weight_s2_per_m2: float = 0.0
    handover_sink_weight_s2_per_m2: float = 0.0
    handover_height_m: float = 10.0
    handover_sink_margin_m_s: float = 2.0
    # The terminal law takes over at its switch height only once the plan has at most this
    # much time left (s; 0 = at the switch height, whatever is left) or the vehicle moves at most
    # handover_lateral_speed_m_s sideways, or below handover_floor_m.
    handover_time_to_go_s: float = 2.0
    handover_lateral_speed_m_s: float = 3.0
    handover_floor_m: float = 3.0


TURBULENCE_LEVELS = ("none", "light", "moderate", "severe")
FILTERS = ("none", "ekf")
# Largest |steady wind| and |gust| (m/s): above the strongest surface gust ever measured
# (113 m/s). A wind of 1e6 m/s made MuJoCo flag an unstable flight, a traceback for user input;
# flights stay stable to 1000 m/s (measured), so the bound is physical, not numerical.
MAX_WIND_M_S = 150.0


@dataclass(frozen=True)
class Wind:
    """Air velocity ``w = (w_up, w_north)`` at the CM (SPEC section 4, ``docs/world.md``)."""

    speed_m_s: float = 0.0  # steady wind at reference_height_m; + = air moving toward +north
    reference_height_m: float = 10.0
    shear_exponent: float = 0.142857  # power law in the CM altitude, clamped at >= 1 m
    turbulence: str = "none"  # one of TURBULENCE_LEVELS (Dryden, MIL-HDBK-1797 low altitude)
    gust_m_s: float = 0.0  # discrete 1-cos gust along north: amplitude
    gust_start_s: float = 0.0
    gust_length_s: float = 2.0
    seed: int = 0  # turbulence realisation


@dataclass(frozen=True)
class Actuators:
    """Between the controller's command and the engine; 0 = ideal (``docs/world.md``)."""

    gimbal_rate_max_deg_s: float = 0.0  # 0 = unlimited
    gimbal_time_constant_s: float = 0.0
    throttle_rate_max_per_s: float = 0.0  # fraction of max thrust per second; 0 = unlimited
    throttle_time_constant_s: float = 0.0
    latency_s: float = 0.0  # transport delay from controller output to actuator input


@dataclass(frozen=True)
class Propellant:
    """Mass flow ``m' = -F / (isp_s g0)``; ``isp_s = 0`` keeps the mass constant (the seed)."""

    isp_s: float = 0.0
    dry_mass_kg: float = 0.0  # the flight must end above it; 0 = no limit


@dataclass(frozen=True)
class Sensors:
    """What the controller sees: 1-sigma white noise per channel at ``rate_hz``; 0 = perfect."""

    rate_hz: float = 50.0
    altitude_m: float = 0.0  # also the leg-height (radar altimeter) reading's noise
    north_m: float = 0.0
    velocity_m_s: float = 0.0
    pitch_deg: float = 0.0
    pitch_rate_deg_s: float = 0.0
    gyro_bias_deg_s: float = 0.0  # constant bias on the pitch-rate channel
    filter: str = "none"  # one of FILTERS


@dataclass(frozen=True)
class Plan:
    """What the optimizer models of the world above."""

    knows_wind: bool = True  # the steady profile only; turbulence and gusts are never planned
    knows_propellant: bool = True
    knows_rate_limits: bool = True  # lags and latency are never planned
    # The share of each actuator rate limit the plan may use (the rest is the feedback's margin;
    # docs/world.md); 1 = all of it.
    rate_limit_fraction: float = 1.0


@dataclass(frozen=True)
class Scenario:
    name: str = "seed"
    vehicle: Vehicle = field(default_factory=Vehicle)
    environment: Environment = field(default_factory=Environment)
    aero: Aero = field(default_factory=Aero)
    initial: InitialState = field(default_factory=InitialState)
    final: FinalState = field(default_factory=FinalState)
    cost: Cost = field(default_factory=Cost)
    solver: Solver = field(default_factory=Solver)
    constraints: Constraints = field(default_factory=Constraints)
    touchdown: Touchdown = field(default_factory=Touchdown)
    dispersions: Dispersions = field(default_factory=Dispersions)
    tracking: Tracking = field(default_factory=Tracking)
    pd: PD = field(default_factory=PD)
    mpc: MPC = field(default_factory=MPC)
    wind: Wind = field(default_factory=Wind)
    actuators: Actuators = field(default_factory=Actuators)
    propellant: Propellant = field(default_factory=Propellant)
    sensors: Sensors = field(default_factory=Sensors)
    plan: Plan = field(default_factory=Plan)
    # Folder against which a relative aero table path is resolved (not a TOML key).
    base_dir: str = field(default=".", compare=False)

    @property
    def final_altitude_m(self) -> float:
        """Final CM altitude (m): ``[final] altitude_m`` or, by default, ``cm_to_gimbal_m``."""
        if self.final.altitude_m is None:
            return self.vehicle.cm_to_gimbal_m
        return self.final.altitude_m

    def initial_state(self) -> tuple[float, ...]:
        """Seed-ordered initial state ``(r_up, r_north, v_up, v_north, phi, omega)`` in SI/rad."""
        return _state_tuple(self.initial, self.initial.altitude_m)

    def final_state(self) -> tuple[float, ...]:
        """Seed-ordered final state ``(r_up, r_north, v_up, v_north, phi, omega)`` in SI/rad."""
        return _state_tuple(self.final, self.final_altitude_m)

    def aero_table_path(self) -> Path | None:
        """Path of the user CSV, or None for the built-in default table."""
        if self.aero.table == "default":
            return None
        path = Path(self.aero.table)
        return path if path.is_absolute() else Path(self.base_dir) / path


def _state_tuple(s: InitialState | FinalState, altitude_m: float) -> tuple[float, ...]:
    return (
        altitude_m,
        s.north_m,
        s.v_up_m_s,
        s.v_north_m_s,
        math.radians(s.pitch_deg),
        math.radians(s.pitch_rate_deg_s),
    )


def state_to_initial_keys(x: Any) -> dict[str, float]:
    """A seed-ordered state ``(r_up, r_north, v_up, v_north, phi, omega)`` (SI/rad) by its
    ``[initial]`` keys (angles in degrees): the inverse of :meth:`Scenario.initial_state`."""
    values = (x[0], x[1], x[2], x[3], math.degrees(x[4]), math.degrees(x[5]))
    return {f.name: float(v) for f, v in zip(dataclasses.fields(InitialState), values, strict=True)}


# The TOML tables and the dataclass behind each.
_SECTIONS: dict[str, type] = {
    "vehicle": Vehicle,
    "environment": Environment,
    "aero": Aero,
    "initial": InitialState,
    "final": FinalState,
    "cost": Cost,
    "solver": Solver,
    "constraints": Constraints,
    "touchdown": Touchdown,
    "dispersions": Dispersions,
    "tracking": Tracking,
    "pd": PD,
    "mpc": MPC,
    "wind": Wind,
    "actuators": Actuators,
    "propellant": Propellant,
    "sensors": Sensors,
    "plan": Plan,
}
# The sections a ``--world FILE`` may replace for a flight (SPEC section 4).
WORLD_SECTIONS = ("wind", "actuators", "propellant", "sensors")


def default_scenario() -> Scenario:
    """The seed problem (SPEC section 1)."""
    return Scenario()


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Load and validate a scenario TOML file; ``None`` gives the built-in seed scenario.

    Raises
    ------
    ScenarioError
        File missing or not TOML, unknown key, wrong type, NaN/inf or impossible value.
    """
    if path is None:
        return default_scenario()
    path = Path(path)
    data = read_regular_file(path, MAX_SCENARIO_BYTES, f"scenario file {path}")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ScenarioError(f"scenario file {path}: not UTF-8 text") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario file {path}: not valid TOML ({exc})") from None
    except RecursionError:
        raise ScenarioError(f"scenario file {path}: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer beyond Python's int-string conversion limit
        raise ScenarioError(f"scenario file {path}: not valid TOML ({exc})") from None
    return scenario_from_dict(raw, base_dir=path.parent)


def preset_path(name: str) -> Path:
    """File of the preset ``name`` (one of :data:`PRESETS`) inside the installed package."""
    if name not in PRESETS:
        raise ScenarioError(f"--scenario: unknown preset {name!r} (presets: {', '.join(PRESETS)})")
    return Path(str(resources.files("starship_mj") / "data" / "presets" / f"{name}.toml"))


def resolve_scenario_arg(text: str | Path | None) -> Scenario:
    """The scenario a ``--scenario`` argument names: a TOML file, or a preset of :data:`PRESETS`.

    ``None`` gives the seed. Text that looks like a path (a ``.toml`` suffix or a folder part) or
    names an existing file is loaded as a file; otherwise it must be a preset name.

    Raises
    ------
    ScenarioError
        Neither a readable scenario file nor a preset (the message lists the presets), or an
        invalid scenario.
    """
    if text is None:
        return default_scenario()
    path = Path(text)
    looks_like_path = path.suffix == ".toml" or len(path.parts) > 1 or path.is_file()
    if looks_like_path:
        return load_scenario(path)
    if str(text) not in PRESETS:
        raise ScenarioError(
            f"--scenario: {str(text)!r} is neither a scenario file nor a preset "
            f"(presets: {', '.join(PRESETS)})"
        )
    return load_scenario(preset_path(str(text)))


def with_world(scenario: Scenario, path: str | Path) -> Scenario:
    """``scenario`` with the world sections of the TOML file ``path`` replacing its own.

    The file holds any of ``[wind] [actuators] [propellant] [sensors]`` (:data:`WORLD_SECTIONS`)
    and nothing else; a section it holds replaces the scenario's whole section (keys it omits take
    their defaults), the others stay. The result is validated like any scenario.

    Raises
    ------
    ScenarioError
        File missing or not TOML, a key outside the world sections, or an invalid value.
    """
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScenarioError(f"world file {path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"world file {path}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"world file {path}: not valid TOML ({exc})") from None
    return with_world_sections(scenario, raw)


def with_world_sections(scenario: Scenario, raw: dict[str, Any]) -> Scenario:
    """``scenario`` with the world sections of a TOML-shaped dict replacing its own.

    The dict form of :func:`with_world` (the viewer's ``"world"`` object), validated the same way.
    """
    sections: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in WORLD_SECTIONS:
            known = ", ".join(WORLD_SECTIONS)
            raise ScenarioError(f"{key}: not a world section (a world file holds: {known})")
        if not isinstance(value, dict):
            raise ScenarioError(f"{key}: must be a table, got {type(value).__name__}")
        sections[key] = _build_section(key, _SECTIONS[key], value)
    out = dataclasses.replace(scenario, **sections)
    validate_scenario(out)
    return out


def world_to_dict(s: Scenario) -> dict[str, Any]:
    """The resolved world sections (:data:`WORLD_SECTIONS`) as a JSON-shaped dict."""
    return {section: dataclasses.asdict(getattr(s, section)) for section in WORLD_SECTIONS}


def scenario_from_dict(raw: dict[str, Any], base_dir: str | Path = ".") -> Scenario:
    """Build a validated :class:`Scenario` from a TOML-shaped dict (as :func:`scenario_to_dict`)."""
    raw = dict(raw)
    raw.pop("base_dir", None)
    name = raw.pop("name", "seed")
    if not isinstance(name, str) or not name.strip():
        raise ScenarioError("name: must be a non-empty string")
    if any(c in name for c in "/\\") or name.startswith("."):
        raise ScenarioError(f"name: {name!r} must not contain path separators or start with '.'")
    sections: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in _SECTIONS:
            known = ", ".join(["name", *_SECTIONS])
            raise ScenarioError(f"{key}: unknown key (known top-level keys: {known})")
        if not isinstance(value, dict):
            raise ScenarioError(f"{key}: must be a table, got {type(value).__name__}")
        sections[key] = _build_section(key, _SECTIONS[key], value)
    scenario = Scenario(name=name, base_dir=str(base_dir), **sections)
    validate_scenario(scenario)
    return scenario


def _build_section(section: str, cls: type, values: dict[str, Any]) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        full = f"{section}.{key}"
        if key not in hints:
            known = ", ".join(f.name for f in dataclasses.fields(cls))
            raise ScenarioError(f"{full}: unknown key (known in [{section}]: {known})")
        kwargs[key] = _coerce(full, hints[key], value)
    return cls(**kwargs)


def _coerce(key: str, hint: Any, value: Any) -> Any:
    allowed = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    # bool is a subclass of int in Python: check it first and strictly.
    if bool in allowed:
        if isinstance(value, bool):
            return value
        raise ScenarioError(f"{key}: must be true or false, got {value!r}")
    if isinstance(value, bool):
        raise ScenarioError(f"{key}: must be a number, got a boolean")
    if isinstance(value, int) and not -(2**63) <= value < 2**63:  # TOML integers are 64-bit
        raise ScenarioError(f"{key}: integer outside the 64-bit range TOML allows")
    if int in allowed:
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ScenarioError(f"{key}: must be an integer, got {value!r}")
    if float in allowed:
        if not isinstance(value, int | float):
            raise ScenarioError(f"{key}: must be a number, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ScenarioError(f"{key}: must be finite, got {value}")
        return value
    if str in allowed:
        if isinstance(value, str):
            return value
        raise ScenarioError(f"{key}: must be a string, got {type(value).__name__}")
    raise AssertionError(f"unsupported type hint {hint} for {key}")  # a bug, not user input


def validate_scenario(s: Scenario) -> None:
    """Check physical consistency; raise :class:`ScenarioError` naming the first bad key."""
    v, e = s.vehicle, s.environment

    def require(ok: bool, key: str, why: str) -> None:
        if not ok:
            raise ScenarioError(f"{key}: {why}")

    # Non-finite values can only come from direct construction; TOML loading rejects them earlier.
    for section in _SECTIONS:
        obj = getattr(s, section)
        for f in dataclasses.fields(obj):
            val = getattr(obj, f.name)
            if isinstance(val, float) and not math.isfinite(val):
                raise ScenarioError(f"{section}.{f.name}: must be finite, got {val}")
            if isinstance(val, float) and abs(val) > MAX_MAGNITUDE:
                raise ScenarioError(
                    f"{section}.{f.name}: |value| must be <= {MAX_MAGNITUDE:g}, got {val:g}"
                )

    require(v.mass_kg > 0, "vehicle.mass_kg", f"must be > 0, got {v.mass_kg}")
    require(
        v.pitch_inertia_kg_m2 > 0,
        "vehicle.pitch_inertia_kg_m2",
        f"must be > 0, got {v.pitch_inertia_kg_m2}",
    )
    require(v.length_m > 0, "vehicle.length_m", f"must be > 0, got {v.length_m}")
    require(v.diameter_m > 0, "vehicle.diameter_m", f"must be > 0, got {v.diameter_m}")
    require(
        v.diameter_m < v.length_m,
        "vehicle.diameter_m",
        f"must be smaller than length_m ({v.length_m}), got {v.diameter_m}",
    )
    require(
        0 < v.cm_to_gimbal_m < v.length_m,
        "vehicle.cm_to_gimbal_m",
        f"must be in (0, length_m={v.length_m}) (the CM inside the hull), got {v.cm_to_gimbal_m}",
    )
    _validate_geometry(v)
    require(v.max_thrust_n > 0, "vehicle.max_thrust_n", f"must be > 0, got {v.max_thrust_n}")
    require(
        0 <= v.throttle_min <= 1, "vehicle.throttle_min", f"must be in [0, 1], got {v.throttle_min}"
    )
    require(
        0 < v.throttle_max <= 1, "vehicle.throttle_max", f"must be in (0, 1], got {v.throttle_max}"
    )
    require(
        v.throttle_min < v.throttle_max,
        "vehicle.throttle_min",
        f"must be < throttle_max ({v.throttle_max}), got {v.throttle_min}",
    )
    require(
        0 < v.gimbal_max_deg < 90,
        "vehicle.gimbal_max_deg",
        f"must be in (0, 90) deg, got {v.gimbal_max_deg}",
    )
    require(e.gravity_m_s2 > 0, "environment.gravity_m_s2", f"must be > 0, got {e.gravity_m_s2}")
    require(
        e.air_density_kg_m3 >= 0,
        "environment.air_density_kg_m3",
        f"must be >= 0, got {e.air_density_kg_m3}",
    )
    require(bool(s.aero.table.strip()), "aero.table", "must be 'default' or a CSV path")
    require(
        s.initial.altitude_m > s.final_altitude_m,
        "initial.altitude_m",
        f"must be above the final altitude ({s.final_altitude_m} m), got {s.initial.altitude_m}",
    )
    require(
        s.final_altitude_m > 0,
        "final.altitude_m",
        f"must be > 0 (the CM above ground), got {s.final_altitude_m}",
    )
    require(
        s.final_altitude_m >= v.cm_to_gimbal_m,
        "final.altitude_m",
        f"must be >= vehicle.cm_to_gimbal_m ({v.cm_to_gimbal_m} m, the feet on the ground), "
        f"got {s.final_altitude_m}",
    )
    lowest = v.geometry.lowest_corner_m(s.initial.altitude_m, math.radians(s.initial.pitch_deg))
    require(
        lowest > 0,
        "initial.altitude_m",
        f"the hull's lowest point starts {-lowest:.3g} m below the ground "
        f"(altitude {s.initial.altitude_m} m, pitch {s.initial.pitch_deg} deg)",
    )
    require(
        s.final.v_up_m_s <= 0,
        "final.v_up_m_s",
        f"must be <= 0 (a touchdown does not move up), got {s.final.v_up_m_s}",
    )
    for key in ("pitch_deg",):
        for section in ("initial", "final"):
            val = getattr(getattr(s, section), key)
            require(abs(val) <= 180, f"{section}.{key}", f"must be in [-180, 180], got {val}")
    require(
        s.cost.throttle_weight >= 0 and s.cost.gimbal_weight >= 0,
        "cost.throttle_weight" if s.cost.throttle_weight < 0 else "cost.gimbal_weight",
        "must be >= 0",
    )
    require(
        s.cost.throttle_weight + s.cost.gimbal_weight > 0,
        "cost.throttle_weight",
        "throttle_weight and gimbal_weight cannot both be 0",
    )
    require(
        s.cost.pad_distance_weight_per_m2 >= 0,
        "cost.pad_distance_weight_per_m2",
        f"must be >= 0, got {s.cost.pad_distance_weight_per_m2}",
    )
    require(s.solver.nodes >= 4, "solver.nodes", f"must be >= 4, got {s.solver.nodes}")
    require(s.solver.nodes <= 20000, "solver.nodes", f"must be <= 20000, got {s.solver.nodes}")
    require(
        s.solver.max_iterations >= 1,
        "solver.max_iterations",
        f"must be >= 1, got {s.solver.max_iterations}",
    )
    require(s.solver.max_cpu_s > 0, "solver.max_cpu_s", f"must be > 0, got {s.solver.max_cpu_s}")
    require(
        0 < s.solver.tolerance < 1,
        "solver.tolerance",
        f"must be in (0, 1), got {s.solver.tolerance}",
    )
    require(
        0 <= s.constraints.glide_slope_deg < 90,
        "constraints.glide_slope_deg",
        f"must be in [0, 90), got {s.constraints.glide_slope_deg}",
    )
    require(
        s.constraints.approach_accel_m_s2 >= 0,
        "constraints.approach_accel_m_s2",
        f"must be >= 0, got {s.constraints.approach_accel_m_s2}",
    )
    require(
        s.constraints.approach_accel_m_s2 == 0 or s.constraints.ground_clearance,
        "constraints.approach_accel_m_s2",
        "shapes the ground clearance: needs constraints.ground_clearance = true",
    )
    for f in dataclasses.fields(s.touchdown):
        val = getattr(s.touchdown, f.name)
        require(val > 0, f"touchdown.{f.name}", f"must be > 0, got {val}")
    for f in dataclasses.fields(s.dispersions):
        val = getattr(s.dispersions, f.name)
        require(val >= 0, f"dispersions.{f.name}", f"must be >= 0 (a 1-sigma value), got {val}")
    for key in ("max_thrust_fraction", "mass_fraction", "aero_fraction", "isp_fraction"):
        val = getattr(s.dispersions, key)
        # 3-sigma truncation must keep the scale factor positive.
        require(val < 1 / 3, f"dispersions.{key}", f"must be < 1/3 (3 sigma below 100%), got {val}")
    require(
        s.tracking.control_rate_hz > 0,
        "tracking.control_rate_hz",
        f"must be > 0, got {s.tracking.control_rate_hz}",
    )
    _validate_controllers(s, require)
    _validate_world(s, require)


def _validate_controllers(s: Scenario, require: Callable[[bool, str, str], None]) -> None:
    """``[pd]`` and ``[mpc]``: positive rates and gains, one key per message."""
    for f in dataclasses.fields(s.pd):
        val = getattr(s.pd, f.name)
        require(val > 0, f"pd.{f.name}", f"must be > 0, got {val}")
    require(
        s.pd.max_pitch_command_deg < 90,
        "pd.max_pitch_command_deg",
        f"must be < 90, got {s.pd.max_pitch_command_deg}",
    )
    m = s.mpc
    require(m.replan_hz > 0, "mpc.replan_hz", f"must be > 0, got {m.replan_hz}")
    require(
        m.latency in MPC_LATENCY,
        "mpc.latency",
        f"must be one of {', '.join(MPC_LATENCY)}, got {m.latency!r}",
    )
    require(m.budget_ms > 0, "mpc.budget_ms", f"must be > 0, got {m.budget_ms}")
    require(m.nodes >= 4, "mpc.nodes", f"must be >= 4, got {m.nodes}")
    require(m.nodes <= 400, "mpc.nodes", f"must be <= 400, got {m.nodes}")
    require(m.max_iterations >= 1, "mpc.max_iterations", f"must be >= 1, got {m.max_iterations}")
    require(0 < m.tolerance < 1, "mpc.tolerance", f"must be in (0, 1), got {m.tolerance}")
    for key in (
        "approach_accel_m_s2",
        "pad_distance_weight_per_m2",
        "handover_lateral_weight_s2_per_m2",
        "handover_sink_weight_s2_per_m2",
        "handover_sink_margin_m_s",
        "handover_time_to_go_s",
        "handover_lateral_speed_m_s",
        "handover_floor_m",
    ):
        require(getattr(m, key) >= 0, f"mpc.{key}", f"must be >= 0, got {getattr(m, key)}")
    require(
        m.handover_height_m > 0, "mpc.handover_height_m", f"must be > 0, got {m.handover_height_m}"
    )
    require(
        0 <= m.throttle_margin < s.vehicle.throttle_max - s.vehicle.throttle_min,
        "mpc.throttle_margin",
        f"must be in [0, throttle_max - throttle_min), got {m.throttle_margin}",
    )
    require(
        m.approach_accel_m_s2 == 0 or m.ground_clearance,
        "mpc.approach_accel_m_s2",
        "shapes the ground clearance: needs mpc.ground_clearance = true",
    )


def _validate_world(s: Scenario, require: Callable[[bool, str, str], None]) -> None:
    """The world sections (SPEC section 4): signs, ranges and names, one key per message."""
    w, a, pr, se = s.wind, s.actuators, s.propellant, s.sensors
    for key in ("speed_m_s", "gust_m_s"):
        val = getattr(w, key)
        require(
            abs(val) <= MAX_WIND_M_S,
            f"wind.{key}",
            f"|value| must be <= {MAX_WIND_M_S:g} m/s, got {val}",
        )
    require(
        w.reference_height_m > 0,
        "wind.reference_height_m",
        f"must be > 0, got {w.reference_height_m}",
    )
    require(
        0 <= w.shear_exponent <= 1,
        "wind.shear_exponent",
        f"must be in [0, 1], got {w.shear_exponent}",
    )
    require(
        w.turbulence in TURBULENCE_LEVELS,
        "wind.turbulence",
        f"must be one of {', '.join(TURBULENCE_LEVELS)}, got {w.turbulence!r}",
    )
    require(w.gust_start_s >= 0, "wind.gust_start_s", f"must be >= 0, got {w.gust_start_s}")
    require(w.gust_length_s > 0, "wind.gust_length_s", f"must be > 0, got {w.gust_length_s}")
    require(w.seed >= 0, "wind.seed", f"must be >= 0, got {w.seed}")
    for f in dataclasses.fields(a):
        val = getattr(a, f.name)
        require(val >= 0, f"actuators.{f.name}", f"must be >= 0 (0 = ideal), got {val}")
    rf = s.plan.rate_limit_fraction
    require(0 < rf <= 1, "plan.rate_limit_fraction", f"must be in (0, 1], got {rf}")
    require(pr.isp_s >= 0, "propellant.isp_s", f"must be >= 0 (0 = constant mass), got {pr.isp_s}")
    require(
        0 <= pr.dry_mass_kg < s.vehicle.mass_kg,
        "propellant.dry_mass_kg",
        f"must be in [0, vehicle.mass_kg={s.vehicle.mass_kg}), got {pr.dry_mass_kg}",
    )
    require(se.rate_hz > 0, "sensors.rate_hz", f"must be > 0, got {se.rate_hz}")
    for key in ("altitude_m", "north_m", "velocity_m_s", "pitch_deg", "pitch_rate_deg_s"):
        val = getattr(se, key)
        require(val >= 0, f"sensors.{key}", f"must be >= 0 (a 1-sigma value), got {val}")
    require(
        se.filter in FILTERS,
        "sensors.filter",
        f"must be one of {', '.join(FILTERS)}, got {se.filter!r}",
    )


def _validate_geometry(v: Vehicle) -> None:
    """The hull must hold its parts, and the mass its inertia (``docs/vehicle.md``)."""
    shortest = min_length_m(v.diameter_m)
    if v.length_m < shortest:
        raise ScenarioError(
            f"vehicle.length_m: must be >= {shortest:.4g} m for diameter_m = {v.diameter_m} "
            f"(engine section, a one-diameter nose and half a diameter of tube), got {v.length_m}"
        )
    # I = sum m_i r_i^2 <= m r_max^2, r_max the hull's farthest point from the CM.
    far = math.hypot(max(v.cm_to_gimbal_m, v.length_m - v.cm_to_gimbal_m), v.diameter_m / 2)
    most = v.mass_kg * far**2
    if v.pitch_inertia_kg_m2 > most:
        raise ScenarioError(
            f"vehicle.pitch_inertia_kg_m2: must be <= mass_kg * {far:.4g}^2 = {most:.4g} (all "
            f"the mass at the hull's farthest point from the CM), got {v.pitch_inertia_kg_m2}"
        )


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """The resolved scenario as a TOML/JSON-shaped dict (every value, final altitude resolved)."""
    out: dict[str, Any] = {"name": s.name}
    for section in _SECTIONS:
        out[section] = dataclasses.asdict(getattr(s, section))
    out["final"]["altitude_m"] = s.final_altitude_m
    table_path = s.aero_table_path()
    out["aero"]["table"] = "default" if table_path is None else str(table_path.resolve())
    return out


def scenario_to_toml(s: Scenario) -> str:
    """Serialise the resolved scenario back to TOML text (loads to an equal scenario)."""
    d = scenario_to_dict(s)
    lines = [f"name = {_toml_value(d.pop('name'))}"]
    for section, values in d.items():
        lines.append(f"\n[{section}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in values.items())
    return "\n".join(lines) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(v)
