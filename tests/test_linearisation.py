"""Linearisations come from CasADi's Jacobians of the one rhs, never by hand."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from starship_mj.sim.tracking import LATERAL_STATES, hover_linearisation

# T = F_max * (m g / F_max) and T / m round to within a few ulps of m g and g.
ROUND_OFF_RTOL = 1e-14


def _hand_written_hover(p):
    """The hover model the tracking layer used to write out: north'' = g (phi + delta),
    phi'' = -(l_cm m g / I) delta (aero vanishes at rest: q = 0 and dq/dv = 0)."""
    g = p.gravity_m_s2
    a = np.zeros((4, 4))
    a[0, 1] = 1.0
    a[1, 2] = g
    a[2, 3] = 1.0
    b = np.array([[0.0], [g], [0.0], [-p.cm_to_gimbal_m * p.mass_kg * g / p.pitch_inertia_kg_m2]])
    return a, b


def test_lateral_states_are_named_in_the_layout(seed_params):
    assert all(seed_params.layout.has(name) for name in LATERAL_STATES)


@pytest.mark.parametrize("isp_s", [0.0, 330.0])
def test_hover_jacobians_equal_the_hand_written_model(seed_params, isp_s):
    p = dataclasses.replace(seed_params, isp_s=isp_s)
    a, b = hover_linearisation(p)
    a_hand, b_hand = _hand_written_hover(p)
    np.testing.assert_allclose(a, a_hand, rtol=ROUND_OFF_RTOL, atol=0.0)
    np.testing.assert_allclose(b, b_hand, rtol=ROUND_OFF_RTOL, atol=0.0)
