"""Tests of ESGRA against published Hock-Schittkowski optima, scipy SLSQP and the KKT conditions."""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DEFAULT_LEVEL
from hock_schittkowski import PROBLEMS, problem, shared_nlp, slsqp

from stagejax.nlp import (
    ESGRA,
    LBFGS,
    NLP,
    BacktrackingStep,
    DenseGram,
    Flat,
    FletcherReeves,
    Nested,
    ProjectedGradient,
    QuadraticStep,
    Status,
    StructuredGram,
    TargetContinuation,
    compiler_options,
    minimize,
    polish,
)

# Q = |grad L|^2 <= 1e-12 leaves |grad L| <= 1e-6, so f is within ~1e-12 of a nondegenerate optimum: far
# inside the 1e-6 test tolerance, yet above the round-off floor of F on these O(1-100) problems.
SOLVER = ESGRA(eps_q=1e-12, max_cycles=200)

# All 25, HS49 included: its minimum is degenerate ((x4 - 1)^4 + (x5 - 1)^6); the conjugate-gradient
# direction creeps there (f = 6e-10 but not Q <= 1e-12 in 500 cycles), the default quasi-Newton one
# converges in 24 cycles.
TESTED = [p.name for p in PROBLEMS]
# HS9, HS12 and HS43 start at f(x0) = 0 exactly, where a first step sized by |f| would be zero; the first
# cycle's step is then sized by the problem's unit instead (stagejax/nlp/_step_rule.py:first_trial). Sized
# from round-off, HS9's first cycles used to build an L-BFGS metric that threw the iterate to a far local
# minimum (x ~ -2e7) at some compile settings and not at others.


def _nlp(p):
    x0, lower, upper = p.nlp_arrays()
    return NLP(p.objective, eq=p.eq, ineq=p.ineq, lower=lower, upper=upper), x0


@functools.cache
def _solved(name):
    """One solve per problem, shared by the tests below (one compiled program per problem shape)."""
    nlp, x0 = shared_nlp(problem(name))
    return _solve_shared(nlp, x0)


@eqx.filter_jit
def _solve_shared(nlp, x0):
    return minimize(nlp, x0, SOLVER, throw=False)


@functools.cache
def _slsqp(name):
    return slsqp(problem(name), tol=1e-10)


def _close_to_optimum(f, f_star):
    # Relative 1e-6 (HS71's f* is printed to 9 digits), absolute 1e-8 where f* = 0.
    if f_star == 0:
        return abs(f) <= 1e-8
    return abs(f - f_star) <= 1e-6 * abs(f_star)


@pytest.mark.parametrize("name", TESTED)
def test_reaches_published_optimum(name):
    p = problem(name)
    sol = _solved(name)
    assert bool(sol.success), sol.message
    assert sol.status == Status.converged
    assert _close_to_optimum(float(sol.objective), p.f_star), (float(sol.objective), p.f_star)
    assert float(sol.violation) <= 1e-8
    assert np.all(np.isfinite(np.asarray(sol.x)))
    if p.lower is not None:
        assert np.all(np.asarray(sol.x) >= np.asarray(p.lower))
    if p.upper is not None:
        assert np.all(np.asarray(sol.x) <= np.asarray(p.upper))


@pytest.mark.parametrize("name", TESTED)
def test_agrees_with_slsqp(name):
    p = problem(name)
    ref = _slsqp(name)
    sol = _solved(name)
    # SLSQP sometimes stops with "positive directional derivative" at the optimum; judge its f, not its flag.
    if _close_to_optimum(ref.fun, p.f_star):
        assert _close_to_optimum(float(sol.objective), ref.fun) or abs(float(sol.objective) - ref.fun) <= 1e-8
    else:
        # Where SLSQP misses f*, ESGRA must be at least as good.
        assert float(sol.objective) <= ref.fun + 1e-8


def _kkt_residual(p, sol):
    """grad f + J_eq^T eq + J_ineq^T ineq - lower + upper at sol.x."""
    x = sol.x
    r = jax.grad(p.objective)(x)
    m = sol.multipliers
    if p.eq is not None:
        r = r + jax.jacfwd(p.eq)(x).T @ m.eq
    if p.ineq is not None:
        r = r + jax.jacfwd(p.ineq)(x).T @ m.ineq
    return r - m.lower + m.upper


@pytest.mark.parametrize("name", TESTED)
def test_multipliers_satisfy_kkt(name):
    p = problem(name)
    sol = _solved(name)
    x = np.asarray(sol.x)
    m = sol.multipliers
    # Stationarity: the free components of the residual are bounded by sqrt(Q) <= 1e-6; the held ones are
    # zero by construction of the bound multipliers. 1e-5 leaves room for the Jacobian at the final point.
    assert np.max(np.abs(np.asarray(_kkt_residual(p, sol))), initial=0.0) <= 1e-5
    # Sign and complementarity (a released bound or slack has a zero multiplier; an active one is held).
    assert np.all(np.asarray(m.lower) >= 0) and np.all(np.asarray(m.upper) >= 0)
    if p.lower is not None:
        gap = np.where(np.isfinite(p.lower), x - np.asarray(p.lower), 0.0)
        assert np.all(np.abs(np.asarray(m.lower) * gap) <= 1e-10)
    if p.upper is not None:
        gap = np.where(np.isfinite(p.upper), np.asarray(p.upper) - x, 0.0)
        assert np.all(np.abs(np.asarray(m.upper) * gap) <= 1e-10)
    if p.ineq is not None:
        d = np.asarray(p.ineq(sol.x))
        mu = np.asarray(m.ineq)
        assert np.all(mu >= -1e-6), mu
        assert np.all(np.abs(mu * d) <= 1e-8), mu * d


