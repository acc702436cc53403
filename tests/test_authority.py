"""Throttle for authority behind the actuators (``starship_mj/sim/tracking.py``,
``docs/tracking.md``): a gimbal command beyond its bound gets its pitch moment from thrust."""

from __future__ import annotations

import dataclasses
import math

import pytest

from starship_mj import codegen
from starship_mj.scenario import resolve_scenario_arg
from starship_mj.sim.actuator_aware import ActuatorMemory
from starship_mj.sim.tracking import (
    AUTHORITY_MAX_FACTOR,
    command_behind_actuators,
    correction,
    design_tracking,
    throttle_for_authority,
)

G_MAX = math.radians(12.0)
# A product and a quotient of floats of size ~1.
ROUND_OFF = 1e-12
# A pitch error the gimbal cannot answer within its bound at 0.5 s (the law asks ~1.1 times it).
PITCH_ERROR_DEG = -12.0


@pytest.mark.parametrize("gimbal_rad", [0.0, 0.5 * G_MAX, -G_MAX, G_MAX])
def test_a_command_inside_the_bound_keeps_its_throttle(gimbal_rad) -> None:
    assert throttle_for_authority(0.37, gimbal_rad, G_MAX) == 0.37


@pytest.mark.parametrize("ratio", [1.25, 2.0, -3.0])
def test_beyond_the_bound_the_moment_asked_for_comes_from_thrust(ratio) -> None:
    """``T delta_max = T_cmd |delta_cmd|``: the moment at the bound is the commanded one."""
    throttle = throttle_for_authority(0.3, ratio * G_MAX, G_MAX)
    assert throttle * G_MAX == pytest.approx(0.3 * abs(ratio) * G_MAX, rel=ROUND_OFF)


def test_the_raise_is_capped() -> None:
    throttle = throttle_for_authority(0.2, 10.0 * G_MAX, G_MAX)
    assert throttle == pytest.approx(0.2 * AUTHORITY_MAX_FACTOR, rel=ROUND_OFF)


def test_the_law_behind_the_actuators_raises_its_throttle_when_the_gimbal_saturates(
    seed_solution, seed_scenario
) -> None:
    """The seed plan behind the realistic actuators, 12 deg of pitch error early in the flip: the
    TV-LQR asks for more gimbal than the bound, and the command carries the thrust that gives
    its moment (rate window off, so the throttle is the closed form's)."""
    world = dataclasses.replace(
        seed_scenario, actuators=resolve_scenario_arg("realistic").actuators
    )
    reference = seed_solution.trajectory
    gains = design_tracking(reference, world)
    aware = dataclasses.replace(gains.actuator_aware, rate_window=False)
    gains = dataclasses.replace(gains, actuator_aware=aware)
    i = 25  # 0.5 s: the belly flop, throttle near its minimum
    t = float(gains.sample_time_s[i])
    x = list(gains.reference_state[i])
    x[4] += math.radians(PITCH_ERROR_DEG)
    rows = (
        aware.gain[i, 0].tolist(),
        aware.gain[i, 1].tolist(),
        [*gains.reference_state[i], *aware.augmentation_reference[i]],
        aware.command_reference[i].tolist(),
    )
    plain = ActuatorMemory(aware.model, aware.plant, aware.initial_command)
    z = (*x, *plain.augmentation(t))
    d_thr, d_gim = correction(rows[0], rows[1], rows[2], z)
    throttle, gimbal = rows[3][0] + d_thr, rows[3][1] + d_gim
    assert abs(gimbal) > gains.gimbal_max_rad, abs(gimbal)  # the case this is about
    memory = ActuatorMemory(aware.model, aware.plant, aware.initial_command)
    out = command_behind_actuators(gains, memory, rows, t, tuple(x))
    lo, hi = gains.throttle_bounds
    assert lo < out[0] < hi and abs(out[1]) == gains.gimbal_max_rad
    assert out[0] * gains.gimbal_max_rad == pytest.approx(throttle * abs(gimbal), rel=ROUND_OFF)


def test_the_traced_rule_is_the_float_rule_bit_for_bit() -> None:
    """The native loop runs the law traced (``codegen``): the traced lines of the rule give the
    float rule's every bit, inside and beyond the bound and at the cap."""
    lines = codegen.trace(
        lambda thr, gim, ops: (throttle_for_authority(thr, gim, G_MAX, ops),),
        ("thr", "gim"),
        ("out",),
    )
    traced = codegen.compile_function("rule", ("thr", "gim"), lines, "out")
    for thr in (-0.1, 0.15, 0.4, 1.0):
        for ratio in (-5.0, -1.5, -1.0, -0.3, 0.0, 0.7, 1.0, 1.0001, 2.5, 4.0, 9.0):
            gim = ratio * G_MAX
            assert traced(thr, gim) == throttle_for_authority(thr, gim, G_MAX)
