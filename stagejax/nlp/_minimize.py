"""The entry point `minimize`: checks of the problem, the jitted solve and its differentiation."""

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .._shared_leaves import Aliases, distinct_arrays
from ._adjoint import ImplicitAdjoint
from ._augmented import Augmented
from ._compile import compiler_options
from ._esgra import ESGRA
from ._jacobian import free_row_norms
from ._kkt import bound
from ._nlp import NLP
from ._polish import newton_polish
from ._solution import Multipliers, Solution

__all__ = ["minimize"]


# Rows and the objective are scaled down where their gradient at the guess is larger than this, as in
# IPOPT's gradient-based scaling (Waechter and Biegler, Math. Program. 106 (2006), Sec. 3.8).
MAX_GRADIENT = 100.0


class _Scaling(eqx.Module):
    """x = var * y; the solver sees rows * (c, d)(x) and obj * f(x)."""

    var: Array
    rows: Array
    obj: Array


def _scaled(nlp: NLP, sc: _Scaling, me: int) -> NLP:
    """The NLP in y = x / sc.var, its rows times sc.rows and its objective times sc.obj."""
    var, row_e, row_i = sc.var, sc.rows[:me], sc.rows[me:]

    def values(func, w):
        return None if func is None else lambda y: func(var * y) * w

    def jac(func, w):
        return None if func is None else lambda y: func(var * y) * w[:, None] * var[None, :]

    def entries(y):
        # The augmented problem asks for rows of (c, d) and columns of x only (it clips them).
        get = nlp.jac_entries(var * y)
        return lambda r, c: get(r, c) * sc.rows[r] * var[c]

    return NLP(
        objective=lambda y: nlp.objective(var * y) * sc.obj,
        eq=values(nlp.eq, row_e),
        ineq=values(nlp.ineq, row_i),
        lower=None if nlp.lower is None else nlp.lower / var,
        upper=None if nlp.upper is None else nlp.upper / var,
        eq_jac=jac(nlp.eq_jac, row_e),
        ineq_jac=jac(nlp.ineq_jac, row_i),
        structure=nlp.structure,
        jac_entries=None if nlp.jac_entries is None else entries,
        sizes=nlp.sizes,
    )


def _gradient_scaling(nlp: NLP, var, y0, lb, ub, n: int, me: int, mi: int, solver: ESGRA) -> _Scaling:
    """Row and objective factors min(1, MAX_GRADIENT / |gradient|) at the guess, in y = x / var."""
    dtype = y0.dtype
    unit = _Scaling(var, jnp.ones((me + mi,), dtype), jnp.ones((), dtype))
    fn = Augmented(_scaled(nlp, unit, me), n, me, mi, dtype, solver.gram)
    z0 = jnp.concatenate([jnp.clip(y0, lb[:n], ub[:n]), jnp.zeros((mi,), dtype)])
    norms = jnp.sqrt(free_row_norms(fn.jacobian(z0), jnp.arange(n + mi) < n))
    grad = jnp.max(jnp.abs(fn.gradient(z0)[:n]), initial=0.0)

    def factor(size):
        return jnp.where(jnp.isfinite(size) & (size > MAX_GRADIENT), MAX_GRADIENT / size, 1.0)

    return _Scaling(var, factor(norms), factor(grad))


def _in_original_units(sol: Solution, sc: _Scaling, nlp: NLP, me: int) -> Solution:
    """A solution of the scaled NLP as one of the NLP: x = var * y, the objective, the multipliers and
    the violation unscaled. P, Q and the history stay those of the scaled problem, where eps_P and eps_Q
    apply."""
    x = sol.x * sc.var
    # max(|c(x)|, max(d(x), 0)), as `violation` of the augmented problem but in the NLP's own rows.
    rows = [jnp.abs(nlp.eq(x))] if nlp.eq is not None else []
    rows += [nlp.ineq(x)] if nlp.ineq is not None else []
    viol = jnp.max(jnp.concatenate(rows), initial=0.0) if rows else sol.violation
    mult = sol.multipliers
    mult = Multipliers(
        eq=mult.eq * sc.rows[:me] / sc.obj,
        ineq=mult.ineq * sc.rows[me:] / sc.obj,
        lower=mult.lower / (sc.var * sc.obj),
        upper=mult.upper / (sc.var * sc.obj),
    )
    return eqx.tree_at(
        lambda s: (s.x, s.objective, s.multipliers, s.violation),
        sol,
        (x, sol.objective / sc.obj, mult, jnp.asarray(viol, sol.violation.dtype)),
    )


