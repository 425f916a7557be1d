"""Ideal staging through the whole engine against the closed-form rocket-equation optimum.

In free space with ms = r mp and equal Isp, the payload of a fixed lift-off mass that must gain dv is
largest for equal stage mass ratios (stagejax/scenarios/ideal.py). The transcription is fourth order, so
the payload error falls 16-fold per halving of the segments; at 16 segments it is below 1e-6 relative
(measured 8e-7), the tolerance here; the equal mass ratios follow to the same accuracy.
"""

import math

import numpy as np
import pytest

import stagejax as sj
from stagejax.scenarios.ideal import ideal_payload, ideal_staging_problem


@pytest.mark.parametrize("stages", [2, 3])
def test_ideal_staging_matches_equal_mass_ratios(stages):
    problem = ideal_staging_problem(stages=stages)
    sol = sj.solve(problem, sj.HermiteSimpson(segments=16), sj.ESGRA())
    assert sol.success, sol.status
    payload = 100.0 * float(sol.trajectory.p["kc"])
    assert payload == pytest.approx(ideal_payload(stages=stages), rel=1e-6)
    # Mass ratio of every stage: mass at ignition over mass at burnout.
    vehicle = problem.phases[0].dynamics.vehicle
    sizing = vehicle.sizing_from(sol.trajectory.p)
    mp = np.asarray(vehicle.propellant_mass(sizing))
    ms = np.asarray(vehicle.structural_mass(sizing))
    m = 10_000.0
    ratios = []
    for k in range(stages):
        ratios.append(m / (m - mp[k]))
        m -= mp[k] + ms[k]
    expected = math.exp(6000.0 / (stages * 9.80665 * 300.0))
    np.testing.assert_allclose(ratios, expected, rtol=1e-5)
