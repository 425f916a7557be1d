"""Tests of the implicit derivative of `minimize` against closed-form parametric optima and re-solves.

The closed-form problems are quadratic programs: their KKT matrix does not depend on the point, so the
implicit derivative is exact whatever the solver's residual error, and the tolerances are round-off of a
small dense eigen-solve. The nonlinear problem (HS71 with its constants as parameters) is checked against
central finite differences of re-solves, whose error budget is stated there.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stagejax.nlp import ESGRA, NLP, ImplicitAdjoint, minimize

# Round-off of a dense symmetric eigen-solve of a KKT matrix of a few rows with O(1) entries.
EXACT = 1e-12


class _Shifted(eqx.Module):
    """(x0 - a)^2 + (x1 - 1)^2, the objective of the issue's example."""

    a: jax.Array

    def __call__(self, x):
        return (x[0] - self.a) ** 2 + (x[1] - 1.0) ** 2


def _sum_is_one(x):
    return jnp.stack([x[0] + x[1] - 1.0])


def _issue_example(a, throw=True):
    """min (x0 - a)^2 + (x1 - 1)^2 s.t. x0 + x1 = 1: x* = (a/2, 1 - a/2), lambda = a, f* = a^2/2."""
    return minimize(NLP(_Shifted(a), eq=_sum_is_one), jnp.zeros(2), throw=throw)


def test_issue_example_grad_and_jacfwd():
    a = jnp.asarray(0.7)
    np.testing.assert_allclose(jax.grad(lambda a: _issue_example(a).x[0])(a), 0.5, rtol=EXACT)
    np.testing.assert_allclose(jax.jacfwd(lambda a: _issue_example(a).x)(a), [0.5, -0.5], rtol=EXACT)
    np.testing.assert_allclose(jax.grad(lambda a: _issue_example(a).multipliers.eq[0])(a), 1.0, rtol=EXACT)
    # d f*/da = a; also the envelope theorem's d/da of the Lagrangian at fixed x*, -2 (x0* - a) = a.
    np.testing.assert_allclose(jax.grad(lambda a: _issue_example(a).objective)(a), 0.7, rtol=EXACT)


def test_jit_and_vmap_compose():
    a = jnp.asarray([-1.0, 0.3, 2.5])
    grad = jax.jit(jax.vmap(jax.grad(lambda a: _issue_example(a, throw=False).x[1])))(a)
    np.testing.assert_allclose(grad, [-0.5, -0.5, -0.5], rtol=EXACT)
    jac = eqx.filter_jit(jax.vmap(jax.jacfwd(lambda a: _issue_example(a, throw=False).objective)))(a)
    np.testing.assert_allclose(jac, a, rtol=EXACT)


def test_forward_solve_is_unchanged_by_differentiation():
    a = jnp.asarray(0.7)
    plain = _issue_example(a)
    primal, _ = jax.jvp(lambda a: _issue_example(a).x, (a,), (jnp.ones(()),))
    np.testing.assert_array_equal(primal, plain.x)


def test_guess_gets_zero_derivative():
    nlp = NLP(_Shifted(jnp.asarray(0.7)), eq=_sum_is_one)
    grad = jax.grad(lambda x0: minimize(nlp, x0).x[0])(jnp.asarray([0.2, 0.1]))
    np.testing.assert_array_equal(grad, [0.0, 0.0])


# A QP whose constraint right-hand side is the parameter: min 1/2 x^T Q x + q^T x s.t. A x = b.
_Q = np.array([[4.0, 1.0, 0.0, 0.5], [1.0, 3.0, 0.2, 0.0], [0.0, 0.2, 2.0, 0.3], [0.5, 0.0, 0.3, 1.5]])
_q = np.array([1.0, -2.0, 0.5, 0.0])
_A = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 2.0, 0.0]])


class _Rhs(eqx.Module):
    b: jax.Array

    def __call__(self, x):
        return jnp.asarray(_A) @ x - self.b


def _qp(b):
    objective = lambda x: 0.5 * x @ jnp.asarray(_Q) @ x + jnp.asarray(_q) @ x  # noqa: E731
    return minimize(NLP(objective, eq=_Rhs(b)), jnp.zeros(4))


