"""ESGRA on optimal control problems transcribed by stagejax (issue 4's transcription check).

The brachistochrone from (0, 10) to (10, 5) with g = 9.80665 has minimum time 1.8016 s (the cycloid through
both points; tests/helpers/brachistochrone.py). Both transcriptions at 20 segments are accurate to well
below 1e-4 s (their SLSQP optima differ from the cycloid by 3e-6 s), so 1e-3 s is the issue's tolerance
with a wide margin for the solver's own stopping error (eps_q).

The Goddard rocket in Betts' data reaches 18 550.872 ft (Betts, Practical Methods for Optimal Control;
tests/helpers/goddard.py).
"""

import equinox as eqx
import jax
import numpy as np
import pytest
from helpers.brachistochrone import T_MIN, brachistochrone_problem
from helpers.goddard import H_FINAL_OPT, M0, M_FINAL, T_MAX, goddard_problem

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
    # scale anywhere (tests/helpers/goddard.py). The automatic scaling (each state over its largest
    # guess magnitude) is what makes it converge: with `state_scale=1` the first restoration fails
    # (benchmarks/results/2026-12-20-automatic-scaling.md).
    sol = sj.solve(goddard_problem(0.5 * T_MAX, 40.0), transcription, sj.ESGRA())
    assert sol.success, sol.result.summary
    # 2 ft (1e-4 relative, the issue asks 1e-3): the thrust is bang-singular-bang and its switches fall
    # between the nodes of a 40-segment mesh without a singular-arc constraint, which limits the
    # transcription to first order in the segment length; the solver's own error at eps_Q is far smaller.
    assert -float(sol.result.objective) == pytest.approx(H_FINAL_OPT, abs=2.0)
    # The point and its multipliers are in the problem's own units (ft, ft/s, slug): the final mass is
    # the burnout mass, and they satisfy stationarity there, grad f + J^T lambda - lower + upper = 0, to
    # the solver's tolerance (|grad f| = 1; sqrt(Q) <= 1e-5 in the scaled problem). Multipliers left in
    # the scaled problem's units would miss it by factors of the state scales (1e3-1e4).
    tp, z, m = sol.transcribed, sol.z, sol.result.multipliers
    assert float(sol.trajectory.phases[0].x[-1, 2]) == pytest.approx(M_FINAL, abs=1e-6)
    grad = eqx.filter_jit(lambda t, z: jax.grad(t.objective)(z))(tp, z)
    jac = eqx.filter_jit(lambda t, z: t.eq_jac(z))(tp, z)
    residual = np.asarray(grad + jac.T @ m.eq - m.lower + m.upper)
    assert np.max(np.abs(residual)) < 1e-4


def test_automatic_state_scale_is_each_states_largest_guess_magnitude():
    problem = goddard_problem(0.5 * T_MAX, 40.0)
    assert problem.automatic_scale
    tp = sj.transcribe(problem, sj.HermiteSimpson(segments=10))
    z0 = tp.guess()
    states = np.concatenate([np.asarray(ph.x) for ph in tp.unpack(z0).phases])
    scale = np.asarray(tp.automatic_state_scale(z0))
    # h and v reach thousands of ft and ft/s over the guess; m stays at or below 3 slug.
    np.testing.assert_array_equal(scale, np.maximum(np.abs(states).max(axis=0), 1.0))
    assert scale[0] > 1e3 and scale[1] > 1e2 and scale[2] == pytest.approx(M0)
    scaled, z_factors, eq_factors = tp.with_state_scale(scale)
    # The rescaled problem reads the same trajectory from the rescaled guess, and its equality rows are
    # the original rows times eq_factors.
    np.testing.assert_allclose(scaled.unpack(z0 * z_factors).phases[0].x, states, rtol=1e-14)
    eq = eqx.filter_jit(lambda t, z: t.eq(z))
    np.testing.assert_allclose(eq(scaled, z0 * z_factors), eq(tp, z0) * eq_factors, rtol=1e-12, atol=1e-14)
    # Turned off by giving the states a scale, one value for all.
    off = goddard_problem(0.5 * T_MAX, 40.0, state_scale=1.0)
    assert not off.automatic_scale and np.all(np.asarray(off.state_scale) == 1.0)
