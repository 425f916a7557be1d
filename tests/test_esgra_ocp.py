"""ESGRA on optimal control problems transcribed by stagejax (issue 4's transcription check).

The brachistochrone from (0, 10) to (10, 5) with g = 9.80665 has minimum time 1.8016 s (the cycloid through
both points; tests/helpers/brachistochrone.py). Both transcriptions at 20 segments are accurate to well
below 1e-4 s (their SLSQP optima differ from the cycloid by 3e-6 s), so 1e-3 s is the issue's tolerance
with a wide margin for the solver's own stopping error (eps_q).
"""

import pytest
from helpers.brachistochrone import T_MIN, brachistochrone_problem

import stagejax as sj


@pytest.mark.parametrize(
    "transcription", [sj.HermiteSimpson(segments=20), sj.MultipleShooting(segments=20)], ids=["hs", "ms"]
)
def test_brachistochrone_through_esgra(transcription):
    sol = sj.solve(brachistochrone_problem(), transcription, sj.ESGRA())
    assert sol.success, sol.status
    assert float(sol.trajectory.durations[0]) == pytest.approx(T_MIN, abs=1e-3)
    # The independent re-simulation of the free control reaches the end point within the mesh error.
    resim = sj.simulate(sol.problem, sol)
    assert abs(float(resim.equality[3])) < 1e-3 and abs(float(resim.equality[4])) < 1e-3
