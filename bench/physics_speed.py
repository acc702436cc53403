"""Cost of the physics on every backend, and of the MuJoCo fast-path options, in one run.

Run: ``python bench/physics_speed.py [--quick]``. Prints medians over repeats:

* one wrench (us per call): the generic float physics; the traced straight-line Python the force
  callback uses (``starship_mj.codegen``), in still air and with the wind as arguments; a CasADi
  ``Function`` of the same terms called per stage; the same CasADi function generated as C,
  compiled with ``gcc -O2`` and called through ``ctypes``; ``sympy.lambdify`` of the same terms
  when sympy happens to be installed (it is not a dependency);
* the cost of specialising each option to one vehicle (every dispersed flight has its own);
* one RK4 step of MuJoCo (us per ``mj_step``: four callback calls) with the generated callback,
  still air / wind / wind and a mass state, on the Python path and on the native one (the C
  callback of ``starship_mj.sim.native``, stepped through its handle);
* one flight (CPU s per ``fly``) of the seed plan, open loop and tracking, on both paths.

docs/architecture.md quotes these figures and the choice they led to.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import functools
import math
import os
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from starship_mj import physics as ph
from starship_mj.geometry import VehicleGeometry
from starship_mj.scenario import default_scenario
from starship_mj.sim import fly
from starship_mj.sim import native as native_module
from starship_mj.sim.callback import StageControl, float_wrench, force_callback
from starship_mj.sim.model import DEFAULT_TIMESTEP_S, load_model, state_to_qpos_qvel
from starship_mj.sim.native import native_callback
from starship_mj.world.wind import WindField

X = (300.0, 5.0, -80.0, 3.0, -0.8, 0.1)
U = (0.6, 0.05)
W = (0.5, 6.0)


def median_us(fn: Any, calls: int, repeats: int = 7) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(samples)


def casadi_wrench(p: ph.VehicleParams) -> Any:
    """``ca.Function`` (v_up, v_north, phi, throttle, gimbal, w_up, w_north) -> wrench (3)."""
    import casadi as ca

    z = ca.SX.sym("z", 7)
    x = [0.0, 0.0, z[0], z[1], z[2], 0.0]
    out = ph.wrench(x, (z[3], z[4]), p, ph.casadi_ops(), wind_m_s=(z[5], z[6]))
    return ca.Function("wrench", [z], [ca.vertcat(*out)])


def compiled_c_wrench(fn: Any, folder: Path) -> Any | None:
    """The CasADi function as C (``Function.generate``), gcc -O2, loaded with ctypes; a Python
    callable ``(7 floats) -> (3 floats)``, or None without a C compiler."""
    if shutil.which("gcc") is None:
        return None
    c_file = fn.generate("wrench_gen.c", {"with_header": False})
    src = Path(c_file)
    if not src.is_absolute():
        src = Path.cwd() / src
    target = folder / "wrench_gen.c"
    shutil.move(str(src), target)
    lib_path = folder / "wrench_gen.so"
    subprocess.run(["gcc", "-O2", "-shared", "-fPIC", str(target), "-o", str(lib_path)], check=True)
    lib = ctypes.CDLL(str(lib_path))
    sizes = [ctypes.c_longlong() for _ in range(4)]
    lib.wrench_work(*(ctypes.byref(s) for s in sizes))
    inp = (ctypes.c_double * 7)()
    out = (ctypes.c_double * 3)()
    arg = (ctypes.POINTER(ctypes.c_double) * max(1, sizes[0].value))(
        ctypes.cast(inp, ctypes.POINTER(ctypes.c_double))
    )
    res = (ctypes.POINTER(ctypes.c_double) * max(1, sizes[1].value))(
        ctypes.cast(out, ctypes.POINTER(ctypes.c_double))
    )
    iw = (ctypes.c_longlong * max(1, sizes[2].value))()
    w = (ctypes.c_double * max(1, sizes[3].value))()
    call = lib.wrench

    def evaluate(*z: float) -> tuple[float, float, float]:
        inp[:] = list(z)
        call(arg, res, iw, w, 0)
        return out[0], out[1], out[2]

    return evaluate


def sympy_wrench(p: ph.VehicleParams) -> Any | None:
    """``sympy.lambdify(modules="math", cse=True)`` of the same terms (sympy is not a dependency:
    None when it is not installed)."""
    try:
        import sympy as sp
    except ImportError:
        return None
    syms = sp.symbols("v_up v_north phi throttle gimbal w_up w_north")
    ops = ph.Ops(
        sp.sin, sp.cos, sp.sqrt, sp.exp, sp.log, sp.Min, sp.Max,
        lambda c, a, b: sp.Piecewise((a, c), (b, True)),
    )  # fmt: skip
    v_up, v_north, phi, thr, gim, w_up, w_north = syms
    x = (0, 0, v_up, v_north, phi, 0)
    expr = ph.wrench(x, (thr, gim), p, ops, wind_m_s=(w_up, w_north))
    return sp.lambdify(syms, expr, modules="math", cse=True)


def _max_relative_difference(got: Any, expected: Any) -> float:
    return max(abs(a - b) / max(abs(b), 1.0) for a, b in zip(got, expected, strict=True))


def wrench_costs(p: ph.VehicleParams, calls: int) -> dict[str, float]:
    z = (X[2], X[3], X[4], *U, *W)
    traced = float_wrench(p)
    traced_wind = float_wrench(p, wind=True)
    cas = casadi_wrench(p)
    out = {
        "physics.wrench, Python floats": median_us(lambda: ph.wrench(X, U, p, wind_m_s=W), calls),
        "traced Python (the fast path), still air": median_us(lambda: traced(*z[:5]), calls),
        "traced Python (the fast path), wind args": median_us(lambda: traced_wind(*z), calls),
        "CasADi Function per call": median_us(lambda: cas(z), max(1, calls // 10)),
    }
    expected = ph.wrench(X, U, p, wind_m_s=W)
    with tempfile.TemporaryDirectory() as tmp:
        c_fn = compiled_c_wrench(cas, Path(tmp))
        if c_fn is not None:
            err = _max_relative_difference(c_fn(*z), expected)
            out["CasADi C (gcc -O2) via ctypes"] = median_us(lambda: c_fn(*z), calls)
            print(f"  (generated C vs float physics: max relative difference {err:.1e})")
    lam = sympy_wrench(p)
    if lam is None:
        print("  (sympy.lambdify: skipped, sympy is not installed)")
    else:
        err = _max_relative_difference(lam(*z), expected)
        out["sympy.lambdify(math, cse=True)"] = median_us(lambda: lam(*z), calls)
        print(f"  (sympy.lambdify vs float physics: max relative difference {err:.1e})")
    return out


def build_costs(p: ph.VehicleParams) -> dict[str, float]:
    """ms to specialise each option to one vehicle (Monte Carlo does it for every flight)."""

    def ms(make: Any) -> float:
        t0 = time.perf_counter()
        make()
        return (time.perf_counter() - t0) * 1e3

    def traced() -> Any:
        # A vehicle never seen (float_wrench caches by content): the tracing itself is timed.
        fresh = dataclasses.replace(p, mass_kg=p.mass_kg * (1.0 + 1e-9 * time.perf_counter()))
        return float_wrench(fresh, wind=True)

    def native_text() -> Any:
        # A sign pattern never seen (the C text is cached by it): tracing + translating to C.
        native_module._SOURCES.clear()
        return native_module._source(p, 0.5, True)

    out = {
        "traced Python, wind args": min(ms(traced) for _ in range(5)),
        "native C text (once per sign pattern)": min(ms(native_text) for _ in range(3)),
    }
    cache = Path(tempfile.mkdtemp())
    os.environ[native_module.CACHE_ENV] = str(cache)
    native_module._LIBS.clear()
    out["native: cc + load (once per text, cached on disk)"] = ms(
        lambda: native_module.library(native_module._source(p, 0.5, True))
    )
    shutil.rmtree(cache, ignore_errors=True)
    del os.environ[native_module.CACHE_ENV]
    native_module._LIBS.clear()
    with tempfile.TemporaryDirectory() as tmp:
        if shutil.which("gcc") is not None:
            out["CasADi C: generate + gcc + load"] = ms(
                lambda: compiled_c_wrench(casadi_wrench(p), Path(tmp))
            )
    try:
        import sympy  # noqa: F401
    except ImportError:
        return out
    out["sympy: expression + lambdify"] = min(ms(lambda: sympy_wrench(p)) for _ in range(3))
    return out


# A 1/7 power-law shear, 6 m/s at 10 m: the world's wind field (both paths can fly it).
_SHEAR = WindField(
    dataclasses.replace(
        default_scenario().wind, speed_m_s=6.0, reference_height_m=10.0, shear_exponent=1 / 7
    )
).value


def _step_us(
    params: ph.VehicleParams, steps: int, wind: Any, callback: bool, native: bool = False
) -> float:
    """Median us per RK4 step (5 repeats after a warm-up) of a constant-feedforward segment,
    contacts off."""
    dt = DEFAULT_TIMESTEP_S
    n = 3 * steps
    samples = []
    for _ in range(6):
        model = load_model(VehicleGeometry(), params, dt)  # the seed vehicle
        data = mujoco.MjData(model)
        data.qpos[:], data.qvel[:] = state_to_qpos_qvel(X)
        model.opt.disableflags = int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        control = StageControl([0.6] * n, [0.01] * n, dt, (0.15, 1.0, math.radians(12)))
        with contextlib.ExitStack() as stack:
            step: Any = functools.partial(mujoco.mj_step, model, data)
            if callback:
                install = native_callback if native else force_callback
                step = stack.enter_context(install(model, data, params, control, wind=wind)).step
            t0 = time.perf_counter()
            for k in range(steps):
                control.base, control.t0 = 3 * k, k * dt
                step()
            samples.append((time.perf_counter() - t0) / steps * 1e6)
    return statistics.median(samples[1:])


def step_costs(p: ph.VehicleParams, steps: int) -> dict[str, float]:
    """us per RK4 step for MuJoCo alone and each fast-path variant."""
    massive = dataclasses.replace(p, isp_s=330.0)
    out = {"no callback (MuJoCo's own cost)": _step_us(p, steps, None, callback=False)}
    for path, native in (("Python", False), ("native", True)):
        out[f"{path}: still air"] = _step_us(p, steps, None, True, native)
        out[f"{path}: wind"] = _step_us(p, steps, _SHEAR, True, native)
        out[f"{path}: wind + mass state"] = _step_us(massive, steps, _SHEAR, True, native)
    return out


def flight_costs(repeats: int) -> dict[str, float]:
    import optimize

    scenario = default_scenario()
    reference = optimize.solve(scenario).trajectory
    out = {}
    for mode in ("open-loop", "tracking"):
        for path, native in (("Python", False), ("native", True)):
            fly(reference, scenario, mode, record=False, native=native)  # warm the caches
            samples = []
            for _ in range(repeats):
                c0 = time.process_time()
                fly(reference, scenario, mode, record=False, native=native)
                samples.append(time.process_time() - c0)
            out[f"{mode}, {path}"] = statistics.median(samples)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer calls (a smoke run)")
    args = parser.parse_args()
    calls, steps, repeats = (2000, 200, 2) if args.quick else (20000, 1500, 5)
    p = ph.params_from_scenario(default_scenario())
    print("one wrench (median of 7 repeats, us/call)")
    for name, us in wrench_costs(p, calls).items():
        print(f"  {name:44s} {us:8.2f}")
    xs = np.tile(np.array(X), (10000, 1))
    us_ = np.tile(np.array(U), (10000, 1))
    batch = median_us(lambda: ph.rhs_array(xs, us_, p), 5) / 10000
    print(f"  {'rhs, NumPy batch of 1e4 (per state)':44s} {batch:8.3f}")
    print("specialising to one vehicle (ms; once per flight)")
    for name, build_ms in build_costs(p).items():
        print(f"  {name:44s} {build_ms:8.2f}")
    print("one MuJoCo RK4 step with the force callback (median of 5, us/step)")
    for name, us in step_costs(p, steps).items():
        print(f"  {name:44s} {us:8.2f}")
    print(f"one seed flight, record=False (median of {repeats}, CPU s)")
    for name, cpu in flight_costs(repeats).items():
        print(f"  {name:44s} {cpu:8.3f}")


if __name__ == "__main__":
    main()
