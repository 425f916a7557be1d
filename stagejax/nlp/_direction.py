"""Search directions of the gradient phase: tangent-space L-BFGS, Fletcher-Reeves, projected gradient.

Each direction starts from the projected gradient pg (the Lagrangian gradient grad f + A^T lambda on the
free variables, tangent to the linearised constraints) and keeps the result in that tangent space.
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, PyTree

from ._gram_solver import GramFactor
from ._jacobian import BlockJacobian, matvec, rmatvec
from ._state import GradientPhase

__all__ = ["AbstractDirection", "FletcherReeves", "LBFGS", "ProjectedGradient", "Tangent"]


class Tangent(eqx.Module):
    """Projector onto the tangent space of the constraints over the free variables:
    v -> v_F - A_F^T (A_F A_F^T)^{-1} A_F v_F."""

    jac: Array | BlockJacobian
    factor: GramFactor
    free: Array

    def __call__(self, v):
        """The projection of v, of shape (N,) or (N, q)."""
        mask = self.free[:, None] if v.ndim == 2 else self.free
        fv = v * mask
        return fv - mask * rmatvec(self.jac, self.factor.solve(matvec(self.jac, fv)))


class AbstractDirection(eqx.Module):
    """How the gradient phase turns the projected gradient into the search direction."""

    @abc.abstractmethod
    def init(self, z: Array) -> PyTree:
        """The empty memory of this direction.

        Arguments:
            z: the (augmented) iterate, for shape and dtype.

        Returns:
            A PyTree of arrays (None when the direction keeps no memory of its own).
        """

    @abc.abstractmethod
    def compute(self, *, z, grad, lam, jac, pg, Q, free, released, tangent: Tangent, previous: GradientPhase):
        """The search direction at the new point z of an accepted cycle.

        Arguments:
            z: the new point.
            grad: grad f there.
            lam: the multipliers there.
            jac: the Jacobian there.
            pg: the projected gradient there.
            Q: |pg|^2.
            free: the free variables there.
            released: whether a held variable was released there.
            tangent: the projector onto the tangent space there.
            previous: the gradient phase of the previous point.

        Returns:
            (direction, newton, memory): the direction (the step is -alpha times it), whether it is scaled
            so that the first trial step is alpha = 1, and the new memory.
        """

    def fallback_step(self, phase: GradientPhase) -> Array:
        """The first trial step of the cycle's retry along the projected gradient (`GradientFallback`).

        Arguments:
            phase: the gradient phase whose direction failed.

        Returns:
            The step size, or 0 for the first-cycle rule.
        """
        return jnp.zeros_like(phase.Q)

    def forget(self, memory: PyTree) -> PyTree:
        """The memory emptied, of the same shapes."""
        return jax.tree.map(jnp.zeros_like, memory)


def _free_set_changed(released, free, previous: GradientPhase):
    """Whether a direction built on the previous point must restart: the free set changed, or the previous
    point had no gradient (the first restoration's placeholder)."""
    return released | jnp.any(free != previous.free) | ~(previous.Q > 0)


class ProjectedGradient(AbstractDirection):
    """The projected gradient itself (steepest descent in the tangent space)."""

    def init(self, z):
        return None

    def compute(self, *, z, grad, lam, jac, pg, Q, free, released, tangent, previous):
        return pg, jnp.asarray(False), None


class FletcherReeves(AbstractDirection):
    """The conjugate-gradient direction of the paper's SGRA: pg + (Q / Q_prev) times the previous
    direction projected onto the current tangent space, restarted with pg when the free set changes or
    the candidate is not a descent direction."""

    def init(self, z):
        return None

    def compute(self, *, z, grad, lam, jac, pg, Q, free, released, tangent, previous):
        gamma = Q / previous.Q
        candidate = pg + gamma * tangent(previous.direction)
        restart = (
            _free_set_changed(released, free, previous) | ~(jnp.dot(pg, candidate) > 0) | ~jnp.isfinite(gamma)
        )
        return jnp.where(restart, pg, candidate), jnp.asarray(False), None


class _Pairs(eqx.Module):
    """The memory of L-BFGS."""

    s: Array  # (memory, N) steps, newest at index (count - 1) % memory
    y: Array  # (memory, N) changes of the Lagrangian gradient
    count: Array  # pairs stored so far (those older than memory are overwritten)


def _two_loop(pairs: _Pairs, g):
    """H g for the limited-memory BFGS inverse Hessian of the stored pairs (Nocedal's two-loop recursion).

    Both loops are scans over the pairs, newest first, so that a program holds one copy of each loop's
    body whatever the memory.
    """
    m = pairs.s.shape[0]
    used = jnp.minimum(pairs.count, m)
    order = (pairs.count - 1 - jnp.arange(m)) % m  # newest first
    s, y = pairs.s[order], pairs.y[order]
    valid = jnp.arange(m) < used

    def newest_to_oldest(q, pair):
        s_k, y_k, ok = pair
        rho = 1.0 / jnp.dot(y_k, s_k)
        a = jnp.where(ok, rho * jnp.dot(s_k, q), 0.0)
        return q - a * y_k, (rho, a)

    q, (rho, coef) = lax.scan(newest_to_oldest, g, (s, y, valid))
    yy = jnp.dot(y[0], y[0])
    gamma = jnp.where(used > 0, jnp.dot(s[0], y[0]) / yy, 1.0)

    def oldest_to_newest(out, pair):
        s_k, y_k, ok, rho_k, a = pair
        b = jnp.where(ok, rho_k * jnp.dot(y_k, out), 0.0)
        return out + jnp.where(ok, a - b, 0.0) * s_k, None

    out, _ = lax.scan(oldest_to_newest, gamma * q, (s, y, valid, rho, coef), reverse=True)
    return out


class LBFGS(AbstractDirection):
    """A limited-memory BFGS metric in the tangent space (beyond the paper's SGRA).

    The direction is H times the projected gradient, projected back onto the tangent space, and the first
    trial step is alpha = 1. The pairs are the steps of the accepted cycles (gradient step and restoration
    together) and the changes of the Lagrangian gradient grad f + A^T lambda with the new lambda, both
    projected onto the current tangent space; the memory is emptied when the free set changes. It turns
    the slow linear tail of an ill-conditioned problem into a superlinear one (docs/solver.md).

    Arguments:
        memory: the number of (step, gradient change) pairs kept.

    Raises:
        ValueError: when `memory` is not a positive integer.
    """

    memory: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        if isinstance(self.memory, bool) or not isinstance(self.memory, int) or self.memory < 1:
            raise ValueError(
                f"LBFGS(memory={self.memory!r}) must be a positive integer; for a direction without a "
                "quasi-Newton metric use FletcherReeves() or ProjectedGradient()."
            )

    def init(self, z):
        zeros = jnp.zeros((self.memory, z.shape[0]), z.dtype)
        return _Pairs(zeros, zeros, jnp.asarray(0))

    def compute(self, *, z, grad, lam, jac, pg, Q, free, released, tangent, previous):
        restart = _free_set_changed(released, free, previous)
        old: _Pairs = previous.memory
        # The new pair: the accepted step and the change of the Lagrangian gradient at this cycle's lambda,
        # both in the current tangent space: the metric acts on tangent directions only, and the
        # restoration's normal correction would otherwise pollute the curvature pairs.
        raw_change = grad + rmatvec(jac, lam) - previous.objective_gradient - rmatvec(previous.jac, lam)
        pair = tangent(jnp.stack([z - previous.point, raw_change], axis=1))
        step, change = pair[:, 0], pair[:, 1]
        sy = jnp.dot(step, change)
        curved = sy > 1e-12 * jnp.linalg.norm(step) * jnp.linalg.norm(change)
        keep = ~restart & curved
        slot = old.count % self.memory
        pairs_s = jnp.where(keep, lax.dynamic_update_index_in_dim(old.s, step, slot, 0), old.s)
        pairs_y = jnp.where(keep, lax.dynamic_update_index_in_dim(old.y, change, slot, 0), old.y)
        count = jnp.where(restart, 0, old.count + keep.astype(old.count.dtype))
        pairs_s = jnp.where(restart, jnp.zeros_like(pairs_s), pairs_s)
        pairs_y = jnp.where(restart, jnp.zeros_like(pairs_y), pairs_y)
        pairs = _Pairs(pairs_s, pairs_y, count)
        # Back onto the tangent space (round-off and the pairs' residual normal parts).
        hg = tangent(_two_loop(pairs, pg))
        usable = (count > 0) & (jnp.dot(pg, hg) > 0) & jnp.all(jnp.isfinite(hg))
        return jnp.where(usable, hg, pg), usable, pairs

    def fallback_step(self, phase: GradientPhase) -> Array:
        # The scale gamma = s^T y / y^T y of the newest pair: the initial inverse Hessian of the recursion,
        # a Barzilai-Borwein step in the gradient's own units.
        pairs: _Pairs = phase.memory
        newest = (pairs.count - 1) % self.memory
        s_new, y_new = pairs.s[newest], pairs.y[newest]
        gamma = jnp.dot(s_new, y_new) / jnp.dot(y_new, y_new)
        return jnp.where((pairs.count > 0) & jnp.isfinite(gamma) & (gamma > 0), gamma, 0.0)
