"""The stage functions' run-time numbers: the vehicle, its aero table, the hull and the scaling.

The stage functions (:func:`optimize.stages.stage_functions`) read these numbers from their
parameter input instead of holding them as constants, so one compiled library serves every
vehicle, aero table, MPC mass estimate and variable scaling of one shape (constraint set,
segment sizes, state layout, wind profile, the table's size and zeros): ``docs/optimize.md``,
"The stage evaluations in C".

The one physics (:mod:`starship_mj.physics`) is traced on :class:`Known` numbers: a CasADi
symbol whose value is known while tracing, as :class:`starship_mj.codegen.ParamExpr` is for the
flights' C. Its arithmetic is the symbol's (the generated code computes ``0.5 * rho`` at run time,
the same IEEE operation as the constant it replaces), its truth tests and comparisons are the
number's (``isp_s > 0``, an aero table's zero harmonics, the widest foot). Every test's outcome is
recorded: with the sizes, they are the shape (:func:`optimize.stages.stage_shape`), and vehicles of one shape trace
to the same graph.
"""

from __future__ import annotations

import dataclasses
import numbers
import operator
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from starship_mj.physics import VehicleParams

# The VehicleParams fields read as numbers (every field but the aero model, in field order).
VEHICLE_FIELDS = tuple(f.name for f in dataclasses.fields(VehicleParams) if f.name != "aero")


class Known:
    """A traced run-time number (``sx``, a CasADi expression) whose value is known (``value``).

    Arithmetic with numbers (any ``numbers.Real``) or other Known gives a Known (both
    computed); with CasADi expressions (a state's symbols) the plain expression; anything else
    raises TypeError (a value must never drop out of the trace unnoticed). ``bool``, ``<`` and the like answer from the
    value and append their outcome to ``tape`` (shared by every Known of one trace).
    """

    __slots__ = ("sx", "value", "tape")

    def __init__(self, sx: Any, value: float, tape: list[Any]) -> None:
        self.sx, self.value, self.tape = sx, float(value), tape

    def _binary(self, other: Any, op: Callable[[Any, Any], Any], swap: bool) -> Any:
        if isinstance(other, Known):
            pair = (other, self) if swap else (self, other)
            return Known(op(pair[0].sx, pair[1].sx), op(pair[0].value, pair[1].value), self.tape)
        if isinstance(other, numbers.Real):  # numpy's scalars too: still a known number
            number = float(other)
            sx = op(number, self.sx) if swap else op(self.sx, number)
            value = op(number, self.value) if swap else op(self.value, number)
            return Known(sx, value, self.tape)
        if not isinstance(other, (ca.SX, ca.MX, ca.DM)):
            raise TypeError(f"a traced number met a {type(other).__name__}")
        return op(other, self.sx) if swap else op(self.sx, other)

    def __add__(self, o: Any) -> Any:
        return self._binary(o, operator.add, False)

    def __radd__(self, o: Any) -> Any:
        return self._binary(o, operator.add, True)

    def __sub__(self, o: Any) -> Any:
        return self._binary(o, operator.sub, False)

    def __rsub__(self, o: Any) -> Any:
        return self._binary(o, operator.sub, True)

    def __mul__(self, o: Any) -> Any:
        return self._binary(o, operator.mul, False)

    def __rmul__(self, o: Any) -> Any:
        return self._binary(o, operator.mul, True)

    def __truediv__(self, o: Any) -> Any:
        return self._binary(o, operator.truediv, False)

    def __rtruediv__(self, o: Any) -> Any:
        return self._binary(o, operator.truediv, True)

    def __pow__(self, o: Any) -> Any:
        return self._binary(o, operator.pow, False)

    def __neg__(self) -> Known:
        return Known(-self.sx, -self.value, self.tape)

    def __pos__(self) -> Known:
        return self

    def _test(self, outcome: bool) -> bool:
        self.tape.append(outcome)
        return outcome

    def _compare(self, other: Any, op: Callable[[Any, Any], bool]) -> bool:
        if not isinstance(other, (Known, numbers.Real)):
            raise TypeError(f"a traced number compared with a {type(other).__name__}")
        value = other.value if isinstance(other, Known) else float(other)
        return self._test(bool(op(self.value, value)))

    def __bool__(self) -> bool:
        return self._test(self.value != 0.0)

    def __lt__(self, o: Any) -> bool:
        return self._compare(o, operator.lt)

    def __le__(self, o: Any) -> bool:
        return self._compare(o, operator.le)

    def __gt__(self, o: Any) -> bool:
        return self._compare(o, operator.gt)

    def __ge__(self, o: Any) -> bool:
        return self._compare(o, operator.ge)

    __hash__ = None  # type: ignore[assignment]  # an expression, not a key


