"""Simple bounds lb <= z <= ub: the variables at a bound, the largest step inside the box, the move."""

import jax.numpy as jnp

__all__ = ["at_bounds", "max_step", "move"]


# A variable this close to a bound (relative to max(1, |bound|)) counts as on it and is held. It is not
# moved onto the bound (docs/solver.md: no snapping); holding it keeps a step along a direction that
# points out of the box from being cut to nothing, which at a distance of round-off (a restoration
# leaves a variable 1e-15 inside its bound, say) would stop the cycle with every trial step ~1e-18.
_AT_BOUND = 1e-10


def at_bounds(z, lb, ub, n=None):
    """Masks of the variables at their lower / upper bounds.

    The first `n` entries (the NLP's own variables; all when None) count within `_AT_BOUND` relative, the
    rest (the slacks of the inequalities, held once they reach 0) to a few ulps.
    """
    size = z.shape[0]
    n = size if n is None else n
    tiny = jnp.where(jnp.arange(size) < n, _AT_BOUND, 4 * jnp.finfo(z.dtype).eps)
    lo = jnp.isfinite(lb) & (z <= lb + tiny * jnp.maximum(1.0, jnp.abs(jnp.where(jnp.isfinite(lb), lb, 0))))
    hi = jnp.isfinite(ub) & (z >= ub - tiny * jnp.maximum(1.0, jnp.abs(jnp.where(jnp.isfinite(ub), ub, 0))))
    return lo, hi


def max_step(z, dz, lb, ub, free):
    """Largest t >= 0 with lb <= z + t dz <= ub on the free variables, the blocking index and its bound."""
    down = free & (dz < 0)
    up = free & (dz > 0)
    safe = jnp.where(down | up, dz, 1.0)
    t = jnp.where(down, (lb - z) / safe, jnp.where(up, (ub - z) / safe, jnp.inf))
    t = jnp.maximum(t, 0.0)
    j = jnp.argmin(t)
    return t[j], j, jnp.where(dz[j] < 0, lb[j], ub[j])


def move(z, dz, t, t_max, j, bound_j, lb, ub):
    """z + t dz with t <= t_max; at t = t_max the blocking variable lands exactly on its bound.

    Scaling the whole step (rather than clipping components) keeps its direction (docs/solver.md:
    clipping one by one blew up); the final clip only removes round-off.
    """
    y = z + t * dz
    y = jnp.where((t >= t_max) & (jnp.arange(z.shape[0]) == j), bound_j, y)
    return jnp.clip(y, lb, ub)