@pytest.mark.parametrize("name", [p.name for p in PROBLEMS if p.active_bounds or p.active_ineq])
def test_active_set_at_optimum(name):
    p = problem(name)
    sol = _solved(name)
    x = np.asarray(sol.x)
    m = sol.multipliers
    for j in p.active_bounds:
        at_lower = p.lower is not None and x[j] == p.lower[j]
        at_upper = p.upper is not None and x[j] == p.upper[j]
        # Held exactly at the bound (the step cap lands it there; no loose snapping).
        assert at_lower or at_upper, (j, x[j])
        assert float(m.lower[j] + m.upper[j]) > 0
    if p.active_ineq:
        d = np.asarray(p.ineq(sol.x))
        mu = np.asarray(m.ineq)
        for i in p.active_ineq:
            assert abs(d[i]) <= 1e-8 and mu[i] > 0, (i, d[i], mu[i])
        inactive = [i for i in range(d.shape[0]) if i not in p.active_ineq]
        assert np.all(d[inactive] < -1e-3) and np.all(mu[inactive] == 0)


def test_history_is_padded_and_feasible():
    sol = _solved("HS71")
    k = int(sol.iterations)
    h = sol.history
    assert h.P.shape == h.Q.shape == h.f.shape == h.violation.shape == (SOLVER.max_cycles + 1,)
    assert np.all(np.isfinite(np.asarray(h.f[: k + 1])))
    assert np.all(np.isnan(np.asarray(h.f[k + 1 :])))
    assert np.all(np.asarray(h.P[: k + 1]) <= SOLVER.eps_p)
    assert float(h.Q[k]) == pytest.approx(float(sol.Q))
    assert float(h.f[k]) == float(sol.objective)
    # Every accepted step lowers F = f + lambda^T c with |c| <= 1e-10, so f itself is monotone to ~1e-9.
    assert np.all(np.diff(np.asarray(h.f[: k + 1])) <= 1e-9)


# ------------------------------------------------------------------------------------ failure statuses


INFEASIBLE = {
    "inconsistent linear equalities (rank-deficient A)": (
        NLP(lambda x: jnp.sum(x**2), eq=lambda x: jnp.array([x[0] + x[1] - 1, x[0] + x[1] - 2])),
        jnp.array([0.3, 0.1]),
    ),
    "x^2 + 1 = 0": (NLP(lambda x: jnp.sum(x**2), eq=lambda x: jnp.array([x[0] ** 2 + 1])), jnp.array([1.0])),
    "bounds exclude the equality": (
        NLP(lambda x: jnp.sum(x), eq=lambda x: jnp.array([x[0] + x[1] + 1]), lower=jnp.zeros(2)),
        jnp.array([1.0, 2.0]),
    ),
    "empty inequality": (
        NLP(lambda x: x[0], ineq=lambda x: jnp.array([x[0] ** 2 + x[1] ** 2 + 1])),
        jnp.array([0.5, -0.5]),
    ),
}


@pytest.mark.parametrize("case", list(INFEASIBLE))
def test_infeasible_problem_reports_restoration_failure(case):
    nlp, x0 = INFEASIBLE[case]
    sol = minimize(nlp, x0, SOLVER, throw=False)
    assert not bool(sol.success)
    assert sol.status == Status.restoration_failed
    assert sol.message.startswith("restoration failed: the constraints could not be satisfied")
    assert sol.status_name == "restoration_failed"
    assert np.all(np.isfinite(np.asarray(sol.x)))
    # The continuation ran after the failed first restoration and gave up before the targets; the
    # status is the direct solve's.
    assert int(sol.stages) > 0 and float(sol.reached) < 1.0
    assert "continuation stages" in str(sol.summary)
    with pytest.raises(Exception, match="restoration failed: the constraints could not be satisfied"):
        jax.block_until_ready(minimize(nlp, x0, SOLVER, throw=True))


@pytest.mark.parametrize("name", ["HS6", "HS43", "HS71"])
def test_continuation_leaves_a_solve_that_restores_unchanged(name):
    # The continuation only runs after a failed first restoration: elsewhere the iterates (counted by
    # cycles, restoration iterations and Jacobian evaluations) are those of the solve without it.
    sol = _solved(name)
    nlp, x0 = shared_nlp(problem(name))
    plain = minimize(nlp, x0, dataclasses.replace(SOLVER, continuation=None), throw=False)
    assert int(sol.stages) == 0 and float(sol.reached) == 1.0
    for field in ("iterations", "restoration_steps", "jacobian_evaluations", "fallbacks"):
        assert int(getattr(sol, field)) == int(getattr(plain, field)), field
    assert sol.status == plain.status
    np.testing.assert_allclose(np.asarray(sol.x), np.asarray(plain.x), rtol=1e-12, atol=1e-14)


