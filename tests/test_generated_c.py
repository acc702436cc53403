"""The C of the world's models is generated from their Python: the same floats, and an edit of
the Python reaches the C.

``starship_mj/sim/native.py`` traces :func:`~starship_mj.world.actuators.lag_advance`,
:func:`~starship_mj.world.wind.air_velocity_m_s`, :func:`~starship_mj.world.wind.cubic_piece`
and the stage command (:func:`~starship_mj.sim.callback.held_command`,
:func:`~starship_mj.sim.callback.saturated_command`) into the flight's C
(:func:`~starship_mj.sim.native.model_sources`). Here each generated function is compiled alone
and called on many inputs: its results must equal the Python's bit for bit, and the Python must
equal the branchy form these models were written in before (``if`` on the values), so the
rewrite for tracing changed no float.
"""

from __future__ import annotations

import ctypes
import math

import numpy as np
import pytest

from starship_mj import cbuild
from starship_mj.physics import FLOAT_OPS
from starship_mj.sim import native
from starship_mj.sim.actuator_aware import window_bounds
from starship_mj.sim.callback import (
    HELD_ARGS,
    SATURATION_ARGS,
    contact_reach_m,
    held_command,
    rk4_increment,
    saturated_command,
    settling_energy,
)
from starship_mj.sim.flight_world import planned_mass_after
from starship_mj.world import actuators as actuator_models
from starship_mj.world import sensors as sensor_models
from starship_mj.world import wind as wind_models
from starship_mj.world.actuators import RATE_LIMIT_LAG_S, ActuatorChannel

pytestmark = pytest.mark.usefixtures("c_compiler")  # conftest: skip, or fail in CI

# (symbol, number of inputs, number of outputs) of each generated function.
GENERATED = {
    "sm_lag_advance": (len(native._LAG_ARGS), 1),
    "sm_air_velocity": (len(native._AIR_ARGS), 2),
    "sm_cubic_piece": (len(native._CUBIC_ARGS), 1),
    "sm_held_command": (len(HELD_ARGS), 2),
    "sm_saturated_command": (len(SATURATION_ARGS), 2),
    "sm_window_bounds": (len(native._WINDOW_ARGS), 2),
    "sm_reading": (len(native._READING_ARGS), 1),
    "sm_mass_after": (len(native._MASS_ARGS), 1),
    "sm_rk4_increment": (len(native._RK4_ARGS), 1),
    "sm_contact_reach": (len(native._REACH_ARGS), 1),
    "sm_settling_energy": (len(native._ENERGY_ARGS), 1),
}
N_DRAWS = 2000  # random inputs per function (each branch of each switch is taken many times)


def _callable_models(folder) -> dict:
    """The generated functions of :func:`native.model_sources` (as the Python is *now*),
    compiled alone, each as ``f(inputs) -> outputs`` (tuples of floats)."""
    wrappers = []
    for name, (n_in, n_out) in GENERATED.items():
        args = ", ".join(f"in[{i}]" for i in range(n_in))
        call = f"out[0] = {name}({args});" if n_out == 1 else f"{name}({args}, out);"
        wrappers.append(f"void call_{name}(const double* in, double* out) {{ {call} }}\n")
    text = "#include <math.h>\n" + native._C_MIN_MAX + native.model_sources() + "".join(wrappers)
    lib = ctypes.CDLL(str(cbuild.build(text, "models", folder, ("-lm",))))

    def make(name, n_in, n_out):
        fn = getattr(lib, f"call_{name}")
        fn.restype = None

        def call(*inputs):
            assert len(inputs) == n_in
            a, out = (ctypes.c_double * n_in)(*inputs), (ctypes.c_double * n_out)()
            fn(a, out)
            return tuple(out)

        return call

    return {name: make(name, *sizes) for name, sizes in GENERATED.items()}


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict:
    """The generated functions of the Python as it is, compiled once for the module."""
    return _callable_models(tmp_path_factory.mktemp("generated-models"))


def _bits(values) -> list[int]:
    """The IEEE bits of each float (equality that tells -0.0 from 0.0)."""
    return np.asarray(values, dtype=np.float64).view(np.int64).tolist()


def _old_advance(channel: ActuatorChannel, flown, command, dt_s):
    """ActuatorChannel.advance as written before it was traceable (if on the values)."""
    if channel.ideal:
        return command
    tau = channel.lag_s
    error = command - flown
    direction = 1.0 if error > 0.0 else -1.0
    band = channel.rate_max * tau
    if abs(error) > band:
        slew_s = (abs(error) - band) / channel.rate_max
        if dt_s <= slew_s:
            return flown + direction * channel.rate_max * dt_s
        dt_s -= slew_s
        error = direction * band
    return command - error * math.exp(-dt_s / tau)


