"""Re-propagation errors (solve_ivp DOP853 vs collocation) per control interpolation and node count.

Run: ``python bench/verify_study.py [--nodes 50 100 200]``. Shows what the seed's linear
interpolation costs against the transcription's own interpolant.
"""

from __future__ import annotations

import argparse
import dataclasses

import optimize
from starship_mj.physics import params_from_scenario
from starship_mj.scenario import default_scenario
from starship_mj.verify import INTERPOLATIONS, verify_solution


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--nodes", type=int, nargs="+", default=[50, 100, 200])
    args = parser.parse_args()
    base = default_scenario()
    params = params_from_scenario(base)
    print(f"{'nodes':>5} {'interpolation':>13} {'final pos [m]':>14} {'max pos [m]':>12} "
          f"{'max vel [m/s]':>13} {'max pitch [deg]':>15}")  # fmt: skip
    for nodes in args.nodes:
        scenario = dataclasses.replace(base, solver=dataclasses.replace(base.solver, nodes=nodes))
        solution = optimize.solve(scenario)
        doc, _ = verify_solution(solution.trajectory, params, INTERPOLATIONS)
        for name, f in doc["by_interpolation"].items():
            print(f"{nodes:>5} {name:>13} {f['final_position_error_m']:>14.3e} "
                  f"{f['max_position_error_m']:>12.3e} {f['max_velocity_error_m_s']:>13.3e} "
                  f"{f['max_pitch_error_deg']:>15.3e}")  # fmt: skip


if __name__ == "__main__":
    main()