def test_bad_continuation_options_are_refused():
    with pytest.raises(ValueError, match="0 < smallest <= first <= 1"):
        TargetContinuation(first=0.0)
    with pytest.raises(ValueError, match="0 < smallest <= first <= 1"):
        TargetContinuation(first=0.1, smallest=0.2)
    with pytest.raises(ValueError, match="max_stages"):
        TargetContinuation(max_stages=0)
    with pytest.raises(ValueError, match="continuation"):
        ESGRA(continuation=True)


def test_nonfinite_objective_is_a_failure_not_an_answer():
    nlp = NLP(lambda x: jnp.log(x[0]) + x[1] ** 2, eq=lambda x: jnp.array([x[0] + x[1] + 2]))
    sol = minimize(nlp, jnp.array([-1.0, -1.0]), SOLVER, throw=False)
    assert not bool(sol.success)
    assert sol.status == Status.nonfinite


def test_max_cycles_status():
    nlp, x0 = _nlp(problem("HS28"))
    sol = minimize(nlp, x0, ESGRA(eps_q=1e-12, max_cycles=2), throw=False)
    assert sol.status == Status.max_cycles and int(sol.iterations) == 2
    with pytest.raises(Exception, match="maximum number of cycles reached"):
        jax.block_until_ready(minimize(nlp, x0, ESGRA(eps_q=1e-12, max_cycles=2)))


def test_bad_structure_raises_value_error():
    nlp, _ = _nlp(problem("HS71"))
    with pytest.raises(ValueError, match="x0"):
        minimize(nlp, jnp.ones((2, 2)))
    with pytest.raises(ValueError, match="NLP.lower"):
        minimize(NLP(lambda x: x @ x, lower=jnp.zeros(3)), jnp.ones(2))
    with pytest.raises(ValueError, match="step_rule"):
        ESGRA(step_rule="golden")
    with pytest.raises(ValueError, match="scalar"):
        minimize(NLP(lambda x: x), jnp.ones(2))
    # A supplied Jacobian of the wrong shape is refused while the solve is traced, before it compiles.
    wrong = NLP(lambda x: x @ x, eq=lambda x: x[:1] - 1.0, eq_jac=lambda x: jnp.ones((2, 2)))
    with pytest.raises(ValueError, match=r"NLP.eq_jac must return shape \(m_e, n\) = \(1, 2\)"):
        minimize(wrong, jnp.ones(2))


def test_declared_sizes_give_the_same_solve():
    # NLP.sizes spares minimize its shape evaluation of eq and ineq; the solve is the same program.
    nlp, x0 = _nlp(problem("HS71"))
    me, mi = jax.eval_shape(nlp.eq, x0).shape[0], jax.eval_shape(nlp.ineq, x0).shape[0]
    found = minimize(nlp, x0, SOLVER)
    given = minimize(dataclasses.replace(nlp, sizes=(me, mi)), x0, SOLVER)
    np.testing.assert_array_equal(np.asarray(given.x), np.asarray(found.x))
    assert int(given.iterations) == int(found.iterations)


# ------------------------------------------------------------------------------------- options, jac


@pytest.mark.parametrize(
    "options",
    [
        dict(direction=FletcherReeves()),
        dict(direction=ProjectedGradient()),
        dict(step_rule=BacktrackingStep()),
        dict(direction=FletcherReeves(), step_rule=BacktrackingStep()),
    ],
    ids=["conjugate-gradient", "plain-gradient", "backtracking", "cg-backtracking"],
)
def test_other_step_options_converge(options):
    # HS71 exercises everything at once: an equality, an active inequality and an active bound.
    p = problem("HS71")
    nlp, x0 = _nlp(p)
    sol = minimize(nlp, x0, ESGRA(eps_q=1e-12, max_cycles=300, **options), throw=False)
    assert bool(sol.success), sol.message
    assert _close_to_optimum(float(sol.objective), p.f_star)