def sx(value: Any) -> Any:
    """The CasADi expression of a Known (anything else as it is)."""
    return value.sx if isinstance(value, Known) else value


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each number sits in the stage physics vector (:func:`values`)."""

    table_shape: tuple[int, int]  # the aero tables' (3, K + 1)
    n_states: int

    @property
    def table_size(self) -> int:
        return self.table_shape[0] * self.table_shape[1]

    @property
    def size(self) -> int:
        """Vehicle fields, both aero tables, the hull's length and diameter, the scaling."""
        return len(VEHICLE_FIELDS) + 2 * self.table_size + 2 + self.n_states + 3


def layout_of(params: VehicleParams) -> Layout:
    shape = params.aero.cos_coeffs.shape
    return Layout((int(shape[0]), int(shape[1])), params.layout.size)


def values(params: VehicleParams, hull_m: tuple[float, float], scaling: Any) -> np.ndarray:
    """The stage physics vector: ``params``' fields (:data:`VEHICLE_FIELDS`), its aero tables
    (cos, then sin, row-major), the hull's length and diameter (m), then ``scaling``'s state
    scales, control scales and time scale."""
    return np.array(
        [
            *(float(getattr(params, name)) for name in VEHICLE_FIELDS),
            *params.aero.cos_coeffs.ravel().tolist(),
            *params.aero.sin_coeffs.ravel().tolist(),
            *(float(v) for v in hull_m),
            *scaling.state,
            *scaling.control,
            scaling.time_s,
        ],
        dtype=float,
    )


@dataclasses.dataclass(frozen=True)
class Traced:
    """The physics with :class:`Known` numbers read from one symbolic physics vector."""

    params: VehicleParams  # every number a Known
    hull: VehicleParams  # the same with the hull's length and diameter
    state_scale: Any  # SX (n_states,)
    control_scale: Any  # SX (2,)
    time_scale: Any  # SX scalar
    tape: list[Any]  # every test's outcome, in order


def traced(params: VehicleParams, hull_m: tuple[float, float], scaling: Any, sym: Any) -> Traced:
    """``params``, its hull and ``scaling`` read from ``sym`` (SX, :func:`values`' layout), each
    number a :class:`Known` of its value here (the tests' outcomes go to the result's tape)."""
    numbers = values(params, hull_m, scaling)
    lay = layout_of(params)
    tape: list[Any] = [_structural(v) for v in numbers.tolist()]
    leaves = [ca.SX(v) if _structural(v) else sym[i] for i, v in enumerate(numbers.tolist())]
    known: list[Any] = [Known(leaves[i], numbers[i], tape) for i in range(lay.size)]
    n_v, n_t = len(VEHICLE_FIELDS), lay.table_size
    tables = np.empty(2 * n_t, dtype=object)
    tables[:] = known[n_v : n_v + 2 * n_t]
    aero = dataclasses.replace(
        params.aero,
        cos_coeffs=tables[:n_t].reshape(lay.table_shape),
        sin_coeffs=tables[n_t:].reshape(lay.table_shape),
    )
    vehicle = dataclasses.replace(
        params, aero=aero, **dict(zip(VEHICLE_FIELDS, known[:n_v], strict=True))
    )
    at = n_v + 2 * n_t
    hull = dataclasses.replace(vehicle, ref_length_m=known[at], ref_diameter_m=known[at + 1])
    at += 2
    n_st = lay.n_states
    return Traced(
        params=vehicle,
        hull=hull,
        state_scale=ca.vertcat(*leaves[at : at + n_st]),
        control_scale=ca.vertcat(*leaves[at + n_st : at + n_st + 2]),
        time_scale=leaves[at + n_st + 2],
        tape=tape,
    )


# Numbers that enter the graph as constants rather than parameters: CasADi drops ``x * 1`` and
# ``x + 0`` (an aero table's zero terms, the unit scales of the angles and the throttle), as it
# did when every number was a constant. Which numbers are 0 or 1 is part of the shape (the tape).
STRUCTURAL = (0.0, 1.0)


def _structural(value: float) -> bool:
    return value in STRUCTURAL


def symbol(params: VehicleParams, name: str = "physics") -> Any:
    """A fresh SX vector of the stage physics vector's size."""
    return ca.SX.sym(name, layout_of(params).size)
