"""Wind models against closed forms and the Dryden spectra (docs/world.md)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
import scipy.signal
from scipy.stats import chi2

from starship_mj.physics import NUMPY_OPS, casadi_ops
from starship_mj.scenario import Wind
from starship_mj.world.wind import (
    FT_M,
    KNOT_M_S,
    TURBULENCE_DT_S,
    AirspeedProfile,
    UniformSpline,
    WindField,
    dryden_psd_u,
    dryden_psd_w,
    dryden_scales,
    gust_north_m_s,
    steady_wind_north_m_s,
    turbulence_samples,
)

# Band-averaged power of one long realisation vs the model's PSD (the target). The
# records below hold ~4500 independent spectral estimates in the narrowest band (bandwidth x
# duration), a ~1.5 % standard error: across seeds 0-7 the worst band is off by 2.7 %.
PSD_BAND_TOLERANCE = 0.10
# Sample standard deviation of those records vs sigma: ~1.5 % across seeds 0-7.
SIGMA_TOLERANCE = 0.05
# Floating-point agreement of two evaluations of the same closed form.
EXACT = 1e-12
# The low-altitude flight of the realism checks: 30 m (98 ft) at 120 m/s, where T_u = 1.27 s and
# T_w = 0.25 s. Each component gets a record and grid that resolve a decade each side of its
# break: u 40000 s at 20 Hz, w 8000 s at 100 Hz (both well below Nyquist at 10 x break).
ALTITUDE_M, AIRSPEED_M_S = 30.0, 120.0
RECORDS = {"u": (40000.0, 0.05, 2**13), "w": (8000.0, TURBULENCE_DT_S, 2**14)}


@pytest.fixture(scope="module")
def long_realisation() -> dict[str, np.ndarray]:
    profile = AirspeedProfile.constant(ALTITUDE_M, AIRSPEED_M_S)
    out = {}
    for component, (duration_s, dt_s, _) in RECORDS.items():
        _, u, w = turbulence_samples("moderate", 3, profile, duration_s, dt_s)
        out[component] = u if component == "u" else w
    return out


def test_shear_closed_form_and_clamp():
    wind = Wind(speed_m_s=8.0, reference_height_m=10.0, shear_exponent=1 / 7)
    assert steady_wind_north_m_s(10.0, wind) == pytest.approx(8.0, abs=EXACT)
    assert steady_wind_north_m_s(640.0, wind) == pytest.approx(8.0 * 64 ** (1 / 7), rel=EXACT)
    # Clamped at 1 m: the ground and below see the 1-m wind.
    at_1m = 8.0 * 0.1 ** (1 / 7)
    for h in (1.0, 0.5, 0.0, -3.0):
        assert steady_wind_north_m_s(h, wind) == pytest.approx(at_1m, rel=EXACT)
    hs = np.array([0.0, 1.0, 10.0, 550.0])
    np.testing.assert_allclose(
        steady_wind_north_m_s(hs, wind, NUMPY_OPS),
        [steady_wind_north_m_s(float(h), wind) for h in hs],
        rtol=EXACT,
    )
    # Westward wind: the sign carries through.
    assert steady_wind_north_m_s(10.0, Wind(speed_m_s=-5.0)) == pytest.approx(-5.0, abs=EXACT)


def test_shear_traces_in_casadi_and_matches_floats():
    wind = Wind(speed_m_s=8.0, shear_exponent=0.2)
    h = ca.SX.sym("h")
    f = ca.Function("w", [h], [steady_wind_north_m_s(h, wind, casadi_ops())])
    for hv in (0.2, 1.0, 20.0, 550.0):
        assert float(f(hv)) == pytest.approx(steady_wind_north_m_s(hv, wind), rel=EXACT)
    # d w / d h = a w / h above the clamp.
    df = ca.Function("dw", [h], [ca.jacobian(f(h), h)])
    assert float(df(20.0)) == pytest.approx(0.2 * steady_wind_north_m_s(20.0, wind) / 20.0)


def test_gust_closed_form():
    wind = Wind(gust_m_s=6.0, gust_start_s=2.0, gust_length_s=4.0)
    assert gust_north_m_s(1.9, wind) == 0.0 and gust_north_m_s(6.1, wind) == 0.0
    assert gust_north_m_s(2.0, wind) == pytest.approx(0.0, abs=EXACT)
    assert gust_north_m_s(4.0, wind) == pytest.approx(6.0, abs=EXACT)  # the peak, mid-window
    assert gust_north_m_s(3.0, wind) == pytest.approx(3.0, abs=EXACT)  # (A/2)(1 - cos(pi/2))
    # C1: the slope vanishes at both ends of the window.
    eps = 1e-6
    for edge in (2.0, 6.0):
        slope = (gust_north_m_s(edge + eps, wind) - gust_north_m_s(edge - eps, wind)) / (2 * eps)
        assert abs(slope) < 1e-4


def test_dryden_scales_follow_the_low_altitude_table():
    w20 = {"light": 15.0, "moderate": 30.0, "severe": 45.0}
    for level, kt in w20.items():
        # At 1000 ft the low-altitude model is isotropic: L_u = L_w = h, sigma_u = sigma_w.
        s = dryden_scales(1000 * FT_M, level)
        assert s.sigma_w_m_s == pytest.approx(0.1 * kt * KNOT_M_S, rel=EXACT)
        assert s.sigma_u_m_s == pytest.approx(s.sigma_w_m_s, rel=1e-12)
        assert s.length_u_m == pytest.approx(1000 * FT_M, rel=1e-12)
        assert s.length_w_m == pytest.approx(1000 * FT_M, rel=1e-12)
    # At 100 ft, moderate: sigma_u = 5.064 ft/s / 0.2593^0.4 = 8.692 ft/s, L_u = 100/0.2593^1.2 ft.
    s = dryden_scales(100 * FT_M, "moderate")
    assert s.sigma_u_m_s / FT_M == pytest.approx(8.692, rel=1e-3)
    assert s.length_u_m / FT_M == pytest.approx(505.1, rel=1e-3)
    assert s.length_w_m / FT_M == pytest.approx(100.0, rel=1e-12)
    # From 2000 ft, the medium/high-altitude model: L = 1750 ft, sigma from MIL-F-8785C Figure 7
    # (moderate: 9.6 ft/s at 1750 ft, 10.6 at 3750 ft; 10.1 at 7500 ft, 8.0 at 15000 ft).
    s = dryden_scales(2000 * FT_M, "moderate")
    assert s.length_u_m / FT_M == pytest.approx(1750.0) and s.length_w_m / FT_M == pytest.approx(
        1750.0
    )
    assert s.sigma_u_m_s / FT_M == pytest.approx(9.6 + 1.0 * 250 / 2000)
    assert s.sigma_w_m_s == pytest.approx(s.sigma_u_m_s)
    assert dryden_scales(10000 * FT_M, "moderate").sigma_w_m_s / FT_M == pytest.approx(9.4)
    # Halfway between 1000 ft and 2000 ft: halfway between the two models' values.
    mid, low = dryden_scales(1500 * FT_M, "moderate"), dryden_scales(1000 * FT_M, "moderate")
    assert mid.length_u_m == pytest.approx(0.5 * (low.length_u_m + s.length_u_m))
    assert mid.sigma_w_m_s == pytest.approx(0.5 * (low.sigma_w_m_s + s.sigma_w_m_s))
    # Continuous where the models meet; held at 10 ft below it; "none" is calm.
    for h_ft in (1000.0, 2000.0):
        below, above = (
            dryden_scales((h_ft - 1e-6) * FT_M, "severe"),
            dryden_scales((h_ft + 1e-6) * FT_M, "severe"),
        )
        assert below.sigma_u_m_s == pytest.approx(above.sigma_u_m_s, rel=1e-6)
        assert below.length_w_m == pytest.approx(above.length_w_m, rel=1e-6)
    assert dryden_scales(0.0, "light") == dryden_scales(10 * FT_M, "light")
    assert dryden_scales(100.0, "none").sigma_u_m_s == 0.0


def test_psds_integrate_to_sigma_squared():
    omega = np.logspace(-5, 5, 200001)
    for psd in (dryden_psd_u, dryden_psd_w):
        assert np.trapezoid(psd(omega, 2.0, 1.3), omega) == pytest.approx(4.0, rel=1e-3)


@pytest.mark.parametrize("component", ["u", "w"])
def test_spectrum_matches_the_model_psd_a_decade_each_side_of_the_break(
    long_realisation, component
):
    s = dryden_scales(ALTITUDE_M, "moderate")
    if component == "u":
        psd, sigma, length = dryden_psd_u, s.sigma_u_m_s, s.length_u_m
    else:
        psd, sigma, length = dryden_psd_w, s.sigma_w_m_s, s.length_w_m
    time_scale = length / AIRSPEED_M_S
    _, dt_s, segment = RECORDS[component]
    f_hz, p_hz = scipy.signal.welch(long_realisation[component], fs=1 / dt_s, nperseg=segment)
    f_break = 1 / (2 * math.pi * time_scale)
    for lo, hi in ((f_break / 10, f_break), (f_break, 10 * f_break)):
        band = (f_hz >= lo) & (f_hz < hi)
        measured = np.trapezoid(p_hz[band], f_hz[band])
        # One-sided per rad/s -> per Hz: Phi_Hz(f) = 2 pi Phi(2 pi f).
        model = np.trapezoid(
            2 * math.pi * psd(2 * math.pi * f_hz[band], sigma, time_scale), f_hz[band]
        )
        assert measured == pytest.approx(model, rel=PSD_BAND_TOLERANCE), (lo, hi)


def test_realisation_sigmas_match_the_table(long_realisation):
    s = dryden_scales(ALTITUDE_M, "moderate")
    assert np.std(long_realisation["u"]) == pytest.approx(s.sigma_u_m_s, rel=SIGMA_TOLERANCE)
    assert np.std(long_realisation["w"]) == pytest.approx(s.sigma_w_m_s, rel=SIGMA_TOLERANCE)


def test_varying_time_scale_keeps_unit_variance():
    # The vehicle slows from 120 to 5 m/s while descending: T grows 10-100x along the path.
    t = np.linspace(0.0, 20.0, 21)
    profile = AirspeedProfile(t, np.linspace(550.0, 20.0, 21), np.linspace(120.0, 0.0, 21))
    runs = 300
    ends = np.array([turbulence_samples("light", k, profile, 20.0)[1:] for k in range(runs)])
    s = dryden_scales(20.0, "light")
    var_u = np.mean(ends[:, 0, -1] ** 2) / s.sigma_u_m_s**2
    var_w = np.mean(ends[:, 1, -1] ** 2) / s.sigma_w_m_s**2
    # 300 independent draws of a unit variance: chi-square(300)/300, two-sided 99.9 % bounds
    # [0.75, 1.29]. The unscaled vertical filter state (covariance diag(T^3/4, T/4)) would not
    # keep it as T changes along the path.
    lo, hi = chi2.ppf([0.0005, 0.9995], runs) / runs
    assert lo < var_u < hi and lo < var_w < hi


def test_turbulence_is_deterministic_per_seed():
    profile = AirspeedProfile.constant(100.0, 60.0)
    a = turbulence_samples("severe", 11, profile, 10.0)
    b = turbulence_samples("severe", 11, profile, 10.0)
    c = turbulence_samples("severe", 12, profile, 10.0)
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    assert np.max(np.abs(a[1] - c[1])) > 0.1 and np.max(np.abs(a[2] - c[2])) > 0.1
    # The first seconds of a longer realisation are the same gusts.
    longer = turbulence_samples("severe", 11, profile, 20.0)
    np.testing.assert_array_equal(longer[1][: a[1].size], a[1])
    assert np.all(turbulence_samples("none", 11, profile, 1.0)[1] == 0.0)


def test_spline_interpolates_the_grid_and_is_c1():
    values = np.sin(np.arange(200) * 0.1) + 0.3 * np.cos(np.arange(200) * 0.37)
    spline = UniformSpline(0.01, values)
    for k in (0, 1, 57, 198, 199):
        assert spline(k * 0.01) == pytest.approx(values[k], abs=1e-12)
    eps = 1e-7
    for knot in (0.5, 1.23):  # left and right slopes agree at knots
        left = (spline(knot) - spline(knot - eps)) / eps
        right = (spline(knot + eps) - spline(knot)) / eps
        assert left == pytest.approx(right, abs=1e-4)
    assert spline(-1.0) == values[0] and spline(10.0) == values[-1]


def test_wind_field_sums_its_parts():
    wind = Wind(speed_m_s=8.0, turbulence="moderate", gust_m_s=3.0, gust_start_s=1.0, seed=4)
    profile = AirspeedProfile.constant(100.0, 50.0)
    field = WindField(wind, profile, duration_s=10.0)
    t_grid, u, w = turbulence_samples("moderate", 4, profile, 10.0)
    for t, r_up in ((0.0, 550.0), (1.5, 100.0), (2.37, 20.0), (7.0, 0.0)):
        w_up, w_north = field.value(t, r_up)
        tu, tn = field.turbulence(t)
        assert w_up == tu
        expect = steady_wind_north_m_s(r_up, wind) + tn + gust_north_m_s(t, wind)
        assert w_north == pytest.approx(expect, abs=EXACT)
    k = 150
    assert field.turbulence(t_grid[k]) == pytest.approx((w[k], u[k]), abs=1e-12)
    calm = WindField(Wind())
    assert calm.value(3.0, 100.0) == (0.0, 0.0)
    with pytest.raises(ValueError, match="AirspeedProfile"):
        WindField(Wind(turbulence="light"))


def test_profile_from_path_is_the_airspeed_against_the_steady_wind():
    wind = Wind(speed_m_s=10.0, shear_exponent=0.0)
    profile = AirspeedProfile.from_path(
        np.array([0.0, 1.0]), np.array([100.0, 50.0]), np.array([-3.0, 0.0]),
        np.array([2.0, 10.0]), wind,
    )  # fmt: skip
    np.testing.assert_allclose(profile.airspeed_m_s, [math.hypot(3.0, 8.0), 0.0])
    h, v = profile.at(np.array([1.0]))
    assert v[0] == 5.0  # the floor


@pytest.mark.usefixtures("c_compiler")
def test_the_compiled_turbulence_recursions_are_the_python_loops_bit_for_bit(monkeypatch):
    """The filters' recursions run in C (their steps traced from the Python) where a compiler is
    available: the realisation must be the Python loops' to the bit, on a time-varying profile."""
    from starship_mj.world import wind as wind_module

    monkeypatch.setattr(wind_module, "_COMPILED", [])  # compiled here (if not yet)
    assert wind_module.turbulence_recursions() is not None
    profile = AirspeedProfile(
        np.array([0.0, 4.0, 9.0]), np.array([900.0, 300.0, 20.0]), np.array([90.0, 40.0, 3.0])
    )
    compiled = turbulence_samples("moderate", 11, profile, 20.0)
    monkeypatch.setattr(wind_module, "_COMPILED", [None])  # the Python loops
    python = turbulence_samples("moderate", 11, profile, 20.0)
    for c, p in zip(compiled, python, strict=True):
        assert c.view(np.int64).tolist() == p.view(np.int64).tolist()
    assert np.std(python[2]) > 0.1  # a realisation, not zeros