def test_supplied_jacobian_matches_autodiff():
    p = problem("HS40")
    x0 = jnp.asarray(p.x0)

    def jac(x):
        x1, x2, x3, x4 = x
        return jnp.array(
            [[3 * x1**2, 2 * x2, 0.0, 0.0], [2 * x1 * x4, 0.0, -1.0, x1**2], [0.0, -1.0, 0.0, 2 * x4]]
        )

    sol = minimize(NLP(p.objective, eq=p.eq, eq_jac=jac), x0, SOLVER)
    ref = _solved("HS40")
    assert int(sol.iterations) == int(ref.iterations)
    # The two Jacobians differ by round-off only; the quasi-Newton pairs carry that difference through
    # the iterations, and both runs stop at Q <= 1e-12, i.e. |x - x*| of order 1e-6 at worst: 1e-8 is
    # tight enough to show that the same path was followed.
    np.testing.assert_allclose(np.asarray(sol.x), np.asarray(ref.x), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(float(sol.objective), p.f_star, rtol=1e-9)


# -------------------------------------------------------------------------- jit, vmap and no retracing


class _HS71Sphere(eqx.Module):
    """HS71's equality with a sweepable radius: sum x^2 = radius2."""

    radius2: jax.Array

    def __call__(self, x):
        return jnp.array([jnp.sum(x**2) - self.radius2])


class _HS71Product(eqx.Module):
    """HS71's inequality with a sweepable level: x1 x2 x3 x4 >= level."""

    level: jax.Array

    def __call__(self, x):
        return jnp.array([self.level - jnp.prod(x)])


def _hs71(radius2, level):
    p = problem("HS71")
    return NLP(
        p.objective,
        eq=_HS71Sphere(jnp.asarray(radius2, float)),
        ineq=_HS71Product(jnp.asarray(level, float)),
        lower=jnp.ones(4),
        upper=jnp.full(4, 5.0, float),
    )


X0_HS71 = jnp.array([1.0, 5.0, 5.0, 1.0])


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=1)
def _solve_one(nlp, x0):
    return minimize(nlp, x0, SOLVER, throw=False)


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=1)
def _solve_batch(nlp, x0):
    return eqx.filter_vmap(lambda n, x: minimize(n, x, SOLVER, throw=False))(nlp, x0)


def test_new_parameter_values_do_not_retrace():
    objectives = []
    for radius2, level in [(40.0, 25.0), (41.0, 24.0), (39.5, 25.5)]:
        sol = _solve_one(_hs71(radius2, level), X0_HS71)
        assert bool(sol.success)
        objectives.append(float(sol.objective))
    # Different parameters, different optima: the values reached the compiled solve as data.
    assert len(set(objectives)) == 3
    assert objectives[0] == pytest.approx(17.0140173, rel=1e-6)


def test_vmap_over_perturbed_problems_equals_loop():
    key = jax.random.PRNGKey(0)
    k1, k2 = jax.random.split(key)
    radius2 = 40.0 + jax.random.uniform(k1, (16,), minval=-1.0, maxval=1.0)
    level = 25.0 + jax.random.uniform(k2, (16,), minval=-1.0, maxval=1.0)
    batch = eqx.filter_vmap(_hs71)(radius2, level)
    x0 = jnp.broadcast_to(X0_HS71, (16, 4))
    sols = _solve_batch(batch, x0)
    assert sols.x.shape == (16, 4) and sols.code.shape == (16,)
    assert np.all(np.asarray(sols.success))
    for i in range(16):
        single = _solve_one(_hs71(radius2[i], level[i]), X0_HS71)
        # The batched program runs the same algorithm, but XLA's batched matrix products sum in another
        # order, so the two runs differ by round-off and may cross a stopping test one cycle apart. Both
        # stop with |grad L| <= sqrt(eps_q) = 1e-6, which bounds their distance in x (curvature ~ 1) and
        # makes f agree to second order.
        assert int(sols.code[i]) == int(single.code)
        assert abs(int(sols.iterations[i]) - int(single.iterations)) <= 1
        np.testing.assert_allclose(np.asarray(sols.x[i]), np.asarray(single.x), atol=1e-6)
        np.testing.assert_allclose(float(sols.objective[i]), float(single.objective), rtol=1e-11)
    # A second batch with new values reuses the compiled batch solve (assert_max_traces), and reports
    # per-case status without raising: level 700 > (40/4)^2 = 100, the largest product of four numbers
    # whose squares sum to 40, makes every third case infeasible.
    infeasible = jnp.arange(16) % 3 == 1
    sols = _solve_batch(eqx.filter_vmap(_hs71)(radius2, jnp.where(infeasible, 700.0, level)), x0)
    np.testing.assert_array_equal(np.asarray(sols.success), ~np.asarray(infeasible))
    messages = sols.message
    assert all(
        m == (Status[Status.restoration_failed] if bad else Status[Status.converged])
        for m, bad in zip(messages, np.asarray(infeasible), strict=True)
    )
    expected = ["restoration_failed" if bad else "converged" for bad in np.asarray(infeasible)]
    assert list(sols.status_name) == expected
    assert np.all(np.isfinite(np.asarray(sols.x)))


def test_named_batch_axis_gives_the_same_batch():
    # Nested(batch_axis=...) only changes how the restoration's re-linearisation is compiled under vmap
    # (a branch over the batch instead of a per-case select); each case still uses its own Jacobian, so
    # the cases follow the same iterations as without it, to round-off.
    radius2 = jnp.linspace(39.0, 41.0, 6)
    level = jnp.linspace(24.0, 26.0, 6)
    batch = eqx.filter_vmap(_hs71)(radius2, level)
    x0 = jnp.broadcast_to(X0_HS71, (6, 4))
    named = dataclasses.replace(SOLVER, loop=Nested(batch_axis="cases"))
    plain = eqx.filter_vmap(lambda n, x: minimize(n, x, SOLVER, throw=False))(batch, x0)
    sols = eqx.filter_vmap(lambda n, x: minimize(n, x, named, throw=False), axis_name="cases")(batch, x0)
    assert np.all(np.asarray(sols.success))
    np.testing.assert_array_equal(np.asarray(sols.iterations), np.asarray(plain.iterations))
    np.testing.assert_allclose(np.asarray(sols.x), np.asarray(plain.x), atol=1e-9)
    np.testing.assert_allclose(np.asarray(sols.objective), np.asarray(plain.objective), rtol=1e-12)


