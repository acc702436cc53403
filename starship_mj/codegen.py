"""Straight-line Python generated from the ONE physics, for the MuJoCo force callback.

The callback runs four times per RK4 step, so per-call overhead matters there: the generic
:func:`starship_mj.physics.wrench` reads its parameters from a dataclass and its table from NumPy
arrays on every call (~2.7 us). Rather than writing the equations a second time, this module
*traces* the physics functions with symbolic stand-ins (a fourth backend besides floats, NumPy and
CasADi): every arithmetic operation they perform is recorded as one line of Python, with the
vehicle's numbers as exact float literals. Identical operations on identical operands are emitted
once (common subexpressions); ``x - 0.0`` is ``x`` (exact), so still air adds no work.
Saturations and switches (``ops.fmin``/``fmax``/``where``) trace as calls of the float backend's
own functions and conditional expressions. Compiled, the result performs the same IEEE operations in the same
order as the float backend, so it returns bit-identical values (tested), ~3x faster.
"""

from __future__ import annotations

import ast
import math
import re
from collections.abc import Callable, Sequence
from typing import Any

from starship_mj.physics import FLOAT_OPS, Ops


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
        if op == "-" and not reflected and _is_zero(other):
            return (
                self  # x - 0.0 is x, bit for bit (-0.0 and NaN included): still air costs nothing
            )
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

    def __pow__(self, other: Any) -> Expr:
        return self._binary("**", other)

    def __rpow__(self, other: Any) -> Expr:
        return self._binary("**", other, reflected=True)

    # Comparisons give a traced truth value, for ``ops.where`` (never for a Python ``if``).
    def __lt__(self, other: Any) -> Expr:
        return self._binary("<", other)

    def __le__(self, other: Any) -> Expr:
        return self._binary("<=", other)

    def __gt__(self, other: Any) -> Expr:
        return self._binary(">", other)

    def __ge__(self, other: Any) -> Expr:
        return self._binary(">=", other)

    def __neg__(self) -> Expr:
        return self.recorder.emit(f"-{self.name}")

    def __abs__(self) -> Expr:  # Python's abs and C's fabs both clear the sign bit
        return self.recorder.emit(f"abs({self.name})")

    def __bool__(self) -> bool:
        raise TypeError("the physics must not branch on the state (a traced value was tested)")


class ParamExpr(Expr):
    """A traced *parameter*: a value read at run time (``P[i]`` in generated C) whose number is
    known while tracing.

    Arithmetic among parameters and constants stays a parameter (its value computed alongside);
    with a state it becomes an ordinary :class:`Expr`. Tests of a parameter (``if p.isp_s > 0``,
    ``if coefficient:``) are decided now, on the value: they choose the structure of the code,
    so the generated text (the compile cache's key) carries every such decision.
    """

    __slots__ = ("value",)

    def __init__(self, name: str, recorder: _Recorder, value: float) -> None:
        super().__init__(name, recorder)
        self.value = float(value)

    def _binary(self, op: str, other: Any, reflected: bool = False) -> Any:
        if isinstance(other, Expr) and not isinstance(other, ParamExpr):
            return Expr._binary(self, op, other, reflected)
        b = other.value if isinstance(other, ParamExpr) else float(other)
        a = self.value
        if op in _COMPARE:
            return _COMPARE[op](b, a) if reflected else _COMPARE[op](a, b)
        value = _ARITHMETIC[op](b, a) if reflected else _ARITHMETIC[op](a, b)
        out = Expr._binary(self, op, other, reflected)
        return ParamExpr(out.name, self.recorder, value) if out is not self else self

    def __neg__(self) -> Expr:
        out = super().__neg__()
        return ParamExpr(out.name, self.recorder, -self.value)

    def __abs__(self) -> Expr:
        out = super().__abs__()
        return ParamExpr(out.name, self.recorder, abs(self.value))

    def __bool__(self) -> bool:
        return bool(self.value)


_ARITHMETIC: dict[str, Callable[[float, float], float]] = {
    "+": lambda a, b: a + b,
    "-": lambda a, b: a - b,
    "*": lambda a, b: a * b,
    "/": lambda a, b: a / b,
    "**": lambda a, b: a**b,
}
_COMPARE: dict[str, Callable[[float, float], bool]] = {
    "<": lambda a, b: a < b,
    "<=": lambda a, b: a <= b,
    ">": lambda a, b: a > b,
    ">=": lambda a, b: a >= b,
}


def _is_zero(value: Any) -> bool:
    """``value`` is +0.0 (x - (-0.0) is x + 0.0, which turns -0.0 into +0.0: not an identity)."""
    return (
        isinstance(value, float | int)
        and not isinstance(value, bool)
        and value == 0.0
        and math.copysign(1.0, value) > 0
    )


