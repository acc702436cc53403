"""Should a discrete gust alone switch the EKF's north-acceleration bias on? Tracking campaigns of
the seed plan in a world with realistic sensors and the EKF, the seed's vehicle dispersions, and
a 1-cos gust (nothing else uncertain), flown with the bias state off (today's rule,
``world/build.py`` ``north_bias``) and forced on (its filter state and the TVLQR's bias gain), on
the same runs. A gust of 0 m/s is the control: the bias in a world where nothing pushes sideways.

Run: ``python bench/north_bias_gust.py [--runs N] [--gusts 0,8,-8,12,-12]``. Prints one line per
gust and start time: landed of N, and the median and 90th percentile of the touchdown miss.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

import optimize
import starship_mj.sim.replay as replay
import starship_mj.sim.tracking as tracking
import starship_mj.world.build as build
from starship_mj import montecarlo as mc
from starship_mj.scenario import default_scenario, resolve_scenario_arg

GUST_STARTS_S = (2.0, 5.0)  # in the belly flop, and near the flip
GUST_LENGTH_S = 2.0
CAMPAIGN_SEED = 7
TODAY: Callable[[Any], Any] = build.north_bias


def use_bias(on: bool) -> None:
    """Today's rule, or the bias forced on wherever the EKF flies (both places that ask)."""

    def forced(scenario: Any) -> Any:
        return build.NORTH_BIAS if scenario.sensors.filter == "ekf" else None

    rule = forced if on else TODAY
    build.north_bias = rule
    tracking.north_bias = rule
    replay._GAINS.clear()  # the gains and worlds are cached by scenario, which does not change
    replay._WORLDS.clear()


def campaign(reference: Any, scenario: Any, runs: int, on: bool) -> str:
    use_bias(on)
    try:
        result = mc.run_campaign(
            reference, scenario, runs, seed=CAMPAIGN_SEED, nominal=False, modes=("tracking",),
            executor=cf.ThreadPoolExecutor(1), workers=1, progress=False,
        )  # fmt: skip
    finally:
        use_bias(False)
    landed = mc.mode_summary(result, "tracking")["landed"]
    miss = np.abs(result.column("tracking", "north_m"))
    return (
        f"bias {'on' if on else 'off'}: {landed}/{runs}, miss median {np.median(miss):.2f} m, "
        f"p90 {np.percentile(miss, 90):.2f} m"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=40)
    parser.add_argument("--gusts", default="0,8,-8,12,-12", help="amplitudes (m/s), commas")
    args = parser.parse_args()
    seed = default_scenario()
    sensors = resolve_scenario_arg("realistic").sensors
    reference = optimize.solve(seed).trajectory
    for amplitude in (float(a) for a in args.gusts.split(",")):
        for start in GUST_STARTS_S[:1] if amplitude == 0.0 else GUST_STARTS_S:
            wind = dataclasses.replace(
                seed.wind, gust_m_s=amplitude, gust_start_s=start, gust_length_s=GUST_LENGTH_S
            )
            scenario = dataclasses.replace(seed, wind=wind, sensors=sensors)
            rows = [campaign(reference, scenario, args.runs, on) for on in (False, True)]
            print(f"gust {amplitude:+5.1f} m/s at {start:.0f} s | " + " | ".join(rows), flush=True)


if __name__ == "__main__":
    main()