def test_qp_rhs_parameter_against_kkt_inverse():
    # x*(b) is linear: [Q A^T; A 0] [x; lambda] = [-q; b], so dx*/db is the top-right block of the inverse.
    kkt = np.block([[_Q, _A.T], [_A, np.zeros((2, 2))]])
    expected = np.linalg.inv(kkt)[:4, 4:]
    b = jnp.asarray([1.0, 0.5])
    np.testing.assert_allclose(jax.jacfwd(lambda b: _qp(b).x)(b), expected, rtol=EXACT, atol=EXACT)
    np.testing.assert_allclose(jax.jacrev(lambda b: _qp(b).x)(b), expected, rtol=EXACT, atol=EXACT)
    # The multipliers (ESGRA's sign: grad f + A^T lambda = 0) are the bottom-right block.
    lam = np.linalg.inv(kkt)[4:, 4:]
    np.testing.assert_allclose(jax.jacrev(lambda b: _qp(b).multipliers.eq)(b), lam, rtol=EXACT, atol=EXACT)


# min (x0 - a)^2 + (x1 - 1)^2 + x2^2 s.t. x0 + x1 + x2 = 1 and x0 >= c. Unconstrained in x0 the optimum is
# x0 = 2a/3, so for a < 3c/2 x0 is held at c: x* = (c, 1 - c/2, -c/2), lambda = c, and the bound's
# multiplier is 2 (c - a) + lambda = 3c - 2a > 0.
class _Shifted3(eqx.Module):
    a: jax.Array

    def __call__(self, x):
        return (x[0] - self.a) ** 2 + (x[1] - 1.0) ** 2 + x[2] ** 2


def _sum3(x):
    return jnp.stack([x[0] + x[1] + x[2] - 1.0])


_PINNED = np.array([[0.0, 1.0], [0.0, -0.5], [0.0, -0.5]])  # d x*/d (a, c)


def _bounded(theta):
    a, c = theta
    lower = jnp.stack([c, -jnp.inf, -jnp.inf])
    return minimize(NLP(_Shifted3(a), eq=_sum3, lower=lower), jnp.asarray([2.0, 0.0, 0.0]))


def test_active_bound_pins_the_variable():
    theta = jnp.asarray([0.6, 1.0])
    sol = _bounded(theta)
    np.testing.assert_allclose(sol.x, [1.0, 0.5, -0.5], rtol=1e-9)  # the solve itself (eps_q)
    np.testing.assert_allclose(jax.jacfwd(lambda t: _bounded(t).x)(theta), _PINNED, atol=EXACT)
    np.testing.assert_allclose(jax.jacrev(lambda t: _bounded(t).x)(theta), _PINNED, atol=EXACT)
    np.testing.assert_allclose(
        jax.grad(lambda t: _bounded(t).multipliers.lower[0])(theta), [-2.0, 3.0], rtol=EXACT
    )


class _AtLeast(eqx.Module):
    """c - x0 <= 0."""

    c: jax.Array

    def __call__(self, x):
        return jnp.stack([self.c - x[0]])


def _inequality(theta):
    a, c = theta
    return minimize(NLP(_Shifted3(a), eq=_sum3, ineq=_AtLeast(c)), jnp.asarray([2.0, 0.0, 0.0]))


def test_active_inequality_pins_the_variable():
    theta = jnp.asarray([0.6, 1.0])
    assert _inequality(theta).multipliers.ineq[0] > 0
    np.testing.assert_allclose(jax.jacfwd(lambda t: _inequality(t).x)(theta), _PINNED, atol=EXACT)
    np.testing.assert_allclose(jax.jacrev(lambda t: _inequality(t).x)(theta), _PINNED, atol=EXACT)
    np.testing.assert_allclose(
        jax.grad(lambda t: _inequality(t).multipliers.ineq[0])(theta), [-2.0, 3.0], rtol=EXACT
    )


def test_inactive_bound_leaves_the_variable_free():
    # For a = 2 > 3c/2 the bound is inactive: x* = (2a/3, 1 - a/3, -a/3).
    theta = jnp.asarray([2.0, 1.0])
    expected = np.array([[2 / 3, 0.0], [-1 / 3, 0.0], [-1 / 3, 0.0]])
    np.testing.assert_allclose(jax.jacrev(lambda t: _bounded(t).x)(theta), expected, atol=EXACT)


# HS71 with its constants as parameters p: min x0 x3 (x0 + x1 + x2) + p0 x2 s.t. sum x^2 = 40 p1,
# x0 x1 x2 x3 >= 25 p2, 1 <= x <= 5. At p = 1 (the book's problem) x0 is held at its lower bound and the
# inequality is active, with positive multipliers: every part of the adjoint is exercised.
def _hs71_f(p, x):
    return x[0] * x[3] * (x[0] + x[1] + x[2]) + p[0] * x[2]