# The functions generated code may call: the float backend's own, so results are identical.
_NAMESPACE: dict[str, Any] = {
    "sin": FLOAT_OPS.sin,
    "cos": FLOAT_OPS.cos,
    "sqrt": FLOAT_OPS.sqrt,
    "exp": FLOAT_OPS.exp,
    "log": FLOAT_OPS.log,
    "fmin": FLOAT_OPS.fmin,
    "fmax": FLOAT_OPS.fmax,
    "abs": abs,
}


def _trace_ops(recorder: _Recorder) -> Ops:
    def function(fname: str) -> Callable[..., Any]:
        def apply(*args: Any) -> Any:
            if not any(isinstance(a, Expr) for a in args):  # constants: evaluate now, as floats
                return _NAMESPACE[fname](*args)
            out = recorder.emit(f"{fname}({', '.join(_operand(a) for a in args)})")
            if all(isinstance(a, ParamExpr) or not isinstance(a, Expr) for a in args):
                values = [a.value if isinstance(a, ParamExpr) else a for a in args]
                return ParamExpr(out.name, recorder, _NAMESPACE[fname](*values))
            return out

        return apply

    def where(condition: Any, if_true: Any, if_false: Any) -> Any:
        if not isinstance(condition, Expr):  # a parameter test: decided now
            return FLOAT_OPS.where(condition, if_true, if_false)
        a, b = _operand(if_true), _operand(if_false)
        return recorder.emit(f"({a} if {condition.name} else {b})")

    return Ops(
        function("sin"),
        function("cos"),
        function("sqrt"),
        function("exp"),
        function("log"),
        function("fmin"),
        function("fmax"),
        where,
    )


def trace(
    fn: Callable[..., Sequence[Any]], arg_names: Sequence[str], out_names: Sequence[str]
) -> list[str]:
    """Lines of Python computing ``out_names = fn(*arg_names, ops)`` from local ``arg_names``.

    ``fn(*args, ops)`` must use only arithmetic, comparisons (for ``ops.where``) and ``ops`` on
    its arguments. The lines call the float backend's functions by name (``sin``, ``fmin``, ...;
    :func:`compile_source` provides them).
    """
    return trace_with_params(lambda *a: fn(*a[:-2], a[-1]), arg_names, out_names, ())


def trace_with_params(
    fn: Callable[..., Sequence[Any]],
    arg_names: Sequence[str],
    out_names: Sequence[str],
    param_values: Sequence[float],
) -> list[str]:
    """:func:`trace` of ``fn(*args, P, ops)`` where ``P[i]`` are run-time parameters.

    ``P`` is a list of :class:`ParamExpr` named ``P[i]`` with the given values: the lines read
    them (the C backend's parameter vector) instead of carrying them as literals, so one compiled
    function serves every vehicle whose parameter tests decide the same way.
    """
    recorder = _Recorder()
    args = [Expr(name, recorder) for name in arg_names]
    params = [ParamExpr(f"P[{i}]", recorder, v) for i, v in enumerate(param_values)]
    outputs = fn(*args, params, _trace_ops(recorder))
    if len(outputs) != len(out_names):
        raise ValueError(f"{len(outputs)} outputs for {len(out_names)} names")
    tail = [f"{name} = {_operand(value)}" for name, value in zip(out_names, outputs, strict=True)]
    return _live(recorder.lines, tail)


_TEMPORARY = re.compile(r"\b_t\d+\b")


def _live(lines: list[str], tail: list[str]) -> list[str]:
    """``lines + tail`` without the lines no output depends on (a term traced for one output
    computes others too, e.g. the accelerations beside the mass flow)."""
    needed = set(_TEMPORARY.findall(" ".join(tail)))
    kept: list[str] = []
    for line in reversed(lines):
        target, _, expression = line.partition(" = ")
        if target in needed:
            kept.append(line)
            needed.update(_TEMPORARY.findall(expression))
    return kept[::-1] + tail


def indent(lines: Sequence[str], depth: int) -> str:
    """The lines as source text, indented by ``depth`` levels of four spaces."""
    return "".join(" " * (4 * depth) + line + "\n" for line in lines)


def compile_source(source: str, name: str) -> Any:
    """Execute generated ``source`` (the float backend's functions in scope); return ``name``."""
    namespace: dict[str, Any] = dict(_NAMESPACE)
    exec(compile(source, f"<generated {name}>", "exec"), namespace)  # noqa: S102
    return namespace[name]


