"""Derivatives of an NLP's optimum by the implicit function theorem on its KKT conditions.

At a regular optimum x*(theta) of min f(x; theta) s.t. c(x; theta) = 0, d(x; theta) <= 0,
lower <= x <= upper, with strict complementarity, the active set is locally constant: the active
inequalities d_A act as equalities, the variables held at a bound are pinned there, and the free variables
x_F with the multipliers nu = (lambda, mu_A) solve the smooth system

    grad_F L(x, nu; theta) = 0,   g_A(x; theta) = (c, d_A)(x; theta) = 0,   x_B = bound_B,

with L = f + lambda^T c + mu^T d. Differentiating it gives the tangent (dx, dnu) from one linear solve
with the KKT matrix

    K = [[H_FF, J_AF^T], [J_AF, 0]],
    K [dx_F; dnu] = -[d_theta grad_F L + H_FB dx_B; d_theta g_A + J_AB dx_B],

H the Hessian of L in x and J_A the active constraints' Jacobian (Nocedal and Wright, "Numerical
Optimization", 2nd ed., Thm. 12.6 for the conditions, section 16.1 for the KKT matrix; Fiacco 1976 for the
sensitivity theorem). The held bounds' multipliers follow from the stationarity rows of the pinned
variables.

Implemented as a `jax.custom_jvp` (through `eqx.filter_custom_jvp`) rather than a `custom_vjp`: one rule
serves forward mode (`jax.jvp`, `jax.jacfwd`) and reverse mode, which JAX derives by linearising the rule
and transposing its tangent part. That part is linear in the input tangents: a `jax.jvp` of the NLP's
functions in their parameters at the fixed optimum, and products with matrices computed from the primal
solve alone (the eigendecomposition of K), so it transposes. The cost of this choice: reverse mode needs
the NLP's functions to be transposable after linearisation (no `lax.while_loop` of a dynamic trip count in
their tangents; algebraic transcriptions such as Hermite-Simpson qualify). Whatever the mode, the Hessian
of the Lagrangian is formed forward-over-reverse, so the NLP's functions must be reverse-differentiable:
a multiple-shooting NLP whose integrals use `diffrax.ForwardMode` is not supported yet.

The active set is read from the `Solution`'s multipliers, which ESGRA sets exactly to zero for the
constraints it does not hold: a bound or an inequality is active where its multiplier is non-zero.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from .._shared_leaves import distinct_arrays
from ._kkt import ActiveSet, Functions, bound, kkt_matrix
from ._nlp import NLP
from ._solution import Multipliers, Solution

__all__ = ["ImplicitAdjoint"]

_MESSAGES = (
    "derivative of the optimum requested for a solve that did not converge: the derivative is undefined "
    "(check Solution.status; with throw=False it is NaN)",
    "degenerate active set: an active bound or inequality has a multiplier at or below degeneracy_tol, or "
    "an inactive inequality or a free variable lies within degeneracy_tol of its bound; the optimum is not "
    "differentiable there (one-sided derivatives differ)",
    "singular KKT matrix at the optimum: the active constraints' Jacobian over the free variables is "
    "rank-deficient (LICQ fails) or the Hessian of the Lagrangian is singular on their null space; the "
    "derivative of the optimum is not defined",
    "the KKT matrix at the optimum has the wrong inertia: the Hessian of the Lagrangian is not positive "
    "definite on the null space of the active constraints (not a strict local minimum); the implicit "
    "derivative does not describe a minimiser",
)


class ImplicitAdjoint(eqx.Module):
    """Differentiate `minimize` by the implicit function theorem at the returned optimum (static options).

    The derivative is taken with respect to every inexact array leaf of the NLP: the array leaves of its
    callables (an `eqx.Module` with `__call__`, an `eqx.Partial`, a bound method of a Module) and its
    bounds. The guess x0 gets a zero derivative, as the optimum does not depend on it. Of the `Solution`,
    `x`, `objective` and `multipliers` carry derivatives; the solver's diagnostics (P, Q, violation,
    history, counters) are treated as constants (zero tangent).

    Where the derivative does not exist, or cannot be trusted, the tangents are NaN, and with
    `minimize(..., throw=True)` an error names the reason: the solve did not converge; the active set is
    degenerate (strict complementarity fails); the KKT matrix is singular (LICQ fails, or the reduced
    Hessian is singular); the reduced Hessian is not positive definite.

    The KKT matrix is built and eigendecomposed densely, O((n + m)^3) for n variables and m constraints,
    and the Hessian of the Lagrangian takes n forward-over-reverse passes: it suits NLPs of up to a few
    thousand variables.

    Arguments:
        degeneracy_tol: an active constraint whose multiplier is at most this, or an inactive inequality
            with d_i(x) >= -degeneracy_tol, or a free variable within degeneracy_tol (times max(1, |bound|))
            of a finite bound, makes the active set degenerate. Absolute, like ESGRA's tolerances, for a
            problem scaled to O(1).
        rcond: the KKT matrix (symmetrically equilibrated) is singular when its smallest eigenvalue in
            magnitude is at most rcond times its largest.

    Raises:
        ValueError: for a non-positive tolerance.
    """

    degeneracy_tol: float = eqx.field(static=True, default=1e-8)
    rcond: float = eqx.field(static=True, default=1e-12)

    def __check_init__(self):
        for name in ("degeneracy_tol", "rcond"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ImplicitAdjoint({name}={getattr(self, name)!r}) must be positive.")

    def solve(self, primal: Callable[[NLP, Array], Solution], nlp: NLP, x0: Array, throw: bool) -> Solution:
        """`primal(nlp, x0)`, made differentiable in the NLP's array leaves.

        Arguments:
            primal: the solve, (nlp, x0) -> Solution; it is not differentiated itself.
            nlp: the problem.
            x0: (n,) the guess.
            throw: raise (instead of returning NaN tangents) where the derivative does not exist.

        Returns:
            The `Solution` of `primal`, unchanged.
        """
        # The rule's inputs are the NLP's distinct arrays, each once (stagejax/_shared_leaves.py).
        arrays, aliases = distinct_arrays(nlp)
        return _differentiable_solve(arrays, x0, aliases=aliases, primal=primal, adjoint=self, throw=throw)

    def tangent(self, nlp: NLP, sol: Solution, t_nlp, throw: bool) -> Solution:
        """The tangent of `sol` along the tangent `t_nlp` of the NLP's leaves (linear in `t_nlp`).

        Arguments:
            nlp: the problem solved.
            sol: its solution.
            t_nlp: tangents of the NLP's inexact array leaves (None: zero).
            throw: raise where the derivative does not exist (else NaN tangents).

        Returns:
            A `Solution`-shaped tangent: x, objective and multipliers set, None (zero) elsewhere.
        """
        x = sol.x
        dtype = x.dtype
        n = x.shape[0]
        mult = sol.multipliers
        me, mi = mult.eq.shape[0], mult.ineq.shape[0]
        # Differentiate in the leaves that carry a tangent (None: a symbolic zero, or not differentiable).
        spec = jax.tree.map(lambda t: t is not None, t_nlp, is_leaf=lambda t: t is None)
        dynamic, static = eqx.partition(nlp, spec)
        dynamic = jax.tree.map(jnp.asarray, dynamic)
        t_dynamic = eqx.filter(t_nlp, spec)

        def functions(dyn):
            return Functions(eqx.combine(dyn, static), me, mi, dtype)

        nu = jnp.concatenate([mult.eq, mult.ineq])

        def residuals(dyn):
            fn = functions(dyn)
            return fn.objective(x), fn.lagrangian_gradient(x, nu), fn.constraints(x)

        fn = functions(dynamic)
        (_, _, g), (df_theta, dgrad_theta, dg_theta) = jax.jvp(residuals, (dynamic,), (t_dynamic,))
        grad_f = jax.grad(fn.objective)(x)
        hessian = fn.lagrangian_hessian(x, nu)
        jac = fn.jacobian(x)

        lower = bound(nlp.lower, n, -jnp.inf, dtype)
        upper = bound(nlp.upper, n, jnp.inf, dtype)
        act = ActiveSet.of(mult, lower, upper)
        fixed, pin_lo, pin_up, free, active = act.fixed, act.pin_lo, act.pin_up, act.free, act.active
        active_ineq = active[me:]
        d_lower = _bound_tangent(nlp.lower, t_nlp.lower if nlp.lower is not None else None, n, dtype)
        d_upper = _bound_tangent(nlp.upper, t_nlp.upper if nlp.upper is not None else None, n, dtype)

        tol = self.degeneracy_tol
        d_value = g[me:]
        weak = (
            jnp.any(pin_lo & ~fixed & (mult.lower <= tol))
            | jnp.any(pin_up & (mult.upper <= tol))
            | jnp.any(active_ineq & (mult.ineq <= tol))
            | jnp.any(~active_ineq & (d_value >= -tol))
            | jnp.any(free & _near(x, lower, tol))
            | jnp.any(free & _near(-x, -upper, tol))
        )

        kkt, scale = kkt_matrix(hessian, jac, act)
        w, v = jnp.linalg.eigh(scale[:, None] * kkt * scale[None, :])
        finite = jnp.all(jnp.isfinite(w)) & jnp.all(jnp.isfinite(v))
        size = jnp.abs(w)
        singular = ~finite | (jnp.min(size) <= self.rcond * jnp.max(size))
        # A regular KKT point of a strict minimum has exactly one negative eigenvalue per active
        # constraint (Nocedal and Wright, Lemma 16.3).
        wrong_inertia = jnp.sum(w < 0) != jnp.sum(active)
        failures = jnp.stack([~sol.success, weak, singular, wrong_inertia])
        failed = jnp.any(failures)
        if throw:
            w = eqx.branched_error_if(w, failed, jnp.argmax(failures), _MESSAGES)
        w = jnp.where(failed, jnp.nan, w)

        # Right-hand side: linear in the tangents (pinned variables move with their bounds).
        dx_pinned = jnp.where(pin_lo, d_lower, 0.0) + jnp.where(pin_up, d_upper, 0.0)
        rhs_x = jnp.where(free, -(dgrad_theta + hessian @ dx_pinned), dx_pinned)
        rhs_c = jnp.where(active, -(dg_theta + jac @ dx_pinned), 0.0)
        rhs = scale * jnp.concatenate([rhs_x, rhs_c])
        y = scale * (v @ ((v.T @ rhs) / w))
        dx, dnu = y[:n], y[n:]
        # The multiplier tangents multiply by the masks (not select) so that NaN propagates everywhere.
        dnu = dnu * active
        stationarity = hessian @ dx + jac.T @ dnu + dgrad_theta
        t_mult = Multipliers(
            eq=dnu[:me],
            ineq=dnu[me:],
            lower=stationarity * pin_lo,
            upper=-stationarity * pin_up,
        )
        t_objective = jnp.dot(grad_f, dx) + df_theta
        t_sol = jax.tree.map(lambda _: None, sol)
        return eqx.tree_at(
            lambda s: (s.x, s.objective, s.multipliers),
            t_sol,
            (dx, t_objective, t_mult),
            is_leaf=lambda leaf: leaf is None,
        )


def _bound_tangent(bound, tangent, n, dtype):
    if bound is None or tangent is None:
        return jnp.zeros((n,), dtype)
    return jnp.asarray(tangent, dtype)


def _near(x, bound, tol):
    """x within tol * max(1, |bound|) above a finite bound."""
    finite = jnp.isfinite(bound)
    safe = jnp.where(finite, bound, 0.0)
    return finite & (x - safe <= tol * jnp.maximum(1.0, jnp.abs(safe)))


@eqx.filter_custom_jvp
def _differentiable_solve(arrays, x0, *, aliases, primal, adjoint, throw):
    return primal(aliases.rebuild(arrays), x0)


@_differentiable_solve.def_jvp
def _differentiable_solve_jvp(primals, tangents, *, aliases, primal, adjoint, throw):
    arrays, x0 = primals
    t_arrays, _ = tangents  # the optimum does not depend on the guess
    nlp = aliases.rebuild(arrays)
    sol = primal(nlp, x0)
    t_nlp = aliases.rebuild_tangent([None] * len(arrays) if t_arrays is None else t_arrays)
    return sol, _tangent(adjoint, nlp, sol, t_nlp, throw)


# Jitted so that a jax.grad at top level does not run the Hessian and the KKT solve op by op; inside a
# caller's jit it is inlined, and JAX still linearises and transposes through it.
@eqx.filter_jit
def _tangent(adjoint: ImplicitAdjoint, nlp: NLP, sol: Solution, t_nlp, throw: bool) -> Solution:
    return adjoint.tangent(nlp, sol, t_nlp, throw)
