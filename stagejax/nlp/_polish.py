"""Newton steps on the KKT conditions of the active set, after ESGRA has converged (`ESGRA(polish=k)`).

ESGRA stops at Q = |grad_F L|^2 <= eps_Q: the free variables are then known to about sqrt(eps_Q) divided
by the reduced curvature of the problem, which along a direction in which the objective is nearly flat is
far less accurate than the objective itself. With the active set held fixed, the KKT conditions are a
smooth square system in (x_F, nu) (`_kkt.py`) and Newton's method on it converges quadratically from
there: each step solves K [dx_F; dnu] = -[grad_F L; g_A] with the exact Hessian of the Lagrangian.

A step is kept only when it lowers the KKT residual max(|grad_F L|, |g_A|) and keeps the active set
valid: the free variables inside their bounds, the inactive inequalities satisfied, the active
inequalities' and the held bounds' multipliers positive. Otherwise the point stays where it is, and the
polish stops. A solve that did not converge is not polished.

`ESGRA(polish=k)` runs the steps inside the solve; `polish(nlp, sol)` runs them on a solution already
returned, as a program of its own.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array

from ._kkt import ActiveSet, Functions, bound, kkt_matrix
from ._nlp import NLP
from ._solution import Multipliers, Solution


def check_steps(steps, where: str) -> None:
    """Refuse a number of Newton steps that is not a non-negative integer (`where` names the argument)."""
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
        raise ValueError(f"{where}: {steps!r} is not a non-negative integer (a number of Newton steps).")


def newton_polish(
    nlp: NLP, sol: Solution, lower: Array, upper: Array, me: int, mi: int, steps: int
) -> Solution:
    """Up to `steps` Newton steps on the KKT conditions of `sol`'s active set.

    Arguments:
        nlp: the problem ESGRA solved (in the units it solved it).
        sol: its solution.
        lower, upper: (n,) the bounds of x (infinite where there are none).
        me, mi: the numbers of equality and inequality constraints.
        steps: the most Newton steps.

    Returns:
        The solution with x, objective, multipliers, violation, P and Q of the polished point (of ESGRA's
        where no step was kept); the status, counters and history are ESGRA's.
    """
    dtype = sol.x.dtype
    n = sol.x.shape[0]
    fn = Functions(nlp, me, mi, dtype)
    act = ActiveSet.of(sol.multipliers, lower, upper)
    free, active = act.free, act.active
    x = jnp.where(act.pin_lo, lower, jnp.where(act.pin_up, upper, sol.x))
    nu = jnp.concatenate([sol.multipliers.eq, sol.multipliers.ineq]) * active

    def residuals(x, nu):
        grad, g = fn.lagrangian_gradient(x, nu), fn.constraints(x)
        error = jnp.maximum(
            jnp.max(jnp.abs(jnp.where(free, grad, 0.0)), initial=0.0),
            jnp.max(jnp.abs(jnp.where(active, g, 0.0)), initial=0.0),
        )
        return grad, g, error

    def valid(x, nu, grad, g):
        inside = jnp.all(~free | ((x >= lower) & (x <= upper)))
        ineq_active = active[me:]
        inequalities = jnp.all(jnp.where(ineq_active, nu[me:] > 0, g[me:] < 0))
        held = jnp.all(jnp.where(act.pin_lo & ~act.fixed, grad > 0, True)) & jnp.all(
            jnp.where(act.pin_up, grad < 0, True)
        )
        finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(nu)) & jnp.all(jnp.isfinite(grad))
        return inside & inequalities & held & finite & jnp.all(jnp.isfinite(g))

    def newton(_, carry):
        x, nu, grad, g, error, going, moved = carry
        kkt, scale = kkt_matrix(fn.lagrangian_hessian(x, nu), fn.jacobian(x), act)
        rhs = -scale * jnp.concatenate([jnp.where(free, grad, 0.0), jnp.where(active, g, 0.0)])
        y = scale * jnp.linalg.solve(scale[:, None] * kkt * scale[None, :], rhs)
        x_new = jnp.where(free, x + y[:n], x)
        nu_new = (nu + y[n:]) * active
        grad_new, g_new, error_new = residuals(x_new, nu_new)
        going = going & (error_new < error) & valid(x_new, nu_new, grad_new, g_new)
        new, old = (x_new, nu_new, grad_new, g_new, error_new), (x, nu, grad, g, error)
        return (*(jnp.where(going, a, b) for a, b in zip(new, old, strict=True)), going, moved | going)

    # A loop rather than unrolled steps: the program holds one copy of the Hessian, however many steps.
    start = (*residuals(x, nu), sol.success, jnp.asarray(False))
    x, nu, grad, g, _, _, moved = lax.fori_loop(0, steps, newton, (x, nu, *start))

    c, d = g[:me], g[me:]
    polished = (
        x,
        fn.objective(x),
        Multipliers(
            eq=nu[:me],
            ineq=nu[me:],
            lower=jnp.where(act.pin_lo, grad, 0.0),
            upper=jnp.where(act.pin_up, -grad, 0.0),
        ),
        jnp.maximum(jnp.max(jnp.abs(c), initial=0.0), jnp.max(jnp.maximum(d, 0.0), initial=0.0)),
        jnp.sum(c**2) + jnp.sum(jnp.where(active[me:], d, 0.0) ** 2),
        jnp.sum(jnp.where(free, grad, 0.0) ** 2),
    )

    def fields(s):
        return s.x, s.objective, s.multipliers, s.violation, s.P, s.Q

    # No step kept (not converged, or the first step rejected): the solution as ESGRA returned it.
    chosen = jax.tree.map(lambda a, b: jnp.where(moved, a, b).astype(b.dtype), polished, fields(sol))
    return eqx.tree_at(fields, sol, chosen)


def polish(nlp: NLP, sol: Solution, steps: int = 2) -> Solution:
    """Newton steps on the KKT conditions of the active set of a solution `minimize` returned.

    The same steps as `ESGRA(polish=steps)`, applied afterwards: useful where the solve's program is
    shared by work that needs no polish, or to refine a stored solution. Traceable (jit, vmap); it is not
    differentiable itself (differentiate the solve).

    Arguments:
        nlp: the problem `sol` solves, as given to `minimize` (a problem with `NLP.scale` is polished in
            its own units).
        sol: the `Solution`.
        steps: the most Newton steps.

    Returns:
        The solution with x, objective, multipliers, violation, P and Q of the polished point (of `sol`
        where no step was kept, or where `sol` did not converge).

    Raises:
        ValueError: for a negative or non-integer number of steps.
    """
    check_steps(steps, "polish(steps=...)")
    x = jnp.asarray(sol.x)
    n, dtype = x.shape[0], x.dtype
    lower, upper = bound(nlp.lower, n, -jnp.inf, dtype), bound(nlp.upper, n, jnp.inf, dtype)
    me, mi = sol.multipliers.eq.shape[-1], sol.multipliers.ineq.shape[-1]
    return newton_polish(nlp, sol, lower, upper, me, mi, steps)
