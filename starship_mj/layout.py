"""The state layout: names, units and positions of the state vector's components.

The base layout is the pitch-plane rigid body ``(r_up, r_north, v_up, v_north, phi, omega)``
(m, m, m/s, m/s, rad, rad/s; ``docs/conventions.md``); :meth:`StateLayout.extended` appends states
(mass, actuator or filter states) after it. Code reads components by name (``x[PHI]``,
``layout.index("mass")``), never by a literal position. No imports: every layer may use it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field


@dataclass(frozen=True)
class StateLayout:
    """Names, units and positions of the state vector's components.

    The base layout is the pitch-plane rigid body ``(r_up, r_north, v_up, v_north, phi, omega)``;
    :meth:`extended` appends states (mass, actuator or filter states) after it, so the base
    components keep their indices in every layout.
    """

    names: tuple[str, ...]
    units: tuple[str, ...]
    _index: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.names) != len(self.units):
            raise ValueError(f"{len(self.names)} state names for {len(self.units)} units")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"state names must be unique: {self.names}")
        object.__setattr__(self, "_index", {n: i for i, n in enumerate(self.names)})

    @property
    def size(self) -> int:
        """Number of states."""
        return len(self.names)

    def index(self, name: str) -> int:
        """Position of state ``name`` (KeyError naming the layout's states if absent)."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no state {name!r} in the layout {self.names}") from None

    def has(self, name: str) -> bool:
        """Whether the layout holds state ``name``."""
        return name in self._index

    def extended(self, names: Sequence[str], units: Sequence[str]) -> StateLayout:
        """This layout with ``names`` (units ``units``) appended."""
        return StateLayout((*self.names, *names), (*self.units, *units))


BASE_LAYOUT = StateLayout(
    ("r_up", "r_north", "v_up", "v_north", "phi", "omega"), ("m", "m", "m/s", "m/s", "rad", "rad/s")
)
# Mass as a 7th state (``VehicleParams.isp_s > 0``): the first extension.
MASS_LAYOUT = BASE_LAYOUT.extended(("mass",), ("kg",))
R_UP, R_NORTH, V_UP, V_NORTH, PHI, OMEGA = (BASE_LAYOUT.index(n) for n in BASE_LAYOUT.names)
MASS = MASS_LAYOUT.index("mass")
# The base (rigid-body) part of any layout's state: ``x[BASE_SLICE]``.
BASE_SLICE = slice(0, BASE_LAYOUT.size)

STATE_NAMES = BASE_LAYOUT.names
STATE_UNITS = BASE_LAYOUT.units
CONTROL_NAMES = ("throttle", "gimbal")
N_STATES = BASE_LAYOUT.size
N_CONTROLS = len(CONTROL_NAMES)
