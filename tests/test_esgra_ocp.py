"""ESGRA on optimal control problems transcribed by stagejax (issue 4's transcription check).

The brachistochrone from (0, 10) to (10, 5) with g = 9.80665 has minimum time 1.8016 s (the cycloid through
both points; tests/helpers/brachistochrone.py). Both transcriptions at 20 segments are accurate to well
below 1e-4 s (their SLSQP optima differ from the cycloid by 3e-6 s), so 1e-3 s is the issue's tolerance
with a wide margin for the solver's own stopping error (eps_q).

The Goddard rocket in Betts' data reaches 18 550.872 ft (Betts, Practical Methods for Optimal Control;
tests/helpers/goddard.py).
"""

import math

import numpy as np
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


@pytest.mark.parametrize(
    "transcription", [sj.HermiteSimpson(segments=40), sj.MultipleShooting(segments=40)], ids=["hs", "ms"]
)
def test_unscaled_goddard_in_lbf_converges_with_the_defaults(transcription):
    # Betts' Goddard rocket as given: states in ft, ft/s and slug, thrust in lbf, objective in ft, no
    # scale anywhere (tests/helpers/goddard.py). The automatic scaling (the states over their largest
    # guess magnitude, rows and objective to gradient 100) is what makes it converge: with
    # `state_scale=1` the first restoration fails (benchmarks/results/2026-12-20-automatic-scaling.md).
    sol = sj.solve(goddard_problem(0.5 * T_MAX, 40.0), transcription, sj.ESGRA())
    assert sol.success, sol.result.summary
    # 2 ft (1e-4 relative, the issue asks 1e-3): the thrust is bang-singular-bang and its switches fall
    # between the nodes of a 40-segment mesh without a singular-arc constraint, which limits the
    # transcription to first order in the segment length; the solver's own error at eps_Q is far smaller.
    assert -float(sol.result.objective) == pytest.approx(H_FINAL_OPT, abs=2.0)
    # The returned point is in the problem's units: the final mass is the burnout mass of 1 slug.
    assert float(sol.trajectory.phases[0].x[-1, 2]) == pytest.approx(1.0, abs=1e-6)


def test_goddard_with_user_state_scales_converges_with_the_defaults():
    # The same rocket with its states scaled by h0, sqrt(g h0) and m0 by the user: solved as given (no
    # automatic scaling).
    problem = goddard_problem(0.5 * T_MAX, 40.0, state_scale=[H0, math.sqrt(G * H0), M0])
    assert sj.transcribe(problem, sj.HermiteSimpson(segments=40)).variable_scale(None) is None
    sol = sj.solve(problem, sj.HermiteSimpson(segments=40), sj.ESGRA())
    assert sol.success, sol.result.summary
    assert -float(sol.result.objective) == pytest.approx(H_FINAL_OPT, abs=2.0)


def test_automatic_variable_scale_is_each_states_largest_guess_magnitude():
    problem = goddard_problem(0.5 * T_MAX, 40.0)
    tp = sj.transcribe(problem, sj.HermiteSimpson(segments=10))
    z0 = tp.guess()
    factors = np.asarray(tp.variable_scale(z0))
    states = np.concatenate([np.asarray(ph.x) for ph in tp.unpack(z0).phases])
    lay = tp.layout
    ((start, size),) = lay.states
    expected = np.maximum(np.abs(states).max(axis=0), 1.0)
    # h and v reach thousands of ft and ft/s over the guess; m stays at or below 3 slug.
    assert expected[0] > 1e3 and expected[1] > 1e2 and expected[2] == pytest.approx(M0)
    np.testing.assert_array_equal(
        factors[start : start + size].reshape(-1, lay.n), np.tile(expected, (size // lay.n, 1))
    )
    np.testing.assert_array_equal(np.delete(factors, np.arange(start, start + size)), 1.0)
    # Turned off by giving the states a scale, one value for all.
    off = goddard_problem(0.5 * T_MAX, 40.0, state_scale=1.0)
    assert not off.automatic_scale and np.all(np.asarray(off.state_scale) == 1.0)
    assert sj.transcribe(off, sj.HermiteSimpson(segments=10)).variable_scale(z0) is None