def test_minimize_inside_jit_on_constants_compiles():
    # At top level minimize compiles with stagejax's compiler options; inside a caller's jit, even on
    # untraced data, it must fall back to the caller's options (XLA refuses options on a nested jit).
    nlp = _hs71(40.0, 25.0)
    top = minimize(nlp, X0_HS71, SOLVER)
    inside = jax.jit(lambda: minimize(nlp, X0_HS71, SOLVER).objective)()
    assert float(inside) == pytest.approx(float(top.objective), rel=1e-12)
    assert compiler_options() is None or compiler_options()["xla_llvm_disable_expensive_passes"]


def test_compiler_options_name_xla_defaults_for_sweeps_and_refuse_an_unknown_kind():
    # A sweep states XLA's defaults, so that XLA_FLAGS (the suite sets the solve options there) cannot
    # change how a sweep compiles.
    if jax.default_backend() == "cpu":
        assert compiler_options("sweep") == {
            "xla_llvm_disable_expensive_passes": False,
            "xla_cpu_use_fusion_emitters": True,
            "xla_disable_hlo_passes": "",
        }
        assert compiler_options("solve")["xla_disable_hlo_passes"] == "while-loop-invariant-code-motion"
        assert compiler_options("solve") == compiler_options()
        assert compiler_options("sweep").keys() == compiler_options("solve").keys()
    with pytest.raises(ValueError, match='kind must be "solve" or "sweep"'):
        compiler_options("batch")


def test_throw_inside_jit_raises_with_the_status_message():
    nlp, x0 = INFEASIBLE["x^2 + 1 = 0"]
    solve = jax.jit(lambda x0: minimize(nlp, x0, SOLVER, throw=True).objective)
    with pytest.raises(Exception, match="restoration failed"):
        jax.block_until_ready(solve(x0))


FLAT = dataclasses.replace(SOLVER, loop=Flat())


@eqx.filter_jit
def _solve_flat(nlp, x0):
    return minimize(nlp, x0, FLAT, throw=False)


# The counts of these two depend on round-off: at the suite's LLVM optimisation level 0 (tests/conftest.py)
# the nested HS12 solve takes 161 restoration steps against the flat one's 143 (HS9: 6 against 9 cycles);
# at XLA's default level, as a user compiles, both loops take the same counts. They are compared there.
_ROUNDOFF_SENSITIVE = {"HS9", "HS12"}


def _at_default_level(solver, nlp, x0):
    options = {**(compiler_options() or {}), "xla_backend_optimization_level": DEFAULT_LEVEL}
    fn = eqx.filter_jit(lambda n, x: minimize(n, x, solver, throw=False))
    return fn.lower(nlp, x0).compile(compiler_options=options)(nlp, x0)


@pytest.mark.parametrize("name", TESTED)
def test_flat_loop_follows_the_nested_iterations(name):
    # The flat loop schedules the same pieces of the algorithm (one constraint evaluation per iteration)
    # in the same order for a single case, so it must take the same cycles, restoration steps and
    # Jacobians to the same point; XLA fuses the two programs differently, hence round-off differences.
    nlp, x0 = shared_nlp(problem(name))
    if name in _ROUNDOFF_SENSITIVE:
        nested, flat = (_at_default_level(s, nlp, x0) for s in (SOLVER, FLAT))
    else:
        nested, flat = _solved(name), _solve_flat(nlp, x0)
    assert int(flat.code) == int(nested.code)
    assert int(flat.iterations) == int(nested.iterations)
    assert int(flat.restoration_steps) == int(nested.restoration_steps)
    assert int(flat.jacobian_evaluations) == int(nested.jacobian_evaluations)
    np.testing.assert_allclose(np.asarray(flat.x), np.asarray(nested.x), atol=1e-7)
    np.testing.assert_allclose(float(flat.objective), float(nested.objective), rtol=1e-10, atol=1e-12)


def test_flat_batch_equals_single_solves():
    # In a batch the flat loop defers the re-linearisations until every running case waits for one and
    # runs while some case does; each case must still follow its own single solve (and the infeasible
    # ones fail alone, with their status).
    radius2 = jnp.linspace(39.0, 41.0, 6)
    level = jnp.array([24.0, 700.0, 25.0, 25.5, 700.0, 26.0])
    batch = eqx.filter_vmap(_hs71)(radius2, level)
    x0 = jnp.broadcast_to(X0_HS71, (6, 4))
    batched = dataclasses.replace(FLAT, loop=Flat(batch_axis="cases"))
    sols = eqx.filter_vmap(lambda n, x: minimize(n, x, batched, throw=False), axis_name="cases")(batch, x0)
    for i in range(6):
        _assert_case_follows(sols, i, _solve_one(_hs71(radius2[i], level[i]), X0_HS71))
    np.testing.assert_array_equal(np.asarray(sols.success), np.asarray(level) < 100)


