"""Cost of one evaluation of the physics: Python floats, vectorised NumPy, CasADi Function.

Run: ``python bench/physics_speed.py``. Prints the median over repeats (microseconds per call).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from starship_mj import physics as ph
from starship_mj.scenario import default_scenario


def median_us(fn, calls: int, repeats: int = 7) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(samples)


def main() -> None:
    p = ph.params_from_scenario(default_scenario())
    x = (300.0, 5.0, -80.0, 3.0, -0.8, 0.1)
    u = (0.6, 0.05)
    rhs_us = median_us(lambda: ph.rhs(x, u, p), 20000)
    wrench_us = median_us(lambda: ph.wrench(x, u, p), 20000)
    f = ph.casadi_rhs_function(p)
    casadi_us = median_us(lambda: f(x, u), 5000)
    xs = np.tile(np.array(x), (10000, 1))
    us = np.tile(np.array(u), (10000, 1))
    batch_us = median_us(lambda: ph.rhs_array(xs, us, p), 20) / 10000
    print("physics evaluation cost (median of 7 repeats)")
    print(f"  rhs, Python floats        {rhs_us:8.2f} us/call  ({1e6 / rhs_us:,.0f} calls/s)")
    print(f"  wrench, Python floats     {wrench_us:8.2f} us/call")
    print(f"  rhs, CasADi Function      {casadi_us:8.2f} us/call")
    print(f"  rhs, NumPy batch of 1e4   {batch_us:8.3f} us/state")


if __name__ == "__main__":
    main()
