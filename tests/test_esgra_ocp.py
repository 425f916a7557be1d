"""ESGRA on optimal control problems transcribed by stagejax (issue 4's transcription check).

The brachistochrone from (0, 10) to (10, 5) with g = 9.80665 has minimum time 1.8016 s (the cycloid through
both points; tests/helpers/brachistochrone.py). Both transcriptions at 20 segments are accurate to well
below 1e-4 s (their SLSQP optima differ from the cycloid by 3e-6 s), so 1e-3 s is the issue's tolerance
with a wide margin for the solver's own stopping error (eps_q).

The Goddard rocket in Betts' data reaches 18 550.872 ft (Betts, Practical Methods for Optimal Control;
tests/helpers/goddard.py).
"""

import math

import pytest
from helpers.brachistochrone import T_MIN, brachistochrone_problem
from helpers.goddard import H0, H_FINAL_OPT, M0, T_MAX, G, goddard_problem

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


def test_goddard_in_lbf_converges_with_the_defaults():
    # Betts' Goddard rocket with thrust in lbf and the objective in feet, states scaled by h0, sqrt(g h0)
    # and m0 (tests/helpers/goddard.py), solved with ESGRA's defaults. Whether a cycle fails on the way
    # (a thrust node landing on its bound leaves the next first step tiny) and the gradient fallback is
    # used depends on the exact guess: from the Tsit5 forward simulation one cycle failed and the
    # fallback rescued it; from the Dopri8 one that the guess and the re-simulation now share, none does.
    # The fallback itself is tested on HS43 in tests/test_esgra.py.
    problem = goddard_problem(0.5 * T_MAX, 40.0, state_scale=[H0, math.sqrt(G * H0), M0])
    transcription = sj.HermiteSimpson(segments=40)
    sol = sj.solve(problem, transcription, sj.ESGRA())
    assert sol.success, sol.result.summary
    # 2 ft (1e-4 relative): the thrust is bang-singular-bang and its switches fall between the nodes of
    # a 40-segment mesh without a singular-arc constraint, which limits the transcription to first order
    # in the segment length (about 1 s of a 40 s flight); the solver's own error at eps_Q is far smaller.
    assert -float(sol.result.objective) == pytest.approx(H_FINAL_OPT, abs=2.0)
