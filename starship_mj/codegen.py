"""Straight-line Python generated from the ONE physics, for the MuJoCo force callback.

The callback runs four times per RK4 step, so per-call overhead matters there: the generic
:func:`starship_mj.physics.wrench` reads its parameters from a dataclass and its table from NumPy
arrays on every call (~2.7 us). Rather than writing the equations a second time, this module
*traces* the physics functions with symbolic stand-ins (a fourth backend besides floats, NumPy and
CasADi): every arithmetic operation they perform is recorded as one line of Python, with the
vehicle's numbers as exact float literals. Identical operations on identical operands are emitted
once (common subexpressions). Compiled, the result performs the same IEEE operations in the same
order as the float backend, so it returns bit-identical values (tested), ~3x faster.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from starship_mj.physics import Ops


class _Recorder:
    """Collects one assignment per distinct operation."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self._memo: dict[str, str] = {}

    def emit(self, expression: str) -> Expr:
        name = self._memo.get(expression)
        if name is None:
            name = f"_t{len(self.lines)}"
            self.lines.append(f"{name} = {expression}")
            self._memo[expression] = name
        return Expr(name, self)


def _operand(value: Any) -> str:
    if isinstance(value, Expr):
        return value.name
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"cannot trace an operation with {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):  # keep NaN/inf parameters' behaviour: they propagate as in floats
        return f"float('{value}')"
    return repr(value)


class Expr:
    """A traced scalar: the name of the local variable that will hold it."""

    __slots__ = ("name", "recorder")

    def __init__(self, name: str, recorder: _Recorder) -> None:
        self.name = name
        self.recorder = recorder

    def _binary(self, op: str, other: Any, reflected: bool = False) -> Expr:
        a, b = _operand(self), _operand(other)
        return self.recorder.emit(f"{b} {op} {a}" if reflected else f"{a} {op} {b}")

    def __add__(self, other: Any) -> Expr:
        return self._binary("+", other)

    def __radd__(self, other: Any) -> Expr:
        return self._binary("+", other, reflected=True)

    def __sub__(self, other: Any) -> Expr:
        return self._binary("-", other)

    def __rsub__(self, other: Any) -> Expr:
        return self._binary("-", other, reflected=True)

    def __mul__(self, other: Any) -> Expr:
        return self._binary("*", other)

    def __rmul__(self, other: Any) -> Expr:
        return self._binary("*", other, reflected=True)

    def __truediv__(self, other: Any) -> Expr:
        return self._binary("/", other)

    def __rtruediv__(self, other: Any) -> Expr:
        return self._binary("/", other, reflected=True)

    def __neg__(self) -> Expr:
        return self.recorder.emit(f"-{self.name}")

    def __bool__(self) -> bool:
        raise TypeError("the physics must not branch on the state (a traced value was tested)")


def _trace_ops(recorder: _Recorder) -> Ops:
    def function(fname: str) -> Callable[[Any], Any]:
        def apply(x: Any) -> Any:
            if not isinstance(x, Expr):  # a constant: evaluate now, as the float backend would
                return getattr(math, fname)(x)
            return recorder.emit(f"{fname}({x.name})")

        return apply

    return Ops(function("sin"), function("cos"), function("sqrt"))


def trace(
    fn: Callable[..., Sequence[Any]], arg_names: Sequence[str], out_names: Sequence[str]
) -> list[str]:
    """Lines of Python computing ``out_names = fn(*arg_names, ops)`` from local ``arg_names``.

    ``fn(*args, ops)`` must use only arithmetic and ``ops`` on its arguments. The lines use
    ``sin``, ``cos`` and ``sqrt`` from :mod:`math` (the namespace must provide them).
    """
    recorder = _Recorder()
    args = [Expr(name, recorder) for name in arg_names]
    outputs = fn(*args, _trace_ops(recorder))
    if len(outputs) != len(out_names):
        raise ValueError(f"{len(outputs)} outputs for {len(out_names)} names")
    tail = [f"{name} = {_operand(value)}" for name, value in zip(out_names, outputs, strict=True)]
    return recorder.lines + tail


def indent(lines: Sequence[str], depth: int) -> str:
    """The lines as source text, indented by ``depth`` levels of four spaces."""
    return "".join(" " * (4 * depth) + line + "\n" for line in lines)


def compile_source(source: str, name: str) -> Any:
    """Execute generated ``source`` (with math's sin/cos/sqrt in scope) and return ``name``."""
    namespace: dict[str, Any] = {"sin": math.sin, "cos": math.cos, "sqrt": math.sqrt}
    exec(compile(source, f"<generated {name}>", "exec"), namespace)  # noqa: S102
    return namespace[name]


def compile_function(
    name: str, arg_names: Sequence[str], lines: Sequence[str], returns: str
) -> Any:
    """Compile ``def name(*arg_names): <lines>; return <returns>``."""
    source = f"def {name}({', '.join(arg_names)}):\n{indent(lines, 1)}    return {returns}\n"
    return compile_source(source, name)
