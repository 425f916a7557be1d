"""The KKT system of an NLP on the active set of a returned point: shared by the implicit adjoint
(`_adjoint.py`) and the Newton polish (`_polish.py`).

With the active set fixed, the variables held at a bound pinned and the active inequalities d_A treated as
equalities, the free variables x_F and the multipliers nu = (lambda, mu_A) satisfy

    grad_F L(x, nu) = 0,   g_A(x) = (c, d_A)(x) = 0,   L = f + lambda^T c + mu^T d,

whose Jacobian in (x_F, nu) is the KKT matrix K = [[H_FF, J_AF^T], [J_AF, 0]] (Nocedal and Wright,
"Numerical Optimization", 2nd ed., section 16.1). It is assembled over all variables and constraints, with
identity rows for the pinned variables and the inactive inequalities, so that its shape does not depend on
the active set.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._nlp import NLP
from ._solution import Multipliers


class Functions:
    """The NLP's functions with absent constraints as empty arrays, in the solve's dtype."""

    def __init__(self, nlp: NLP, me: int, mi: int, dtype):
        self.nlp, self.me, self.mi, self.dtype = nlp, me, mi, dtype

    def objective(self, x):
        return jnp.asarray(self.nlp.objective(x), self.dtype)

    def constraints(self, x):
        c = jnp.asarray(self.nlp.eq(x), self.dtype) if self.me else jnp.zeros((0,), self.dtype)
        d = jnp.asarray(self.nlp.ineq(x), self.dtype) if self.mi else jnp.zeros((0,), self.dtype)
        return jnp.concatenate([c, d])

    def lagrangian_gradient(self, x, nu):
        """grad f + J^T nu, by one reverse pass over the constraints."""
        _, pullback = jax.vjp(self.constraints, x)
        (jt_nu,) = pullback(nu)
        return jax.grad(self.objective)(x) + jt_nu

    def lagrangian_hessian(self, x, nu):
        """The Hessian of L in x, forward-over-reverse (n passes), symmetrised."""
        hessian = jax.jacfwd(lambda y: self.lagrangian_gradient(y, nu))(x)
        return 0.5 * (hessian + hessian.T)

    def jacobian(self, x):
        """The constraints' Jacobian, from the NLP's own Jacobians where it supplies them (as ESGRA)."""
        n = x.shape[0]
        parts = []
        nlp = self.nlp
        for count, func, jac in ((self.me, nlp.eq, nlp.eq_jac), (self.mi, nlp.ineq, nlp.ineq_jac)):
            if count == 0:
                parts.append(jnp.zeros((0, n), self.dtype))
            elif jac is not None:
                parts.append(jnp.asarray(jac(x), self.dtype))
            else:
                parts.append(jax.jacfwd(lambda y, func=func: jnp.asarray(func(y), self.dtype))(x))
        return jnp.concatenate(parts, axis=0)


def bound(value, n, fill, dtype):
    """A bound of the NLP as an (n,) array (fill where the NLP has none)."""
    return jnp.full((n,), fill, dtype) if value is None else jnp.asarray(value, dtype)


class ActiveSet(eqx.Module):
    """The active set of a returned point, read from its multipliers (ESGRA zeroes the multipliers of what
    it does not hold); a fixed variable (lower = upper) is pinned whatever its multipliers' signs."""

    fixed: Array
    pin_lo: Array
    pin_up: Array
    active: Array  # (m_e + m_i,): every equality, and the inequalities whose multiplier is non-zero

    @property
    def pinned(self):
        return self.pin_lo | self.pin_up

    @property
    def free(self):
        return ~self.pinned

    @staticmethod
    def of(mult: Multipliers, lower, upper) -> ActiveSet:
        fixed = jnp.isfinite(lower) & (lower == upper)
        pin_lo = (mult.lower != 0) | fixed
        pin_up = (mult.upper != 0) & ~pin_lo
        me = mult.eq.shape[0]
        active = jnp.concatenate([jnp.ones((me,), bool), mult.ineq != 0])
        return ActiveSet(fixed, pin_lo, pin_up, active)


def kkt_matrix(hessian, jac, active_set: ActiveSet):
    """The symmetric KKT matrix over all variables and constraints, and its symmetric equilibration.

    Returns:
        (kkt, scale): scale[:, None] * kkt * scale[None, :] has rows of largest entry 1 (its inertia is
        that of kkt, by Sylvester's law), so that tests of its eigenvalues do not depend on the relative
        scaling of the Hessian and the Jacobian rows.
    """
    dtype = hessian.dtype
    free, pinned, active = active_set.free, active_set.pinned, active_set.active
    both = free[:, None] & free[None, :]
    a = jac * active[:, None] * free[None, :]
    top = jnp.concatenate([jnp.where(both, hessian, 0.0) + jnp.diag(pinned.astype(dtype)), a.T], axis=1)
    bottom = jnp.concatenate([a, jnp.diag((~active).astype(dtype))], axis=1)
    kkt = jnp.concatenate([top, bottom], axis=0)
    row = jnp.max(jnp.abs(kkt), axis=1)
    scale = jnp.where(row > 0, 1.0 / jnp.sqrt(jnp.where(row > 0, row, 1.0)), 1.0)
    return kkt, scale
