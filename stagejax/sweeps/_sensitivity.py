"""Sensitivities of an optimum to the numbers of its problem, from the optimum's multipliers.

Envelope theorem: for J*(theta) = min_z f(z; theta) s.t. c(z; theta) = 0, d(z; theta) <= 0,
lower(theta) <= z <= upper(theta), at a regular KKT point z* with multipliers (lambda, mu, nu_l, nu_u),

    dJ*/dtheta = d/dtheta [f + lambda^T c + mu^T d - nu_l^T (z - lower) + nu_u^T (z - upper)] at fixed z*.

ESGRA returns exactly these multipliers (`stagejax.nlp.Multipliers`: grad f + J_eq^T lambda + J_ineq^T mu
- nu_l + nu_u = 0, mu >= 0) for the NLP's own scaled functions, so the Lagrangian is evaluated with those
same functions and needs no rescaling. The result is the derivative of the discretised (transcribed)
optimum, which is what finite differences of re-solves on the same mesh measure; differentiating through
the solve itself (`stagejax.nlp.ImplicitAdjoint`) gives the derivative of z* too.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp


def lagrangian_gradient(build: Callable, values, z, multipliers):
    """d/d(values) of the Lagrangian of `build(values)` at fixed z and multipliers (traceable).

    Arguments:
        build: values -> TranscribedProblem of one structure.
        values: any PyTree of arrays (the problem's numbers).
        z: the optimum (held fixed: no derivative flows through it).
        multipliers: the optimum's `Multipliers` (ESGRA convention).

    Returns:
        The gradient, with the structure of `values`: by one reverse pass, or by one forward pass per
        number in `values` where the transcription's defects have no reverse mode
        (`AbstractTranscription.reverse_differentiable`, False for `MultipleShooting`).
    """
    z = jax.lax.stop_gradient(z)
    m = jax.lax.stop_gradient(multipliers)

    def lagrangian(v):
        tp = build(v)
        value = tp.objective(z) + jnp.dot(m.eq, tp.eq(z))
        if tp.num_ineq > 0:
            value = value + jnp.dot(m.ineq, tp.ineq(z))
        # Infinite bounds carry zero multipliers; they are zeroed so that no inf enters the sum.
        lower = jnp.where(jnp.isfinite(tp.lower), tp.lower, 0.0)
        upper = jnp.where(jnp.isfinite(tp.upper), tp.upper, 0.0)
        return value + jnp.dot(m.lower, lower) - jnp.dot(m.upper, upper)

    reverse = build(values).method.reverse_differentiable
    return (jax.grad if reverse else jax.jacfwd)(lagrangian)(values)