def _hs71_c(p, x):
    return jnp.stack([jnp.sum(x**2) - 40.0 * p[1]])


def _hs71_d(p, x):
    return jnp.stack([25.0 * p[2] - jnp.prod(x)])


# Q <= 1e-16 leaves |grad L| <= 1e-8 on the free variables, which the finite differences below divide
# by their step; the solve reaches it in a few cycles.
TIGHT = ESGRA(eps_q=1e-16)


@eqx.filter_jit
def _hs71(p):
    nlp = NLP(
        eqx.Partial(_hs71_f, p),
        eq=eqx.Partial(_hs71_c, p),
        ineq=eqx.Partial(_hs71_d, p),
        lower=jnp.ones(4),
        upper=jnp.full(4, 5.0),
    )
    return minimize(nlp, jnp.asarray([1.0, 5.0, 5.0, 1.0]), TIGHT, throw=False)


def _outputs(sol):
    m = sol.multipliers
    return jnp.concatenate([sol.x, sol.objective[None], m.eq, m.ineq, m.lower[:1]])


def test_nonlinear_problem_against_finite_differences_of_resolves():
    p = jnp.ones(3)
    sol = _hs71(p)
    assert bool(sol.success) and sol.multipliers.lower[0] > 0 and sol.multipliers.ineq[0] > 0
    forward = jax.jacfwd(lambda p: _outputs(_hs71(p)))(p)
    reverse = jax.jacrev(lambda p: _outputs(_hs71(p)))(p)
    # Central differences with h = 1e-4: truncation ~h^2 |x'''| ~ 1e-8, and the re-solves' error
    # (|grad L| <= 1e-8, P <= 1e-20) over 2h adds ~1e-7 at most; 1e-6 relative to the largest entry of
    # each output's row covers both with a margin and still fails for any wrong term of the KKT system.
    h = 1e-4
    fd = jnp.stack(
        [(_outputs(_hs71(p.at[k].add(h))) - _outputs(_hs71(p.at[k].add(-h)))) / (2 * h) for k in range(3)],
        axis=1,
    )
    scale = np.maximum(np.abs(np.asarray(fd)).max(axis=1, keepdims=True), 1e-3)
    np.testing.assert_array_less(np.abs(np.asarray(forward - fd)) / scale, 1e-6)
    # Forward and reverse mode are the same linear map, transposed: round-off apart.
    np.testing.assert_allclose(reverse, forward, rtol=1e-12, atol=1e-12)
    # The pinned x0 does not move; its derivative is exactly zero.
    np.testing.assert_array_equal(forward[0], 0.0)


def test_nonlinear_problem_vmapped_gradient_equals_single():
    ps = jnp.asarray([[1.0, 1.0, 1.0], [1.01, 0.99, 1.02]])
    batched = eqx.filter_vmap(jax.grad(lambda p: _hs71(p).x[3]))(ps)
    # The batched program rounds differently, so its solve may stop at another last iterate within the
    # tolerance (|grad L| <= 1e-8 on O(1) variables); the derivative at it differs by as much, relatively.
    for p, g in zip(ps, batched, strict=True):
        np.testing.assert_allclose(g, jax.grad(lambda p: _hs71(p).x[3])(p), rtol=1e-7)


# Where the derivative does not exist: NaN with throw=False, an error that says why with throw=True.
def _weak_bound(a, throw):
    # min (x0 - a)^2 + (x1 - 1)^2, x0 >= 0, at a = 0: x0* = 0 with a zero bound multiplier.
    nlp = NLP(_Shifted(a), lower=jnp.asarray([0.0, -jnp.inf]))
    return minimize(nlp, jnp.asarray([1.0, 0.0]), throw=throw)


def _dependent(x):
    return jnp.stack([x[0] + x[1] - 1.0, 2.0 * x[0] + 2.0 * x[1] - 2.0])


def _rank_deficient(a, throw):
    # The issue's example with its constraint stated twice: LICQ fails (the optimum itself is regular).
    return minimize(NLP(_Shifted(a), eq=_dependent), jnp.zeros(2), throw=throw)


