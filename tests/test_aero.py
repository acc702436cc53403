"""The aerodynamic table: default physics, user CSVs, malformed tables, smooth periodic model."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from starship_mj import aero
from starship_mj.errors import ScenarioError
from starship_mj.physics import V_EPS_M_S, aero_coefficients

# The CSV stores 10 decimals: the series reproduces it to that round-off.
CSV_ROUNDOFF = 1e-9


def test_default_csv_is_generated_by_cylinder_table():
    shipped = aero.read_table(aero.default_table_path())
    np.testing.assert_allclose(shipped, aero.cylinder_table(), atol=CSV_ROUNDOFF)


def test_default_table_numbers_from_cylinder_data():
    model = aero.load_aero_model()
    cx, cz, cm = model.coefficients_deg(np.array([0.0, 90.0, 180.0, 270.0]))
    end_on = 0.8 * math.pi * 9.0 / (4 * 50.0)  # SPEC: 0.8 on the end area, rescaled to L*D
    np.testing.assert_allclose(cx, [-end_on, 0, end_on, 0], atol=CSV_ROUNDOFF)
    np.testing.assert_allclose(cz, [0, -1.2, 0, 1.2], atol=CSV_ROUNDOFF)
    np.testing.assert_allclose(cm[[0, 2]], 0.0, atol=CSV_ROUNDOFF)
    assert model.harmonics == 1  # the default table is one sinusoid per column
    assert model.fit_max_error < CSV_ROUNDOFF


def test_forces_oppose_the_flow_at_every_angle():
    model = aero.load_aero_model()
    alpha = np.linspace(0, 360, 721)
    cx, cz, _ = model.coefficients_deg(alpha)
    # (cos a, sin a) is the body-frame flow direction: the force never has a component along it.
    along = cx * np.cos(np.radians(alpha)) + cz * np.sin(np.radians(alpha))
    assert np.all(along <= 1e-12)


def test_moment_restores_tail_first_descent():
    model = aero.load_aero_model()
    _, _, cm = model.coefficients_deg(np.array([170.0, 180.0, 190.0]))
    # alpha = flow angle - phi: alpha > 180 must give a positive (phi-increasing) moment.
    assert cm[0] < 0 < cm[2] and abs(cm[1]) < 1e-12


def test_user_csv_round_trips_and_is_interpolated(tmp_path: Path):
    table = aero.cylinder_table(cm_level=0.35, step_deg=10.0)
    table[:, 2] *= 1.1
    path = tmp_path / "mine.csv"
    aero.write_table(table, path)
    model = aero.load_aero_model(path)
    np.testing.assert_allclose(model.coefficients_deg(table[:, 0]).T, table[:, 1:], atol=1e-9)


def test_user_table_with_sharp_features_is_smoothed_with_a_warning(tmp_path: Path):
    table = aero.cylinder_table()
    table[10, 3] += 0.5  # a spike
    path = tmp_path / "spiky.csv"
    aero.write_table(table, path)
    with pytest.warns(UserWarning, match="deviates from the table"):
        model = aero.load_aero_model(path)
    assert model.fit_max_error > aero.FIT_WARN_TOL


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("alpha_deg,cx,cz\n0,0,0\n360,0,0\n", "missing column(s) cm"),
        ("alpha_deg,cx,cz,cm\n0,0,0,0\n180,nan,0,0\n360,0,0,0\n", "cx is not finite"),
        ("alpha_deg,cx,cz,cm\n0,0,0,0\n180,0,0,0\n350,0,0,0\n", "from 0 to 360"),
        ("alpha_deg,cx,cz,cm\n0,0,0,0\n180,0,0,0\n360,0.1,0,0\n", "differs at 0 and 360"),
        ("alpha_deg,cx,cz,cm\n0,0,0,0\n200,0,0,0\n100,0,0,0\n360,0,0,0\n", "increase strictly"),
        ("alpha_deg,cx,cz,cm\n0,0,0,0\n180,abc,0,0\n360,0,0,0\n", "not numeric"),
        ("alpha_deg,cx,cz,cm\n0,0,0,0\n", "at least 3 rows"),
        ("", "empty file"),
        (b"alpha_deg,cx,cz,cm\n0,0,0,0\xff\n", "not UTF-8"),
    ],
)
def test_malformed_tables_are_rejected(tmp_path: Path, text: str | bytes, fragment: str):
    path = tmp_path / "bad.csv"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ScenarioError) as info:
        aero.load_aero_model(path)
    assert str(info.value).startswith("aero.table") and fragment in str(info.value)


def test_series_is_smooth_and_periodic_symbolically():
    import casadi as ca

    model = aero.load_aero_model()
    a = ca.SX.sym("a")
    coeffs = ca.vertcat(*aero_coefficients(ca.cos(a), ca.sin(a), model))
    f = ca.Function(
        "c", [a], [coeffs, ca.jacobian(coeffs, a), ca.jacobian(ca.jacobian(coeffs, a), a)]
    )
    for k in range(3):  # value, first and second derivative match across 0 = 2 pi
        np.testing.assert_allclose(
            np.array(f(0.0)[k]).ravel(), np.array(f(2 * np.pi)[k]).ravel(), atol=1e-12
        )


def test_direction_regularisation_is_negligible_in_flight():
    # Relative change of the flow direction cosines at 1 m/s, the slowest speed where aero matters.
    assert 1.0 - 1.0 / math.sqrt(1.0 + V_EPS_M_S**2) < 1e-4
