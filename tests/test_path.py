"""Path constraints, bounds, phase links and the initial state as a constraint (issue 17, parts 1, 2, 5).

References: the dense jax.jacfwd of the same NLP functions and central finite differences (Jacobians),
numpy's dense solve (the Gram structure with path rows), exact arithmetic of the links (mass drops),
the other transcription (an active path inequality), the published brachistochrone time, and the
errors the issue asks for on bad input.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.reference_problems import free_guess, two_phase_problem

import stagejax as sj
from stagejax.nlp._augmented import Augmented
from stagejax.nlp._gram_solver import DenseGram, StructuredGram, factorize
from stagejax.nlp._jacobian import dense as blocks_to_dense
from stagejax.nlp._jacobian import gather_blocks
from stagejax.problem import Free, Phase, Problem
from stagejax.scenarios.textbook import brachistochrone as B
from stagejax.transcription import transcribe

jitted = eqx.filter_jit(lambda tp, z: (tp.eq(z), tp.eq_jac(z), tp.ineq(z), tp.ineq_jac(z)))
dense = eqx.filter_jit(lambda tp, z: (jax.jacfwd(tp.eq)(z), jax.jacfwd(tp.ineq)(z)))


class Wall(eqx.Module):
    """A path inequality of the state and control: y >= 8.5 - x / 2 and a cap on theta (rad)."""

    def __call__(self, t, x, u, p):
        return jnp.stack([(8.5 - 0.5 * x[0] - x[1]) / 10.0, u[0] - 2.5])


class Energy(eqx.Module):
    """A path equality: v^2 / 2 - g (10 - y) = 0 (holds on every exact brachistochrone trajectory)."""

    def __call__(self, t, x, u, p):
        return jnp.atleast_1d((0.5 * x[2] ** 2 - B.G * (10.0 - x[1])) / 100.0)


def _linked_two_phase():
    # The two-phase reference problem with a link (a jump of state 0 that depends on the state), a path
    # equality on the free control (given a value at every midpoint too, so that nodes and midpoints
    # leave it consistent), path inequalities of both origins (a function, the bounds of a Linear law)
    # and state and control bounds.
    prob = two_phase_problem()
    n, m = prob.num_states, prob.num_controls
    push, glide = prob.phases
    prob = prob.replace_phase(
        push.name,
        controls=(push.controls[0], Free(guess=free_guess, lower=-2.0, upper=2.0, midpoints=True)),
        path_eq=lambda t, x, u, p: jnp.atleast_1d(u[1] - 0.5 * jnp.sin(x[0]) + 0.1 * t),
        state_bounds=(np.full(n, -50.0), np.full(n, 50.0)),
        control_bounds=(np.full(m, -40.0), np.full(m, 40.0)),
    )
    return prob.replace_phase(
        glide.name,
        link=lambda x, p: x.at[0].add(-0.1 * x[1] * x[0]),
        path_ineq=lambda t, x, u, p: jnp.atleast_1d(x[0] ** 2 + u[1] * t - 3.0),
    )


METHODS = {
    "hs": sj.HermiteSimpson(segments=(8, 8)),
    "hs-separated": sj.HermiteSimpson(segments=(6, 6), compressed=False),
    "ms": sj.MultipleShooting(segments=(8, 8)),
    # Two steps per segment: the path points are then the free control's nodes and midpoints, where its
    # path equality can hold (at more points per segment it would over-determine the control).
    "ms-substeps": sj.MultipleShooting(segments=(5, 5), substeps=2, path_substeps=True),
}


@pytest.fixture(scope="module", params=list(METHODS))
def linked(request):
    tp = transcribe(_linked_two_phase(), METHODS[request.param])
    z = jnp.asarray(np.random.default_rng(1).uniform(0.3, 1.2, tp.layout.size))
    return tp, z


def test_path_rows_jacobians_equal_dense_jacfwd(linked):
    # The coloured Jacobians of the path rows (and of the link rows, in the boundary block) against the
    # dense forward-mode Jacobian of the same functions: the same derivatives by a different
    # assembly, so they agree to round-off (entries O(1-10): 1e-12).
    tp, z = linked
    eq, eq_jac, ineq, ineq_jac = jitted(tp, z)
    eq_dense, ineq_dense = dense(tp, z)
    assert tp.path is not None and tp.path.num_eq > 0 and tp.path.num_ineq > 0
    assert eq.shape == (tp.num_eq,) and ineq.shape == (tp.num_ineq,)
    np.testing.assert_allclose(eq_jac, eq_dense, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ineq_jac, ineq_dense, rtol=0, atol=1e-12)


def test_path_rows_jacobian_matches_finite_differences(linked):
    # Central differences with step 1e-6 have truncation error ~h^2 |f'''| ~ 1e-12 and round-off
    # ~eps |f| / h ~ 1e-10 on these O(1-10) functions: 1e-6 leaves a wide margin for both.
    tp, z = linked
    f = eqx.filter_jit(lambda tp, z: jnp.concatenate([tp.eq(z), tp.ineq(z)]))
    _, eq_jac, _, ineq_jac = jitted(tp, z)
    h = 1e-6
    cols = [
        (np.asarray(f(tp, z.at[j].add(h))) - np.asarray(f(tp, z.at[j].add(-h)))) / (2 * h)
        for j in range(z.size)
    ]
    np.testing.assert_allclose(np.concatenate([eq_jac, ineq_jac]), np.stack(cols, axis=1), rtol=0, atol=1e-6)


def test_path_rows_sit_in_the_gram_band_and_the_structured_solve_is_exact(linked):
    # Path equalities and inequalities (with their slacks) join the band beside their segment; a wrong
    # block or border pattern makes the structured solve wrong (an O(1) residual).
    # Reference: the residual of the same scaled matrix in numpy, for a right-hand side in its range,
    # as tests/test_gram.py does; the dense Cholesky reaches ~1e-15 here, the structured solve within
    # a few orders of it (its Woodbury step loses about cond(B) eps): 1e-10.
    tp, z = linked
    fn = Augmented(tp.nlp, z.shape[0], tp.num_eq, tp.num_ineq, z.dtype)
    assert fn.structure is not None
    banded = set(np.asarray(tp.structure.banded_rows).ravel().tolist())
    start = tp.path.eq_start
    assert set(range(start, start + tp.path.num_eq)) <= banded
    # The path inequalities are banded too (in the slack-augmented numbering), the problem's own two
    # inequalities are in the border.
    assert fn.structure.augmented
    first = tp.num_eq + tp.path.ineq_start
    assert set(range(first, first + tp.path.num_ineq)) <= banded
    assert {tp.num_eq, tp.num_eq + 1} <= set(np.asarray(fn.structure.border_rows).tolist())
    za = jnp.concatenate([z, jnp.maximum(-fn.ineq(z), 0.0) + 0.1])
    a_dense = jax.jit(fn.dense_jacobian)(za)
    jac = jax.jit(fn.jacobian)(za)  # the blocks that the solver holds
    # The blocks hold every nonzero of the Jacobian, path rows and their slacks included: put back
    # together they are the dense Jacobian exactly (a missed entry would be missing whole); the solver's
    # own program computes the same entries to round-off.
    exact = blocks_to_dense(gather_blocks(a_dense, fn.structure))
    np.testing.assert_array_equal(np.asarray(exact), np.asarray(a_dense))
    np.testing.assert_allclose(np.asarray(blocks_to_dense(jac)), np.asarray(a_dense), rtol=1e-12, atol=1e-15)
    free = jnp.ones(jac.shape[1], bool)
    structured = factorize(jac, free, 1e-14, StructuredGram(), fn.structure)
    dense_factor = factorize(a_dense, free, 1e-14, DenseGram())
    scale = np.asarray(structured.scale)
    a = np.asarray(a_dense)
    scaled = scale[:, None] * (a @ a.T) * scale[None, :] + 1e-14 * np.eye(a.shape[0])
    x = np.random.default_rng(0).standard_normal(a.shape[0])
    b = (scaled @ x) / scale

    def residual(y):
        return np.linalg.norm(scaled @ (np.asarray(y) / scale) - b * scale) / np.linalg.norm(b * scale)

    assert np.linalg.cond(scaled) < 1e8
    assert residual(dense_factor.solve(jnp.asarray(b))) < 1e-12
    assert residual(structured.solve(jnp.asarray(b))) < 1e-10


def test_link_and_bounds_in_the_nlp():
    # The link row vanishes exactly when phase 2 starts at link(end of phase 1); bounds are the
    # scaled state and control bounds; the initial-state bounds are those of the first state point.
    prob = _linked_two_phase()
    tp = transcribe(prob, sj.HermiteSimpson(segments=(3, 4)))
    d = tp.decode(jnp.asarray(np.random.default_rng(2).uniform(0.3, 1.2, tp.layout.size)))
    x_end = d.states[0][-1]
    states = [d.states[0], d.states[1].at[0].set(prob.phases[1].link(x_end, d.p))]
    z = tp.encode(d.durations, d.p, d.law_params, states)
    n = prob.num_states
    boundary = np.asarray(tp.boundary_eq(z))
    assert np.all(boundary[:n] == 0.0)
    lo = np.asarray(tp.lower)
    s0, k0 = tp.layout.states[0]
    np.testing.assert_array_equal(lo[s0 : s0 + k0], np.tile(-50.0 / np.asarray(prob.state_scale), 4))


def _brachistochrone(**phase_changes):
    prob = B.brachistochrone_problem()
    return prob.replace_phase("slide", **phase_changes) if phase_changes else prob


def test_active_path_inequality_agrees_between_transcriptions():
    # A wall y >= 8.5 - x / 2 (1.5 m below the chord) cuts the cycloid: the constrained minimum time is
    # longer than 1.8016 s. Both transcriptions at 40 segments agree on it within their mesh errors
    # (~1e-4 s where the path meets and leaves the wall, corners of the optimal theta): 1e-3 s. The
    # wall holds at every path point (to ESGRA's feasibility, P <= 1e-20) and the multipliers are
    # complementary to it. The shooting nodes' multipliers are >= 0; Hermite-Simpson's alternate
    # between nodes and midpoints along the wall (a state constraint imposed at both is degenerate, so
    # its multipliers are not unique) and only their sum is checked.
    times = {}
    for kind, method in {
        "hs": sj.HermiteSimpson(segments=40),
        "ms": sj.MultipleShooting(segments=40),
    }.items():
        sol = sj.solve(_brachistochrone(path_ineq=Wall()), method)
        assert sol.success, sol.result.message
        times[kind] = float(sol.trajectory.durations[0])
        vals = sol.transcribed.path_values(sol.z)["slide"]["ineq"]
        mult = sol.transcribed.path_multipliers(sol.result)["slide"]
        points = 81 if kind == "hs" else 41
        assert (
            vals.shape == (points, 2) and mult["ineq"].shape == (points, 2) and mult["t"].shape == (points,)
        )
        wall, lam = vals[:, 0], mult["ineq"][:, 0]
        assert np.max(vals) < 1e-9
        assert np.sum(wall > -1e-9) > 3 and np.sum(lam) > 0.1
        assert np.max(np.abs(lam * wall)) < 1e-9
        assert np.all(mult["ineq"][:, 1] == 0.0)  # theta <= 2.5 rad is inactive
        if kind == "ms":
            assert np.min(lam) >= 0.0
    assert times["hs"] > B.PUBLISHED_TIME + 0.01
    assert abs(times["hs"] - times["ms"]) < 1e-3


def test_shooting_path_limit_between_the_nodes():
    # Shooting enforces the wall at its nodes only by default; between them the integrated trajectory
    # crosses it where the optimum rides along it: the nodes-only optimum of the test above, read at the
    # ends of its integration steps (the same decision vector, transcribed with path_substeps), breaks
    # the wall there. With path_substeps the wall holds at those points too (P <= 1e-20) and the optimum
    # is at least as slow. Two steps per segment, where the piecewise-linear theta (one value per node)
    # can keep the state on the wall at every path point; at four, the wall's active points outnumber
    # the control's values along the arc and ESGRA stops at Q ~ 2e-19 with step_failed (degenerate
    # multipliers).
    problem = _brachistochrone(path_ineq=Wall())
    at_nodes = sj.solve(problem, sj.MultipleShooting(segments=40))
    assert at_nodes.success, at_nodes.result.message
    probe = transcribe(problem, sj.MultipleShooting(segments=40, path_substeps=True))
    crossed = probe.path_values(at_nodes.z)["slide"]["ineq"][:, 0]
    assert crossed.shape == (161,)
    assert np.max(crossed[0::4]) < 1e-9  # it holds at the nodes...
    assert np.max(crossed) > 1e-5  # ...and crosses between them (by ~1e-4 of the wall's scale)
    inside = sj.solve(problem, sj.MultipleShooting(segments=40, substeps=2, path_substeps=True))
    assert inside.success, inside.result.message
    vals = inside.transcribed.path_values(inside.z)["slide"]
    assert vals["ineq"].shape == (81, 2) and vals["t"].shape == (81,)
    assert np.max(vals["ineq"]) < 1e-9
    t_nodes, t_inside = (float(s.trajectory.durations[0]) for s in (at_nodes, inside))
    assert t_nodes - 1e-6 <= t_inside < t_nodes + 1e-3


# -- bad input ------------------------------------------------------------------------------------


def _phase(**changes):
    base = dict(
        name="slide",
        dynamics=B.BrachistochroneDynamics(),
        controls=(Free(guess=0.5),),
        duration=2.0,
        duration_bounds=(0.5, 10.0),
    )
    base.update(changes)
    return Phase(**base)


def _problem(phases, **changes):
    base = dict(
        phases=phases,
        state_names=("x", "y", "v"),
        control_names=("theta",),
        x0=jnp.array([0.0, 10.0, 0.0]),
        objective=lambda b: b.t_end[0],
    )
    base.update(changes)
    return Problem(**base)


def test_path_function_of_the_wrong_shape_is_named():
    with pytest.raises(ValueError, match="phase 'slide': path_ineq.*vector"):
        _problem((_phase(path_ineq=lambda t, x, u, p: jnp.zeros((2, 2))),))


def test_link_of_the_wrong_shape_and_on_the_first_phase_are_named():
    with pytest.raises(ValueError, match="phase 'second': link.*shape \\(2,\\).*must return \\(3,\\)"):
        _problem((_phase(), _phase(name="second", link=lambda x, p: x[:2])))
    with pytest.raises(ValueError, match="phase 'slide': a link.*first phase"):
        _problem((_phase(link=lambda x, p: x),))


def test_bounds_with_lower_above_upper_are_named():
    with pytest.raises(ValueError, match="phase 'slide': state_bounds has lower > upper.*'y'"):
        _problem((_phase(state_bounds=((0, 5, 0), (1, 4, 1))),))
    with pytest.raises(ValueError, match="phase 'slide': control_bounds needs"):
        _problem((_phase(control_bounds=((0, 0), (1, 1))),))
    with pytest.raises(ValueError, match="x0 'y' = 10.0 lies outside x0_bounds"):
        _problem((_phase(),), x0_bounds=((0, 0, 0), (0, 5, 0)))


def test_nan_at_the_guess_is_named_before_compiling():
    # log(x) is NaN at x < 0 and -inf at x = 0: the guess starts at x = 0.
    prob = _problem((_phase(path_ineq=lambda t, x, u, p: jnp.atleast_1d(jnp.log(x[0]))),))
    tp = transcribe(prob, sj.HermiteSimpson(segments=5))
    with pytest.raises(ValueError, match="phase 'slide': path_ineq.*not finite at the guess.*path point 0"):
        tp.guess()


# -- guesses in physical units ----------------------------------------------------------------------


def test_guess_from_a_coarse_solution_starts_the_fine_mesh_near_its_optimum():
    # Mesh refinement through guess_from: the 10-segment optimum interpolated onto 20 segments is
    # feasible to the interpolation error and ESGRA converges from it to the same optimum (1e-4 s:
    # the coarse mesh's error plus the stopping error).
    coarse = sj.solve(B.brachistochrone_problem(), sj.HermiteSimpson(segments=10))
    fine_tp = transcribe(B.brachistochrone_problem(), sj.HermiteSimpson(segments=20))
    z = fine_tp.guess_from(coarse.trajectory)
    d = fine_tp.decode(z)
    assert float(d.durations[0]) == pytest.approx(float(coarse.trajectory.durations[0]), rel=1e-14)
    fine = sj.solve(B.brachistochrone_problem(), sj.HermiteSimpson(segments=20), guess=z)
    assert fine.success
    assert abs(float(fine.trajectory.durations[0]) - float(coarse.trajectory.durations[0])) < 1e-4
    with pytest.raises(ValueError, match="phase 'slide': the sample's x has shape"):
        fine_tp.guess_from([{"t": np.array([0.0, 1.0]), "x": np.zeros((2, 2))}])


def test_boundary_is_exported():
    assert sj.Boundary is sj.problem.Boundary
