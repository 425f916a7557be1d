"""Differentiable optimal-control solves: the optimum of a transcribed problem as a traceable function.

`solve_transcribed(tp, z0)` runs ESGRA on the transcribed problem's NLP and unpacks the optimum; it is
pure JAX, so `jax.grad`, `jax.jacfwd`, `jax.jit` and `jax.vmap` compose with it. The derivative flows
from every numeric leaf of `tp` (those of its `Problem`: vehicle data, target orbit, fixed phase times,
bounds) through `minimize`'s implicit adjoint (`stagejax.nlp.ImplicitAdjoint`) to any function of the
returned decision vector and trajectory. To differentiate with respect to a value of the problem, put the
traced value into `tp` inside the differentiated function (`eqx.tree_at` on `tp.problem`, or
`stagejax.sweeps.set_vehicle_values` for the vehicle's technology levels, which sit in several places).

The guess z0 is an input, not differentiated (the optimum does not depend on it): `stagejax.solve`
builds it by a forward simulation (`TranscribedProblem.guess`), outside the differentiated function.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from .nlp import ESGRA, Multipliers, Solution, minimize
from .transcription import Trajectory, TranscribedProblem

__all__ = ["Optimum", "minimize_transcribed", "solve_transcribed"]


class Optimum(eqx.Module):
    """The differentiable part of a solve's outcome.

    Attributes:
        z: the optimal decision vector (non-dimensional).
        trajectory: its trajectory in physical units (`TranscribedProblem.unpack`).
        result: the NLP solver's `Solution` (status, multipliers; x, objective and multipliers carry
            derivatives, the diagnostics do not).
    """

    z: Array
    trajectory: Trajectory
    result: Solution


def solve_transcribed(
    tp: TranscribedProblem, z0: Array, solver: ESGRA | None = None, *, throw: bool = False
) -> Optimum:
    """Solve a transcribed problem from the guess z0, differentiably in the problem's numeric leaves.

    Arguments:
        tp: the transcribed problem (`stagejax.transcription.transcribe`).
        z0: (n,) the guess (e.g. `tp.guess()`); it gets a zero derivative.
        solver: the ESGRA options (default `ESGRA()`).
        throw: raise when the solve does not converge or, when differentiated, where its derivative does
            not exist; when False, read `Optimum.result.success`, and derivatives are NaN where they do not
            exist.

    Returns:
        The `Optimum`.

    Raises:
        EquinoxRuntimeError: with throw=True, as `stagejax.nlp.minimize`.
    """
    sol = minimize_transcribed(tp, z0, solver, throw=throw)
    return Optimum(sol.x, tp.unpack(sol.x), sol)


def minimize_transcribed(
    tp: TranscribedProblem, z0: Array, solver: ESGRA | None = None, *, throw: bool = False
) -> Solution:
    """`minimize` on a transcribed problem's NLP from z0, automatically scaled when its problem asks.

    With `Problem.automatic_scale`, the NLP solved is that of `tp.with_state_scale(scale)` with the
    guess's state magnitudes as the scale (`TranscribedProblem.automatic_state_scale`): its state
    variables, defects and continuity rows are then of order one. The returned point, its objective and
    its multipliers are mapped back to `tp`'s own units; P, Q, the violation and the history are those
    of the problem solved.

    Arguments and raises: as `solve_transcribed`; also ValueError at trace time when differentiated with a
    transcription whose defects have no reverse mode (`MultipleShooting`): the implicit adjoint forms the
    Hessian of the Lagrangian forward-over-reverse.

    Returns:
        The NLP solver's `Solution`, in `tp`'s units.
    """
    if not tp.method.reverse_differentiable:
        arrays, static = eqx.partition(tp, eqx.is_inexact_array)
        tp = eqx.combine(_not_differentiated(arrays, method=type(tp.method).__name__), static)
    if not tp.problem.automatic_scale:
        return minimize(tp.nlp, z0, solver=solver, throw=throw)
    scaled, z_factors, eq_factors = tp.with_state_scale(tp.automatic_state_scale(z0))
    sol = minimize(scaled.nlp, jnp.asarray(z0) * z_factors, solver=solver, throw=throw)
    m = sol.multipliers
    multipliers = Multipliers(
        eq=m.eq * eq_factors, ineq=m.ineq, lower=m.lower * z_factors, upper=m.upper * z_factors
    )
    return eqx.tree_at(lambda s: (s.x, s.multipliers), sol, (sol.x / z_factors, multipliers))


@eqx.filter_custom_jvp
def _not_differentiated(arrays, *, method):
    return arrays


@_not_differentiated.def_jvp
def _not_differentiated_jvp(primals, tangents, *, method):
    raise ValueError(
        f"A solve transcribed by {method} cannot be differentiated: the implicit adjoint needs the "
        "Hessian of the Lagrangian, formed forward-over-reverse, and its defects integrate in forward mode "
        "only. Differentiate a HermiteSimpson transcription of the problem, or use the envelope "
        "sensitivities (stagejax.sweeps.lagrangian_gradient) for the optimal objective."
    )