def _assert_case_follows(sols, i, single):
    # Case i of a batched solve ended as its single solve: status, cycles, Jacobian evaluations, x.
    assert int(sols.code[i]) == int(single.code)
    assert int(sols.iterations[i]) == int(single.iterations)
    assert int(sols.jacobian_evaluations[i]) == int(single.jacobian_evaluations)
    if bool(single.success):
        np.testing.assert_allclose(np.asarray(sols.x[i]), np.asarray(single.x), atol=1e-7)


# Guesses of HS71 (x0 + N(0, 10) draws, clipped into the box by the solve) far from its feasible set.
HS71_FAR = jnp.array([[-4.36, 8.62, 18.04, 10.47], [-6.04, -7.65, -1.23, 1.41], [-22.25, 2.81, -7.46, -6.32]])


def test_continued_cases_of_a_batch_follow_their_single_solves():
    # A batch whose cases need the continuation or not, or fail (level 700 is infeasible): the batch's
    # stage loop runs while some case does, and each case must still end as its own single solve with
    # the same loop schedule.
    level = jnp.array([25.0, 25.0, 25.0, 25.0, 700.0, 700.0])
    batch = eqx.filter_vmap(_hs71)(jnp.full(6, 40.0), level)
    x0 = jnp.concatenate([X0_HS71[None], HS71_FAR, X0_HS71[None], HS71_FAR[:1]])
    batched = dataclasses.replace(FLAT, loop=Flat(batch_axis="cases"))
    sols = eqx.filter_vmap(lambda n, x: minimize(n, x, batched, throw=False), axis_name="cases")(batch, x0)
    f_star = problem("HS71").f_star
    for i in range(6):
        single = minimize(_hs71(40.0, level[i]), x0[i], FLAT, throw=False)
        _assert_case_follows(sols, i, single)
        assert int(sols.stages[i]) == int(single.stages)
    np.testing.assert_array_equal(np.asarray(sols.success), np.asarray(level) < 100)
    # Case 0 restores directly; cases 1 and 2 reached the optimum by continuation; 4 and 5 tried it and
    # failed. Case 3 sits on the edge, and which side it takes depends on the CPU's round-off: on some
    # machines its first restoration succeeds, to HS71's other KKT point (f = 27.146, bounds on x1 and x2
    # active), on others it fails and the continuation takes it to the optimum in 3 stages. Either way it
    # ends as its single solve (checked above).
    continued = np.asarray(sols.stages) > 0
    np.testing.assert_array_equal(continued[[0, 1, 2, 4, 5]], [False, True, True, True, True])
    for i in (1, 2):
        assert _close_to_optimum(float(sols.objective[i]), f_star)


def test_continuation_stops_after_max_stages():
    # From HS71_FAR[0] the default continuation needs 5 stages (the test above); with at most 2 it
    # stops after them, feasible stages or not, and reports the direct solve's failure.
    limited = dataclasses.replace(SOLVER, continuation=TargetContinuation(max_stages=2))
    sol = minimize(_hs71(40.0, 25.0), HS71_FAR[0], limited, throw=False)
    assert sol.status == Status.restoration_failed
    assert int(sol.stages) == 2 and float(sol.reached) < 1.0


def test_bad_loop_option_is_refused():
    with pytest.raises(ValueError, match="loop"):
        ESGRA(loop="parallel")


# ------------------------------------------------------------------ the fallback and the stop messages

# One trial step per cycle (and halving only) leaves no room to adjust a poor step: on HS43 some cycles
# reject their only trial, so without the fallback the solve stops there, and with it those cycles are
# retried along the projected gradient.
ONE_TRIAL = ESGRA(eps_q=1e-12, max_cycles=200, max_restorations=1, step_rule=BacktrackingStep())
# Two trials per cycle: on HS12 some cycles still reject both, and the retries along the projected
# gradient carry the solve to the optimum. (HS43 with ONE_TRIAL retries too, yet stops later.)
TWO_TRIALS = dataclasses.replace(ONE_TRIAL, max_restorations=2)


def test_fallback_retries_a_failed_cycle_along_the_gradient():
    p = problem("HS12")
    nlp, x0 = shared_nlp(p)
    with_fallback = minimize(nlp, x0, TWO_TRIALS, throw=False)
    without = minimize(nlp, x0, dataclasses.replace(TWO_TRIALS, fallback=None), throw=False)
    assert int(with_fallback.fallbacks) >= 1
    assert bool(with_fallback.success), with_fallback.summary
    assert _close_to_optimum(float(with_fallback.objective), p.f_star)
    # The same start without the safeguard stops at the first rejected cycle, feasible or not, but not
    # at the optimum.
    assert not bool(without.success)
    assert bool((without.status == Status.step_failed) | (without.status == Status.step_restoration_failed))
    assert int(without.fallbacks) == 0