def _old_wind(t_s, r_up_m, speed, h_ref, exponent, gust, start, length, turbulence):
    """WindField.value and gust_north_m_s as written before (turbulence: None or (w, u))."""
    h = r_up_m if r_up_m > wind_models.SHEAR_MIN_ALTITUDE_M else wind_models.SHEAR_MIN_ALTITUDE_M
    w_north = speed * (h / h_ref) ** exponent if speed else 0.0
    w_up = 0.0
    if turbulence is not None:
        w_up = turbulence[0]
        w_north += turbulence[1]
    tau = (t_s - start) / length
    bump = 0.0
    if not (gust == 0.0 or tau <= 0.0 or tau >= 1.0):
        bump = 0.5 * gust * (1.0 - math.cos(2.0 * math.pi * tau))
    return w_up, w_north + bump


def _old_saturation(throttle, gimbal, lo, hi, gmax):
    if throttle < lo:
        throttle = lo
    elif throttle > hi:
        throttle = hi
    if gimbal < -gmax:
        gimbal = -gmax
    elif gimbal > gmax:
        gimbal = gmax
    return throttle, gimbal


def _channels(rng):
    """Channels of every kind: lag only, rate limit only, both; slow and fast."""
    for _ in range(N_DRAWS):
        kind = rng.integers(3)
        rate = math.inf if kind == 0 else float(rng.uniform(0.05, 3.0))
        lag = 0.0 if kind == 1 else float(rng.uniform(0.01, 0.5))
        yield ActuatorChannel(rate, lag)


def test_the_lag_in_c_is_the_python_lag_bit_for_bit(models):
    rng = np.random.default_rng(5)
    kinds = set()
    for channel in _channels(rng):
        flown, command = (float(v) for v in rng.uniform(-1.0, 1.0, 2))
        dt_s = float(rng.choice([0.0, float(rng.uniform(0.0, 0.05)), float(rng.uniform(0, 4))]))
        python = channel.advance(flown, command, dt_s)
        assert _bits([python]) == _bits([_old_advance(channel, flown, command, dt_s)])
        c = models["sm_lag_advance"](flown, command, dt_s, channel.rate_max, channel.lag_s)
        assert _bits(c) == _bits([python]), (channel, flown, command, dt_s)
        band = channel.rate_max * channel.lag_s
        slew = (abs(command - flown) - band) / channel.rate_max
        kinds.add("lag" if abs(command - flown) <= band else "slope" if dt_s <= slew else "both")
    assert kinds == {"lag", "slope", "both"}  # every branch was compared
    assert ActuatorChannel(2.0).lag_s == RATE_LIMIT_LAG_S  # the rate-only channels' lag


def test_the_wind_in_c_is_the_python_wind_bit_for_bit(models):
    rng = np.random.default_rng(6)
    for i in range(N_DRAWS):
        t_s = float(rng.uniform(-1.0, 12.0))
        r_up = float(rng.choice([0.3, 1.0, float(rng.uniform(-5.0, 800.0))]))
        speed = float(rng.choice([0.0, -0.0, float(rng.uniform(-15.0, 15.0))]))
        h_ref, exponent = float(rng.uniform(5.0, 20.0)), float(rng.uniform(0.0, 0.3))
        gust = float(rng.choice([0.0, float(rng.uniform(-8.0, 8.0))]))
        start, length = float(rng.uniform(0.0, 8.0)), float(rng.uniform(0.5, 4.0))
        turbulence = None if i % 3 == 0 else tuple(float(v) for v in rng.normal(0.0, 2.0, 2))
        args = (t_s, r_up, speed, h_ref, exponent, gust, start, length)
        w_up, w_north = (0.0, 0.0) if turbulence is None else turbulence
        python = wind_models.air_velocity_m_s(*args, w_up, w_north)
        assert _bits(python) == _bits(_old_wind(*args, turbulence)), args
        assert _bits(models["sm_air_velocity"](*args, w_up, w_north)) == _bits(python), args
    for _ in range(200):
        s, *c = (float(v) for v in rng.normal(0.0, 1.0, 5))
        python = wind_models.cubic_piece(s, *c)
        assert _bits(models["sm_cubic_piece"](s, *c)) == _bits([python])


def test_the_stage_command_in_c_is_the_python_command_bit_for_bit(models):
    rng = np.random.default_rng(7)
    for _ in range(N_DRAWS):
        w, ff_t, ff_g, c_t, c_g = (float(v) for v in rng.normal(0.5, 0.6, 5))
        python = held_command(w, ff_t, ff_g, c_t, c_g)
        assert _bits(models["sm_held_command"](w, ff_t, ff_g, c_t, c_g)) == _bits(python)
        lo, hi, gmax = 0.4, 1.0, float(rng.uniform(0.05, 0.3))
        saturated = saturated_command(*python, lo, hi, gmax)
        assert _bits(saturated) == _bits(_old_saturation(*python, lo, hi, gmax))
        c = models["sm_saturated_command"](*python, lo, hi, gmax)
        assert _bits(c) == _bits(saturated)


