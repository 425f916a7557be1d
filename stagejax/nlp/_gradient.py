"""The gradient phase: multipliers, the active set, the optimality error Q and the search direction."""

from __future__ import annotations

from typing import TYPE_CHECKING

import equinox as eqx
import jax.numpy as jnp

from ._batch import select
from ._bounds import at_bounds
from ._direction import Tangent
from ._jacobian import column, matvec, rmatvec
from ._state import GradientPhase

if TYPE_CHECKING:
    from ._augmented import Augmented
    from ._esgra import ESGRA

__all__ = ["fallback", "finite_gradient", "gradient_phase"]


def gradient_phase(fn: Augmented, opts: ESGRA, z, jac, factor0, lb, ub, previous: GradientPhase):
    """Multipliers, optimality error Q and search direction at the feasible point z.

    jac is A at z and factor0 the factorisation of A_F A_F^T over the variables not at a bound (both from
    the restoration that ended at z); `previous` is the gradient phase of the cycle's start.

    Every variable at a bound is held; the held one whose bound multiplier has the wrong sign most strongly
    (largest |r_j| with -r_j pointing into the box) is released, one per cycle, and only when the
    direction recomputed with it free still moves it inward (docs/solver.md).
    """
    grad = fn.gradient(z)
    lo, hi = at_bounds(z, lb, ub, fn.n)
    free0 = ~(lo | hi)
    lam0 = -factor0.solve(matvec(jac, grad * free0))
    r0 = grad + rmatvec(jac, lam0)

    inward = ((lo & (r0 < 0)) | (hi & (r0 > 0))) & ~(lo & hi)
    score = jnp.where(inward, r0**2, 0.0)
    j = jnp.argmax(score)
    wanted = score[j] > opts.eps_q
    free1 = free0 | (jnp.arange(free0.shape[0]) == j)
    factor1, lam1 = factor0.add_column_solve(column(jac, j), matvec(jac, grad * free1))
    lam1 = -lam1
    r1 = grad + rmatvec(jac, lam1)
    released = wanted & jnp.where(lo[j], r1[j] < 0, r1[j] > 0)

    factor, free, lam, r = select(released, (factor1, free1, lam1, r1), (factor0, free0, lam0, r0))
    pg = r * free
    Q = jnp.dot(pg, pg)
    direction, newton, memory = opts.direction.compute(
        z=z,
        grad=grad,
        lam=lam,
        jac=jac,
        pg=pg,
        Q=Q,
        free=free,
        released=released,
        tangent=Tangent(jac, factor, free),
        previous=previous,
    )
    return GradientPhase(
        jac=jac,
        factor=factor,
        free=free,
        lam=lam,
        residual=r,
        Q=Q,
        released=released,
        direction=direction,
        slope=-jnp.dot(pg, direction),
        point=z,
        objective_gradient=grad,
        memory=memory,
        newton=newton,
        fallback=jnp.asarray(False),
        fallback_step=jnp.zeros((), z.dtype),
    )


def fallback(opts: ESGRA, gp: GradientPhase) -> GradientPhase:
    """The gradient phase of a cycle that retries, from the same point, a direction along which no step was
    accepted (`GradientFallback`): the projected gradient, the direction's memory emptied, and the first
    trial step of the direction's `fallback_step`."""
    return eqx.tree_at(
        lambda q: (q.direction, q.slope, q.newton, q.memory, q.fallback, q.fallback_step),
        gp,
        (
            gp.residual * gp.free,
            -gp.Q,
            jnp.asarray(False),
            opts.direction.forget(gp.memory),
            jnp.asarray(True),
            opts.direction.fallback_step(gp),
        ),
        is_leaf=lambda x: x is None,
    )


def finite_gradient(gp: GradientPhase):
    """Whether the gradient phase's numbers are finite."""
    return jnp.isfinite(gp.Q) & jnp.all(jnp.isfinite(gp.lam)) & jnp.isfinite(gp.slope)