def test_flat_loop_follows_the_nested_loop_through_fallbacks():
    # The fallback lives in the pieces both loops share (cycle_end, first_trial), so the flat loop must
    # take the nested loop's cycles, fallbacks and restoration steps; round-off only, as above.
    nlp, x0 = shared_nlp(problem("HS43"))
    nested = minimize(nlp, x0, ONE_TRIAL, throw=False)
    flat = minimize(nlp, x0, dataclasses.replace(ONE_TRIAL, loop=Flat()), throw=False)
    assert int(nested.fallbacks) >= 1
    assert int(flat.code) == int(nested.code)
    assert int(flat.iterations) == int(nested.iterations)
    assert int(flat.fallbacks) == int(nested.fallbacks)
    assert int(flat.restoration_steps) == int(nested.restoration_steps)
    np.testing.assert_allclose(np.asarray(flat.x), np.asarray(nested.x), atol=1e-7)


def test_step_failure_summary_gives_the_numbers():
    nlp, x0 = shared_nlp(problem("HS43"))
    sol = minimize(nlp, x0, dataclasses.replace(ONE_TRIAL, fallback=None), throw=False)
    text = sol.summary
    assert text.startswith(sol.message)
    # The numbers behind the cause: Q against eps_Q (here far above it, so not the round-off floor).
    assert f"Q = {float(sol.Q):.3g} (eps_Q = 1e-12)" in text
    assert f"P = {float(sol.P):.3g} (eps_P = 1e-20)" in text
    assert f"alpha = {float(sol.step):.3g}" in text and np.isfinite(float(sol.step))
    assert "round-off" not in sol.message.split(";")[0]


def test_nonfinite_constraints_at_the_guess_are_named():
    # sqrt(x0) at x0 = -1 is NaN: no restoration can start, which used to read "restoration failed ...
    # guess too far"; both loops say that the guess is not finite.
    nlp = NLP(lambda x: jnp.sum(x**2), eq=lambda x: jnp.array([jnp.sqrt(x[0]) + x[1] - 1.0]))
    for solver in (SOLVER, FLAT):
        sol = minimize(nlp, jnp.array([-1.0, 0.5]), solver, throw=False)
        assert sol.status == Status.nonfinite_guess, sol.message
        assert int(sol.iterations) == 0
    # A finite guess of the same problem solves: the status is about the guess, not the problem.
    sol = minimize(nlp, jnp.array([0.5, 0.5]), SOLVER, throw=False)
    assert bool(sol.success), sol.summary


def test_fallback_option_is_checked():
    with pytest.raises(ValueError, match="fallback"):
        ESGRA(fallback="gradient")


# ------------------------------------------------------------------------- strategies and the status