def _solve(nlp: NLP, x0, solver: ESGRA, n: int, me: int, mi: int) -> Solution:
    dtype = x0.dtype
    lower, upper = bound(nlp.lower, n, -jnp.inf, dtype), bound(nlp.upper, n, jnp.inf, dtype)
    scaling, original = None, nlp
    if nlp.scale is not None:
        var = jnp.broadcast_to(jnp.asarray(nlp.scale, dtype), (n,))
        x0, lower, upper = x0 / var, lower / var, upper / var
        scaling = _gradient_scaling(nlp, var, x0, lower, upper, n, me, mi, solver)
        nlp = _scaled(nlp, scaling, me)
    fn = Augmented(nlp, n, me, mi, dtype, solver.gram)
    lb = jnp.concatenate([lower, jnp.zeros((mi,), dtype)])
    ub = jnp.concatenate([upper, jnp.full((mi,), jnp.inf, dtype)])
    if solver.continuation is None:
        state = solver.loop.run(solver, fn, lb, ub, solver.init(fn, x0, lb, ub))
        sol = solver.postprocess(fn, lb, ub, state)
    else:
        state, stages, reached = solver.continuation.run(solver, fn, x0, lb, ub)
        sol = solver.postprocess(fn, lb, ub, state, stages, reached)
    if solver.polish:
        sol = newton_polish(nlp, sol, lower, upper, me, mi, solver.polish)
    return sol if scaling is None else _in_original_units(sol, scaling, original, me)


def _solve_distinct(arrays: list, aliases: Aliases, x0, solver: ESGRA, n: int, me: int, mi: int) -> Solution:
    return _solve(aliases.rebuild(arrays), x0, solver, n, me, mi)


@functools.cache
def _jitted_solve(options: tuple) -> Callable:
    # Built on first use, with the compiler options of the backend then in use (_compile.py).
    return eqx.filter_jit(_solve_distinct, compiler_options=dict(options) or None)


def _output_shape(name: str, func: Callable | None, x0, expected_ndim: int) -> tuple[int, ...]:
    if func is None:
        return (0,) * expected_ndim
    try:
        out = jax.eval_shape(func, x0)
    except Exception as e:
        raise ValueError(f"NLP.{name} could not be evaluated on x0 of shape {x0.shape}: {e}") from e
    if not hasattr(out, "shape") or len(out.shape) != expected_ndim:
        kind = {0: "a scalar", 1: "a 1-D array", 2: "a 2-D (dense Jacobian) array"}[expected_ndim]
        raise ValueError(f"NLP.{name} must return {kind}; it returned {out}.")
    return tuple(out.shape)


def _run(nlp: NLP, x0, solver: ESGRA, n: int, me: int, mi: int) -> Solution:
    """The jitted solve, with stagejax's compiler options when called outside any trace."""
    # Compiler options belong to the outermost jit: only a call at top level (no traced input) sets them;
    # a call inside a jit on untraced data is told so by JAX and compiles with its caller's options.
    # Decided here, inside the differentiable wrapper, so that the primal solve of a top-level jax.grad
    # (whose primal inputs are concrete there) runs the same program as a plain call.
    traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((nlp, x0)))
    options = () if traced else tuple(sorted((compiler_options() or {}).items()))
    # The NLP's arrays once each (stagejax/_shared_leaves.py).
    arrays, aliases = distinct_arrays(nlp)
    try:
        return _jitted_solve(options)(arrays, aliases, x0, solver, n, me, mi)
    except ValueError as e:
        if not options or "compiler_options" not in str(e):
            raise
        return _jitted_solve(())(arrays, aliases, x0, solver, n, me, mi)