def compile_function(
    name: str, arg_names: Sequence[str], lines: Sequence[str], returns: str
) -> Any:
    """Compile ``def name(*arg_names): <lines>; return <returns>``."""
    source = f"def {name}({', '.join(arg_names)}):\n{indent(lines, 1)}    return {returns}\n"
    return compile_source(source, name)


# -- C --------------------------------------------------------------------------------------------
# The traced lines as C99 (the native force callback, ``starship_mj/sim/native.py``). Every line is
# one operation of the float backend, so the translation is one C operation each: IEEE doubles in
# the same order (compiled without contraction or fast-math), libm's sin/cos/sqrt/exp/log/pow
# (which Python's math module and float ``**`` call), and Python's ``min``/``max`` as
# ``sm_min``/``sm_max`` (first argument unless the second compares less/greater: NaN included).
_C_BINARY = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/"}
_C_COMPARE = {ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">="}
_C_CALLS = {"sin": "sin", "cos": "cos", "sqrt": "sqrt", "exp": "exp", "log": "log",
            "fmin": "sm_min", "fmax": "sm_max", "abs": "fabs"}  # fmt: skip
_C_SPECIAL = {"inf": "INFINITY", "-inf": "(-INFINITY)", "nan": "NAN"}


def _c_expression(node: ast.expr) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Constant) and isinstance(node.value, float):
        return repr(node.value)
    if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name):
        return f"{node.value.id}[{_c_expression(node.slice)}]"
    if isinstance(node, ast.Constant) and isinstance(node.value, int):
        return str(node.value)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return f"(-{_c_expression(node.operand)})"
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
        return f"pow({_c_expression(node.left)}, {_c_expression(node.right)})"
    if isinstance(node, ast.BinOp) and type(node.op) in _C_BINARY:
        op = _C_BINARY[type(node.op)]
        return f"({_c_expression(node.left)} {op} {_c_expression(node.right)})"
    if isinstance(node, ast.Compare) and len(node.ops) == 1 and type(node.ops[0]) in _C_COMPARE:
        op = _C_COMPARE[type(node.ops[0])]
        return f"(double)({_c_expression(node.left)} {op} {_c_expression(node.comparators[0])})"
    if isinstance(node, ast.IfExp):
        cond, yes, no = (_c_expression(n) for n in (node.test, node.body, node.orelse))
        return f"({cond} != 0.0 ? {yes} : {no})"
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
        name = node.func.id
        if name == "float" and isinstance(node.args[0], ast.Constant):
            return _C_SPECIAL[str(node.args[0].value)]
        if name in _C_CALLS:
            return f"{_C_CALLS[name]}({', '.join(_c_expression(a) for a in node.args)})"
    raise ValueError(f"no C for the traced expression {ast.unparse(node)!r}")


def c_statements(lines: Sequence[str]) -> list[str]:
    """Traced lines (``name = expression``) as C declarations ``const double name = ...;``."""
    out = []
    for line in lines:
        target, _, expression = line.partition(" = ")
        out.append(
            f"const double {target} = {_c_expression(ast.parse(expression, mode='eval').body)};"
        )
    return out


def c_function(
    name: str,
    fn: Callable[..., Any],
    arg_names: Sequence[str],
    out_names: Sequence[str],
) -> str:
    """``fn(*args, ops)`` traced (:func:`trace`) as a ``static`` C function of scalar arguments.

    One output: ``static double name(double a, ...)`` returns it; several:
    ``static void name(double a, ..., double* out)`` writes ``out[i]``. The text calls
    ``sm_min``/``sm_max`` where ``fn`` saturates (``starship_mj/sim/native.py`` defines them
    before it). So the C of a model written once in Python (``ops.where`` for its switches) is
    generated from it instead of written a second time.
    """

    def outputs(*args: Any) -> Sequence[Any]:
        out = fn(*args)
        return (out,) if len(out_names) == 1 and not isinstance(out, tuple) else out

    body = c_statements(trace(outputs, arg_names, out_names))
    used = set(re.findall(r"\b\w+\b", " ".join(body)))
    unused = [f"(void){a};" for a in arg_names if a not in used]  # no output depends on them
    args = ", ".join(f"double {a}" for a in arg_names)
    if len(out_names) == 1:
        head, tail = f"static double {name}({args})", [f"return {out_names[0]};"]
    else:
        head = f"static void {name}({args}, double* out)"
        tail = [f"out[{i}] = {o};" for i, o in enumerate(out_names)]
    lines = "".join(f"    {line}\n" for line in (*unused, *body, *tail))
    return f"{head} {{\n{lines}}}\n"