class _Saddle(eqx.Module):
    a: jax.Array

    def __call__(self, x):
        return x[0] ** 2 - x[1] ** 2 + self.a * x[0]


def _saddle(a, throw):
    # From x1 = 0 the gradient never leaves the x1 = 0 line: ESGRA converges to the saddle (-a/2, 0).
    return minimize(NLP(_Saddle(a)), jnp.asarray([1.0, 0.0]), throw=throw)


def _unconverged(a, throw):
    nlp = NLP(_Shifted(a), eq=_sum_is_one)
    return minimize(nlp, jnp.asarray([3.0, -4.0]), ESGRA(max_cycles=1), throw=throw)


@pytest.mark.parametrize(
    "solve, message",
    [
        (_weak_bound, "degenerate active set"),
        (_rank_deficient, "singular KKT matrix"),
        (_saddle, "wrong inertia"),
        (_unconverged, "did not converge"),
    ],
)
def test_no_derivative_gives_nan_or_error(solve, message):
    a = jnp.asarray(0.0) if solve is _weak_bound else jnp.asarray(0.4)
    assert bool(solve(a, False).success) == (solve is not _unconverged)
    assert np.all(np.isnan(jax.grad(lambda a: solve(a, False).x[0])(a)))
    assert np.all(np.isnan(jax.jacfwd(lambda a: solve(a, False).x)(a)))
    with pytest.raises(Exception, match=message):
        jax.block_until_ready(eqx.filter_jit(jax.grad(lambda a: solve(a, True).x[0]))(a))


def test_adjoint_options_are_validated():
    with pytest.raises(ValueError, match="degeneracy_tol"):
        ImplicitAdjoint(degeneracy_tol=0.0)
    with pytest.raises(ValueError, match="adjoint"):
        minimize(NLP(_Shifted(jnp.asarray(0.0))), jnp.zeros(2), adjoint="implicit")


class _ShiftedInW(eqx.Module):
    """The issue's objective times 1e4 in w = k x."""

    a: jax.Array
    k: jax.Array

    def __call__(self, w):
        return 1e4 * _Shifted(self.a)(w / self.k)


def test_scaled_solve_has_the_same_derivative():
    # The issue's example in w = k x with k = (100, 0.01) and its objective times 1e4: with NLP.scale = k
    # the solver works in x again (rows and objective scaled down to gradient 100), and returns w, the
    # objective and the multipliers in the problem's own units, so the implicit derivative is the
    # unscaled one: d w0*/da = k0 / 2 and d f*/da = 1e4 a.
    k = jnp.asarray([100.0, 0.01])

    def solved(a):
        nlp = NLP(_ShiftedInW(a, k), eq=eqx.Partial(lambda k, w: _sum_is_one(w / k), k), scale=k)
        return minimize(nlp, jnp.zeros(2))

    a = jnp.asarray(0.7)
    sol = solved(a)
    np.testing.assert_allclose(sol.x / k, [0.35, 0.65], rtol=1e-9)
    np.testing.assert_allclose(sol.objective, 1e4 * 0.7**2 / 2, rtol=1e-9)
    # Stationarity in w: 1e4 grad f(w / k) / k + lambda grad c(w / k) / k = 0, so lambda = 1e4 a.
    np.testing.assert_allclose(sol.multipliers.eq, [1e4 * 0.7], rtol=1e-9)
    np.testing.assert_allclose(jax.grad(lambda a: solved(a).x[0])(a), 50.0, rtol=1e-9)
    np.testing.assert_allclose(jax.grad(lambda a: solved(a).objective)(a), 1e4 * 0.7, rtol=1e-9)


def test_differentiating_a_multiple_shooting_solve_names_the_limitation():
    # Its defects integrate in forward mode only, and the adjoint needs reverse mode for the Hessian: the
    # error says so at trace time, instead of JAX's own error from inside diffrax's loop.
    from helpers.brachistochrone import brachistochrone_problem

    import stagejax as sj

    tp0 = sj.transcribe(brachistochrone_problem(), sj.MultipleShooting(segments=3))
    z0 = tp0.guess()

    def time(g):
        tp = eqx.tree_at(lambda tp: tp.problem.phases[0].dynamics.g, tp0, g)
        return sj.solve_transcribed(tp, z0).result.objective

    for derivative in (jax.grad, jax.jacfwd):
        with pytest.raises(ValueError, match="MultipleShooting cannot be differentiated.*HermiteSimpson"):
            derivative(time)(9.81)