def minimize(
    nlp: NLP,
    x0,
    solver: ESGRA | None = None,
    *,
    throw: bool = True,
    adjoint: ImplicitAdjoint | None = None,
) -> Solution:
    """Minimise an NLP from the guess x0.

    The guess is first moved into the bounds (clipped) and restored to feasibility; slacks start at the
    inequality margins. Works under `jax.jit` and `eqx.filter_vmap` (use `throw=False` there and read the
    per-case `success`/`status`), and under `jax.grad`, `jax.jvp` and `jax.jacfwd` with respect to the
    NLP's array leaves (see `adjoint`); the iterates do not depend on whether the solve is differentiated.

    Arguments:
        nlp: the problem.
        x0: (n,) initial guess.
        solver: the ESGRA options (default `ESGRA()`).
        throw: raise when the solve does not converge, or, when differentiated, where the derivative of
            the optimum does not exist; when False, never raise, report through `Solution.success` and
            `Solution.status`, and give NaN derivatives where they do not exist.
        adjoint: how the optimum is differentiated (default `ImplicitAdjoint()`: the implicit function
            theorem on the KKT conditions at the returned point; x0 gets a zero derivative).

    Returns:
        A `Solution`.

    Raises:
        ValueError: at trace time, when x0 is not a 1-D array or the NLP's functions or bounds have shapes
            inconsistent with it.
        EquinoxRuntimeError: at run time, with throw=True, when the solve fails (the message is the
            `Status` message) or its derivative does not exist (the message says why).
    """
    if not isinstance(nlp, NLP):
        raise ValueError(f"minimize(nlp=...) expects an NLP, got {type(nlp).__name__}.")
    if solver is None:
        solver = ESGRA()
    if not isinstance(solver, ESGRA):
        raise ValueError(f"minimize(solver=...) expects ESGRA options, got {type(solver).__name__}.")
    x0 = jnp.asarray(x0)
    if not jnp.issubdtype(x0.dtype, jnp.floating):
        x0 = x0.astype(float)
    if x0.ndim != 1:
        raise ValueError(f"minimize(x0=...) must be a 1-D array of decision variables, got shape {x0.shape}.")
    n = x0.shape[0]
    _output_shape("objective", nlp.objective, x0, 0)
    if nlp.sizes is None:
        (me,) = _output_shape("eq", nlp.eq, x0, 1)
        (mi,) = _output_shape("ineq", nlp.ineq, x0, 1)
    else:
        me, mi = (int(k) for k in nlp.sizes)
    for name in ("lower", "upper"):
        bound = getattr(nlp, name)
        if bound is not None and jnp.shape(bound) != (n,):
            raise ValueError(f"NLP.{name} must have shape (n,) = ({n},) like x0, got {jnp.shape(bound)}.")
    if nlp.scale is not None:
        if jnp.shape(nlp.scale) not in ((), (n,)):
            raise ValueError(
                f"NLP.scale must be one value or have shape (n,) = ({n},) like x0, "
                f"got {jnp.shape(nlp.scale)}."
            )
        if not isinstance(nlp.scale, jax.core.Tracer) and not np.all(
            np.isfinite(np.asarray(nlp.scale)) & (np.asarray(nlp.scale) > 0)
        ):
            raise ValueError("NLP.scale must be positive and finite: the solver works in x / scale.")
    if nlp.lower is not None and nlp.upper is not None:
        lower, upper = nlp.lower, nlp.upper
        if not isinstance(lower, jax.core.Tracer) and not isinstance(upper, jax.core.Tracer):
            if np.any(np.asarray(lower) > np.asarray(upper)):
                raise ValueError("NLP.lower must not exceed NLP.upper: the bounds are empty.")
    if adjoint is None:
        adjoint = ImplicitAdjoint()
    if not isinstance(adjoint, ImplicitAdjoint):
        raise ValueError(f"minimize(adjoint=...) expects an ImplicitAdjoint, got {type(adjoint).__name__}.")
    sol = adjoint.solve(lambda nlp, x0: _run(nlp, x0, solver, n, me, mi), nlp, x0, throw)
    if throw:
        # Thread the check through every output, so that it runs whichever field a jitted caller uses.
        sol = sol.status.error_if(sol, ~sol.success)
    return sol