def test_an_edit_of_the_python_models_reaches_the_c(models, tmp_path, monkeypatch):
    """A deliberately changed lag and gust (as an edit of their Python would change them): the
    regenerated C follows, bit for bit, and differs from the C of the unchanged models."""
    before = models
    lag, gust = actuator_models.lag_advance, wind_models.one_minus_cos_gust_m_s

    def slower_lag(flown, command, dt_s, rate_max, tau_s, ops=FLOAT_OPS):
        return lag(flown, command, dt_s, 0.5 * rate_max, 1.5 * tau_s, ops)

    def sharper_gust(t_s, gust_m_s, start_s, length_s, ops=FLOAT_OPS):
        return gust(t_s, gust_m_s, start_s, 0.5 * length_s, ops) ** 2

    monkeypatch.setattr(actuator_models, "lag_advance", slower_lag)
    monkeypatch.setattr(wind_models, "one_minus_cos_gust_m_s", sharper_gust)
    after = _callable_models(tmp_path)
    rng = np.random.default_rng(8)
    moved = 0
    for channel in _channels(rng):
        flown, command, dt_s = (float(v) for v in rng.uniform(0.0, 1.0, 3))
        args = (flown, command, dt_s, channel.rate_max, channel.lag_s)
        python = channel.advance(flown, command, dt_s)  # ActuatorChannel reads the edited lag
        assert _bits(after["sm_lag_advance"](*args)) == _bits([python])
        moved += before["sm_lag_advance"](*args) != after["sm_lag_advance"](*args)
    assert moved > N_DRAWS // 2
    wind = (5.0, 40.0, 8.0, 10.0, 0.14, 6.0, 4.0, 2.0, 0.0, 0.0)  # inside the edited gust
    python = wind_models.air_velocity_m_s(*wind)
    assert _bits(after["sm_air_velocity"](*wind)) == _bits(python)
    assert after["sm_air_velocity"](*wind) != before["sm_air_velocity"](*wind)


def test_the_window_and_the_reading_in_c_are_the_python_bit_for_bit(models):
    rng = np.random.default_rng(9)
    for _ in range(N_DRAWS):
        window = tuple(float(v) for v in rng.uniform(0.0, 1.0, 4))
        python = window_bounds(*window)
        assert _bits(models["sm_window_bounds"](*window)) == _bits(python)
        reading_args = tuple(float(v) for v in rng.normal(0.0, 3.0, 4))
        python = sensor_models.reading(*reading_args)
        assert _bits(models["sm_reading"](*reading_args)) == _bits([python])


def test_the_lowest_point_in_c_is_the_python_lowest_point_bit_for_bit(tmp_path, monkeypatch):
    """The outline's lowest point is generated per number of points; called through its
    address as the C loop calls it, on outlines of 1 to 12 points and every attitude."""
    from starship_mj.sim.model import lowest_point_m

    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path))
    rng = np.random.default_rng(10)
    lowest = ctypes.CFUNCTYPE(
        None, ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)
    )
    for n in range(1, 13):
        fn = lowest(native._lowest_function(n))
        for _ in range(100):
            points = [tuple(float(v) for v in rng.uniform(-25.0, 25.0, 2)) for _ in range(n)]
            up, phi = float(rng.uniform(-5.0, 500.0)), float(rng.uniform(-4.0, 4.0))
            flat = [up, phi, *(v for p in points for v in p)]
            out = ctypes.c_double()
            fn((ctypes.c_double * len(flat))(*flat), ctypes.byref(out))
            assert _bits([out.value]) == _bits([lowest_point_m(up, phi, points)])


def test_the_step_loops_arithmetic_in_c_is_the_python_bit_for_bit(models):
    """The RK4 combination of the extra states, the collision switch's reach, the settling
    energy (callback.rk4_increment, contact_reach_m, settling_energy) and the filter's planned
    mass (flight_world.planned_mass_after)."""
    rng = np.random.default_rng(11)
    for _ in range(N_DRAWS):
        k = tuple(float(v) for v in rng.normal(-300.0, 50.0, 4))
        assert _bits(models["sm_rk4_increment"](*k)) == _bits([rk4_increment(*k)])
        reach = tuple(float(v) for v in rng.normal(0.0, 10.0, 5))
        assert _bits(models["sm_contact_reach"](*reach)) == _bits([contact_reach_m(*reach)])
        energy = tuple(float(v) for v in rng.normal(0.0, 10.0, 7))
        assert _bits(models["sm_settling_energy"](*energy)) == _bits([settling_energy(*energy)])
        mass = (float(rng.uniform(5e4, 1e5)), float(rng.uniform(100.0, 600.0)), *rng.random(2))
        assert _bits(models["sm_mass_after"](*mass)) == _bits([planned_mass_after(*mass)])