def test_default_strategies():
    solver = ESGRA()
    assert solver.direction == LBFGS(memory=8)
    assert solver.step_rule == QuadraticStep()
    assert solver.gram == StructuredGram()
    assert solver.loop == Nested() and solver.batch_axis is None
    assert dataclasses.replace(solver, loop=Flat(batch_axis="cases")).batch_axis == "cases"


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: ESGRA(direction="lbfgs"), r"ESGRA\(direction='lbfgs'\): use LBFGS\(\), FletcherReeves\(\)"),
        (lambda: ESGRA(direction=8), r"ESGRA\(direction=8\)"),
        (lambda: ESGRA(step_rule="quadratic"), r"ESGRA\(step_rule='quadratic'\): use QuadraticStep\(\)"),
        (lambda: ESGRA(step_rule=LBFGS()), r"use QuadraticStep\(\) or BacktrackingStep\(\)"),
        (lambda: ESGRA(gram=True), r"ESGRA\(gram=True\): use StructuredGram\(\) or DenseGram\(\)"),
        (lambda: ESGRA(loop="flat"), r"ESGRA\(loop='flat'\): use Nested\(\) or Flat\(\)"),
        (lambda: LBFGS(memory=0), r"LBFGS\(memory=0\) must be a positive integer.*FletcherReeves\(\)"),
        (lambda: LBFGS(memory=2.5), r"LBFGS\(memory=2.5\)"),
        (lambda: LBFGS(memory=True), r"LBFGS\(memory=True\)"),
        (lambda: Flat(batch_axis=""), r"Flat\(batch_axis=''\) must be None or the name of a vmap axis"),
        (lambda: Nested(batch_axis=3), r"Nested\(batch_axis=3\)"),
    ],
)
def test_bad_strategies_are_refused(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_dense_gram_follows_the_structured_iterations_without_a_structure():
    # The HS problems supply no block structure, so StructuredGram() falls back to the dense Cholesky:
    # the same program and the same iterates as DenseGram().
    nlp, x0 = _nlp(problem("HS71"))
    a = minimize(nlp, x0, SOLVER, throw=False)
    b = minimize(nlp, x0, dataclasses.replace(SOLVER, gram=DenseGram()), throw=False)
    assert int(a.iterations) == int(b.iterations)
    assert int(a.jacobian_evaluations) == int(b.jacobian_evaluations)
    assert float(a.objective) == float(b.objective)


def test_status_works_through_its_own_methods():
    sol = _solved("HS71")
    assert isinstance(sol.status, Status)
    assert bool(sol.status == Status.converged) and not bool(sol.status != Status.converged)
    assert Status[sol.status] == Status[Status.converged] == sol.message
    # Printed under its public name.
    assert repr(sol.status) == f"stagejax.nlp.Status<{sol.message}>"
    picked = Status.where(jnp.asarray(False), Status.converged, Status.step_failed)
    assert bool(picked == Status.step_failed)
    # Threaded as an error: the message is the member's.
    with pytest.raises(Exception, match="gradient step failed"):
        jax.block_until_ready(Status.step_failed.error_if(jnp.zeros(()), jnp.asarray(True)))


# Problems whose optimum the book states in closed form (hock_schittkowski.py), one of each kind: an
# equality (HS42), bounds (HS5), inequalities with an active bound (HS76), mixed (HS14).
_CLOSED_FORM = ("HS42", "HS5", "HS76", "HS14")


@functools.cache
def _polished(name, steps):
    nlp, x0 = _nlp(problem(name))
    return minimize(nlp, x0, dataclasses.replace(SOLVER, polish=steps), throw=False)


@pytest.mark.parametrize("name", _CLOSED_FORM)
def test_polish_reaches_the_closed_form_optimum_to_round_off(name):
    p = problem(name)
    plain, polished = _polished(name, 0), _polished(name, 3)
    x_star = np.asarray(p.x_star)
    # ESGRA stops at Q <= 1e-12, |grad L| <= 1e-6: x within ~1e-7 of x*; Newton's steps on the KKT
    # conditions of the active set converge quadratically from there, to the round-off of x* (~1e-16).
    error = np.max(np.abs(np.asarray(polished.x) - x_star) / np.maximum(1.0, np.abs(x_star)))
    assert error <= 1e-14, (error, np.asarray(plain.x) - x_star)
    assert np.max(np.abs(np.asarray(_kkt_residual(p, polished)))) <= 1e-13
    assert float(polished.Q) <= 1e-26 and float(polished.violation) <= 1e-14
    assert abs(float(polished.objective) - p.f_star) <= 1e-14 * max(1.0, abs(p.f_star))
    # The polish comes after ESGRA: the same cycles and counters, the same status, the same active set.
    assert int(polished.iterations) == int(plain.iterations)
    assert int(polished.restoration_steps) == int(plain.restoration_steps)
    assert polished.status_name == plain.status_name == "converged"
    for field in ("lower", "upper", "ineq"):
        np.testing.assert_array_equal(
            np.asarray(getattr(polished.multipliers, field)) != 0,
            np.asarray(getattr(plain.multipliers, field)) != 0,
        )


def test_polish_leaves_an_unconverged_solve_alone():
    nlp, x0 = _nlp(problem("HS71"))
    plain = minimize(nlp, x0, dataclasses.replace(SOLVER, max_cycles=2), throw=False)
    polished = minimize(nlp, x0, dataclasses.replace(SOLVER, max_cycles=2, polish=2), throw=False)
    assert polished.status_name == plain.status_name == "max_cycles"
    np.testing.assert_array_equal(np.asarray(polished.x), np.asarray(plain.x))
    assert float(polished.Q) == float(plain.Q)


def test_polish_of_a_returned_solution_equals_the_option():
    # The same Newton steps, run after the solve (one program each) instead of inside it.
    p = problem("HS76")
    nlp, _ = _nlp(p)
    after = polish(nlp, _polished("HS76", 0), steps=3)
    inside = _polished("HS76", 3)
    np.testing.assert_allclose(np.asarray(after.x), np.asarray(inside.x), rtol=0, atol=1e-15)
    mu_after, mu_inside = np.asarray(after.multipliers.ineq), np.asarray(inside.multipliers.ineq)
    np.testing.assert_allclose(mu_after, mu_inside, rtol=0, atol=1e-14)
    assert int(after.iterations) == int(inside.iterations)


@pytest.mark.parametrize("value", [-1, 1.5, True])
def test_polish_option_is_checked(value):
    with pytest.raises(ValueError, match="polish"):
        ESGRA(polish=value)
    with pytest.raises(ValueError, match="polish"):
        polish(_nlp(problem("HS76"))[0], _polished("HS76", 0), steps=value)


def test_step_memory_skips_a_step_that_a_bound_cut_short():
    # The next cycle's first trial doubles the memory (stagejax/nlp/_step_rule.py, `first_trial`): after a
    # step cut by a bound (alpha = t_max) it is the step before, after an ordinary one that step, and the
    # first accepted step is remembered whatever cut it (there is no earlier one).
    from types import SimpleNamespace as NS

    from stagejax.nlp._cycle import _step_memory

    def memory(before, alpha, t_max):
        return float(
            _step_memory(NS(alpha=jnp.asarray(before)), NS(t_max=t_max), NS(alpha=jnp.asarray(alpha)))
        )

    assert memory(1e-3, 2e-7, 2e-7) == 1e-3
    assert memory(1e-3, 2e-7, jnp.inf) == 2e-7
    assert memory(1e-3, 0.5 * 2e-7, 2e-7) == 1e-7  # halved below the cut: an ordinary step
    assert memory(jnp.nan, 2e-7, 2e-7) == 2e-7
