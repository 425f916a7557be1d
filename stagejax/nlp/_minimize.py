"""The entry point `minimize`: checks of the problem, the jitted solve and its differentiation."""

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._adjoint import ImplicitAdjoint
from ._augmented import Augmented
from ._compile import compiler_options
from ._esgra import ESGRA
from ._nlp import NLP
from ._solution import Solution

__all__ = ["minimize"]


def _solve(nlp: NLP, x0, solver: ESGRA, n: int, me: int, mi: int) -> Solution:
    dtype = x0.dtype
    fn = Augmented(nlp, n, me, mi, dtype, solver.gram)
    lower = jnp.full((n,), -jnp.inf, dtype) if nlp.lower is None else jnp.asarray(nlp.lower, dtype)
    upper = jnp.full((n,), jnp.inf, dtype) if nlp.upper is None else jnp.asarray(nlp.upper, dtype)
    lb = jnp.concatenate([lower, jnp.zeros((mi,), dtype)])
    ub = jnp.concatenate([upper, jnp.full((mi,), jnp.inf, dtype)])
    state = solver.init(fn, x0, lb, ub)
    state = solver.loop.run(solver, fn, lb, ub, state)
    return solver.postprocess(fn, lb, ub, state)


@functools.cache
def _jitted_solve(options: tuple) -> Callable:
    # Built on first use, with the compiler options of the backend then in use (_compile.py).
    return eqx.filter_jit(_solve, compiler_options=dict(options) or None)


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
    try:
        return _jitted_solve(options)(nlp, x0, solver, n, me, mi)
    except ValueError as e:
        if not options or "compiler_options" not in str(e):
            raise
        return _jitted_solve(())(nlp, x0, solver, n, me, mi)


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
    (me,) = _output_shape("eq", nlp.eq, x0, 1)
    (mi,) = _output_shape("ineq", nlp.ineq, x0, 1)
    for name in ("lower", "upper"):
        bound = getattr(nlp, name)
        if bound is not None and jnp.shape(bound) != (n,):
            raise ValueError(f"NLP.{name} must have shape (n,) = ({n},) like x0, got {jnp.shape(bound)}.")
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
